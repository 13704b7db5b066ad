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

A change is measured against the code before it with `--baseline DIR` (a checkout of that code, e.g. `git worktree
add DIR <commit>`): every row then runs in a process of its own, the baseline's rows (DIR's spotter, this script)
interleaved with the current code's, so both share the machine's load; the baseline's rows go to
`--baseline-out`, with the same reference times. `--prefetch off,on` runs the current code with each
`localizer.prefetch_features` value, `--match-threads 1,0` with each `localizer.match_threads` value,
`--precision float32,int8` with each `localizer.match_precision` value (every combination). Each row records the
1-minute load average at its start and ms per frame end to end
(`ms_end_to_end`, what a user waits: with prefetching the features stage reports only the wait for the background
extraction, so the engine's sum of stages undercounts).
"""

from __future__ import annotations

import argparse
import csv
import hashlib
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


def run_mode(
    catalog: Path,
    seq: Path,
    gt: Path,
    mode: str,
    out: Path,
    runtime: str = "auto",
    prefetch: bool | None = None,
    match_threads: int | None = None,
    match_precision: str | None = None,
) -> dict:
    over: dict = {"feature_runtime": runtime}
    if prefetch is not None:
        over["prefetch_features"] = prefetch
    if match_threads is not None:
        over["match_threads"] = match_threads
    if match_precision is not None:
        over["match_precision"] = match_precision
    cfg = SpotterConfig().override({"localizer": over})
    load = round(os.getloadavg()[0], 2)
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
        "prefetch_features": getattr(cfg.localizer, "prefetch_features", None),
        "match_threads": getattr(cfg.localizer, "match_threads", None),
        "match_precision": getattr(cfg.localizer, "match_precision", None),
        "code": code_version(),
        "load_avg_1m": load,
        "frames": len(results),
        "localized": sum(r.status == "localized" for r in results),
        "ms_per_stage": {st: float(np.mean([r.ms.get(st, 0.0) for r in results[1:]])) for st in STAGES},
        "ms_engine": float(np.mean([r.ms_total for r in results[1:]])),
        "ms_end_to_end": float(1000.0 * np.mean(steady)) if len(steady) else None,
        "fps_engine": s.fps,
        "fps_end_to_end": float(1.0 / np.mean(steady)) if len(steady) else None,
        "fps_including_startup": len(results) / wall,
        "ape_mean": s.ape_mean,
        "r5": s.r5,
        "r10": s.r10,
        "trajectory_sha256": hashlib.sha256(trajectory_text(out).encode()).hexdigest(),
    }


def trajectory_text(csv_path: Path) -> str:
    """A run's trajectory CSV without its ms_* columns: equal text, equal results."""
    with open(csv_path, newline="") as fh:
        rows = list(csv.reader(fh))
    keep = [i for i, name in enumerate(rows[0]) if not name.startswith("ms_")] if rows else []
    return "\n".join(",".join(r[i] for i in keep) for r in rows)


def code_version() -> dict:
    """Where the spotter package this process runs comes from, and that checkout's commit (dirty: with changes)."""
    import spotter

    root = Path(spotter.__file__).resolve().parent.parent
    git = ["git", "-C", str(root)]
    try:
        commit = subprocess.run([*git, "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
        dirty = bool(
            subprocess.run([*git, "status", "--porcelain", "--", "spotter"], capture_output=True, text=True).stdout
        )
    except (OSError, subprocess.CalledProcessError):
        commit, dirty = None, None
    return {"path": str(root), "commit": commit, "dirty": dirty}


def run_row_in_process(code: Path, spec: dict) -> dict:
    """One row in a fresh process whose `spotter` is the checkout at `code` (this script, that package)."""
    env = {**os.environ, "PYTHONPATH": str(code)}
    done = subprocess.run(
        [sys.executable, str(Path(__file__).resolve()), "--row", json.dumps(spec)],
        env=env,
        cwd=Path.cwd(),
        capture_output=True,
        text=True,
    )
    if done.returncode != 0:
        sys.stderr.write(done.stderr)
        raise SystemExit(f"a row failed ({code}): {spec}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def _print_row(r: dict, label: str) -> None:
    stages = "  ".join(f"{k} {v:6.1f}" for k, v in r["ms_per_stage"].items())
    pf = {True: " prefetch", False: "", None: ""}[r.get("prefetch_features")]
    pf += f" match_threads {r['match_threads']}" if r.get("match_threads") is not None else ""
    pf += f" {r['match_precision']}" if r.get("match_precision") is not None else ""
    print(
        f"{label:>8} {r['mode']:>4} {r['feature_runtime']:>5}{pf}: end to end {r['ms_end_to_end']:6.1f} ms, engine"
        f" {r['ms_engine']:6.1f} ms | {stages} | localized {r['localized']}/{r['frames']} | load {r['load_avg_1m']}",
        flush=True,
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workdir", type=Path, default=Path("bench-out/localize"))
    ap.add_argument("--layout", default="eixample")
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--db", type=Path, help="an existing database (catalog or device folder) instead of building one")
    ap.add_argument("--sequence", type=Path, help="the sequence folder to localize with --db (holds gt.csv)")
    ap.add_argument("--runtimes", default="auto", help="comma-separated localizer.feature_runtime values")
    ap.add_argument(
        "--prefetch",
        default="",
        help="comma-separated localizer.prefetch_features values (on, off); default: the config's",
    )
    ap.add_argument(
        "--match-threads",
        default="",
        help="comma-separated localizer.match_threads values (0: one per core); default: the config's",
    )
    ap.add_argument(
        "--precision",
        default="",
        help="comma-separated localizer.match_precision values (float32, int8); default: the config's",
    )
    ap.add_argument("--rounds", type=int, default=1, help="times each (mode, runtime) runs, interleaved")
    ap.add_argument("--out", type=Path, help="write the raw rows here as JSON (with machine, reference and command)")
    ap.add_argument("--baseline", type=Path, help="a checkout of the code to compare against, run interleaved")
    ap.add_argument("--baseline-out", type=Path, help="write the baseline's rows here (with --baseline)")
    ap.add_argument("--row", help=argparse.SUPPRESS)  # internal: run the row this JSON names, print it as JSON
    args = ap.parse_args()
    if args.row:
        spec = json.loads(args.row)
        row = run_mode(
            *(Path(spec[k]) for k in ("catalog", "seq", "gt")),
            spec["mode"],
            Path(spec["out"]),
            spec["runtime"],
            spec["prefetch"],
            spec.get("match_threads"),
            spec.get("match_precision"),
        )
        print(json.dumps(row))
        return
    if args.baseline and not args.baseline_out:
        ap.error("--baseline needs --baseline-out")
    args.workdir.mkdir(parents=True, exist_ok=True)
    if args.db:
        if not args.sequence:
            ap.error("--db needs --sequence")
        catalog, seq, gt = args.db, args.sequence, args.sequence / "gt.csv"
    else:
        catalog, seq, gt = prepare(args.workdir, args.layout, args.seconds, 0.0, args.seed)
    on_off = {"on": True, "off": False, "true": True, "false": False}
    prefetches = [on_off[v.strip().lower()] for v in args.prefetch.split(",") if v.strip()] or [None]
    threads = [int(v) for v in args.match_threads.split(",") if v.strip()] or [None]
    precisions = [v.strip() for v in args.precision.split(",") if v.strip()] or [None]
    variants = [(p, t, m) for p in prefetches for t in threads for m in precisions]
    current = Path(code_version()["path"])
    rows: list[dict] = []
    base_rows: list[dict] = []
    reference = []
    for _ in range(args.rounds):  # GPS-free starts from the sequence's first GPS fix with its sigma (the default)
        reference.append(reference_ms())
        for mode in ("gps", "free"):
            for runtime in args.runtimes.split(","):
                out = args.workdir / f"{mode}-{runtime}.csv"
                spec = {"catalog": str(catalog), "seq": str(seq), "gt": str(gt), "mode": mode, "runtime": runtime}
                if args.baseline:
                    base = {**spec, "out": str(args.workdir / f"baseline-{mode}-{runtime}.csv"), "prefetch": None}
                    base_rows.append(run_row_in_process(args.baseline, base))
                    _print_row(base_rows[-1], "baseline")
                for prefetch, mt, mp in variants:
                    if args.baseline:
                        row_spec = {**spec, "out": str(out), "prefetch": prefetch, "match_threads": mt}
                        rows.append(run_row_in_process(current, {**row_spec, "match_precision": mp}))
                    else:
                        rows.append(run_mode(catalog, seq, gt, mode, out, runtime, prefetch, mt, mp))
                    _print_row(rows[-1], "current")
    payload = {
        "database": str(catalog),
        "sequence": str(seq),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
        "reference": REFERENCE,
        "reference_ms": reference,
    }
    command = " ".join(["python", *sys.argv])
    if args.out:
        write_raw_report(args.out, command, {**payload, "rows": rows})
    else:
        print(json.dumps(rows, indent=1))
    if args.baseline:
        write_raw_report(args.baseline_out, command, {**payload, "baseline": str(args.baseline), "rows": base_rows})


if __name__ == "__main__":
    main()
