"""The paper's OSM facade-distance filter plus a multi-view consistency check against occluders.

Facade distance: a landmark whose ground projection lies farther than tau_dist from any OSM building
edge is not on a facade (a tree, a car, a mis-estimated depth) and is dropped. Multi-view check: a
point must agree with what neighbouring views see. Its match in a neighbour must lift to the same 3D
place (within max_deviation); a point that a neighbour can see (it projects into the neighbour and is
not hidden behind a wall) but that no neighbour confirms is dropped too. A car in front of a wall is
lifted onto the wall from each view at a different place, so its matches disagree and it goes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from spotter.vision.features.base import Matcher
from spotter.vision.lift.base import Lifted, LiftView
from spotter.vision.lift.neighbours import in_image
from spotter.vision.lift.raycast import WallIndex

# A point is hidden in a neighbour when that neighbour's ray meets a wall this much before it.
OCCLUSION_MARGIN_M = 1.0


def facade_distance_keep(xyz: np.ndarray, walls: WallIndex, tau_dist_m: float) -> np.ndarray:
    """Keep points whose ground projection is within tau_dist_m of a building edge (NaN points are dropped)."""
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    finite = np.isfinite(xyz).all(axis=1)
    keep = np.zeros(len(xyz), dtype=bool)
    if finite.any():
        keep[finite] = walls.within(xyz[finite, :2], tau_dist_m)
    return keep


@dataclass
class ConsistencyResult:
    """Per point of the view: keep flag, and how many neighbours confirmed, contradicted or could see it (visible is
    None with min_support 0, where visibility decides nothing and its raycasts are skipped)."""

    keep: np.ndarray
    confirmed: np.ndarray
    contradicted: np.ndarray
    visible: np.ndarray | None


def visible_from(view: LiftView, xyz: np.ndarray, walls: WallIndex | None, max_depth_m: float) -> np.ndarray:
    """Which world points a view can see: inside its image, in range, and (with a map) not behind a wall."""
    cam = view.crop.camera
    vis = np.isfinite(xyz).all(axis=1)
    if not vis.any():
        return vis
    vis[vis] = in_image(cam, xyz[vis])
    rng = np.linalg.norm(xyz - cam.pose.C, axis=1)
    vis &= np.nan_to_num(rng, nan=np.inf) <= max_depth_m
    if walls is not None and vis.any():
        idx = np.flatnonzero(vis)
        hits = walls.cast(cam.pose.C, xyz[idx] - cam.pose.C, max_depth_m)
        vis[idx] = hits.range_m >= rng[idx] - OCCLUSION_MARGIN_M
    return vis


def multiview_consistency(
    view: LiftView,
    lifted: Lifted,
    neighbours: Sequence[tuple[LiftView, Lifted]],
    matcher: Matcher,
    max_deviation_m: float,
    min_support: int,
    walls: WallIndex | None = None,
    max_depth_m: float = 80.0,
) -> ConsistencyResult:
    """Check each valid point of `view` against neighbouring views and their lifted points."""
    n = len(lifted)
    confirmed = np.zeros(n, int)
    contradicted = np.zeros(n, int)
    visible = np.zeros(n, int) if min_support > 0 else None
    size0 = (view.crop.image.shape[1], view.crop.image.shape[0])
    valid = np.flatnonzero(lifted.valid)  # only valid points count: the visibility of the others is not computed
    xyz = lifted.xyz[valid]
    for nb_view, nb_lift in neighbours:
        if visible is not None:
            visible[valid] += visible_from(nb_view, xyz, walls, max_depth_m)
        size1 = (nb_view.crop.image.shape[1], nb_view.crop.image.shape[0])
        m = matcher.match(view.features, nb_view.features, size0, size1)
        if len(m) == 0:
            continue
        both = lifted.valid[m.idx0] & nb_lift.valid[m.idx1]
        i0, i1 = m.idx0[both], m.idx1[both]
        dev = np.linalg.norm(lifted.xyz[i0] - nb_lift.xyz[i1], axis=1)
        np.add.at(confirmed, i0[dev <= max_deviation_m], 1)
        np.add.at(contradicted, i0[dev > max_deviation_m], 1)
    keep = lifted.valid.copy()
    keep &= ~((contradicted > 0) & (confirmed == 0))
    if visible is not None:  # with min_support 0 no point has fewer confirmations than it needs
        keep &= ~((visible > 0) & (confirmed < min_support))
    return ConsistencyResult(keep, confirmed, contradicted, visible)
