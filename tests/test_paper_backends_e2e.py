"""Issue 14's done-when through the CLI: `spotter build` of a tiny simulated region with the paper's backends from
tiny random checkpoints in the published formats, then `spotter localize` of a short sequence from it.

The networks are random, so accuracy is not asserted: the path through the Dask workers, the shapes, the tile
attributes and catalog records (backends, weight checksums) and the one-line refusal of other weights are.
Kept small: 3 viewpoints of 320x240 in one tile of central Helsinki, a 2 s sequence (10 frames) at 320x180.
"""

from __future__ import annotations

import csv
import json

import pytest
import yaml

from spotter.catalog.folder import Catalog
from spotter.config import SpotterConfig
from spotter.fileio import sha256_file
from spotter.tiles.store import read_tile
from spotter.weights import path_sha256
from tests import checkpoints as ck

pytestmark = pytest.mark.slow

BOX = "24.9415,60.1696,24.9435,60.1706"
# one view per sample, samples 40 m apart at least: 3 viewpoints in one tile
SMALL = {
    "sampling": {"spacing_m": 60.0, "views_segment": 1, "views_intersection": 1, "dedup_radius_m": 40.0},
    "imagery": {"width": 320, "height": 240},
    "features": {"db_max_keypoints": 256},
}


def _ok(res):
    assert res.code == 0, res.out[-2000:] + res.err[-2000:]
    return res


def _write_config(path, sections: dict) -> dict:
    merged = {k: {**SMALL.get(k, {}), **sections.get(k, {})} for k in {*SMALL, *sections}}
    path.write_text(yaml.safe_dump(merged))
    return merged


def _build(run_cli, root, city, name: str, sections: dict):
    """`spotter build` of the world's city with these config sections: (config, catalog folder, build summary)."""
    conf, cat = root / f"{name}.yaml", root / f"cat-{name}"
    cfg = SpotterConfig.from_dict(_write_config(conf, sections))
    res = run_cli("build", "--region", city, "--imagery", "sim", "--catalog", cat, "--workers", 1, "--config", conf)
    return conf, cfg, cat, json.loads(_ok(res).out)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """The tiny city and one short query sequence through it."""
    from spotter.cli import main

    root = tmp_path_factory.mktemp("paper")
    city, seqs = root / "city", root / "seqs"
    for args in (
        ("sim", "city", "--layout", "helsinki", "--bbox", BOX, "--map-error", "none", "--seed", 0, "--out", city),
        ("sim", "sequences", "--city", city, "--count", 1, "--seconds", 2, "--seed", 1, "--width", 320)
        + ("--height", 180, "--out", seqs),
    ):
        with pytest.raises(SystemExit) as done:
            main([str(a) for a in args])
        assert done.value.code == 0
    return root, city, seqs / "seq_000"


