"""Run a build or refresh from a terminal: one Prefect API, one Dask cluster, live progress, clean shutdown.

This is what `spotter build` and `spotter refresh` call; scheduled runs go through flows/serve.py instead.
`build_on_dask` is the build as a flow of its own, for the `build-region` work-pool deployment (prefect.yaml):
the worker's Prefect API, and a Dask cluster like the CLI's.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from prefect import flow

from spotter.catalog.folder import Catalog
from spotter.catalog.stale import find_stale_tiles
from spotter.config import SpotterConfig
from spotter.errors import InputError
from spotter.flows.build_region import build_region, task_runner
from spotter.flows.progress import BuildProgress, progress_listener
from spotter.flows.refresh import refresh_stale
from spotter.flows.runtime import catalog_from_env, dask_cluster, prefect_api, refresh_lock, scratch_dir
from spotter.flows.throughput import build_throughput
from spotter.region import RegionSpec, load_map, make_region_provider, resolve_config


def run_build(
    spec: RegionSpec,
    catalog_dir: Path,
    cfg: SpotterConfig,
    workers: int = 2,
    dask_address: str | None = None,
    on_start: Callable[[str, str], None] | None = None,
    on_progress: Callable[[BuildProgress], None] | None = None,
) -> dict[str, Any]:
    """Build a region into `catalog_dir`; `on_start(prefect_ui, dask_dashboard)` is told the addresses."""
    # Bad or empty regions and unusable imagery (no key, sim without a city) fail here, before a server or
    # cluster starts; the map is cached for the flow, which runs in this process.
    load_map(spec, cfg)
    cat = Catalog.create(catalog_dir)
    make_region_provider(spec, cfg, cat.root / "cache" / "imagery")
    start = time.perf_counter()
    with prefect_api() as api, dask_cluster(workers, dask_address, scratch_dir(cat.root)) as cluster:
        if on_start:
            on_start(api.ui_url, cluster.dashboard)
        with progress_listener(on_progress or (lambda p: None)):
            flow = build_region.with_options(task_runner=task_runner(cluster.address, workers))
            startup_s = time.perf_counter() - start
            summary = flow(spec.to_dict(), cat.location, cfg.to_dict())
            return with_throughput(summary, cluster.workers, startup_s)


def with_throughput(summary: dict[str, Any], workers: int, startup_s: float = 0.0) -> dict[str, Any]:
    """The build summary with its `throughput` (CPU-s per viewpoint, busy and orchestration shares, the workers'
    idle time) added; `startup_s`: the Prefect server's and the Dask cluster's start before the flow."""
    return summary | {"throughput": build_throughput(summary, workers, startup_s).to_dict()}


SPEC_KEYS = ("name", "region", "osm", "bbox", "imagery")


def region_from_params(spec: dict[str, Any]) -> RegionSpec:
    """A RegionSpec from a deployment's `spec` parameter, checked as the CLI checks `spotter build`."""
    unknown = sorted(set(spec) - set(SPEC_KEYS))
    if unknown:
        raise InputError(f"spec has unknown keys {', '.join(unknown)} (give region or osm, bbox, imagery)")
    bbox = spec.get("bbox")
    if isinstance(bbox, list | tuple):
        bbox = ",".join(str(v) for v in bbox)
    return RegionSpec.make(spec.get("region"), spec.get("osm"), bbox, spec.get("imagery") or "sim")


@flow(name="build-on-dask", log_prints=False, persist_result=False)
def build_on_dask(
    spec: dict[str, Any],
    catalog_dir: str | None = None,
    config: dict[str, Any] | None = None,
    workers: int = 2,
    dask_address: str | None = None,
) -> dict[str, Any]:
    """Build (or resume) one region on Dask: `dask_address`, or a local cluster on 127.0.0.1 with free ports.

    `spec` is what `spotter build` takes: `{"region": NAME_OR_DIR | "osm": FILE, "bbox": "W,S,E,N", "imagery":
    "sim"}`; `config` overrides the default configuration; `catalog_dir` defaults to $SPOTTER_CATALOG. Bad
    input fails the run in one line before any cluster starts.
    """
    region = region_from_params(spec)
    cfg = resolve_config(region, SpotterConfig().override(config or {}), config)
    catalog = catalog_from_env(catalog_dir)
    load_map(region, cfg)
    cat = Catalog.create(catalog)
    make_region_provider(region, cfg, cat.root / "cache" / "imagery")
    start = time.perf_counter()
    with dask_cluster(workers, dask_address, scratch_dir(cat.root)) as cluster:
        flow_ = build_region.with_options(task_runner=task_runner(cluster.address, workers))
        startup_s = time.perf_counter() - start
        summary = flow_(region.to_dict(), cat.location, cfg.to_dict())
        return with_throughput(summary, cluster.workers, startup_s)


def run_refresh(
    catalog_dir: Path,
    max_age_days: float | None = None,
    config_path: Path | None = None,
    workers: int = 2,
    dask_address: str | None = None,
    newer_imagery: dict[str, str] | None = None,
    on_start: Callable[[str, str], None] | None = None,
    on_progress: Callable[[BuildProgress], None] | None = None,
    profile: str | None = None,
) -> dict[str, Any]:
    """Rebuild the stale tiles of `catalog_dir` (see flows.refresh; `profile`: see its `refresh_stale`).

    Staleness is checked from the catalog first: with nothing stale the answer comes without starting a
    Prefect server or a Dask cluster; a catalog another refresh holds is refused before either starts.
    """
    cat = Catalog.open(catalog_dir)
    config = str(config_path) if config_path else None
    with refresh_lock(cat.root):  # refused here, in one line, when another refresh runs; released below
        stale = find_stale_tiles(cat.location, max_age_days, config, newer_imagery, profile)
    if not stale:
        return {"stale": {}, "builds": []}
    with prefect_api() as api, dask_cluster(workers, dask_address, scratch_dir(cat.root)) as cluster:
        if on_start:
            on_start(api.ui_url, cluster.dashboard)
        with progress_listener(on_progress or (lambda p: None)):
            return refresh_stale(
                cat.location, max_age_days, config, newer_imagery, cluster.address, workers, profile=profile
            )
