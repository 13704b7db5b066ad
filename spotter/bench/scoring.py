"""Scores pooled over several sequences: every ground-truth frame of every sequence counts once.

Per-sequence errors come from spotter.eval (the same APE and FPS as `spotter evaluate`); pooling keeps the
paper's definitions: APE mean/median over frames with an estimate, R@k over all frames, FPS = frames / time;
`with_estimate` is the fraction of frames that have an estimate at all (the APE columns cover only those).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from spotter.bench.stamps import stamp_path
from spotter.eval.metrics import THRESHOLDS_M, frame_errors
from spotter.eval.trajectory import read_trajectory
from spotter.localize.sequence import read_ground_truth

SCORE_KEYS = (
    "ape_mean",
    "ape_median",
    "r3",
    "r5",
    "r10",
    "fps",
    "ms_per_frame",
    "ms_per_stage",
    "reference_ms",
    "frames",
    "with_estimate",
)


def sequence_errors(pred_csv: Path, gt_csv: Path) -> tuple[np.ndarray, list[float]]:
    """APE per ground-truth frame (NaN where no estimate) and the per-frame processing times (ms) of one run."""
    rows = read_trajectory(pred_csv)
    ape = frame_errors(rows, read_ground_truth(gt_csv)).ape
    return ape, [p.ms_total for p in rows if p.ms_total is not None]


def stage_means(runs: list[tuple[Path, Path]]) -> dict[str, float] | None:
    """Mean milliseconds per engine stage over every timed frame of the runs; None where nothing is timed."""
    stages = [p.ms_stages for pred, _ in runs for p in read_trajectory(pred) if p.ms_stages]
    if not stages:
        return None
    return {k: float(np.mean([s.get(k, 0.0) for s in stages])) for k in stages[0]}


def run_reference_ms(pred_csv: Path) -> float | None:
    """The reference extraction time (ms) that the bench invocation which timed this run measured, from its stamp."""
    try:
        ref = json.loads(stamp_path(pred_csv).read_text()).get("reference_ms")
    except (OSError, json.JSONDecodeError, AttributeError):
        return None
    return float(ref) if isinstance(ref, int | float) and ref > 0 else None


def timed_reference_ms(runs: list[tuple[Path, Path, int]]) -> float | None:
    """The reference of the timed runs, weighted by their timed frames, so that a resumed or rescored suite divides
    each run's frame times by the yardstick measured beside them (issue 19: a ratio in one run); None when a timed
    run has no recorded reference."""
    timed = [(pred, n) for pred, _, n in runs if n]
    refs = [run_reference_ms(pred) for pred, _ in timed]
    if not timed or any(r is None for r in refs):
        return None
    return float(np.average(refs, weights=[n for _, n in timed]))


def pooled_scores(runs: list[tuple[Path, Path]]) -> dict[str, Any]:
    """The results.json record of one method over (trajectory CSV, gt.csv) pairs; fps None where nothing is timed."""
    apes, ms, timed = [], [], []
    for pred, gt in runs:
        ape, times = sequence_errors(pred, gt)
        apes.append(ape)
        ms += times
        timed.append((pred, gt, len(times)))
    ape = np.concatenate(apes) if apes else np.zeros(0)
    ok = ape[~np.isnan(ape)]
    n = len(ape)
    recalls = [float(np.sum(ok <= th) / n) if n else 0.0 for th in THRESHOLDS_M]
    total_s = sum(ms) / 1000.0
    return {
        "ape_mean": float(ok.mean()) if len(ok) else None,
        "ape_median": float(np.median(ok)) if len(ok) else None,
        "r3": recalls[0],
        "r5": recalls[1],
        "r10": recalls[2],
        "fps": len(ms) / total_s if total_s > 0 else None,
        "ms_per_frame": 1000.0 * total_s / len(ms) if total_s > 0 else None,
        "ms_per_stage": stage_means(runs),
        "reference_ms": timed_reference_ms(timed),
        "frames": n,
        "with_estimate": len(ok) / n if n else 0.0,
    }


def pooled_apes(runs: list[tuple[Path, Path]]) -> np.ndarray:
    """All per-frame APEs of a method (frames without an estimate left out), for the CDF plot."""
    out = [sequence_errors(pred, gt)[0] for pred, gt in runs]
    ape = np.concatenate(out) if out else np.zeros(0)
    return ape[~np.isnan(ape)]
