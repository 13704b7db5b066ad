"""Multiview lifting under street-view pose error: the neighbour is re-posed against the view from the matches.

Hand-built two-view cases: facade points with known positions, keypoints projected through the true cameras, and
the neighbour reported off its true pose by about a metre and a degree, as `typical` street-view poses are.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from spotter.camera import Camera, Intrinsics, Pose
from spotter.imagery.base import Crop, Viewpoint
from spotter.vision.features.base import Features
from spotter.vision.lift import LiftView
from spotter.vision.lift.multiview import MultiviewLifter
from spotter.vision.lift.relpose import refine_neighbour
from spotter.vision.matching import MutualNearestNeighbour

E0, N0 = 500000.0, 4600000.0
K = Intrinsics.from_fov(640, 480, 90.0)


def _facade_points(rng: np.random.Generator, n: int) -> np.ndarray:
    """Points on two walls facing the cameras (12 m and 20 m north) and one side wall (x = E0 + 9)."""
    front = np.stack([E0 + rng.uniform(-8, 8, n), np.full(n, N0 + 12.0), rng.uniform(0.5, 14, n)], axis=1)
    back = np.stack([E0 + rng.uniform(-12, -4, n), np.full(n, N0 + 20.0), rng.uniform(0.5, 14, n)], axis=1)
    side = np.stack([np.full(n, E0 + 9.0), N0 + rng.uniform(4, 12, n), rng.uniform(0.5, 14, n)], axis=1)
    return np.concatenate([front, back, side])


def _view(X: np.ndarray, true: Camera, reported: Camera, desc: np.ndarray, rng: np.random.Generator, name: str):
    """A crop seen from `true` (keypoints with 0.3 px noise) that carries the `reported` camera."""
    uv, z = true.project(X)
    inside = np.flatnonzero((z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < K.width) & (uv[:, 1] >= 0) & (uv[:, 1] < K.height))
    kp = uv[inside] + rng.normal(0, 0.3, (len(inside), 2))
    vp = Viewpoint(name, *reported.pose.C[:2], reported.pose.heading_deg, 0.0, 90.0, K.width, K.height, False)
    crop = Crop(vp, np.zeros((K.height, K.width, 3), np.uint8), reported)
    return LiftView(crop, Features(kp, desc[inside], np.ones(len(inside)))), inside


def _pair(pos_error_m: tuple[float, float], heading_error_deg: float, seed: int = 0):
    """View at the origin (reported = true) and a neighbour 8 m east whose reported pose is off by the errors."""
    rng = np.random.default_rng(seed)
    X = _facade_points(rng, 150)
    desc = rng.normal(size=(len(X), 32)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    cam0 = Camera(K, Pose.from_heading([E0, N0, 2.5], 0.0))
    true1 = Camera(K, Pose.from_heading([E0 + 8.0, N0, 2.5], 0.0))
    rep1 = Camera(K, Pose.from_heading([E0 + 8.0 + pos_error_m[0], N0 + pos_error_m[1], 2.5], heading_error_deg))
    v0, ids0 = _view(X, cam0, cam0, desc, rng, "v0")
    v1, _ = _view(X, true1, rep1, desc, rng, "v1")
    return X, v0, ids0, v1, true1


def test_refined_neighbour_recovers_the_true_relative_pose():
    _, v0, _, v1, true1 = _pair((0.6, -0.8), 1.2)
    m = MutualNearestNeighbour(0.9).match(v0.features, v1.features, (640, 480), (640, 480))
    cam1, inliers = refine_neighbour(
        v0.crop.camera, v0.features.keypoints[m.idx0], v1.crop.camera, v1.features.keypoints[m.idx1]
    )
    assert inliers.mean() > 0.9
    rot = np.degrees(np.arccos(np.clip((np.trace(cam1.pose.R @ true1.pose.R.T) - 1) / 2, -1, 1)))
    assert rot < 0.1  # the reported 1.2 degrees are gone
    # the baseline's direction comes back (its 8 m length from the reported 8.6 m, which stays unobservable)
    direction = (cam1.pose.C - v0.crop.camera.pose.C) / np.linalg.norm(cam1.pose.C - v0.crop.camera.pose.C)
    assert np.degrees(np.arccos(np.clip(direction @ np.array([1.0, 0.0, 0.0]), -1, 1))) < 0.5
    assert np.linalg.norm(cam1.pose.C - true1.pose.C) < 0.7


def test_multiview_triangulates_within_tolerance_despite_the_neighbours_pose_error():
    """0.8 m across the baseline and 1.2 degrees: the direction and rotation come back, the length was right."""
    X, v0, ids0, v1, _ = _pair((0.0, -0.8), 1.2)
    lifter = MultiviewLifter(MutualNearestNeighbour(0.9), 80.0)
    out = lifter.lift(v0, [v1])
    err = np.linalg.norm(out.xyz[out.valid] - X[ids0[out.valid]], axis=1)
    assert out.valid.mean() > 0.8
    assert np.median(err) < 0.15 and np.percentile(err, 90) < 0.3
    # with the reported poses as they are, the points fail reprojection or land off (1.2 degrees of yaw mostly
    # slide keypoints along the epipolar lines, which moves depth and passes the reprojection check)
    plain = MultiviewLifter(MutualNearestNeighbour(0.9), 80.0, refine_poses=False).lift(v0, [v1])
    plain_err = np.linalg.norm(plain.xyz[plain.valid] - X[ids0[plain.valid]], axis=1)
    assert plain.valid.sum() < 0.8 * out.valid.sum() and np.median(plain_err) > 2 * np.median(err)


def test_an_error_along_the_baseline_scales_the_depths():
    """The baseline's length is unobservable from images: 0.6 m too long on 8 m puts points 7.5 % too far."""
    X, v0, ids0, v1, _ = _pair((0.6, 0.0), 0.0)
    out = MultiviewLifter(MutualNearestNeighbour(0.9), 80.0).lift(v0, [v1])
    C = v0.crop.camera.pose.C
    ratio = np.linalg.norm(out.xyz[out.valid] - C, axis=1) / np.linalg.norm(X[ids0[out.valid]] - C, axis=1)
    assert out.valid.mean() > 0.8
    assert np.median(ratio) == pytest.approx(8.6 / 8.0, abs=0.01)


