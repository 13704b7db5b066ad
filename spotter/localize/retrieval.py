"""Cascaded candidate retrieval: spatial filter (disc or street-graph region), heading filter, top-K cosine."""

from __future__ import annotations

import numpy as np

from spotter.localize.priors import angle_diff_deg
from spotter.localize.tilestore import ViewIndex


def spatial_mask(index: ViewIndex, centre: np.ndarray, radius_m: float) -> np.ndarray:
    """Viewpoints within radius_m of centre (Euclidean, UTM metres)."""
    d2 = (index.easting - centre[0]) ** 2 + (index.northing - centre[1]) ** 2
    return d2 <= radius_m * radius_m


def heading_mask(index: ViewIndex, heading_deg: float | None, max_dev_deg: float) -> np.ndarray:
    """Viewpoints whose capture heading is within max_dev_deg of the walking heading (all when unknown)."""
    if heading_deg is None:
        return np.ones(len(index), dtype=bool)
    return angle_diff_deg(index.heading, heading_deg) <= max_dev_deg


def top_k(index: ViewIndex, mask: np.ndarray, query_global: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows of the k most similar viewpoints among `mask`, by cosine (descriptors are L2-normalised)."""
    rows = np.flatnonzero(mask)
    if len(rows) == 0:
        return rows, np.zeros(0, np.float32)
    sim = index.global_desc[rows] @ np.asarray(query_global, np.float32)
    order = np.argsort(-sim, kind="stable")[:k]
    return rows[order], sim[order]


def covering_radius(index: ViewIndex, usable: np.ndarray, centre: np.ndarray, radius_m: float, places: int) -> float:
    """`radius_m`, widened where needed to reach the `places` nearest distinct viewpoint positions among `usable`.

    Not in the paper: at λ = 0.5 the radius 15·λ + σ (7.5 m at σ = 0) is shorter than the 30 m viewpoint spacing,
    so a query between two viewpoints found none. The floor keeps the viewpoints either side of the query in the
    search whatever the spacing; it never narrows the radius.
    """
    if places <= 0 or not usable.any():
        return radius_m
    xy = np.round(np.stack([index.easting[usable], index.northing[usable]], axis=1), 1)
    positions = np.unique(xy, axis=0)
    d = np.sort(np.hypot(positions[:, 0] - centre[0], positions[:, 1] - centre[1]))
    return max(radius_m, float(d[min(places, len(d)) - 1]))
