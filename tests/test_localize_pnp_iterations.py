"""PnP RANSAC's iteration bound (spotter.localize.pose.pnp_iterations): hand-computed counts, and the same pose as
the full count wherever a pose with enough inliers exists."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from spotter.camera import Camera, Intrinsics, Pose
from spotter.config import LocalizerConfig
from spotter.localize import pose
from spotter.localize.pose import pnp_iterations, ransac_iterations, solve_pnp

CFG = LocalizerConfig()
K = Intrinsics.from_fov(640, 360, 90.0)


def test_ransac_iterations_by_hand():
    # log(0.001) / log(1 - 0.5^5) = 217.6
    assert ransac_iterations(0.999, 0.5, 5, 1000) == 218
    # (20/23)^5 = 0.4972: log(0.001) / log(0.5028) = 10.04
    assert ransac_iterations(0.999, 20 / 23, 5, 1000) == 11
    assert ransac_iterations(0.999, 0.3, 5, 1000) == 1000  # 2840 capped
    assert ransac_iterations(0.999, 0.0, 5, 1000) == 1000
    assert ransac_iterations(0.999, 1.0, 5, 1000) == 1


def test_pnp_iterations_are_twice_the_bound_for_min_pnp_inliers():
    assert [pnp_iterations(CFG, n) for n in (20, 23, 24, 30, 42, 56, 111)] == [2, 22, 28, 98, 558, 1000, 1000]
    paper = dataclasses.replace(CFG, min_pnp_inliers=6)
    assert pnp_iterations(paper, 6) == 2 and pnp_iterations(paper, 60) == 1000


def _scene(n: int, inliers: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """n facade points 15-25 m ahead of a camera at 1.6 m, the first `inliers` projected with 0.5 px noise, the rest
    at random pixels; returns the camera centre, pixels and points."""
    C = np.array([431_000.0, 4_581_000.0, 1.6])
    cam = Camera(K, Pose.from_heading(C, 30.0, 0.0))
    rng = np.random.default_rng(seed)
    fwd = np.array([math.sin(math.radians(30)), math.cos(math.radians(30)), 0.0])
    right = np.array([math.cos(math.radians(30)), -math.sin(math.radians(30)), 0.0])
    X = C + fwd * rng.uniform(15, 25, (n, 1)) + right * rng.uniform(-10, 10, (n, 1))
    X[:, 2] = rng.uniform(0, 12, n)
    uv, _ = cam.project(X)
    uv = uv + rng.normal(0, 0.5, uv.shape)
    uv[inliers:] = rng.uniform(0, [640, 360], (n - inliers, 2))
    return C, uv, X


@pytest.mark.parametrize(("n", "inliers"), [(23, 22), (24, 21), (30, 25), (42, 24), (120, 60)])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_bound_gives_the_full_counts_pose(monkeypatch, n, inliers, seed):
    C, uv, X = _scene(n, inliers, seed)
    bounded = solve_pnp(CFG, K, uv, X)
    monkeypatch.setattr(pose, "pnp_iterations", lambda cfg, n: cfg.pnp_iterations)
    full = solve_pnp(CFG, K, uv, X)
    assert bounded == full
    assert full is not None and full.inliers >= inliers - 1
    assert math.hypot(full.easting - C[0], full.northing - C[1]) < 1.0


def test_too_few_consistent_correspondences_stop_at_the_bound(monkeypatch):
    _, uv, X = _scene(23, 10, 4)  # 10 consistent of 23: no pose with 20 inliers exists
    calls = []
    real = pose.cv2.solvePnPRansac

    def spy(*args, **kwargs):
        calls.append(kwargs["iterationsCount"])
        return real(*args, **kwargs)

    monkeypatch.setattr(pose.cv2, "solvePnPRansac", spy)
    assert solve_pnp(CFG, K, uv, X) is None
    assert calls == [22]
