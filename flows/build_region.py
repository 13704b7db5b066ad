"""`build_region`: region -> map -> viewpoints by tile -> codebook (once, versioned) -> tiles on Dask -> publish.

Tiles are submitted longest first. A build that trains the region's codebook submits the training first and each
tile as an extract task (everything but the global descriptors) and a finish task that waits for the codebook, so
the workers extract tiles while the codebook trains instead of waiting for it. The summary keeps every task's
interval on the workers (`timeline`), from which `flows.throughput` says where the workers stood idle.

Idempotent: a tile whose published record matches the region's config hash, codebook and OSM source (and
whose file verifies) is skipped, so a crashed or interrupted run resumes where it stopped. Each finished tile
is published as soon as it is done (one catalog version per tile), so a crash loses only tiles in flight.
"""

from __future__ import annotations

import queue
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import dask
from prefect import flow, get_run_logger
from prefect.futures import PrefectFuture
from prefect_dask import DaskTaskRunner

from spotter.catalog.folder import Catalog, StagedTile, utc_now
from spotter.catalog.geometry import tile_polygon_wkb
from spotter.catalog.records import TileRecord
from spotter.config import SpotterConfig
from spotter.eval.landmarks import filtered_share, summarise_histograms
from spotter.flows.progress import BuildProgress, report
from spotter.region import RegionSpec, load_map, region_viewpoints
from spotter.tasks.build import build_tile_task, extract_tile_task, finish_tile_task, viewpoints_to_params
from spotter.tasks.codebook import await_codebook, current_codebook, submit_codebook, with_new_codebook

# No tile finished for this long means the build is stuck (a lost worker, a hung fetch): it fails naming the
# tiles still unfinished instead of waiting forever. A tile takes seconds to a few minutes; this is generous.
TILE_STALL_TIMEOUT_S = 1800.0
RESULT_TIMEOUT_S = 60.0  # fetching the small summary of a tile that is already done
# Dask priorities (higher first): the codebook, then any tile ready to finish, then the tiles longest first (-rank)
CODEBOOK_PRIORITY = 2
FINISH_PRIORITY = 1


class BuildStalled(TimeoutError):
    """No tile of a build finished within the stall timeout."""


def finished(futures: list[PrefectFuture], names: dict[Any, str], stall_timeout_s: float) -> Iterator[PrefectFuture]:
    """Yield each future as it finishes; raise BuildStalled when none finished for `stall_timeout_s` seconds.

    Hand-written because `as_completed(timeout=...)` keeps one deadline for the whole iteration, across its
    yields: it would count (and, by SIGALRM, interrupt) the publishing done between tiles, and bound the whole
    build instead of the wait for the next tile. `names` maps a future's task_run_id to the tile it builds.
    """
    done: queue.SimpleQueue[PrefectFuture] = queue.SimpleQueue()
    for future in futures:
        future.add_done_callback(done.put)  # called at once for a future already done
    pending = {f.task_run_id for f in futures}
    while pending:
        try:
            future = done.get(timeout=stall_timeout_s)
        except queue.Empty:
            stuck = sorted(names.get(t, str(t)) for t in pending)
            more = f" and {len(stuck) - 10} more" if len(stuck) > 10 else ""
            raise BuildStalled(
                f"build stalled: no tile finished in {stall_timeout_s:g} s; unfinished: {', '.join(stuck[:10])}{more}"
            ) from None
        if future.task_run_id in pending:
            pending.discard(future.task_run_id)
            yield future


def _is_current(cat: Catalog, rec: TileRecord | None, config_hash: str, codebook_id: str, osm_sha: str) -> bool:
    if rec is None or (rec.config_hash, rec.codebook_id, rec.osm_sha256) != (config_hash, codebook_id, osm_sha):
        return False
    return cat.object_intact(rec)


def release(future: Any) -> None:
    """Drop the Dask future once its result is in: a worker lost later would otherwise recompute the tile."""
    if future is None:
        return
    wrapped = getattr(future, "wrapped_future", None)
    if hasattr(wrapped, "release"):
        wrapped.release()


def staged_from_summary(summary: dict[str, Any]) -> StagedTile:
    """Rebuild the publishable StagedTile from a build task's small summary."""
    record = TileRecord(geometry=tile_polygon_wkb(summary["tile_id"]), **summary["record"])
    return StagedTile(Path(summary["staging"]), record)


