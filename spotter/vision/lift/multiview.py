"""`multiview` lifting: triangulate each keypoint from its matches in neighbouring posed views.

Per neighbour, the neighbour is first re-posed relative to the view from the matches (`relpose`: the reported
street-view poses of two crops differ by about a metre and a degree), then the essential matrix's inlier matches
are triangulated with cv2.triangulatePoints and kept when both reprojection errors are small, the point is in
front of both cameras within range and the rays have enough parallax; a keypoint seen by several neighbours
takes the median of the estimates that agree with it. The default for a folder of posed photos with no map.

With street-view crops every 30 m (4 or 8 headings per pano) few pairs see the same facade: most mutual-nearest
matches between them are look-alike facades, which neither the re-posing nor the reprojection check accepts, so
few points come out
(docs/bench/lifting.json); it needs imagery whose neighbouring crops overlap.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from spotter.camera import Camera
from spotter.vision.features.base import Matcher, Matches
from spotter.vision.lift.base import Lifted, LiftView
from spotter.vision.lift.relpose import refine_neighbour


def projection_matrix(camera: Camera) -> np.ndarray:
    """3x4 P = K [R | t] of a camera."""
    return camera.K.K @ np.hstack([camera.pose.R, camera.pose.t[:, None]])


def reprojection_error(camera: Camera, xyz: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Pixel distance between projected points and observations (inf behind the camera)."""
    proj, z = camera.project(xyz)
    err = np.linalg.norm(proj - uv, axis=1)
    return np.where(z > 0, err, np.inf)


def parallax_deg(c0: np.ndarray, c1: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Angle at each point between the rays to two camera centres."""
    a = c0[None, :] - xyz
    b = c1[None, :] - xyz
    cos = np.sum(a * b, axis=1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-12)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def triangulate_pair(
    cam0: Camera,
    uv0: np.ndarray,
    cam1: Camera,
    uv1: np.ndarray,
    max_reproj_px: float,
    min_parallax: float,
    max_range: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triangulated points [M,3], a validity flag [M] and a confidence [M] for matched pixels."""
    if len(uv0) == 0:
        return np.zeros((0, 3)), np.zeros(0, bool), np.zeros(0)
    hom = cv2.triangulatePoints(
        projection_matrix(cam0), projection_matrix(cam1), uv0.T.astype(np.float64), uv1.T.astype(np.float64)
    )
    with np.errstate(divide="ignore", invalid="ignore"):
        xyz = (hom[:3] / hom[3]).T
    err = np.maximum(reprojection_error(cam0, xyz, uv0), reprojection_error(cam1, xyz, uv1))
    par = parallax_deg(cam0.pose.C, cam1.pose.C, xyz)
    rng = np.linalg.norm(xyz - cam0.pose.C, axis=1)
    ok = np.isfinite(xyz).all(axis=1) & (err <= max_reproj_px) & (par >= min_parallax) & (rng <= max_range)
    conf = np.clip(par / (4.0 * min_parallax), 0.0, 1.0) * np.clip(1.0 - err / max_reproj_px, 0.0, 1.0)
    return xyz, ok, np.where(ok, conf, 0.0)


class MultiviewLifter:
    """Triangulation from matches with neighbouring posed views; `refine_poses` re-poses each neighbour against
    the view first (`relpose`), for reported poses with metre and degree errors."""

    name = "multiview"

    def __init__(
        self,
        matcher: Matcher,
        max_depth_m: float,
        max_reproj_px: float = 2.0,
        min_parallax_deg: float = 1.0,
        max_deviation_m: float = 1.0,
        refine_poses: bool = True,
    ) -> None:
        self.matcher = matcher
        self.max_depth_m = max_depth_m
        self.max_reproj_px = max_reproj_px
        self.min_parallax_deg = min_parallax_deg
        self.max_deviation_m = max_deviation_m
        self.refine_poses = refine_poses

    def lift(self, view: LiftView, neighbours: Sequence[LiftView]) -> Lifted:
        n = len(view.features)
        estimates: list[list[np.ndarray]] = [[] for _ in range(n)]
        confs: list[list[float]] = [[] for _ in range(n)]
        size0 = (view.crop.image.shape[1], view.crop.image.shape[0])
        for nb in neighbours:
            size1 = (nb.crop.image.shape[1], nb.crop.image.shape[0])
            m = self.matcher.match(view.features, nb.features, size0, size1)
            if len(m) == 0:
                continue
            uv0, uv1 = view.features.keypoints[m.idx0], nb.features.keypoints[m.idx1]
            cam1 = nb.crop.camera
            # re-posed where the matches determine it; else the reported poses and their reprojection check
            refined = refine_neighbour(view.crop.camera, uv0, cam1, uv1) if self.refine_poses else None
            if refined is not None:
                cam1, inliers = refined
                m = Matches(m.idx0[inliers], m.idx1[inliers], np.asarray(m.confidence)[inliers])
                uv0, uv1 = uv0[inliers], uv1[inliers]
            xyz, ok, conf = triangulate_pair(
                view.crop.camera,
                uv0,
                cam1,
                uv1,
                self.max_reproj_px,
                self.min_parallax_deg,
                self.max_depth_m,
            )
            match_conf = conf[ok] * np.clip(np.asarray(m.confidence, dtype=np.float64)[ok], 0.0, 1.0)
            for k, p, c in zip(m.idx0[ok], xyz[ok], match_conf, strict=True):
                estimates[k].append(p)
                confs[k].append(float(c))
        out = Lifted.empty(n)
        for k in range(n):
            if not estimates[k]:
                continue
            pts = np.asarray(estimates[k])
            med = np.median(pts, axis=0)
            agree = np.linalg.norm(pts - med, axis=1) <= self.max_deviation_m
            if agree.sum() * 2 < len(pts):  # the neighbours disagree about this keypoint
                continue
            out.xyz[k] = pts[agree].mean(axis=0)
            out.conf[k] = min(1.0, float(np.mean(np.asarray(confs[k])[agree])) * (1.0 + 0.25 * (agree.sum() - 1)))
            out.valid[k] = True
        return out
