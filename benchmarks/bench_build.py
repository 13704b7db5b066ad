"""Build throughput on this machine: tiles/min and viewpoints/s of `build_region` with 1 and 2 Dask workers.

Not a test. Each run builds the same simulator region into a fresh catalog, prints a JSON line per worker count
and the speed-up, and writes them with the machine and the load average to --out (docs/bench/build.json).
`--codebook pretrained` (the default) trains the codebook once beforehand and reuses it, so only the per-tile work
is timed; `--codebook fresh` times a region's first build, which trains its codebook while the workers extract
the first tiles. `--config bench` is a small region (60 m spacing, 320x240 crops: 14 tiles, 108 viewpoints),
`default` the default settings. Each run also keeps the build summary's `throughput` block: CPU seconds per
viewpoint overall and per stage, the workers' busy share, the orchestration share of the flow's wall time and
where the workers stood idle (before their first task, between tasks, after their last), the codebook's time
alone, and the start-up (Prefect server, Dask cluster) before the flow.
Run: .venv/bin/python benchmarks/bench_build.py [--region eixample] [--config bench|default]
     [--codebook pretrained|fresh] [--workers 1 2] [--out docs/bench/build.json]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

from spotter.bench.machine import write_raw_report
from spotter.catalog.folder import Catalog
from spotter.config import SpotterConfig
from spotter.flows.run import run_build
from spotter.region import RegionSpec

BENCH_CONFIG = {
    "sampling": {"spacing_m": 60.0, "views_segment": 2, "views_intersection": 4},
    "imagery": {"width": 320, "height": 240},
    "features": {"db_max_keypoints": 512},
    "global_desc": {"clusters": 16, "pca_dim": 0, "codebook_samples": 8000, "codebook_images": 12},
    "tiles": {"size_m": 150.0},
}


def relative_timeline(summary: dict) -> list[dict]:
    """The build's task intervals in seconds since the flow started (which task, which tile, which worker)."""
    t0 = summary["flow_started_at"]
    workers = {w: k for k, w in enumerate(dict.fromkeys(i["worker"] for i in summary["timeline"]))}
    return [
        {
            "task": i["task"],
            "tile_id": i.get("tile_id", ""),
            "worker": workers[i["worker"]],
            "start": round(i["started_at"] - t0, 3),
            "end": round(i["ended_at"] - t0, 3),
        }
        for i in summary["timeline"]
    ]


def timed_build(spec: RegionSpec, cfg: SpotterConfig, seed_catalog: Path | None, workers: int) -> dict:
    """Build every tile into a copy of the catalog holding only the codebook (None: into an empty catalog, the
    codebook trained in the build), and time the per-tile phase and the whole run."""
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "cat"
        if seed_catalog is not None:
            shutil.copytree(seed_catalog, root)
        marks: dict[str, float] = {}

        def on_progress(p) -> None:
            """Time of the first and the latest progress report."""
            marks.setdefault("first", time.perf_counter())
            marks["last"] = time.perf_counter()

        start = time.perf_counter()
        summary = run_build(spec, root, cfg, workers=workers, on_progress=on_progress)
        total = time.perf_counter() - start
        tiles_s = marks["last"] - marks["first"]
        n_tiles = len(summary["built"])
        return {
            "workers": workers,
            "tiles": n_tiles,
            "viewpoints": summary["viewpoints"],
            "tile_phase_s": round(tiles_s, 2),
            "total_s": round(total, 2),
            "tiles_per_min": round(60.0 * n_tiles / tiles_s, 2),
            "viewpoints_per_s": round(summary["viewpoints"] / tiles_s, 2),
            "cpu_s_per_viewpoint": round(sum(b["cpu_seconds"] for b in summary["built"]) / summary["viewpoints"], 3),
            "throughput": summary["throughput"],  # the build summary's: busy and orchestration shares, CPU per stage
            "timeline": relative_timeline(summary),
            "failed": len(summary["failed"]),
            "catalog_ok": Catalog(root).verify() == [],
            "load_avg_1m": round(os.getloadavg()[0], 1),  # other users of the CPUs during the run
        }


def main() -> None:
    """Train the codebook once, then time full builds for each worker count."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--region", default="eixample")
    parser.add_argument("--config", choices=("bench", "default"), default="bench")
    parser.add_argument("--codebook", choices=("pretrained", "fresh"), default="pretrained")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--out", type=Path, default=Path("docs/bench/build.json"))
    args = parser.parse_args()
    spec = RegionSpec.make(args.region, None, None, "sim")
    overrides = BENCH_CONFIG if args.config == "bench" else {}
    cfg = SpotterConfig().override(overrides)
    with tempfile.TemporaryDirectory() as tmp:
        seed = None
        if args.codebook == "pretrained":
            seed = Path(tmp) / "seed"
            run_build(spec, seed, cfg, workers=2)  # trains and stores the codebook
            cat = Catalog(seed)
            for path in cat.tiles_dir.iterdir():
                path.unlink()
            (cat.root / "catalog.parquet").unlink()
        results = [timed_build(spec, cfg, seed, w) for w in args.workers]
    for r in results:
        print(json.dumps(r))
    base = results[0]["viewpoints_per_s"]
    speedup = {str(r["workers"]): round(r["viewpoints_per_s"] / base, 2) for r in results}
    print(json.dumps({"speedup": speedup}))
    command = (
        f"python benchmarks/bench_build.py --region {args.region} --config {args.config} --codebook {args.codebook}"
        f" --workers {' '.join(map(str, args.workers))}"
    )
    report = {"config": overrides, "config_name": args.config, "codebook": args.codebook, "runs": results}
    write_raw_report(args.out, command, report | {"speedup": speedup})


if __name__ == "__main__":
    main()
