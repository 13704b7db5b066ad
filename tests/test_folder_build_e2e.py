"""Issue 14's folder done-when through the CLI: `spotter build --imagery folder:PATH` with no OSM file, then
`spotter localize` of held-back photos of the same scene, scored by their raw PnP positions against the truth.

The photos are rendered by the simulator (`spotter.sim.photos`: 11 hand-held 640x480 photos, 70° field of view,
every 2 m along an Eixample street, each turned and pitched a little; 5 more held back between them, 1 m nearer or
farther from the facade and turned about 12°). From there on it is the path real photos take: the folder provider
reads images/ and poses.csv, the build has no map (multiview lifting, no masks, no facade filter, a street graph
from the camera centres), and the localizer reads the catalog. Measured on this scene (docs/bench/folder-build.json,
2026-12-16): every held-back photo got a raw PnP position with GPS, 1.9-4.5 cm from the true camera centre (median
4.1 cm); GPS-free is held to the same bounds.
"""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from spotter.catalog.folder import Catalog
from spotter.tiles.store import read_tile

MEDIAN_M, MAX_M = 0.08, 0.15  # measured with GPS: median 4.1 cm, worst 4.5 cm


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from spotter.sim.city import SimCity
    from spotter.sim.photos import write_photo_scene

    city = SimCity.build("eixample", 0, map_error="none")
    return write_photo_scene(city, tmp_path_factory.mktemp("photo-scene"))


def _ok(res):
    assert res.code == 0, res.out[-2000:] + res.err[-2000:]
    return res


def _pnp_errors(traj, held) -> dict[str, float | None]:
    truth = json.loads((held / "poses.json").read_text())["frames"]
    out = {}
    with open(traj, newline="") as fh:
        for row in csv.DictReader(fh):
            c = truth[row["frame"]]
            has = row["pnp_easting"] != ""
            e, n = (float(row["pnp_easting"]), float(row["pnp_northing"])) if has else (np.nan, np.nan)
            out[row["frame"]] = float(np.hypot(e - c[0], n - c[1])) if has else None
    return out


@pytest.mark.slow
def test_folder_alone_builds_with_no_map_and_localizes_held_back_photos(scene, run_cli, tmp_path):
    cat = tmp_path / "catalog"
    res = _ok(run_cli("build", "--imagery", f"folder:{scene.photos}", "--catalog", cat, "--workers", 1))
    built = json.loads(res.out)
    assert built["failed"] == {} and built["viewpoints"] == len(scene.cameras) == 11
    assert built["region"] == "photos" and built["landmark_error_m"] is None  # no simulated truth on this path

    catalog = Catalog.open(cat)
    region = catalog.info()["regions"]["photos"]
    assert region["spec"]["region"] is None and region["spec"]["osm"] is None
    assert region["osm"]["name"] == "folder:photos"  # the map source is the pose file
    assert (region["config"]["lift"]["mask"], region["config"]["lift"]["depth"]) == ("none", "multiview")
    (rec,) = catalog.records()
    tile = read_tile(catalog.tile_path(rec.tile_id))
    a = tile.attrs
    assert (a["mask_backend"], a["depth_backend"]) == ("none", "multiview")
    assert a["counts"]["lifted"] == a["counts"]["facade"] == a["counts"]["consistent"] > 2000  # no facade filter
    assert a["focal_px"] == pytest.approx(scene.cameras[0].K.fx, abs=1e-3)
    # the street graph is the camera centres: 11 nodes, connected
    assert len(tile.graph.node_id) == 11 and len(tile.graph.edges) >= 10
    np.testing.assert_allclose(
        np.sort(tile.graph.node_xy[:, 0]), np.sort([c.pose.C[0] for c in scene.cameras]), atol=1e-6
    )

    for mode in ("gps", "free"):
        out = tmp_path / f"{mode}.csv"
        _ok(run_cli("localize", "--db", cat, "--sequence", scene.held, "--mode", mode, "--out", out))
        errors = _pnp_errors(out, scene.held)
        assert len(errors) == len(scene.held_cameras) == 5
        assert all(e is not None for e in errors.values()), (mode, errors)
        values = np.array(list(errors.values()))
        assert np.median(values) <= MEDIAN_M and values.max() <= MAX_M, (mode, errors)

    # nothing is stale on a second look: the poses' checksum stands in for the OSM file's
    assert json.loads(_ok(run_cli("refresh", "--catalog", cat)).out) == {"stale": {}, "builds": []}


def test_map_only_settings_are_refused_in_one_line(run_cli, tmp_path):
    """Before anything is read or started: the photo folder is not even opened."""
    cat, photos = tmp_path / "catalog", tmp_path / "photos"
    photos.mkdir()
    for setting, instead in (("depth: raycast", "lifting 'multiview'"), ("mask: map", "masks 'none'")):
        conf = tmp_path / "map-only.yaml"
        conf.write_text(f"lift:\n  {setting}\n")
        res = run_cli("build", "--imagery", f"folder:{photos}", "--catalog", cat, "--config", conf)
        key, value = setting.split(": ")
        assert res.code == 2, res.err
        assert res.err == (
            f"spotter: error: lift.{key} '{value}' needs a map (OSM buildings), and a folder build with no --osm or "
            f"--region has none: give --osm FILE, or leave lift.{key} out ({instead} then)\n"
        )
    res = run_cli("build", "--imagery", f"folder:{photos}", "--catalog", cat, "--bbox", "2.1,41.3,2.2,41.4")
    assert res.code == 2 and "a photo folder alone takes every photo" in res.err
    res = run_cli("build", "--imagery", "sim", "--catalog", cat)
    assert res.err == "spotter: error: give exactly one of --region or --osm (or neither, with --imagery folder:PATH)\n"
    assert not cat.exists()
