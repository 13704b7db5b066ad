"""`refresh_stale`: find the catalog's stale tiles (age, config, codebook, OSM, newer imagery), rebuild only those.

Each region's expectation comes from its entry in catalog.json (the config it was built with, or a new
config file applied to every region), its current OSM source, and the imagery dates the caller or the
provider reports. The rebuild runs `build_region` with `only_tiles`, on one Dask cluster for the run.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger
from prefect.states import Cancelled

from spotter.catalog.folder import Catalog
from spotter.catalog.stale import find_stale_tiles, provider_newer_imagery, region_config, stale_by_region
from spotter.flows.build_region import build_region, task_runner
from spotter.flows.runtime import RefreshBusy, catalog_from_env, dask_cluster, refresh_lock, scratch_dir


def run_staging_files(cat: Catalog, tile_ids: list[str], since: float) -> list[Path]:
    """Staging files (staged tiles and their writers' temp files) of `tile_ids` written since `since`."""
    out = []
    for tile_id in tile_ids:
        for path in [*cat.staging_dir.glob(f"{tile_id}.*"), *cat.staging_dir.glob(f".{tile_id}.*")]:
            try:
                if path.stat().st_mtime >= since:
                    out.append(path)
            except FileNotFoundError:  # published or removed meanwhile
                continue
    return sorted(out)


@flow(name="refresh-stale", log_prints=False, persist_result=False)
def refresh_stale(
    catalog_dir: str | None = None,
    max_age_days: float | None = None,
    config_path: str | None = None,
    newer_imagery: dict[str, str] | None = None,
    dask_address: str | None = None,
    workers: int = 2,
    ask_imagery: bool = False,
    profile: str | None = None,
) -> dict[str, Any]:
    """Rebuild exactly the stale tiles, region by region; returns {stale: {tile: reasons}, builds: [...]}.

    `catalog_dir` defaults to $SPOTTER_CATALOG. One refresh per catalog at a time: a run that finds the
    catalog's refresh lock held ends Cancelled, saying who holds it. The tiles are found stale under the lock,
    so a run that starts after another finished sees only what is still stale. With nothing stale no Dask
    cluster starts; otherwise the tiles run on `dask_address` or on a local cluster bound to 127.0.0.1 on free
    ports (dashboard included). However the run ends (done, failed, cancelled, killed by SIGTERM), the
    cluster is closed first and then the staging files this run wrote and did not publish are removed.
    `ask_imagery` asks each region's imagery provider which tiles have newer imagery (a scheduled refresh's
    way to follow new captures; `spotter refresh --ask-imagery` asks before any server starts instead).
    `profile` (with or without `config_path`) rebuilds with that named configuration; neither: each region's stored one.
    """
    logger = get_run_logger()
    cat = Catalog.open(catalog_from_env(catalog_dir))
    started = time.time() - 1.0  # file mtimes have coarse resolution on some filesystems
    try:
        with refresh_lock(cat.root):
            if ask_imagery:  # the provider's answer, with any dates the caller gave on top
                newer_imagery = {**provider_newer_imagery(cat.location, config_path, profile), **(newer_imagery or {})}
            stale = find_stale_tiles(cat.location, max_age_days, config_path, newer_imagery, profile)
            logger.info("%d stale tiles", len(stale))
            builds: list[dict[str, Any]] = []
            if not stale:
                return {"stale": {}, "builds": builds}
            regions = cat.info()["regions"]
            by_region = stale_by_region(stale, regions)
            tiles = sorted(s.tile_id for s in stale)
            try:
                with dask_cluster(workers, dask_address, scratch_dir(cat.root)) as cluster:
                    runner = task_runner(cluster.address, workers)
                    for name, only in by_region.items():
                        entry = regions[name]
                        cfg = region_config(entry, config_path, profile)
                        flow_ = build_region.with_options(task_runner=runner)
                        builds.append(flow_(entry["spec"], cat.location, cfg.to_dict(), only))
            finally:
                for path in run_staging_files(cat, tiles, started):
                    path.unlink(missing_ok=True)
                    logger.info("removed unpublished staging file %s", path.name)
            return {"stale": {s.tile_id: s.reasons for s in stale}, "builds": builds}
    except RefreshBusy as exc:
        logger.warning("%s; this run is cancelled", exc)
        return Cancelled(message=str(exc))
