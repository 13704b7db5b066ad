"""Issue 18's done-when for Mapillary, through the CLI against the simulator's Mapillary emulator: a Mapillary build
of a simulated region localizes a sequence, and a provider-driven refresh (`spotter refresh --ask-imagery`)
rebuilds exactly the tile whose area got newer imagery.

Kept small for CI: about 180 m of central Helsinki (3 tiles, 88 planned viewpoints), one 4 s sequence at 640x360, one
Dask worker. The world is the ideal one (`--map-error none`), like issue 7's localizer targets; the emulator's
honesty about reported poses in the `typical` world is tested in tests/test_imagery_mapillary.py.
"""

from __future__ import annotations

import json

import pytest

from spotter.catalog.folder import Catalog
from spotter.geo import TileKey
from spotter.sim.capture import StreetViewSim
from spotter.sim.city import load_region
from spotter.sim.mapillary import SEARCH_PATH, MapillaryWorld, serve_mapillary

pytestmark = pytest.mark.slow

BOX = "24.9412,60.1694,24.9443,60.1711"
TOKEN = "MLY|e2e|never-to-be-seen-9876543210"


def _ok(res):
    assert res.code == 0, res.out[-2000:] + res.err[-2000:]
    return res


def test_mapillary_build_localizes_a_sequence_and_refresh_rebuilds_the_recaptured_tile(run_cli, tmp_path, monkeypatch):
    city, seqs, cat = tmp_path / "city", tmp_path / "seqs", tmp_path / "cat"
    _ok(
        run_cli("sim", "city", "--layout", "helsinki", "--bbox", BOX, "--map-error", "none", "--seed", 0, "--out", city)
    )
    shape = ("--width", 640, "--height", 360)  # what the localizer works at: a quarter of the default's rendering
    _ok(run_cli("sim", "sequences", "--city", city, "--count", 1, "--seconds", 4, "--seed", 1, *shape, "--out", seqs))
    seq = seqs / "seq_000"
    world = MapillaryWorld(StreetViewSim(load_region(str(city)), seed=0), width=640, height=480)
    with serve_mapillary(world) as server:
        monkeypatch.setenv("SPOTTER_MAPILLARY_BASE_URL", server.url)
        monkeypatch.setenv("SPOTTER_MAPILLARY_TOKEN", TOKEN)
        built = json.loads(
            _ok(run_cli("build", "--region", city, "--imagery", "mapillary", "--catalog", cat, "--workers", 1)).out
        )
        before = {r.tile_id: r for r in Catalog.open(cat).records()}
        tiles = sorted(before)
        assert built["failed"] == {} and [b["tile_id"] for b in built["built"]] == tiles and len(tiles) == 3
        assert (
            built["viewpoints"] - built["viewpoint_failures"] >= 70
        )  # most viewpoints have an image looking their way

        traj = tmp_path / "traj.csv"
        _ok(run_cli("localize", "--db", cat, "--sequence", seq, "--mode", "gps", "--out", traj))
        scores = json.loads(_ok(run_cli("evaluate", "--pred", traj, "--gt", seq / "gt.csv", "--json")).out)
        assert scores["frames"] == 20 and scores["r5"] >= 0.5, scores

        # a new capture run over one tile's area: the provider is asked once per tile, and only that tile is rebuilt
        tid = tiles[0]
        world.recapture(TileKey.parse(tid).bounds, "2026-11-03")
        n = len(server.log)
        refreshed = json.loads(_ok(run_cli("refresh", "--catalog", cat, "--ask-imagery", "--workers", 1)).out)
        asks = [r for r in server.log[n:] if r.path == SEARCH_PATH and "start_captured_at" in r.params]
    assert sorted(refreshed["stale"]) == [tid] and "newer imagery (2026-11-03 > " in refreshed["stale"][tid][0]
    assert [b["tile_id"] for build in refreshed["builds"] for b in build["built"]] == [tid]
    assert len(asks) == len(tiles)  # asked once, before any server starts; the flow gets the answer
    after = {r.tile_id: r for r in Catalog.open(cat).records()}
    assert after[tid].capture_date_max == "2026-11-03" and after[tid].sha256 != before[tid].sha256
    assert all(after[t] == before[t] for t in tiles[1:])