def test_paper_backends_build_and_localize_through_the_cli(world, run_cli):
    root, city, seq = world
    w = {
        "sp": ck.superpoint_checkpoint(root / "superpoint_v1.pth"),
        "lg": ck.lightglue_checkpoint(root / "superpoint_lightglue.pth"),
        "nv": ck.netvlad_checkpoint(root / "netvlad.pth.tar"),
        "gd": ck.grounding_dino_folder(root / "grounding-dino"),
        "sam": ck.sam_folder(root / "sam"),
        "depth": ck.depth_anything_folder(root / "depth-anything"),
    }
    sections = {
        "features": {
            "backend": "superpoint",
            "weights_path": str(w["sp"]),
            "matcher": "lightglue",
            "matcher_weights_path": str(w["lg"]),
        },
        "global_desc": {"backend": "netvlad", "weights_path": str(w["nv"])},
        "lift": {
            "mask": "langsam",
            "langsam_detector": str(w["gd"]),
            "langsam_segmenter": str(w["sam"]),
            "depth": "depthmap",
            "depth_model": str(w["depth"]),
        },
    }
    conf, cfg, cat, built = _build(run_cli, root, city, "paper", sections)
    assert built["failed"] == {} and built["codebook_id"] == "" and len(built["built"]) == 1
    assert built["viewpoints"] == 3 and built["viewpoint_failures"] == 0

    expected = {
        "features": sha256_file(w["sp"]),
        "matcher": sha256_file(w["lg"]),
        "global": sha256_file(w["nv"]),
        "mask_detector": path_sha256(w["gd"]),
        "mask_segmenter": path_sha256(w["sam"]),
        "depth_model": path_sha256(w["depth"]),
    }
    (rec,) = Catalog.open(cat).records()
    tile = read_tile(Catalog.open(cat).tile_path(rec.tile_id))
    a = tile.attrs
    assert (a["feature_backend"], a["matcher"], a["global_backend"]) == ("superpoint", "lightglue", "netvlad")
    assert (a["mask_backend"], a["depth_backend"], a["codebook_id"]) == ("langsam", "depthmap", "")
    assert a["weights_sha256"] == expected and json.loads(rec.weights_sha256) == expected
    assert rec.config_hash == a["config_hash"] == cfg.hash()
    assert tile.n_viewpoints == 3 and tile.global_desc.shape == (3, 32)  # the checkpoint's WPCA size
    assert tile.kp_desc.shape[1] == 256 and tile.kp_xyz.shape == (len(tile.kp_xy), 3)

    out = root / "traj.csv"
    _ok(run_cli("localize", "--db", cat, "--sequence", seq, "--mode", "gps", "--out", out, "--config", conf))
    with open(out, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["frame"]) for r in rows] == list(range(10))
    assert {"lat", "lon", "status", "inliers", "pnp_easting"} <= set(rows[0])

    # a localizer with other NetVLAD or SuperPoint weights refuses the database in one line
    other = ck.netvlad_checkpoint(root / "other-netvlad.pth", seed=1)
    for key, section, path, role in (
        ("nv", "global_desc", other, "global"),
        ("sp", "features", ck.superpoint_checkpoint(root / "other-sp.pth", seed=1), "features"),
    ):
        changed = {**sections, section: {**sections[section], "weights_path": str(path)}}
        bad = root / f"other-{key}.yaml"
        _write_config(bad, changed)
        res = run_cli("localize", "--db", cat, "--sequence", seq, "--mode", "gps", "--out", out, "--config", bad)
        assert res.code == 2 and len(res.err.strip().splitlines()) == 1, res.err
        assert f"was built with other {role} weights (sha256 {expected[role][:12]})" in res.err


def test_aliked_lightglue_from_the_wheel_with_a_vlad_codebook(world, run_cli):
    from spotter.vision.features.lightglue_weights import lightglue_wheel_file

    root, city, seq = world
    sections = {
        "features": {"backend": "aliked", "matcher": "lightglue"},
        "global_desc": {"clusters": 8, "pca_dim": 0, "codebook_samples": 2000, "codebook_images": 3},
    }
    conf, cfg, cat, built = _build(run_cli, root, city, "aliked", sections)
    assert built["failed"] == {} and built["codebook_id"] and built["viewpoints"] == 3
    expected = {
        "features": sha256_file(lightglue_wheel_file("aliked-n16.pth", "aliked")),
        "matcher": sha256_file(lightglue_wheel_file("aliked_lightglue.pth", "lightglue for aliked")),
    }
    catalog = Catalog.open(cat)
    (rec,) = catalog.records()
    tile = read_tile(catalog.tile_path(rec.tile_id))
    assert tile.attrs["weights_sha256"] == expected and json.loads(rec.weights_sha256) == expected
    assert rec.codebook_id == tile.attrs["codebook_id"] == built["codebook_id"] and rec.config_hash == cfg.hash()
    assert tile.kp_desc.shape[1] == 128 and tile.global_desc.shape == (3, 8 * 128)

    out = root / "traj-aliked.csv"
    _ok(run_cli("localize", "--db", cat, "--sequence", seq, "--mode", "gps", "--out", out, "--config", conf))
    with open(out, newline="") as fh:
        assert [int(r["frame"]) for r in csv.DictReader(fh)] == list(range(10))

    other = ck.lightglue_checkpoint(root / "other-aliked-lightglue.pth", features="aliked", seed=1)
    bad = root / "other-matcher.yaml"
    _write_config(bad, {**sections, "features": {**sections["features"], "matcher_weights_path": str(other)}})
    res = run_cli("localize", "--db", cat, "--sequence", seq, "--mode", "gps", "--out", out, "--config", bad)
    assert res.code == 2 and f"was built with other matcher weights (sha256 {expected['matcher'][:12]})" in res.err
