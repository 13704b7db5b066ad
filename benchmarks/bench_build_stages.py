"""CPU seconds per viewpoint of each build stage, in one process that starts as cold as a fresh Dask worker.

Not a test. A child process plans the simulated region and trains its codebook into a temporary catalog; this
process then builds the first --tiles tiles with the build task's own function (`build_one_tile`, no Prefect or
Dask) and one torch thread (a worker's share of 2 cores with 2 workers), summing the CPU time it reports per stage:
setup (imports, city, renderer, codebook), fetch (the simulator's rendering), mask, extract, lift, filter (facade
and multi-view), global, write, truth (the landmarks' error against the simulator's walls) and other (the rest).
CPU time, not wall time, so that other work on the machine matters less; the load average is recorded with it.
Facade textures are read from the disk cache that every build shares (`spotter.sim.facadecache`, `--facade-cache
shared`, as a rebuild or a second worker finds them) or drawn into an empty one (`cold`, a city's first build on a
machine); `textures` counts those drawn and read. `--label` names the code measured (e.g. an older tree on
PYTHONPATH, which has no facade cache: then `textures` is null).
Run: .venv/bin/python benchmarks/bench_build_stages.py [--region eixample] [--tiles 3] [--config default|bench]
     [--facade-cache shared|cold] [--label TEXT] [--out docs/bench/build-stages.json]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any

os.environ.setdefault("SPOTTER_TORCH_THREADS", "1")

from spotter.bench.machine import write_raw_report  # noqa: E402
from spotter.config import SpotterConfig  # noqa: E402
from spotter.region import RegionSpec  # noqa: E402

# bench_build.py's small configuration; "default" is SpotterConfig() unchanged
BENCH_CONFIG: dict[str, Any] = {
    "sampling": {"spacing_m": 60.0, "views_segment": 2, "views_intersection": 4},
    "imagery": {"width": 320, "height": 240},
    "features": {"db_max_keypoints": 512},
    "global_desc": {"clusters": 16, "pca_dim": 0, "codebook_samples": 8000, "codebook_images": 12},
    "tiles": {"size_m": 150.0},
}
STAGES = ("setup", "fetch", "mask", "extract", "lift", "filter", "global", "write", "truth", "other")


def prepare(spec: dict[str, Any], catalog: str, config: dict[str, Any]) -> tuple[dict[str, list], str]:
    """In the child process: plan the region's viewpoints by tile and train its codebook into `catalog`."""
    from spotter.catalog.folder import Catalog
    from spotter.region import region_viewpoints
    from spotter.tasks.build import viewpoints_to_params
    from spotter.tasks.codebook import sample_viewpoints, train_region_codebook

    region, cfg = RegionSpec.from_dict(spec), SpotterConfig.from_dict(config)
    cat = Catalog.create(catalog)
    groups = region_viewpoints(region, cfg, cat.root / "cache" / "imagery")
    sample = viewpoints_to_params(sample_viewpoints(groups, cfg.global_desc.codebook_images))
    codebook_id = train_region_codebook(sample, spec, catalog, config)
    return {t: viewpoints_to_params(v) for t, v in groups.items()}, codebook_id


def stage_table(summaries: list[dict[str, Any]]) -> dict[str, float]:
    """CPU seconds per stage summed over tiles; `other` is each tile's total less its stages."""
    total = dict.fromkeys(STAGES, 0.0)
    for s in summaries:
        for stage, sec in s["stage_cpu_seconds"].items():
            total[stage] = total.get(stage, 0.0) + sec
        total["other"] += s["cpu_seconds"] - sum(s["stage_cpu_seconds"].values())
    return total


def texture_stats(spec: dict[str, Any], config: dict[str, Any], catalog: str) -> dict[str, int] | None:
    """Facade textures the build's renderer drew and read from disk (the sim provider is one per process and city)."""
    from spotter.region import make_region_provider

    region, cfg = RegionSpec.from_dict(spec), SpotterConfig.from_dict(config)
    provider = make_region_provider(region, cfg, Path(catalog) / "cache" / "imagery")
    return getattr(provider.sim.renderer, "texture_stats", None)


def main() -> None:
    """Prepare in a child process, build the tiles cold here, and write per-stage CPU-s per viewpoint."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--region", default="eixample")
    parser.add_argument("--tiles", type=int, default=3, help="how many tiles (in tile-id order) to build")
    parser.add_argument("--config", choices=("default", "bench"), default="default")
    parser.add_argument("--facade-cache", choices=("shared", "cold"), default="shared")
    parser.add_argument("--label", default="", help="what code is measured (recorded in the output)")
    parser.add_argument("--out", type=Path, default=Path("docs/bench/build-stages.json"))
    args = parser.parse_args()
    spec = RegionSpec.make(args.region, None, None, "sim").to_dict()
    config = SpotterConfig().override(BENCH_CONFIG if args.config == "bench" else {}).to_dict()
    load_start = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        catalog = str(Path(tmp) / "cat")
        with ProcessPoolExecutor(1, mp_context=get_context("spawn")) as pool:
            groups, codebook_id = pool.submit(prepare, spec, catalog, config).result()
        from spotter.tasks.build import build_one_tile

        if args.facade_cache == "cold":  # this process only: the child that trained the codebook used the shared one
            from spotter.sim import facadecache

            empty = Path(tmp) / "sim-facades"
            facadecache.facade_cache_dir = lambda: empty
        tiles = sorted(groups)[: args.tiles]
        start, cpu_start = time.perf_counter(), time.process_time()
        summaries = [build_one_tile(t, groups[t], spec, catalog, config, codebook_id) for t in tiles]
        wall, cpu = time.perf_counter() - start, time.process_time() - cpu_start
        textures = texture_stats(spec, config, catalog)
    n = sum(s["viewpoints"] for s in summaries)
    stages = stage_table(summaries)
    first_setup = summaries[0]["stage_cpu_seconds"]["setup"]
    result = {
        "label": args.label,
        "region": args.region,
        "config": args.config,
        "facade_cache": args.facade_cache,
        "textures": textures,
        "overrides": BENCH_CONFIG if args.config == "bench" else {},
        "torch_threads": int(os.environ["SPOTTER_TORCH_THREADS"]),
        "tiles": tiles,
        "viewpoints": n,
        "wall_s": round(wall, 2),
        "cpu_s": round(cpu, 2),
        "cpu_s_per_viewpoint": round(cpu / n, 4),
        "cpu_s_per_viewpoint_warm": round((cpu - first_setup) / n, 4),  # without the first tile's one-off setup
        "stage_cpu_s": {k: round(v, 3) for k, v in stages.items()},
        "stage_cpu_s_per_viewpoint": {k: round(v / n, 4) for k, v in stages.items()},
        "tile_cpu_s": {s["tile_id"]: round(s["cpu_seconds"], 2) for s in summaries},
        "load_avg_1m": {"start": round(load_start, 2), "end": round(os.getloadavg()[0], 2)},
    }
    print(json.dumps(result, indent=1))
    command = (
        f"python benchmarks/bench_build_stages.py --region {args.region} --tiles {args.tiles} --config {args.config}"
        f" --facade-cache {args.facade_cache}" + (f" --label '{args.label}'" if args.label else "")
    )
    write_raw_report(args.out, command, result)


if __name__ == "__main__":
    main()
