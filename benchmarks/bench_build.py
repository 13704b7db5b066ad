"""Build throughput on this machine: tiles/min and viewpoints/s of `build_region` with 1 and 2 Dask workers.

Not a test. Each run builds the same small simulator region into a fresh catalog (the codebook is trained
once beforehand and reused, so only the per-tile work is timed), prints a JSON line per worker count and the
speed-up, and writes them with the machine and the load average to --out (docs/bench/build.json). Each run
also keeps the build summary's `throughput` block: CPU seconds per viewpoint overall and per stage, the
workers' busy share and the orchestration share of the flow's wall time.
Run: .venv/bin/python benchmarks/bench_build.py [--region eixample] [--workers 1 2] [--out docs/bench/build.json]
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


def timed_build(spec: RegionSpec, cfg: SpotterConfig, seed_catalog: Path, workers: int) -> dict:
    """Copy the catalog holding only the codebook, build every tile, and time the per-tile phase."""
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "cat"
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
            "failed": len(summary["failed"]),
            "catalog_ok": Catalog(root).verify() == [],
            "load_avg_1m": round(os.getloadavg()[0], 1),  # other users of the CPUs during the run
        }


def main() -> None:
    """Train the codebook once, then time full builds for each worker count."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--region", default="eixample")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--out", type=Path, default=Path("docs/bench/build.json"))
    args = parser.parse_args()
    spec = RegionSpec.make(args.region, None, None, "sim")
    cfg = SpotterConfig().override(BENCH_CONFIG)
    with tempfile.TemporaryDirectory() as tmp:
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
    command = f"python benchmarks/bench_build.py --region {args.region} --workers {' '.join(map(str, args.workers))}"
    write_raw_report(args.out, command, {"config": BENCH_CONFIG, "runs": results, "speedup": speedup})


if __name__ == "__main__":
    main()
