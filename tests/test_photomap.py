"""A photo folder with no map: its region spec, the camera street graph, the no-map config, the poses' checksum."""

from __future__ import annotations

import json

import networkx as nx
import numpy as np
import pytest

from spotter.config import SpotterConfig
from spotter.errors import InputError
from spotter.photomap import LINK_M, MERGE_M, camera_graph, given_settings, no_map_config, photo_map
from spotter.region import RegionSpec, load_map, map_for_build, resolve_config

EPSG = 32631


def _folder(root, positions) -> str:
    """A posed-photo folder with one tiny image per camera centre, each camera looking north."""
    import cv2

    from spotter.imagery.folder import COLUMNS

    (root / "images").mkdir(parents=True)
    rows = [",".join(COLUMNS)]
    R = [1, 0, 0, 0, 0, -1, 0, 1, 0]  # x right = east, y down, z forward = north
    for k, (e, n) in enumerate(positions):
        cv2.imwrite(str(root / "images" / f"p{k}.png"), np.zeros((8, 8, 3), np.uint8))
        rows.append(",".join(map(str, [f"p{k}.png", 8, 8, 6.0, 6.0, 4.0, 4.0, EPSG, e, n, 1.6, *R])))
    (root / "poses.csv").write_text("\n".join(rows) + "\n")
    return str(root)


def test_camera_graph_merges_links_and_connects():
    # a walk of 5 photos 2 m apart, a near-duplicate 0.4 m from the first, and a second group 100 m away
    walk = [(430000.0 + 2 * k, 4580000.0) for k in range(5)]
    far = [(430100.0, 4580000.0), (430102.0, 4580000.0)]
    g = camera_graph(np.array([*walk, (430000.4, 4580000.0), *far]), EPSG)
    assert g.number_of_nodes() == 7  # the near-duplicate merged (closer than MERGE_M)
    assert nx.is_connected(g)  # the spanning tree joins the far group, 92 m beyond LINK_M
    lengths = sorted(d["length"] for _, _, d in g.edges(data=True))
    assert max(lengths) == pytest.approx(92.0) and sum(1 for v in lengths if v > LINK_M) == 1
    # each walk photo links to its nearest neighbours within LINK_M: more than a chain
    assert g.number_of_edges() > g.number_of_nodes() - 1
    assert all("geometry" in d and d["highway"] == "photos" for _, _, d in g.edges(data=True))
    # stable ids: the same positions give the same graph
    again = camera_graph(np.array([*far, *walk]), EPSG)
    assert set(again.nodes) <= set(g.nodes) and MERGE_M == 1.0


def test_camera_graph_of_one_photo_has_no_edges():
    g = camera_graph(np.array([[430000.0, 4580000.0]]), EPSG)
    assert g.number_of_nodes() == 1 and g.number_of_edges() == 0


def test_photo_folder_spec_and_map(tmp_path):
    root = _folder(tmp_path / "survey", [(430000.0, 4580000.0), (430003.0, 4580000.0), (430006.0, 4580001.0)])
    spec = RegionSpec.make(None, None, None, f"folder:{root}")
    assert (spec.name, spec.region, spec.osm, spec.has_map) == ("survey", None, None, False)
    assert RegionSpec.from_dict(json.loads(json.dumps(spec.to_dict()))) == spec
    mapdata = load_map(spec, SpotterConfig())
    assert mapdata.epsg == EPSG and mapdata.buildings == [] and mapdata.roads.number_of_nodes() == 3
    assert mapdata.source.name == "folder:survey" and map_for_build(spec, mapdata) is None
    # the map source is the pose file: a changed pose changes it
    before = photo_map(root, "survey").source.sha256
    text = (tmp_path / "survey" / "poses.csv").read_text().replace("430006.0", "430007.0")
    (tmp_path / "survey" / "poses.csv").write_text(text)
    assert photo_map(root, "survey").source.sha256 != before
    assert RegionSpec.make("eixample", None, None, f"folder:{root}").has_map  # with a map: the usual path
    with pytest.raises(InputError, match="^imagery folder not found: nope$"):
        RegionSpec.make(None, None, None, "folder:nope")
    with pytest.raises(InputError, match="a photo folder alone takes every photo"):
        RegionSpec.make(None, None, "2,41,3,42", f"folder:{root}")
    with pytest.raises(InputError, match=r"^give exactly one of --region or --osm \(or neither, with --imagery"):
        RegionSpec.make(None, None, None, "gsv")


def test_no_map_config_swaps_defaults_and_refuses_explicit_map_settings(tmp_path):
    cfg = no_map_config(SpotterConfig(), {})
    assert (cfg.lift.mask, cfg.lift.depth) == ("none", "multiview")
    kept = no_map_config(SpotterConfig().override({"lift": {"mask": "langsam", "depth": "depthmap"}}), {})
    assert (kept.lift.mask, kept.lift.depth) == ("langsam", "depthmap")
    with pytest.raises(InputError, match=r"^lift.depth 'raycast' needs a map \(OSM buildings\)"):
        no_map_config(SpotterConfig(), {"lift": {"depth": "raycast"}})
    with pytest.raises(InputError, match=r"^lift.mask 'map' needs a map .* \(masks 'none' then\)$"):
        no_map_config(SpotterConfig(), {"lift": {"mask": "map"}})
    conf = tmp_path / "c.yaml"
    conf.write_text("lift:\n  depth: raycast\nfeatures:\n  backend: sift\n")
    assert given_settings(str(conf), {"features": {"db_max_keypoints": 9}}) == {
        "lift": {"depth": "raycast"},
        "features": {"backend": "sift", "db_max_keypoints": 9},
    }
    spec = RegionSpec(name="x", imagery="folder:/x")
    with pytest.raises(InputError, match="lift.depth 'raycast' needs a map"):
        resolve_config(spec, SpotterConfig.load(conf), given_settings(str(conf)))
    assert resolve_config(RegionSpec(name="e", region="eixample"), SpotterConfig(), {}) == SpotterConfig()
