"""The per-tile build task: fetch, extract, lift, write the tile to staging; return a small summary.

One tile is one unit of work. The tile's arrays never enter Prefect results: the task writes the Zarr file under
the catalog's staging/ and returns its checksum and counts; the flow publishes it. A build that trains its
codebook runs each tile as two tasks instead, so the workers extract tiles while the codebook trains: extract
(everything but the global descriptors; its result stays in the worker's Dask memory) and finish (global
descriptors from the new codebook, write). Each task reports its interval on the build's timeline.
"""

from __future__ import annotations

import json
import os
import socket
import time
import uuid
from dataclasses import asdict
from functools import lru_cache
from pathlib import Path
from typing import Any

from prefect import task
from prefect.cache_policies import NO_CACHE
from prefect.tasks import exponential_backoff

from spotter.catalog.folder import Catalog
from spotter.catalog.records import record_for_tile
from spotter.config import SpotterConfig
from spotter.errors import InputError
from spotter.eval.landmarks import error_histogram, tile_landmark_errors
from spotter.geo import TileKey
from spotter.imagery.base import Viewpoint
from spotter.region import RegionSpec, load_city, load_map, make_region_provider, map_for_build
from spotter.worker_settings import keep_freed_memory, opencv_threads


def viewpoints_to_params(viewpoints: list[Viewpoint]) -> list[dict[str, Any]]:
    """Viewpoints as plain dicts (small, JSON-able task parameters)."""
    return [asdict(v) for v in viewpoints]


@lru_cache(maxsize=2)
def _truth_walls(spec_key: str):
    """The simulator's true walls of a sim region (None for an OSM region: no ground truth there)."""
    city = load_city(RegionSpec.from_dict(json.loads(spec_key)))
    return None if city is None else city.map.walls()


@lru_cache(maxsize=2)
def _codebook(path: str):
    from spotter.vision.globaldesc import VladCodebook

    return VladCodebook.load(path)


def task_clock() -> tuple[float, float, float]:
    """A task's start: wall clock (epoch, comparable across the machine's processes), perf counter, CPU time."""
    return time.time(), time.perf_counter(), time.process_time()


def task_timing(clock: tuple[float, float, float]) -> dict[str, Any]:
    """The task's interval on the build's timeline since `clock` (task_clock()): which worker process ran it,
    from when to when (epoch seconds), its wall and CPU seconds (every thread of the process)."""
    started_at, start, cpu_start = clock
    wall = time.perf_counter() - start
    return {
        "worker": f"{socket.gethostname()}:{os.getpid()}",
        "started_at": started_at,
        "ended_at": started_at + wall,
        "seconds": wall,
        "cpu_seconds": time.process_time() - cpu_start,
    }


class ExtractedTile:
    """A tile built but for its global descriptors and write, as it passes from the extract task to the finish task.

    A plain class, not a dataclass: Prefect walks a task's dataclass and dict parameters (and rebuilds them) to
    resolve futures inside; this one holds arrays only and is passed as it is.
    """

    __slots__ = ("result", "stage_cpu_seconds", "timing")

    def __init__(self, result: Any, stage_cpu_seconds: dict[str, float], timing: dict[str, Any]) -> None:
        self.result = result  # the pipeline's TileBuildResult (its pending_global set when the codebook waited)
        self.stage_cpu_seconds = stage_cpu_seconds
        self.timing = timing


def extract_one_tile(
    tile_id: str,
    viewpoints: list[dict[str, Any]],
    spec: dict[str, Any],
    catalog_dir: str,
    config: dict[str, Any],
    codebook_id: str | None,
) -> ExtractedTile:
    """Fetch, mask, extract, lift and filter one tile in memory, with its global descriptors when the region's
    codebook `codebook_id` is at hand ("" for a backend that needs none). `codebook_id` None: the codebook is still
    training, so the global descriptors are left for `finish_one_tile` (vlad's `defer_global`).
    """
    clock = task_clock()  # a fresh worker's first imports count too
    keep_freed_memory()
    opencv_threads()
    from spotter.pipeline import build_tile
    from spotter.tiling import tile_graph

    cfg = SpotterConfig.from_dict(config)
    region = RegionSpec.from_dict(spec)
    cat = Catalog(catalog_dir)
    mapdata = load_map(region, cfg)
    provider = make_region_provider(region, cfg, cat.root / "cache" / "imagery")
    codebook = _codebook(str(cat.codebook_path(codebook_id))) if codebook_id else None  # "": netvlad needs none
    graph = tile_graph(mapdata, TileKey.parse(tile_id), cfg.tiles.halo_m)
    source = {
        "osm_name": mapdata.source.name,
        "osm_sha256": mapdata.source.sha256,
        "osm_date": mapdata.source.date,
        "imagery": provider.name,
        "region": region.name,
    }
    vps = [Viewpoint(**v) for v in viewpoints]
    setup_cpu = time.process_time() - clock[2]
    result = build_tile(
        tile_id,
        vps,
        provider,
        map_for_build(region, mapdata),
        cfg,
        codebook,
        graph,
        source,
        defer_global=codebook_id is None,
    )
    return ExtractedTile(result, {"setup": setup_cpu} | result.cpu, task_timing(clock))


