"""Localizer speed end to end on this CPU, per stage, in GPS and GPS-free mode (a benchmark, not a test).

Builds (once, reused on later runs) a simulated city, a pedestrian sequence and the database around it with
the project's own commands, or takes a given database and sequence, then localizes the sequence at the working
resolution (640 px wide, e.g. 640x360) and prints milliseconds per stage, FPS of the engine and FPS end to end (image
decode + resize included). With several `--runtimes` each mode runs once per feature runtime, interleaved over
`--rounds`, so the runtimes share the machine's load; `--out` writes the raw rows as JSON (with the OpenMP wait
policy in force: importing spotter makes it PASSIVE unless OMP_WAIT_POLICY is set).

    .venv/bin/python benchmarks/bench_localize.py --workdir bench-out/localize --seconds 30
    .venv/bin/python benchmarks/bench_localize.py --db demo-out/catalog --sequence demo-out/sequences/seq_000 \
        --runtimes torch,onnx --rounds 2 --out docs/bench/localize-runtime.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from spotter.bench.machine import REFERENCE, reference_ms, write_raw_report
from spotter.config import SpotterConfig
from spotter.eval.metrics import score
from spotter.eval.trajectory import read_trajectory
from spotter.localize.engine import STAGES
from spotter.localize.output import write_all
from spotter.localize.run import localize_sequence
from spotter.localize.sequence import read_ground_truth


def spotter(*args: str) -> None:
    subprocess.run([sys.executable, "-c", "from spotter.cli import main; main()", *args], check=True)


def prepare(work: Path, layout: str, seconds: float, gps_sigma: float, seed: int) -> tuple[Path, Path, Path]:
    """City, one sequence and the database of the whole (small) simulated city."""
    city, seqs, catalog = work / "city", work / f"seq_sigma{gps_sigma:g}", work / "catalog"
    if not (city / "map.json").is_file():
        spotter("sim", "city", "--layout", layout, "--seed", "0", "--out", str(city))
    if not list(seqs.glob("*/frames.csv")):
        spotter(
            "sim",
            "sequences",
            "--city",
            str(city),
            "--count",
            "1",
            "--seconds",
            str(seconds),
            "--gps-sigma",
            str(gps_sigma),
            "--seed",
            str(seed),
            "--out",
            str(seqs),
        )
    seq = sorted(seqs.glob("*/frames.csv"))[0].parent
    gt = next(p for p in (seq / "gt.csv", seqs / "gt.csv", seq.parent / f"{seq.name}_gt.csv") if p.is_file())
    if not (catalog / "catalog.parquet").is_file():
        spotter("build", "--region", str(city), "--imagery", "sim", "--catalog", str(catalog))
    return catalog, seq, gt


def run_mode(catalog: Path, seq: Path, gt: Path, mode: str, out: Path, runtime: str = "auto") -> dict:
    cfg = SpotterConfig().override({"localizer": {"feature_runtime": runtime}})
    stamps: list[float] = []
    t0 = time.perf_counter()
    results, epsg = localize_sequence(catalog, seq, mode, cfg, on_frame=lambda r: stamps.append(time.perf_counter()))
    wall = stamps[-1] - t0
    write_all(out, results, epsg)
    s = score(read_trajectory(out), read_ground_truth(gt))
    # the first frame pays for model and tile loading; steady state is measured from frame 2 on
    steady = np.diff(stamps[1:])
    return {
        "mode": mode,
        "feature_runtime": runtime,
        "frames": len(results),
        "localized": sum(r.status == "localized" for r in results),
        "ms_per_stage": {st: float(np.mean([r.ms.get(st, 0.0) for r in results[1:]])) for st in STAGES},
        "ms_engine": float(np.mean([r.ms_total for r in results[1:]])),
        "fps_engine": s.fps,
        "fps_end_to_end": float(1.0 / np.mean(steady)) if len(steady) else None,
        "fps_including_startup": len(results) / wall,
        "ape_mean": s.ape_mean,
        "r5": s.r5,
        "r10": s.r10,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workdir", type=Path, default=Path("bench-out/localize"))
    ap.add_argument("--layout", default="eixample")
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--db", type=Path, help="an existing database (catalog or device folder) instead of building one")
    ap.add_argument("--sequence", type=Path, help="the sequence folder to localize with --db (holds gt.csv)")
    ap.add_argument("--runtimes", default="auto", help="comma-separated localizer.feature_runtime values")
    ap.add_argument("--rounds", type=int, default=1, help="times each (mode, runtime) runs, interleaved")
    ap.add_argument("--out", type=Path, help="write the raw rows here as JSON (with machine, reference and command)")
    args = ap.parse_args()
    args.workdir.mkdir(parents=True, exist_ok=True)
    if args.db:
        if not args.sequence:
            ap.error("--db needs --sequence")
        catalog, seq, gt = args.db, args.sequence, args.sequence / "gt.csv"
    else:
        catalog, seq, gt = prepare(args.workdir, args.layout, args.seconds, 0.0, args.seed)
    rows = []
    reference = []
    for _ in range(args.rounds):  # GPS-free starts from the sequence's first GPS fix with its sigma (the default)
        reference.append(reference_ms())
        for mode in ("gps", "free"):
            for runtime in args.runtimes.split(","):
                rows.append(run_mode(catalog, seq, gt, mode, args.workdir / f"{mode}-{runtime}.csv", runtime))
                r = rows[-1]
                stages = "  ".join(f"{k} {v:6.1f}" for k, v in r["ms_per_stage"].items())
                print(
                    f"{r['mode']:>4} {runtime:>5}: engine {r['ms_engine']:6.1f} ms ({r['fps_engine']:.1f} FPS), end to"
                    f" end {r['fps_end_to_end']:.1f} FPS | {stages} | localized {r['localized']}/{r['frames']}",
                    flush=True,
                )
    if args.out:
        payload = {
            "database": str(catalog),
            "sequence": str(seq),
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
            "reference": REFERENCE,
            "reference_ms": reference,
        }
        write_raw_report(args.out, " ".join(["python", *sys.argv]), {**payload, "rows": rows})
    else:
        print(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
