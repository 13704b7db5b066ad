"""APE, recall at distance thresholds and FPS of an estimated trajectory against ground truth, matched by frame.

A ground-truth frame with no estimate (missing row or empty position) is a miss for every recall and is left out
of the APE mean/median; `frames_with_estimate` says how many were scored.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from spotter.errors import InputError
from spotter.eval.trajectory import PredictedPose
from spotter.geo import Projector
from spotter.localize.sequence import GroundTruthPose

THRESHOLDS_M = (3.0, 5.0, 10.0)


@dataclass(frozen=True)
class Scores:
    ape_mean: float | None
    ape_median: float | None
    r3: float
    r5: float
    r10: float
    fps: float | None
    frames: int
    frames_with_estimate: int

    def to_dict(self) -> dict:
        """The JSON `spotter evaluate --json` prints."""
        return asdict(self)


@dataclass(frozen=True)
class FrameErrors:
    """Per ground-truth frame: ids, ground truth and estimate in UTM, and APE (NaN when no estimate)."""

    frame: list[str]
    gt_xy: np.ndarray
    est_xy: np.ndarray
    ape: np.ndarray


def frame_errors(pred: list[PredictedPose], gt: list[GroundTruthPose]) -> FrameErrors:
    """APE(t) = ‖ĝ_t − g_t^GT‖₂ in the prediction's UTM zone, one entry per ground-truth frame."""
    if not gt:
        raise InputError("ground truth has no frames")
    proj = Projector(pred[0].epsg)
    by_frame = {p.frame: p for p in pred}
    e, n = proj.to_utm(np.array([g.lat for g in gt]), np.array([g.lon for g in gt]))
    gt_xy = np.stack([np.atleast_1d(e), np.atleast_1d(n)], axis=1)
    est = np.full_like(gt_xy, np.nan)
    for k, g in enumerate(gt):
        p = by_frame.get(g.frame)
        if p is not None and p.easting is not None:
            est[k] = (p.easting, p.northing)
    ape = np.linalg.norm(est - gt_xy, axis=1)
    if not any(g.frame in by_frame for g in gt):
        raise InputError("prediction and ground truth share no frame ids")
    return FrameErrors([g.frame for g in gt], gt_xy, est, ape)


def track_lost(ape: np.ndarray, within_m: float = 10.0, frames: int = 15) -> bool:
    """Whether a track was lost (issue 15): no frame ever within `within_m` of the truth, or, after the first that
    is, `frames` frames in a row beyond it (15 frames: 3 s at 5 FPS). A frame without an estimate (NaN) is beyond."""
    near = np.nan_to_num(np.asarray(ape, dtype=np.float64), nan=np.inf) <= within_m
    if not near.any():
        return True
    run = 0
    for ok in near[int(np.argmax(near)) :]:
        run = 0 if ok else run + 1
        if run >= frames:
            return True
    return False


def fps(pred: list[PredictedPose]) -> float | None:
    """Frames per second from the per-frame processing times recorded by localize (None if absent)."""
    ms = [p.ms_total for p in pred if p.ms_total is not None]
    if not ms or sum(ms) <= 0:
        return None
    return len(ms) / (sum(ms) / 1000.0)


def score(pred: list[PredictedPose], gt: list[GroundTruthPose]) -> Scores:
    """The paper's metrics: mean/median APE (m), R@3/5/10 m as fractions of ground-truth frames, FPS."""
    fe = frame_errors(pred, gt)
    ok = ~np.isnan(fe.ape)
    ape = fe.ape[ok]
    recall = [float(np.sum(ape <= th) / len(fe.ape)) for th in THRESHOLDS_M]
    return Scores(
        ape_mean=float(ape.mean()) if len(ape) else None,
        ape_median=float(np.median(ape)) if len(ape) else None,
        r3=recall[0],
        r5=recall[1],
        r10=recall[2],
        fps=fps(pred),
        frames=len(fe.ape),
        frames_with_estimate=int(ok.sum()),
    )
