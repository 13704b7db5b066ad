"""Candidate verification: local matching, per-candidate homography MAGSAC, and the score used to rank.

Score = inliers × mean match confidence × (1 + boost × agreeing neighbours), where a neighbour agrees when
it also verified and lies within `neighbour_radius_m` of the candidate (consistent places support each other).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from spotter.config import LocalizerConfig
from spotter.localize.pose import ransac_iterations
from spotter.vision.features.base import Features, Matcher

HOMOGRAPHY_SAMPLE = 4


@dataclass
class Verified:
    """One candidate viewpoint after matching: its row in the view index and its homography inliers."""

    row: int
    similarity: float
    query_idx: np.ndarray  # [M] indices into the query features (inliers only)
    db_idx: np.ndarray  # [M] indices into the candidate's keypoints
    confidence: np.ndarray  # [M]
    matches: int
    score: float = 0.0

    @property
    def inliers(self) -> int:
        return len(self.query_idx)

    @property
    def mean_confidence(self) -> float:
        return float(self.confidence.mean()) if len(self.confidence) else 0.0


def homography_iterations(cfg: LocalizerConfig, m: int) -> int:
    """The MAGSAC iterations verify allows m matches: `homography_iterations`, or twice the iterations after which a
    homography with the `min_homography_inliers` a candidate needs is sampled from inliers only with probability
    `homography_confidence`, where that is fewer (spotter.localize.pose.pnp_iterations's bound for homographies).

    Most candidates fail with 15-40 matches and ran all 2000 iterations; on the demo sequence's 1173 homographies
    (SpotterGPS) the bound took 32 % off their time and changed one (38 matches: 15 inliers found after it, 9 within).
    """
    single = ransac_iterations(
        cfg.homography_confidence,
        min(1.0, cfg.min_homography_inliers / max(m, 1)),
        HOMOGRAPHY_SAMPLE,
        cfg.homography_iterations,
    )
    return min(cfg.homography_iterations, 2 * single)


def verify(
    cfg: LocalizerConfig,
    matcher: Matcher,
    query: Features,
    query_size: tuple[int, int],
    db: Features,
    db_size: tuple[int, int],
    row: int,
    similarity: float,
) -> Verified:
    """Match the query against one candidate and keep the MAGSAC homography inliers."""
    empty = np.zeros(0, dtype=np.int64)
    if len(query) < 4 or len(db) < 4:
        return Verified(row, similarity, empty, empty, np.zeros(0, np.float32), 0)
    m = matcher.match(query, db, query_size, db_size)
    if len(m) < max(4, cfg.min_homography_inliers):
        return Verified(row, similarity, empty, empty, np.zeros(0, np.float32), len(m))
    p0 = query.keypoints[m.idx0].astype(np.float64)
    p1 = db.keypoints[m.idx1].astype(np.float64)
    H, mask = cv2.findHomography(
        p0,
        p1,
        cv2.USAC_MAGSAC,
        cfg.homography_reproj_px,
        maxIters=homography_iterations(cfg, len(m)),
        confidence=cfg.homography_confidence,
    )
    if H is None or mask is None:
        return Verified(row, similarity, empty, empty, np.zeros(0, np.float32), len(m))
    keep = mask.ravel().astype(bool)
    if keep.sum() < cfg.min_homography_inliers:
        keep[:] = False
    return Verified(row, similarity, m.idx0[keep], m.idx1[keep], m.confidence[keep].astype(np.float32), len(m))


def score(cfg: LocalizerConfig, verified: list[Verified], xy: np.ndarray) -> None:
    """Fill `score` of every verified candidate; xy [V,2] are the index's viewpoint positions."""
    ok = [v for v in verified if v.inliers > 0]
    if not ok:
        return
    pos = xy[[v.row for v in ok]]
    d = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=2)
    agree = (d <= cfg.neighbour_radius_m).sum(axis=1) - 1
    for v, n in zip(ok, agree, strict=True):
        v.score = v.inliers * v.mean_confidence * (1.0 + cfg.neighbour_boost * float(n))


def pool(cfg: LocalizerConfig, verified: list[Verified], xy: np.ndarray) -> list[Verified]:
    """The best-scoring candidate and up to `max_neighbours` verified ones within the neighbour radius of it."""
    ok = sorted((v for v in verified if v.inliers > 0), key=lambda v: -v.score)
    if not ok:
        return []
    best = ok[0]
    near = [v for v in ok[1:] if np.linalg.norm(xy[v.row] - xy[best.row]) <= cfg.neighbour_radius_m]
    return [best, *near[: cfg.max_neighbours]]
