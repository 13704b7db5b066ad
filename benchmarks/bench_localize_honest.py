"""The localizer's accuracy in the honest world (issue 15): the paper suite's sequences against its `typical`-world
databases, default profile, before and after a change of the localizer's settings (a benchmark, not a test).

For every sequence of every layout it runs SpotterGPS on the recorded GPS (`native`, the suite's σ = 0) and on the
σ = 30 m variant (`noise-30`), and GPS-free Spotter from the σ = 30 m variant's first fix (the coarse start), once
per variant, scored with the bench's own scoring (spotter.bench.scoring). All variants and runs of one sequence
share one FrameMemo, so the images are matched once (`--memo-dir` keeps it between invocations). A variant is a
set of `localizer` overrides on the default profile: `before` turns the settings under test off, `after` is the
default. From the `before` SpotterGPS runs it also tabulates how far the PnP positions lie from the ground truth by
inlier count, beside the σ_r the filter gave them (the diagnosis behind `sigma_r_ref_inliers`).

    nice -n 10 .venv/bin/python benchmarks/bench_localize_honest.py --bench-dir /work/paper-bench \
        --out docs/bench/localize-honest.json
"""

from __future__ import annotations

import argparse
import csv
import json
import pickle
import sys
import time
from pathlib import Path

import numpy as np

from spotter.bench.machine import write_raw_report
from spotter.bench.scoring import pooled_scores
from spotter.config import SpotterConfig
from spotter.eval.metrics import frame_errors
from spotter.eval.trajectory import read_trajectory
from spotter.localize.memo import FrameMemo
from spotter.localize.output import write_all
from spotter.localize.run import localize_sequence
from spotter.localize.sequence import read_ground_truth

# the settings this benchmark measures, as they were before (the `after` variant is the default profile)
BEFORE = {
    "gps_odometry_prediction": False,
    "gps_update": False,
    "sigma_r_ref_inliers": 0,
    "innovation_huber_k": 0.0,
    "sigma_q_odo_m": 0.5,
}
RUNS = (("gps", "native"), ("gps", "noise-30"), ("free", "noise-30"))
INLIER_BINS = (20, 25, 30, 40, 60, 100)
SCORES = ("ape_mean", "ape_median", "r5", "r10", "with_estimate", "frames")


def sequence_dir(bench: Path, layout: str, seq: str, variant_set: str) -> Path:
    """The suite's sequence folder: the recorded one (`native`) or a GPS-σ variant of it."""
    return (
        bench / "sequences" / layout / seq
        if variant_set == "native"
        else bench / "sequences" / layout / variant_set / seq
    )


def summary(runs: list[tuple[Path, Path]]) -> dict:
    """The bench's pooled scores, without the timing columns (memoised runs are not timed)."""
    s = pooled_scores(runs)
    return {k: s[k] for k in SCORES}


def lost_frames(pred: Path, gt: Path) -> dict:
    """Frames over 10 m and the longest run of them (seconds at the sequence's frame times), and the last error."""
    rows = read_trajectory(pred)
    ape = frame_errors(rows, read_ground_truth(gt)).ape
    bad = ~(ape <= 10.0)
    longest = run = 0
    for b in bad:
        run = run + 1 if b else 0
        longest = max(longest, run)
    dt = float(np.median(np.diff([r.t for r in rows]))) if len(rows) > 1 else 0.0
    return {"over_10m": float(bad.mean()), "longest_over_10m_s": longest * dt, "last_ape": float(ape[-1])}


def pnp_by_inliers(pairs: list[tuple[Path, Path]]) -> list[dict]:
    """PnP position error against ground truth per inlier-count bin, with the σ_r the filter gave those fixes."""
    inl, err, sr = [], [], []
    for pred, gt in pairs:
        fe = frame_errors(read_trajectory(pred), read_ground_truth(gt))
        by_frame = dict(zip(fe.frame, fe.gt_xy, strict=True))
        with open(pred, newline="") as fh:
            for r in csv.DictReader(fh):  # the trajectory CSV's PnP columns (spotter.localize.output)
                if not r["pnp_easting"] or r["frame"] not in by_frame:
                    continue
                g = by_frame[r["frame"]]
                inl.append(int(r["inliers"]))
                err.append(float(np.hypot(float(r["pnp_easting"]) - g[0], float(r["pnp_northing"]) - g[1])))
                sr.append(float(r["sigma_r_m"]))
    inl, err, sr = np.array(inl), np.array(err), np.array(sr, float)
    out = []
    for lo, hi in zip(INLIER_BINS, (*INLIER_BINS[1:], 10**9), strict=True):
        m = (inl >= lo) & (inl < hi)
        if not m.any():
            continue
        e = err[m]
        out.append(
            {
                "inliers": [lo, hi if hi < 10**9 else None],
                "n": int(m.sum()),
                "median_m": float(np.median(e)),
                "p90_m": float(np.percentile(e, 90)),
                "over_10m": float(np.mean(e > 10)),
                "over_30m": float(np.mean(e > 30)),
                "sigma_r_median_m": float(np.nanmedian(sr[m])),
            }
        )
    return out


