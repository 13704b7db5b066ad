"""Load: the localizer runs 10 000 real simulator frames with flat memory, and the tile cache never exceeds its bound.

In the honest `typical` world (the map the pipeline gets carries OSM error), a simulated Eixample walk of 40 s
(200 distinct 320x180 frames at 5 FPS) is rendered by `spotter.sim.sequences`,
and a small database of the viewpoints within 40 m of it is built by the functions the build tasks run
(`spotter.pipeline` underneath, no Prefect or Dask). A 10 000-row frames.csv walks those frames back and forth
(ping-pong, so the track stays continuous; timestamps keep increasing; each frame keeps its GPS fix and the
odometry step is reversed on the way back). Every one of the 10 000 frames is read, extracted and localized:
nothing is cached between frames but what the engine caches itself. Numbers are printed for the report.

The walker walks backwards on the return passes, so the walking-direction prior (GPS heading) points away from
where the camera looks: the test turns that prior off (`heading_max_dev_deg` 180). Settings that keep 10 000
frames affordable on 2 shared cores: 256 query keypoints, top-5 candidates, 300 PnP RANSAC iterations, and
one thread for torch, OpenCV and BLAS (threadpoolctl: OpenBLAS's own threads made each tiny mutual-nearest-
neighbour product ~20x slower on busy cores).
"""

from __future__ import annotations

import csv
import math
import resource
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import psutil
import pytest
import shapely
from shapely.geometry import LineString
from threadpoolctl import threadpool_limits

from spotter.catalog.folder import Catalog
from spotter.config import SpotterConfig
from spotter.flows.build_region import staged_from_summary
from spotter.geo import Projector
from spotter.localize.run import localize_sequence
from spotter.localize.sequence import read_ground_truth
from spotter.localize.tilestore import TileStore
from spotter.region import RegionSpec, load_map
from spotter.sim.city import SimCity
from spotter.sim.sequences import QueryCamera, write_sequences
from spotter.tasks.build import build_one_tile, viewpoints_to_params
from spotter.tasks.codebook import sample_viewpoints, train_region_codebook
from spotter.tiling import plan_region

N_FRAMES = 10_000
SECONDS = 40.0
CORRIDOR_M = 40.0  # database viewpoints within this distance of the walk
CFG = SpotterConfig().override(
    {
        "sampling": {"spacing_m": 10.0},
        "imagery": {"width": 320, "height": 320},
        "features": {"db_max_keypoints": 1024, "query_max_keypoints": 256},
        "global_desc": {"clusters": 16, "pca_dim": 0, "codebook_images": 24},
        "tiles": {"size_m": 50.0},
        "localizer": {
            "tile_cache_size": 4,
            "top_k": 5,
            "batch_size": 1,
            "pnp_iterations": 300,
            "heading_max_dev_deg": 180.0,
        },
    }
)
# Measured in this test (2026-12-16, 2 shared cores): of the 10 000 frames 0.547 were localized by PnP within 5 m
# of the truth and 0.887 had their output position within 5 m; the GPS fixes alone (1 Hz, so on 20 % of the
# frames; median error 9.4 m) put 0.045 of the frames within 5 m. The thresholds leave a margin below those.
MIN_LOCALIZED_5M = 0.40
MIN_POSITION_5M = 0.75
MAX_RSS_GROWTH_MIB = 40.0  # from frame 2000 (warm) to frame 10 000; measured 3.1 MiB (the per-frame results)


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict:
    """A sim city, a rendered walk through it and a catalog of the viewpoints along that walk."""
    root = tmp_path_factory.mktemp("load")
    city = SimCity.build("eixample", 0, map_error="typical")
    city.save(root / "city")
    walk = write_sequences(
        city, root / "walk", count=1, seconds=SECONDS, gps_sigma=5.0, seed=3, camera=QueryCamera(320, 180)
    )[0]
    proj = Projector(city.map.epsg)
    truth = np.array([proj.to_utm(g.lat, g.lon) for g in read_ground_truth(walk / "gt.csv")], dtype=float)
    path = LineString(truth)
    spec = RegionSpec.make(str(root / "city"), None, None, "sim")
    groups = {
        tid: near
        for tid, vps in plan_region(load_map(spec, CFG), CFG).items()
        if (near := [v for v in vps if path.distance(shapely.Point(v.easting, v.northing)) <= CORRIDOR_M])
    }
    cat = Catalog.create(root / "catalog")
    sample = viewpoints_to_params(sample_viewpoints(groups, CFG.global_desc.codebook_images))
    codebook_id = train_region_codebook(sample, spec.to_dict(), str(cat.root), CFG.to_dict())
    summaries = [
        build_one_tile(
            tid, viewpoints_to_params(groups[tid]), spec.to_dict(), str(cat.root), CFG.to_dict(), codebook_id
        )
        for tid in sorted(groups)
    ]
    cat.publish([staged_from_summary(s) for s in summaries])
    return {"root": root, "walk": walk, "truth": truth, "catalog": cat.root, "tiles": len(groups)}


def ping_pong(n_distinct: int, n: int) -> np.ndarray:
    """Frame indices 0, 1, ..., n_distinct-1, n_distinct-2, ..., 0, 1, ... (n of them)."""
    cycle = np.r_[np.arange(n_distinct), np.arange(n_distinct - 2, 0, -1)]
    return np.resize(cycle, n)


