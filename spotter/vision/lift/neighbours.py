"""Which posed views can see the same facade points: close enough, with a baseline, overlapping frusta."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from spotter.camera import Camera

# Depths (metres) along a view's optical axis and across its image used to test frustum overlap.
_PROBE_DEPTHS = (6.0, 12.0, 24.0)
_PROBE_UV = ((0.5, 0.5), (0.2, 0.5), (0.8, 0.5))


def in_image(camera: Camera, xyz: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Which world points project inside the camera's image with positive depth."""
    uv, z = camera.project(np.asarray(xyz, dtype=np.float64).reshape(-1, 3))
    w, h = camera.K.width, camera.K.height
    with np.errstate(invalid="ignore"):
        return (
            (z > 0.1)
            & (uv[:, 0] >= -margin)
            & (uv[:, 0] < w + margin)
            & (uv[:, 1] >= -margin)
            & (uv[:, 1] < h + margin)
        )


def frusta_overlap(a: Camera, b: Camera) -> bool:
    """True when probe points in front of camera a (centre and sides, 6-24 m) appear in camera b."""
    uv = np.array([[fx * a.K.width, fy * a.K.height] for fx, fy in _PROBE_UV])
    pts = np.concatenate([a.unproject(uv, np.full(len(uv), d)) for d in _PROBE_DEPTHS])
    return bool(in_image(b, pts).any())


def select_neighbours(
    cameras: Sequence[Camera], index: int, radius_m: float, min_baseline_m: float, limit: int
) -> list[int]:
    """Up to `limit` cameras near cameras[index] (baseline in [min, radius]) with overlapping frusta, closest first."""
    me = cameras[index]
    found = []
    for j, other in enumerate(cameras):
        if j == index:
            continue
        baseline = float(np.linalg.norm(other.pose.C - me.pose.C))
        if min_baseline_m <= baseline <= radius_m and frusta_overlap(me, other):
            found.append((baseline, j))
    return [j for _, j in sorted(found)[:limit]]
