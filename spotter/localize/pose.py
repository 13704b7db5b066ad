"""Pose from pooled 2D–3D correspondences: SQPnP inside RANSAC (OpenCV), reduced to easting, northing, heading."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from spotter.camera import Intrinsics, heading_from_rotation
from spotter.config import LocalizerConfig


@dataclass(frozen=True)
class PnpResult:
    """3-DoF pose (UTM metres, degrees clockwise from north), camera height, tilt, and the fit quality.

    `tilt_deg` is the angle between the camera's image-down axis and gravity (roll and pitch together), the part of
    the 6-DoF pose the 3-DoF output drops (benchmarks/bench_pnp_plausibility.py measures it on right and wrong poses).
    """

    easting: float
    northing: float
    up: float
    heading_deg: float
    inliers: int
    rmse_px: float
    correspondences: int
    tilt_deg: float = 0.0


def unique_correspondences(query_idx: np.ndarray, xyz: np.ndarray, conf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Keep one 3D point per query keypoint (the most confident), so pooled views do not double-count it."""
    order = np.lexsort((-conf, query_idx))
    q, x = query_idx[order], xyz[order]
    first = np.ones(len(q), dtype=bool)
    first[1:] = q[1:] != q[:-1]
    return q[first], x[first]


# cv2.solvePnPRansac draws 5 correspondences per hypothesis (EPnP on the sample; `flags` solves the final refit)
PNP_SAMPLE = 5


def ransac_iterations(confidence: float, inlier_ratio: float, sample: int, max_iters: int) -> int:
    """Iterations after which RANSAC has drawn an all-inlier sample of a model with this inlier ratio with
    probability `confidence`, at most `max_iters`: OpenCV's RANSACUpdateNumIters, rounded up instead of to nearest."""
    good = inlier_ratio**sample
    if good <= 0.0:
        return max_iters
    if good >= 1.0:
        return 1
    need = math.log(max(1.0 - confidence, 1e-300)) / math.log(1.0 - good)
    return max(1, min(max_iters, math.ceil(need)))


def pnp_iterations(cfg: LocalizerConfig, n: int) -> int:
    """The RANSAC iterations solve_pnp allows n correspondences: `pnp_iterations`, or twice the iterations after
    which a pose with the `min_pnp_inliers` it needs is sampled from inliers only with probability `pnp_confidence`,
    where that is fewer.

    OpenCV's PnP RANSAC lowers its count as it finds better poses, and a pose with k ≥ min_pnp_inliers inliers
    lowers it below this bound; its sampler is seeded the same on every call, so the run is the same, iteration for
    iteration, unless no such pose turned up within the bound: then no pose is accepted where the full count might
    still have found one. Twice, because an all-inlier sample of near-coplanar facade points does not always give a
    pose that every inlier agrees with: on the demo sequence's 308 PnP calls (both modes) the single bound changed
    one (24 correspondences, a 20-inlier pose found later), twice changed none. A third of those calls had about 23
    correspondences, too few inliers, and ran all 1000 iterations (12 ms); with 23 and 20 needed the bound is 22.
    """
    single = ransac_iterations(
        cfg.pnp_confidence, min(1.0, cfg.min_pnp_inliers / max(n, 1)), PNP_SAMPLE, cfg.pnp_iterations
    )
    return min(cfg.pnp_iterations, 2 * single)


def solve_pnp(cfg: LocalizerConfig, intrinsics: Intrinsics, pixels: np.ndarray, xyz: np.ndarray) -> PnpResult | None:
    """cv2.solvePnPRansac with SOLVEPNP_SQPNP (iterations: `pnp_iterations`); None when too few inliers or an
    implausible camera."""
    n = len(pixels)
    if n < max(cfg.min_pnp_inliers, 6):
        return None
    # UTM coordinates are ~1e6: solve in a local frame centred on the points to keep the solver well conditioned
    centre = xyz.mean(axis=0)
    centre[2] = 0.0
    obj = (xyz - centre).astype(np.float64)
    img = np.ascontiguousarray(pixels, dtype=np.float64)
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        obj,
        img,
        intrinsics.K,
        None,
        iterationsCount=pnp_iterations(cfg, n),
        reprojectionError=cfg.pnp_reproj_px,
        confidence=cfg.pnp_confidence,
        flags=cv2.SOLVEPNP_SQPNP,
    )
    if not ok or inl is None or len(inl) < cfg.min_pnp_inliers:
        return None
    inl = inl.ravel()
    R, _ = cv2.Rodrigues(rvec)
    C = -R.T @ tvec.ravel()
    depth = (obj[inl] - C) @ R[2]
    too_high = cfg.max_camera_height_m > 0 and abs(C[2]) > cfg.max_camera_height_m
    if np.mean(depth > 0) < 0.9 or too_high:
        return None
    proj, _ = cv2.projectPoints(obj[inl], rvec, tvec, intrinsics.K, None)
    rmse = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img[inl]) ** 2, axis=1))))
    e, nn = C[0] + centre[0], C[1] + centre[1]
    if not (math.isfinite(e) and math.isfinite(nn)):
        return None
    tilt = math.degrees(math.acos(float(np.clip(-R[1, 2], -1.0, 1.0))))  # image-down axis R.T @ [0,1,0] vs -z
    return PnpResult(float(e), float(nn), float(C[2]), heading_from_rotation(R), len(inl), rmse, n, tilt)
