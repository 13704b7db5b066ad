"""The region's VLAD codebook: trained once per region on a spread-out sample of its crops, versioned.

A codebook is reused while the region's config hash and OSM source are unchanged; otherwise a new one is
trained (on a Dask worker, while the other workers extract the first tiles), stored as codebooks/<id>.npz and
appended to the region's codebook history.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

from prefect import task
from prefect.cache_policies import NO_CACHE
from prefect.futures import PrefectFuture

from spotter.catalog.folder import Catalog, utc_now
from spotter.config import SpotterConfig
from spotter.imagery.base import FetchError, Viewpoint
from spotter.region import RegionSpec, load_map, make_region_provider
from spotter.tasks.build import task_clock, task_timing, viewpoints_to_params

# Training fetches and extracts `codebook_images` crops (48 by default: a minute or two); a worker that never
# answers fails the build with this bound instead of hanging it.
CODEBOOK_TIMEOUT_S = 1800.0


def sample_viewpoints(groups: dict[str, list[Viewpoint]], count: int) -> list[Viewpoint]:
    """`count` viewpoints spread evenly over the region (every k-th in tile-id order), all of them if fewer."""
    flat = [vp for tid in sorted(groups) for vp in groups[tid]]
    if len(flat) <= count:
        return flat
    step = len(flat) / count
    return [flat[int(i * step)] for i in range(count)]


def train_region_codebook(
    viewpoints: list[dict[str, Any]], spec: dict[str, Any], catalog_dir: str, config: dict[str, Any]
) -> str:
    """Fetch the sample crops, train the codebook, store it in the catalog; returns its id."""
    from spotter.pipeline import train_codebook

    cfg = SpotterConfig.from_dict(config)
    region = RegionSpec.from_dict(spec)
    cat = Catalog(catalog_dir)
    provider = make_region_provider(region, cfg, cat.root / "cache" / "imagery")
    crops = []
    for v in viewpoints:
        try:
            crops.append(provider.fetch(Viewpoint(**v)))
        except FetchError:
            continue
    codebook = train_codebook(crops, cfg)
    with tempfile.TemporaryDirectory(dir=cat.codebooks_dir) as tmp:
        path = codebook.save(Path(tmp) / f"{codebook.id}.npz")
        cat.add_codebook(codebook.id, path)
    return codebook.id


def train_and_time_codebook(
    viewpoints: list[dict[str, Any]], spec: dict[str, Any], catalog_dir: str, config: dict[str, Any]
) -> dict[str, Any]:
    """`train_region_codebook` as a build's task: {"codebook_id", "timing"} (its interval on the build's timeline)."""
    clock = task_clock()
    codebook_id = train_region_codebook(viewpoints, spec, catalog_dir, config)
    return {"codebook_id": codebook_id, "timing": task_timing(clock)}


train_codebook_task = task(
    train_and_time_codebook,
    name="train-codebook",
    task_run_name="codebook-{spec[name]}",
    retries=2,
    retry_delay_seconds=10,
    persist_result=False,
    cache_policy=NO_CACHE,
)


def current_codebook(cat: Catalog, region: RegionSpec, cfg: SpotterConfig) -> tuple[str | None, list[dict[str, Any]]]:
    """The region's current codebook id ("" for a backend that needs none; None: one must be trained) and the
    region's codebook history. A codebook is current while the config hash and OSM source are unchanged."""
    if cfg.global_desc.backend != "vlad":
        return "", []
    history = list(cat.info()["regions"].get(region.name, {}).get("codebooks", []))
    osm_sha = load_map(region, cfg).source.sha256
    for past in reversed(history):
        if (past["config_hash"], past["osm_sha256"]) == (cfg.hash(), osm_sha) and cat.codebook_path(
            past["id"]
        ).exists():
            return past["id"], history
    return None, history


def submit_codebook(
    cat: Catalog, region: RegionSpec, cfg: SpotterConfig, groups: dict[str, list[Viewpoint]]
) -> PrefectFuture:
    """Submit the training of the region's codebook to the flow's task runner (inside a flow), first of the build's
    tasks: Dask runs tasks submitted earlier first, so it starts before any tile."""
    sample = viewpoints_to_params(sample_viewpoints(groups, cfg.global_desc.codebook_images))
    return train_codebook_task.submit(sample, region.to_dict(), cat.location, cfg.to_dict())


def await_codebook(future: PrefectFuture, region: RegionSpec) -> dict[str, Any]:
    """The training task's result ({"codebook_id", "timing"}); its own error after its retries, or a TimeoutError
    when it has not finished within CODEBOOK_TIMEOUT_S."""
    start = time.monotonic()
    try:
        return future.result(timeout=CODEBOOK_TIMEOUT_S)
    except TimeoutError:
        if time.monotonic() - start < CODEBOOK_TIMEOUT_S:
            raise  # the task's own error after its retries, not the wait
        raise TimeoutError(
            f"codebook training for region '{region.name}' did not finish in {CODEBOOK_TIMEOUT_S:g} s"
        ) from None


def with_new_codebook(
    history: list[dict[str, Any]], codebook_id: str, region: RegionSpec, cfg: SpotterConfig
) -> list[dict[str, Any]]:
    """The region's codebook history with the codebook just trained appended (the next version number)."""
    entry = {
        "id": codebook_id,
        "version": len(history) + 1,
        "trained_at": utc_now(),
        "config_hash": cfg.hash(),
        "osm_sha256": load_map(region, cfg).source.sha256,
    }
    return [*history, entry]
