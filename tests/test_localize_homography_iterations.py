"""Verification's homography iteration bound (spotter.localize.verify.homography_iterations): hand-computed counts,
and the same inliers as the full 2000 iterations wherever a homography with enough inliers exists."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from spotter.config import LocalizerConfig
from spotter.localize import verify
from spotter.localize.verify import homography_iterations
from spotter.vision.features.base import Features, Matches

CFG = LocalizerConfig()
HOMOGRAPHY = np.array([[0.9, 0.05, 10.0], [-0.04, 0.95, 5.0], [2e-4, -1e-4, 1.0]])


def test_homography_iterations_by_hand():
    # 15 needed of m, 4-point samples, confidence 0.999: ceil(ln 0.001 / ln(1 - (15/m)^4)), doubled, at most 2000
    # m = 20: (0.75)^4 = 0.3164 -> 18.2 -> 19 -> 38; m = 30: 0.0625 -> 107.0 -> 108 -> 216; m = 16: 4.67 -> 5 -> 10
    assert [homography_iterations(CFG, m) for m in (15, 16, 20, 30, 38, 55, 200)] == [2, 10, 38, 216, 564, 2000, 2000]
    assert homography_iterations(dataclasses.replace(CFG, homography_iterations=100), 30) == 100


class _Given:
    """A matcher that returns the matches it was given."""

    name = "given"

    def __init__(self, m: Matches) -> None:
        self.m = m

    def match(self, *args) -> Matches:
        return self.m


def _candidate(m: int, inliers: int, seed: int):
    """m matches, the first `inliers` related by HOMOGRAPHY with 0.5 px noise, the rest at random pixels."""
    rng = np.random.default_rng(seed)
    p0 = rng.uniform([0, 0], [640, 360], (m, 2))
    h = np.c_[p0, np.ones(m)] @ HOMOGRAPHY.T
    p1 = h[:, :2] / h[:, 2:] + rng.normal(0, 0.5, (m, 2))
    p1[inliers:] = rng.uniform([0, 0], [640, 360], (m - inliers, 2))
    feats = [Features(p.astype(np.float32), np.zeros((m, 8), np.float32), np.ones(m, np.float32)) for p in (p0, p1)]
    idx = np.arange(m)
    return feats, _Given(Matches(idx, idx, np.full(m, 0.5, np.float32)))


@pytest.mark.parametrize(("m", "inliers"), [(16, 16), (20, 18), (30, 20), (38, 17), (60, 25)])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_bound_keeps_the_full_counts_inliers(monkeypatch, m, inliers, seed):
    (q, db), matcher = _candidate(m, inliers, seed)
    bounded = verify.verify(CFG, matcher, q, (640, 360), db, (640, 360), 0, 0.5)
    monkeypatch.setattr(verify, "homography_iterations", lambda cfg, m: cfg.homography_iterations)
    full = verify.verify(CFG, matcher, q, (640, 360), db, (640, 360), 0, 0.5)
    assert bounded.inliers >= inliers - 1 and full.inliers >= inliers - 1
    assert set(bounded.query_idx.tolist()) == set(full.query_idx.tolist())


def test_a_candidate_without_a_homography_stops_at_the_bound(monkeypatch):
    (q, db), matcher = _candidate(30, 8, 4)  # 8 consistent of 30: no homography with 15 inliers exists
    calls = []
    real = verify.cv2.findHomography

    def spy(*args, **kwargs):
        calls.append(kwargs["maxIters"])
        return real(*args, **kwargs)

    monkeypatch.setattr(verify.cv2, "findHomography", spy)
    assert verify.verify(CFG, matcher, q, (640, 360), db, (640, 360), 0, 0.5).inliers == 0
    assert calls == [216]
