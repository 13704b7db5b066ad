"""The per-tile build task: fetch, extract, lift, write the tile to staging; return a small summary.

One tile is one unit of work. The tile's arrays never enter Prefect or Dask results: the task writes the
Zarr file under the catalog's staging/ and returns its checksum and counts; the flow publishes it.
"""

from __future__ import annotations

import json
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


def build_one_tile(
    tile_id: str,
    viewpoints: list[dict[str, Any]],
    spec: dict[str, Any],
    catalog_dir: str,
    config: dict[str, Any],
    codebook_id: str,
) -> dict[str, Any]:
    """Build one tile into staging/; returns its staging path, record, counts, failures, timings and CPU seconds
    per stage (setup, the pipeline's fetch/mask/extract/lift/filter/global, write, truth).

    For a simulated region it also returns the histogram of its landmarks' distances to the true walls.
    """
    start, cpu_start = time.perf_counter(), time.process_time()  # a fresh worker's first imports count too
    keep_freed_memory()
    opencv_threads()
    from spotter.pipeline import build_tile
    from spotter.tiles.store import write_tile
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
    stage_cpu = {"setup": time.process_time() - cpu_start}
    result = build_tile(tile_id, vps, provider, map_for_build(region, mapdata), cfg, codebook, graph, source)
    path = cat.staging_path(tile_id, uuid.uuid4().hex[:12])
    cpu = time.process_time()
    sha = write_tile(result.tile, path)
    stage_cpu |= result.cpu
    stage_cpu["write"] = time.process_time() - cpu
    failures: dict[str, int] = {}
    for failure in result.failures:
        failures[failure.reason] = failures.get(failure.reason, 0) + 1
    record = record_for_tile(
        result.tile,
        sha,
        Path(path).stat().st_size,
        region.name,
        provider.name,
        n_failures=len(result.failures),
        osm_sha256=mapdata.source.sha256,
        osm_date=mapdata.source.date,
    )
    cpu = time.process_time()
    truth = _truth_walls(region.key())
    hist = None if truth is None else error_histogram(tile_landmark_errors(result.tile, truth))
    stage_cpu["truth"] = time.process_time() - cpu
    return {
        "tile_id": tile_id,
        "staging": str(path),
        "counts": result.counts,
        "landmark_error_hist": hist,
        "record": record.summary(),
        "viewpoints": len(vps),
        "failures": failures,
        "seconds": time.perf_counter() - start,
        "cpu_seconds": time.process_time() - cpu_start,
        "stage_cpu_seconds": stage_cpu,
    }


# Errors that a retry cannot fix: bad input and deterministic data/programming errors. Everything else
# (network, disk, a dying worker's OSError, timeouts) is retried with backoff.
PERMANENT_ERRORS = (InputError, ValueError, TypeError, KeyError)


def retry_transient(task_obj: Any, task_run: Any, state: Any) -> bool:
    """Prefect retry condition: retry a failed tile unless its exception is a permanent error."""
    exc = state.data if isinstance(state.data, BaseException) else state.result(raise_on_failure=False)
    return not isinstance(exc, PERMANENT_ERRORS)


build_tile_task = task(
    build_one_tile,
    name="build-tile",
    task_run_name="build-{tile_id}",
    retries=2,
    retry_delay_seconds=exponential_backoff(backoff_factor=5),
    retry_jitter_factor=0.5,
    retry_condition_fn=retry_transient,
    persist_result=False,
    cache_policy=NO_CACHE,
)