def finish_one_tile(
    tile_id: str, extracted: ExtractedTile, spec: dict[str, Any], catalog_dir: str, codebook: dict[str, Any]
) -> dict[str, Any]:
    """Complete `extract_one_tile`'s tile (its global descriptors, when they waited for the region's codebook:
    `codebook` is the training task's result, {"codebook_id": ...}) and write it to staging/; returns its staging
    path, record, counts, failures, the tile's task intervals on the timeline (`tasks`) and its seconds, CPU
    seconds and CPU seconds per stage (setup, the pipeline's fetch/mask/extract/lift/filter/global, write, truth).

    For a simulated region it also returns the histogram of its landmarks' distances to the true walls.
    """
    clock = task_clock()
    from spotter.pipeline import describe_tile
    from spotter.tiles.store import write_tile

    region = RegionSpec.from_dict(spec)
    cat = Catalog(catalog_dir)
    result = extracted.result
    stage_cpu = dict(extracted.stage_cpu_seconds)
    if result.pending_global is not None:
        cpu = time.process_time()
        result = describe_tile(result, _codebook(str(cat.codebook_path(codebook["codebook_id"]))))
        stage_cpu["global"] = stage_cpu.get("global", 0.0) + time.process_time() - cpu
    path = cat.staging_path(tile_id, uuid.uuid4().hex[:12])
    cpu = time.process_time()
    sha = write_tile(result.tile, path)
    stage_cpu["write"] = time.process_time() - cpu
    failures: dict[str, int] = {}
    for failure in result.failures:
        failures[failure.reason] = failures.get(failure.reason, 0) + 1
    source = result.tile.attrs["source"]
    record = record_for_tile(
        result.tile,
        sha,
        Path(path).stat().st_size,
        region.name,
        source["imagery"],
        n_failures=len(result.failures),
        osm_sha256=source["osm_sha256"],
        osm_date=source["osm_date"],
    )
    cpu = time.process_time()
    truth = _truth_walls(region.key())
    hist = None if truth is None else error_histogram(tile_landmark_errors(result.tile, truth))
    stage_cpu["truth"] = time.process_time() - cpu
    tasks = [extracted.timing, task_timing(clock)]
    return {
        "tile_id": tile_id,
        "staging": str(path),
        "counts": result.counts,
        "landmark_error_hist": hist,
        "record": record.summary(),
        "viewpoints": result.counts["requested"],
        "failures": failures,
        "seconds": sum(t["seconds"] for t in tasks),
        "cpu_seconds": sum(t["cpu_seconds"] for t in tasks),
        "stage_cpu_seconds": stage_cpu,
        "tasks": tasks,
    }


def build_one_tile(
    tile_id: str,
    viewpoints: list[dict[str, Any]],
    spec: dict[str, Any],
    catalog_dir: str,
    config: dict[str, Any],
    codebook_id: str,
) -> dict[str, Any]:
    """Build one tile into staging/ with the region's codebook at hand: `extract_one_tile` then `finish_one_tile`
    in one task; returns the finish's summary (its `tasks` hold the two parts' intervals)."""
    extracted = extract_one_tile(tile_id, viewpoints, spec, catalog_dir, config, codebook_id)
    return finish_one_tile(tile_id, extracted, spec, catalog_dir, {"codebook_id": codebook_id})


# Errors that a retry cannot fix: bad input and deterministic data/programming errors. Everything else
# (network, disk, a dying worker's OSError, timeouts) is retried with backoff.
PERMANENT_ERRORS = (InputError, ValueError, TypeError, KeyError)


def retry_transient(task_obj: Any, task_run: Any, state: Any) -> bool:
    """Prefect retry condition: retry a failed tile unless its exception is a permanent error."""
    exc = state.data if isinstance(state.data, BaseException) else state.result(raise_on_failure=False)
    return not isinstance(exc, PERMANENT_ERRORS)


_TILE_TASK_OPTIONS: dict[str, Any] = {
    "retries": 2,
    "retry_delay_seconds": exponential_backoff(backoff_factor=5),
    "retry_jitter_factor": 0.5,
    "retry_condition_fn": retry_transient,
    "persist_result": False,
    "cache_policy": NO_CACHE,
}
# a tile whose region's codebook is current: one task
build_tile_task = task(build_one_tile, name="build-tile", task_run_name="build-{tile_id}", **_TILE_TASK_OPTIONS)
# a tile of a build that trains its codebook: extracted while the codebook trains (the result stays on the worker,
# in Dask's memory), finished once the codebook is in
extract_tile_task = task(extract_one_tile, name="extract-tile", task_run_name="extract-{tile_id}", **_TILE_TASK_OPTIONS)
finish_tile_task = task(finish_one_tile, name="finish-tile", task_run_name="finish-{tile_id}", **_TILE_TASK_OPTIONS)
