"""Pinhole cameras and poses, in the one convention used everywhere in Spotter.

World axes are east-north-up (metres, in a UTM zone or a local frame); camera axes are OpenCV's
(x right, y down, z forward). R is world-to-camera: x_cam = R (X - C). Heading is clockwise from
north in degrees, pitch is positive upwards.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float) -> Intrinsics:
        f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(width, height, f, f, width / 2.0, height / 2.0)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)

    @property
    def hfov_deg(self) -> float:
        return math.degrees(2 * math.atan(self.width / (2 * self.fx)))

    def scaled(self, width: int, height: int) -> Intrinsics:
        sx, sy = width / self.width, height / self.height
        return Intrinsics(width, height, self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy)


def rotation_from_heading(heading_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
    """World-to-camera rotation for a camera looking along heading/pitch (roll about the optical axis)."""
    th, p = math.radians(heading_deg), math.radians(pitch_deg)
    fwd = np.array([math.sin(th) * math.cos(p), math.cos(th) * math.cos(p), math.sin(p)])
    right = np.array([math.cos(th), -math.sin(th), 0.0])
    down = np.cross(fwd, right)
    R = np.stack([right, down, fwd])
    if roll_deg:
        r = math.radians(roll_deg)
        Rz = np.array([[math.cos(r), -math.sin(r), 0], [math.sin(r), math.cos(r), 0], [0, 0, 1]])
        R = Rz @ R
    return R


def heading_from_rotation(R: np.ndarray) -> float:
    """Compass heading (degrees in [0, 360)) of the camera's optical axis."""
    fwd = R[2]
    return math.degrees(math.atan2(fwd[0], fwd[1])) % 360.0


@dataclass(frozen=True)
class Pose:
    """Camera pose: world-to-camera rotation R and camera centre C (world metres)."""

    R: np.ndarray
    C: np.ndarray

    @classmethod
    def from_heading(cls, C, heading_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> Pose:
        return cls(rotation_from_heading(heading_deg, pitch_deg, roll_deg), np.asarray(C, dtype=np.float64))

    @property
    def t(self) -> np.ndarray:
        return -self.R @ self.C

    @property
    def heading_deg(self) -> float:
        return heading_from_rotation(self.R)

    def world_to_camera(self, X: np.ndarray) -> np.ndarray:
        return (np.asarray(X, float) - self.C) @ self.R.T


@dataclass(frozen=True)
class Camera:
    """Intrinsics plus pose, with projection and back-projection."""

    K: Intrinsics
    pose: Pose

    def project(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points [N,3] -> pixels [N,2] and depth along the optical axis [N]."""
        Xc = self.pose.world_to_camera(X)
        z = Xc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.K.fx * Xc[:, 0] / z + self.K.cx
            v = self.K.fy * Xc[:, 1] / z + self.K.cy
        return np.stack([u, v], axis=1), z

    def rays(self, uv: np.ndarray) -> np.ndarray:
        """Pixels [N,2] -> world ray directions [N,3] scaled so that camera z = 1 (depth units)."""
        uv = np.asarray(uv, float)
        d = np.stack([(uv[:, 0] - self.K.cx) / self.K.fx, (uv[:, 1] - self.K.cy) / self.K.fy, np.ones(len(uv))], axis=1)
        return d @ self.pose.R

    def unproject(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Pixels and z-depth -> world points [N,3]."""
        return self.pose.C + self.rays(uv) * np.asarray(depth, float)[:, None]