@flow(name="build-region", flow_run_name="build-{spec[name]}", log_prints=False, persist_result=False)
def build_region(
    spec: dict[str, Any],
    catalog_dir: str,
    config: dict[str, Any],
    only_tiles: list[str] | None = None,
    stall_timeout_s: float = TILE_STALL_TIMEOUT_S,
) -> dict[str, Any]:
    """Build (or resume) one region into the catalog; `only_tiles` forces a rebuild of exactly those tiles.

    The build fails (BuildStalled, naming the unfinished tiles) when no tile finishes for `stall_timeout_s`.
    """
    start, started_at = time.perf_counter(), time.time()
    logger = get_run_logger()
    region = RegionSpec.from_dict(spec)
    cfg = SpotterConfig.from_dict(config)
    cat = Catalog.create(catalog_dir)
    cat.clean_staging()
    mapdata = load_map(region, cfg)
    groups = region_viewpoints(region, cfg, cat.root / "cache" / "imagery")
    codebook_id, codebooks = current_codebook(cat, region, cfg)
    existing = {r.tile_id: r for r in cat.records()}
    if only_tiles is not None:
        todo = [t for t in sorted(only_tiles) if t in groups]
    else:  # with a codebook to train no tile is current: a current one was built with a codebook still current
        todo = [
            t
            for t in sorted(groups)
            if codebook_id is None
            or not _is_current(cat, existing.get(t), cfg.hash(), codebook_id, mapdata.source.sha256)
        ]
    todo = longest_first(todo, groups)
    progress = BuildProgress(region=region.name, tiles_total=len(todo), tiles_skipped=len(groups) - len(todo))
    report(progress)
    logger.info("%s: %d tiles to build, %d current", region.name, len(todo), progress.tiles_skipped)
    args, config_params = (region.to_dict(), cat.location), cfg.to_dict()
    params = {t: viewpoints_to_params(groups[t]) for t in todo}
    training = None
    if codebook_id is None:  # submitted right before the tiles, so that no worker waits long for a first task
        with dask.annotate(priority=CODEBOOK_PRIORITY):
            training = submit_codebook(cat, region, cfg, groups)
    extracts: dict[str, PrefectFuture] = {}  # tile -> its extract task, while a codebook trains
    futures = []
    for rank, t in enumerate(todo):
        vps = params[t]
        with dask.annotate(priority=-rank):  # Dask starts the tasks it has in this order
            if training is None:
                futures.append(build_tile_task.submit(t, vps, *args, config_params, codebook_id))
                continue
            extracts[t] = extract_tile_task.submit(t, vps, *args, config_params, None)  # while the codebook trains
        with dask.annotate(priority=FINISH_PRIORITY):  # its worker runs it next: the extracted tile waits little
            futures.append(finish_tile_task.submit(t, extracts[t], *args, training))
    timeline: list[dict[str, Any]] = []  # the tasks' intervals on the workers
    if training is not None:
        trained = await_codebook(training, region)
        release(training)
        codebook_id = trained["codebook_id"]
        codebooks = with_new_codebook(codebooks, codebook_id, region, cfg)
        timeline.append({"task": "codebook", **trained["timing"]})
    cat.set_region(
        region.name,
        {
            "spec": region.to_dict(),
            "epsg": mapdata.epsg,
            "config": cfg.to_dict(),
            "config_hash": cfg.hash(),
            "codebook_id": codebook_id,
            "osm": {"name": mapdata.source.name, "sha256": mapdata.source.sha256, "date": mapdata.source.date},
            "updated_at": utc_now(),
            "codebooks": codebooks,
        },
    )
    tile_of = {f.task_run_id: t for f, t in zip(futures, todo, strict=True)}
    built, failed, counts, histograms = [], {}, [], []
    for future in finished(futures, tile_of, stall_timeout_s):
        tile_id = tile_of[future.task_run_id]
        extract = extracts.pop(tile_id, None)
        try:
            summary = future.result(timeout=RESULT_TIMEOUT_S)
        except Exception as exc:  # a tile that failed all its retries; the others carry on
            cause = upstream_error(extract) or exc  # a finish that never ran: the extract's own error
            release(future)
            release(extract)
            failed[tile_id] = f"{type(cause).__name__}: {cause}"
            progress.tiles_failed += 1
            report(progress)
            continue
        release(future)
        release(extract)
        version = cat.publish([staged_from_summary(summary)])
        counts.append(summary["counts"])
        if summary["landmark_error_hist"] is not None:
            histograms.append(summary["landmark_error_hist"])
        timeline.extend({"task": "tile", "tile_id": tile_id, **interval} for interval in summary["tasks"])
        built.append(
            {
                "tile_id": summary["tile_id"],
                "version": version,
                "viewpoints": summary["viewpoints"],
                "failures": summary["failures"],
                "seconds": summary["seconds"],
                "cpu_seconds": summary["cpu_seconds"],
                "stage_cpu_seconds": summary["stage_cpu_seconds"],
            }
        )
        progress.tiles_done += 1
        progress.viewpoints += summary["viewpoints"]
        progress.viewpoint_failures += sum(summary["failures"].values())
        report(progress)
    return {
        "region": region.name,
        "catalog_version": cat.version,
        "codebook_id": codebook_id,
        "tiles_planned": len(groups),
        "tiles_skipped": progress.tiles_skipped,
        "built": sorted(built, key=lambda b: b["tile_id"]),
        "failed": failed,
        "viewpoints": progress.viewpoints,
        "viewpoint_failures": progress.viewpoint_failures,
        "filtered_share": filtered_share(counts),
        "landmark_error_m": summarise_histograms(histograms).to_dict() if histograms else None,
        "codebook_s": sum(i["seconds"] for i in timeline if i["task"] == "codebook"),  # training it, on a worker
        "flow_started_at": started_at,
        "flow_s": time.perf_counter() - start,
        "timeline": sorted(timeline, key=lambda i: i["started_at"]),
    }


def longest_first(tiles: list[str], groups: dict[str, list[Any]]) -> list[str]:
    """The order to run the tiles in: most viewpoints first (ties by tile id), so that no long tile starts last
    while the other workers run out of work."""
    return sorted(tiles, key=lambda t: (-len(groups[t]), t))


def upstream_error(extract: PrefectFuture | None) -> BaseException | None:
    """The error of a tile's failed extract task (its finish task then never ran); None when it did not fail."""
    if extract is None:
        return None
    try:
        extract.result(timeout=RESULT_TIMEOUT_S)
    except Exception as exc:
        return exc
    return None


def task_runner(dask_address: str | None, workers: int) -> DaskTaskRunner:
    """A DaskTaskRunner on an existing scheduler, or on a temporary local cluster of `workers` processes."""
    if dask_address:
        return DaskTaskRunner(address=dask_address)
    return DaskTaskRunner(cluster_kwargs={"n_workers": workers, "threads_per_worker": 1, "processes": True})