def fmt(s: dict) -> str:
    """mean APE / R@5 / R@10 (%) of one scores record."""
    return f"{s['ape_mean']:.2f}/{100 * s['r5']:.1f}/{100 * s['r10']:.1f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bench-dir", type=Path, required=True, help="a paper-suite bench folder (sequences/, worlds/)")
    ap.add_argument("--world", default="typical")
    ap.add_argument("--layouts", default="helsinki,eixample,oldtown")
    ap.add_argument("--sequences", default="seq_000,seq_001")
    ap.add_argument("--variants", default="{}", help="JSON {name: localizer overrides} run besides before/after")
    ap.add_argument("--workdir", type=Path, default=Path("bench-out/localize-honest"))
    ap.add_argument(
        "--memo-dir",
        type=Path,
        help="keep each sequence's FrameMemo here between invocations (valid while the database, the features and the "
        "matching and PnP settings stay the same: only the filter's settings may differ)",
    )
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()

    variants = {"before": BEFORE, "after": {}, **json.loads(args.variants)}
    layouts, seqs = args.layouts.split(","), args.sequences.split(",")
    db_root = args.bench_dir / "worlds" / args.world / "db"
    csvs: dict[tuple[str, str, str, str, str], tuple[Path, Path]] = {}
    for layout in layouts:
        for seq in seqs:
            memo_file = args.memo_dir / f"{layout}_{seq}.pkl" if args.memo_dir else None
            memo = pickle.loads(memo_file.read_bytes()) if memo_file and memo_file.is_file() else FrameMemo()
            known = len(memo)
            gt = args.bench_dir / "sequences" / layout / seq / "gt.csv"
            for mode, vset in RUNS:
                for name, over in variants.items():
                    cfg = SpotterConfig().override({"localizer": over})
                    tic = time.perf_counter()
                    res, epsg = localize_sequence(
                        db_root / f"{layout}-xfeat",
                        sequence_dir(args.bench_dir, layout, seq, vset),
                        mode,
                        cfg,
                        memo=memo,
                    )
                    pred = args.workdir / name / f"{mode}-{vset}" / layout / f"{seq}.csv"
                    write_all(pred, res, epsg)
                    csvs[(name, mode, vset, layout, seq)] = (pred, gt)
                    s = summary([(pred, gt)])
                    print(
                        f"{name:8s} {mode}:{vset:9s} {layout}/{seq}  APE {s['ape_mean']:7.2f}  R@5 {s['r5']:.3f}  "
                        f"R@10 {s['r10']:.3f}  ({time.perf_counter() - tic:.0f} s)",
                        flush=True,
                    )
            if memo_file and len(memo) > known:
                memo_file.parent.mkdir(parents=True, exist_ok=True)
                memo_file.write_bytes(pickle.dumps(memo, protocol=5))

    results: dict = {}
    for name in variants:
        for mode, vset in RUNS:
            key = f"{mode}:{vset}"
            rec: dict = {"per_sequence": {}, "per_layout": {}}
            for layout in layouts:
                pairs = [csvs[(name, mode, vset, layout, s)] for s in seqs]
                rec["per_layout"][layout] = summary(pairs)
                for s, pair in zip(seqs, pairs, strict=True):
                    rec["per_sequence"][f"{layout}/{s}"] = {**summary([pair]), **lost_frames(*pair)}
            rec["pooled"] = summary([csvs[(name, mode, vset, la, s)] for la in layouts for s in seqs])
            results.setdefault(name, {})[key] = rec
        native, noisy = results[name]["gps:native"]["pooled"], results[name]["gps:noise-30"]["pooled"]
        results[name]["gps_sigma30_over_sigma0"] = noisy["ape_mean"] / native["ape_mean"]
    diagnosis = {
        layout: pnp_by_inliers([csvs[("before", "gps", v, layout, s)] for v in ("native", "noise-30") for s in seqs])
        for layout in layouts
    }
    for name, rec in results.items():
        for key in ("gps:native", "gps:noise-30", "free:noise-30"):
            per = "  ".join(f"{la} {fmt(v)}" for la, v in rec[key]["per_layout"].items())
            print(f"{name:8s} {key:14s} pooled {fmt(rec[key]['pooled'])}  {per}")
        print(f"{name:8s} SpotterGPS mean APE sigma 30 / sigma 0: {rec['gps_sigma30_over_sigma0']:.2f}")
    if args.out:
        payload = {
            "world": args.world,
            "profile": "default",
            "variants": variants,
            "runs": [f"{m}:{v}" for m, v in RUNS],
            "results": results,
            "pnp_error_by_inliers_before": diagnosis,
        }
        write_raw_report(args.out, " ".join(["python", *sys.argv]), payload)


if __name__ == "__main__":
    main()