def write_long_sequence(walk: Path, out: Path, n: int) -> np.ndarray:
    """A sequence folder of `n` frames that walks `walk`'s frames back and forth; returns the source index of each."""
    with open(walk / "frames.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    fps = 1.0 / (float(rows[1]["t"]) - float(rows[0]["t"]))
    order = ping_pong(len(rows), n)
    out.mkdir(parents=True)
    (out / "frames").symlink_to((walk / "frames").resolve())
    (out / "camera.json").write_text((walk / "camera.json").read_text())
    with open(out / "frames.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        for k, src in enumerate(order):
            row = dict(rows[src], frame=str(k), t=f"{k / fps:.3f}", odo_dx="", odo_dy="")
            if k > 0:  # the step from the previous frame: forward as recorded, backward reversed
                prev = order[k - 1]
                step = rows[src] if src == prev + 1 else rows[prev]
                sign = 1.0 if src == prev + 1 else -1.0
                if step["odo_dx"]:
                    row.update(
                        odo_dx=f"{sign * float(step['odo_dx']):.4f}", odo_dy=f"{sign * float(step['odo_dy']):.4f}"
                    )
            w.writerow(row)
    return order


@pytest.mark.slow
@pytest.mark.timeout(1800)  # includes the module's database build; ~6 CPU-minutes, 20 wall-minutes at load 15
def test_ten_thousand_real_frames_localized_with_flat_memory_and_a_bounded_tile_cache(world, monkeypatch):
    seq = world["root"] / "long"
    order = write_long_sequence(world["walk"], seq, N_FRAMES)
    monkeypatch.setenv("SPOTTER_TORCH_THREADS", "1")
    stores: list[TileStore] = []
    cached_max = [0]
    real_tile = TileStore.tile

    def tile(self, tile_id):
        data = real_tile(self, tile_id)
        if not stores or stores[-1] is not self:
            stores.append(self)
        cached_max[0] = max(cached_max[0], len(self.cached_ids))
        assert len(self.cached_ids) <= self.cache_size
        return data

    monkeypatch.setattr(TileStore, "tile", tile)
    proc = psutil.Process()
    rss: dict[int, float] = {}
    count = [0]

    def on_frame(res) -> None:
        count[0] += 1
        if count[0] % 1000 == 0:
            rss[count[0]] = proc.memory_info().rss / 2**20

    cv_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        with threadpool_limits(1):
            results, _ = localize_sequence(world["catalog"], seq, "gps", CFG, None, on_frame)
    finally:
        cv2.setNumThreads(cv_threads)
    truth = world["truth"][order]
    pos_err = np.array(
        [
            math.inf if r.easting is None else math.hypot(r.easting - t[0], r.northing - t[1])
            for r, t in zip(results, truth, strict=True)
        ]
    )
    pnp_err = np.array(
        [
            math.hypot(r.pnp_easting - t[0], r.pnp_northing - t[1]) if r.status == "localized" else math.inf
            for r, t in zip(results, truth, strict=True)
        ]
    )
    statuses = {s: sum(r.status == s for r in results) for s in sorted({r.status for r in results})}
    ms = np.array([r.ms_total for r in results])
    store = stores[-1]
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    localized_5m, position_5m = float(np.mean(pnp_err < 5.0)), float(np.mean(pos_err < 5.0))
    print(
        f"\nload: {len(results)} frames over {len(set(order.tolist()))} distinct, {world['tiles']} tiles; "
        f"localized within 5 m {localized_5m:.3f}, position within 5 m {position_5m:.3f}, statuses {statuses}; "
        f"engine ms/frame mean {ms.mean():.1f} median {np.median(ms):.1f}; RSS (MiB) by frame "
        f"{ {k: round(v, 1) for k, v in rss.items()} }, peak {peak_mb:.0f} MiB; tile cache at most {cached_max[0]} "
        f"of {CFG.localizer.tile_cache_size}, {store.loads} tile loads"
    )
    assert len(results) == N_FRAMES
    assert localized_5m >= MIN_LOCALIZED_5M and position_5m >= MIN_POSITION_5M
    assert 0 < cached_max[0] <= CFG.localizer.tile_cache_size
    assert store.loads > world["tiles"]  # the walk outgrows the cache: tiles were evicted and read again
    assert rss[N_FRAMES] - rss[2000] < MAX_RSS_GROWTH_MIB, rss


@dataclass
class EmptyTile:
    """What the store reads of a tile here: its id and attributes (checked for the weights' identity)."""

    tile_id: str
    attrs: dict = field(default_factory=dict)


class GridSource:
    """An 8 x 8 grid of 100 m tile ids whose reads are counted (the store never looks inside a tile here)."""

    def __init__(self) -> None:
        self.reads = 0

    def tile_ids(self) -> list[str]:
        return [f"32631_{4300 + i}_{45900 + j}_100" for i in range(8) for j in range(8)]

    def read_tile(self, tile_id: str) -> EmptyTile:
        self.reads += 1
        return EmptyTile(tile_id)


def test_tile_cache_never_exceeds_its_bound_while_walking_a_grid():
    source = GridSource()
    store = TileStore(source, cache_size=3)
    seen = set()
    for row in range(8):  # a lawnmower walk over the grid, 10 m steps, one row of tiles after the other
        for x in np.arange(10.0, 790.0, 10.0):
            e = 430_000 + (x if row % 2 == 0 else 800.0 - x)
            for tid in store.tile_ids_around(e, 4_590_000 + 50.0 + 100.0 * row, 60.0):  # up to 6 tiles
                assert store.tile(tid).tile_id == tid
                seen.add(tid)
                assert len(store.cached_ids) <= 3
    assert len(seen) == 64 and store.loads == source.reads > 64  # every tile visited; evicted ones reloaded
