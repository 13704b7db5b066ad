"""Do wrong PnP poses look implausible? Height and tilt of every pose the localizer's PnP returns, right and wrong.

Issue 15 asks for 6-DoF plausibility checks before the filter (camera height above the street, roll and pitch
against gravity). This runs SpotterGPS over given sequences, records every pose `solve_pnp` returns (accepted by the
gate or not) with its position error against the ground truth, and reports the distributions for right (< 3 m) and
wrong (> 10 m) poses and how many of each a height/tilt window keeps.

    .venv/bin/python benchmarks/bench_pnp_plausibility.py --db demo-out/catalog \\
        --sequences bench-out/probe/seq_000 bench-out/probe/seq_001 --out docs/bench/pnp-plausibility.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

import spotter.localize.engine as engine
from spotter.bench.machine import write_raw_report
from spotter.config import SpotterConfig
from spotter.geo import Projector
from spotter.localize.pose import PnpResult
from spotter.localize.run import localize_sequence
from spotter.localize.sequence import read_ground_truth

WINDOWS = [(0.5, 3.0, 15.0), (0.8, 2.5, 10.0), (1.0, 2.2, 8.0)]  # (height min, height max, tilt max)


def poses_with_errors(db: Path, seq: Path) -> list[tuple[float, float, float]]:
    """(position error m, camera height m, tilt deg) of every PnP pose of a SpotterGPS run over `seq`."""
    seen: list[tuple[str, PnpResult]] = []
    frame = {"id": ""}
    solve, process = engine.solve_pnp, engine.Localizer.process

    def recording_solve(*args):
        res = solve(*args)
        if res is not None:
            seen.append((frame["id"], res))
        return res

    def recording_process(self, fin):
        frame["id"] = fin.frame
        return process(self, fin)

    engine.solve_pnp, engine.Localizer.process = recording_solve, recording_process
    try:
        _, epsg = localize_sequence(db, seq, "gps", SpotterConfig())
    finally:
        engine.solve_pnp, engine.Localizer.process = solve, process
    proj = Projector(epsg)
    truth = {}
    for g in read_ground_truth(seq / "gt.csv"):
        e, n = proj.to_utm(np.array([g.lat]), np.array([g.lon]))
        truth[g.frame] = (float(e[0]), float(n[0]))
    return [(float(np.hypot(r.easting - truth[f][0], r.northing - truth[f][1])), r.up, r.tilt_deg) for f, r in seen]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--db", type=Path, required=True)
    ap.add_argument("--sequences", type=Path, nargs="+", required=True)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    rows = np.array([p for seq in args.sequences for p in poses_with_errors(args.db, seq)])
    right, wrong = rows[:, 0] < 3.0, rows[:, 0] > 10.0

    def spread(mask: np.ndarray, col: int) -> list[float]:
        return [round(float(v), 2) for v in np.percentile(rows[mask, col], [5, 50, 95])] if mask.any() else []

    windows = []
    for lo, hi, tilt in WINDOWS:
        keep = (rows[:, 1] > lo) & (rows[:, 1] < hi) & (rows[:, 2] < tilt)
        kept = {"keeps_right": int(keep[right].sum()), "keeps_wrong": int(keep[wrong].sum())}
        windows.append({"height_m": [lo, hi], "tilt_max_deg": tilt, **kept})
    payload = {
        "database": str(args.db),
        "sequences": [str(s) for s in args.sequences],
        "poses": len(rows),
        "right_lt_3m": int(right.sum()),
        "wrong_gt_10m": int(wrong.sum()),
        "height_p5_p50_p95": {"right": spread(right, 1), "wrong": spread(wrong, 1)},
        "tilt_p5_p50_p95": {"right": spread(right, 2), "wrong": spread(wrong, 2)},
        "windows": windows,
    }
    for w in windows:
        print(w)
    write_raw_report(args.out, " ".join(["python", *sys.argv]), payload)


if __name__ == "__main__":
    main()
