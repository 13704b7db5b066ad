"""Relative-pose refinement of a neighbour against a view from their matches (OpenCV's five-point solver).

Street-view poses are reported metres and degrees off the truth; two crops 30 m apart differ in their errors by
about 1 m and 1 degree (`spotter.sim.poseerror`), which moves a keypoint several pixels, so triangulating with the
reported poses rejects most matches on reprojection error. The essential matrix of the matches gives the relative
rotation and the direction of the baseline exactly; its length is unobservable from images and is kept at the
reported one. Matches far from the reported pose's epipolar lines are dropped first: between crops 30 m apart most
mutual-nearest matches are look-alike facades, and the five-point RANSAC alone then settles on a wrong solution.
The view stays the anchor, so the triangulated points carry only the view's own pose error (what a
common error of a capture run does to every lifter), not the difference between two crops.
"""

from __future__ import annotations

import cv2
import numpy as np

from spotter.camera import Camera, Pose

# Sanity bounds on the refined pair against the reported one: beyond them the essential matrix found a wrong
# solution (look-alike facades, too few true matches) and the reported poses stay.
MAX_ROTATION_CHANGE_DEG = 5.0
MAX_BASELINE_TURN_DEG = 15.0
MIN_INLIERS = 15
# A match counts as possible under the reported poses when its Sampson distance to their epipolar geometry is
# below this (1 degree of heading moves a pixel by 5.6 px at 640 px and 90 degrees of field of view).
PRIOR_EPIPOLAR_PX = 20.0


def _normalised(camera: Camera, uv: np.ndarray) -> np.ndarray:
    k = camera.K
    return np.stack([(uv[:, 0] - k.cx) / k.fx, (uv[:, 1] - k.cy) / k.fy], axis=1)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    cos = float(np.dot(a, b) / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-12))
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def _skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])


def sampson_px(cam0: Camera, p0: np.ndarray, cam1: Camera, p1: np.ndarray) -> np.ndarray:
    """Sampson distance [M] (pixels) of normalised matches p0 <-> p1 to the epipolar geometry of two cameras."""
    R = cam1.pose.R @ cam0.pose.R.T
    t = cam1.pose.R @ (cam0.pose.C - cam1.pose.C)
    E = _skew(t) @ R
    x0 = np.c_[p0, np.ones(len(p0))]
    x1 = np.c_[p1, np.ones(len(p1))]
    ex0 = x0 @ E.T
    etx1 = x1 @ E
    num = np.sum(x1 * ex0, axis=1) ** 2
    den = ex0[:, 0] ** 2 + ex0[:, 1] ** 2 + etx1[:, 0] ** 2 + etx1[:, 1] ** 2
    return np.sqrt(num / np.maximum(den, 1e-18)) * float(np.mean([cam0.K.fx, cam1.K.fx]))


def refine_neighbour(
    cam0: Camera, uv0: np.ndarray, cam1: Camera, uv1: np.ndarray, threshold_px: float = 1.0
) -> tuple[Camera, np.ndarray] | None:
    """cam1 re-posed relative to cam0 from matched pixels, and the essential matrix's inlier mask [M].

    None when there are too few matches or the solution strays from the reported relative pose beyond the
    sanity bounds (the caller then keeps the reported poses).
    """
    p0 = _normalised(cam0, np.asarray(uv0, np.float64))
    p1 = _normalised(cam1, np.asarray(uv1, np.float64))
    possible = sampson_px(cam0, p0, cam1, p1) <= PRIOR_EPIPOLAR_PX
    if possible.sum() < MIN_INLIERS:
        return None
    thresh = threshold_px / float(np.mean([cam0.K.fx, cam1.K.fx]))
    E, mask = cv2.findEssentialMat(
        p0[possible], p1[possible], np.eye(3), method=cv2.USAC_ACCURATE, prob=0.999, threshold=thresh
    )
    if E is None or E.shape[0] < 3:
        return None
    E = E[:3]  # several solutions come stacked; RANSAC's best is the first
    n_in, R_rel, t_rel, mask = cv2.recoverPose(E, p0[possible], p1[possible], np.eye(3), mask=mask)
    if n_in < MIN_INLIERS:
        return None
    inliers = np.zeros(len(p0), dtype=bool)
    inliers[np.flatnonzero(possible)[mask.ravel() > 0]] = True
    R0, C0 = cam0.pose.R, cam0.pose.C
    reported_rel = cam1.pose.R @ R0.T
    change = np.degrees(np.arccos(np.clip((np.trace(R_rel @ reported_rel.T) - 1.0) / 2.0, -1.0, 1.0)))
    R1 = R_rel @ R0
    baseline = cam1.pose.C - C0
    direction = -R1.T @ t_rel.ravel()  # x1 = R_rel x0 + t  =>  C1 = C0 - R1^T t (unit length)
    if change > MAX_ROTATION_CHANGE_DEG or _angle_deg(direction, baseline) > MAX_BASELINE_TURN_DEG:
        return None
    C1 = C0 + direction / np.linalg.norm(direction) * np.linalg.norm(baseline)
    return Camera(cam1.K, Pose(R1, C1)), inliers