def test_exact_poses_triangulate_to_centimetres():
    X, v0, ids0, v1, _ = _pair((0.0, 0.0), 0.0, seed=3)
    out = MultiviewLifter(MutualNearestNeighbour(0.9), 80.0).lift(v0, [v1])
    err = np.linalg.norm(out.xyz[out.valid] - X[ids0[out.valid]], axis=1)
    assert out.valid.mean() > 0.8 and np.median(err) < 0.1


def test_a_neighbour_whose_matches_contradict_its_reported_pose_gives_no_points():
    """Look-alike facades: every match pairs a point with another one, so no geometry fits the reported pose;
    the reported poses stay and the reprojection check rejects all but the few that fit by chance."""
    X, v0, _, v1, _ = _pair((0.6, -0.8), 1.2)
    shuffled = np.random.default_rng(5).permutation(len(v1.features))
    v1 = replace(v1, features=Features(v1.features.keypoints[shuffled], v1.features.descriptors, v1.features.scores))
    m = MutualNearestNeighbour(0.9).match(v0.features, v1.features, (640, 480), (640, 480))
    assert len(m) > 100
    assert (
        refine_neighbour(v0.crop.camera, v0.features.keypoints[m.idx0], v1.crop.camera, v1.features.keypoints[m.idx1])
        is None
    )
    out = MultiviewLifter(MutualNearestNeighbour(0.9), 80.0).lift(v0, [v1])
    assert out.valid.mean() < 0.03
