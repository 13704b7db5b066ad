"""Cascaded candidate retrieval: spatial filter (disc or street-graph region), heading filter, top-K cosine.

Each tile is ranked with its own region's codebook (spotter.localize.codebooks). Cosines of different codebooks
are not calibrated against each other: how high related and unrelated views score moves with the codebook's
cluster count, whitening (its dimension is min(pca_dim, rank of the training VLADs), so it varies per region) and
training data; tests/test_multi_codebook.py shows a whitened codebook's unrelated views scoring ten times higher
than a plain one's. So candidates of several codebooks are ordered by their rank within
their own codebook, then by cosine: each region's best view comes first whatever its codebook's scale; within one
codebook the order is the plain cosine order.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from spotter.errors import InputError
from spotter.localize.codebooks import QueryGlobal
from spotter.localize.priors import angle_diff_deg
from spotter.localize.tilestore import ViewIndex


class DescribedRows(Protocol):
    """Rows with global descriptors and the codebook that described each: a ViewIndex, or the cold start's
    GlobalIndex (spotter.localize.globalindex)."""

    global_desc: np.ndarray
    codebook: np.ndarray
    codebook_ids: list[str]


def spatial_mask(index: ViewIndex, centre: np.ndarray, radius_m: float) -> np.ndarray:
    """Viewpoints within radius_m of centre (Euclidean, UTM metres)."""
    d2 = (index.easting - centre[0]) ** 2 + (index.northing - centre[1]) ** 2
    return d2 <= radius_m * radius_m


def heading_mask(index: ViewIndex, heading_deg: float | None, max_dev_deg: float) -> np.ndarray:
    """Viewpoints whose capture heading is within max_dev_deg of the walking heading (all when unknown)."""
    if heading_deg is None:
        return np.ones(len(index), dtype=bool)
    return angle_diff_deg(index.heading, heading_deg) <= max_dev_deg


def similarities(index: DescribedRows, rows: np.ndarray, query: QueryGlobal | np.ndarray) -> np.ndarray:
    """Cosine of each row's descriptor with the query described by that row's codebook (descriptors are
    L2-normalised); a plain vector `query` serves a single-codebook index only."""
    if not isinstance(query, QueryGlobal):
        if len(set(index.codebook[rows].tolist())) > 1:
            raise InputError("these tiles record several codebooks: rank them with a per-codebook query descriptor")
        return index.global_desc[rows] @ np.asarray(query, np.float32)
    sim = np.zeros(len(rows), np.float32)
    groups = index.codebook[rows]
    for g in np.unique(groups):
        sel = groups == g
        q = query.vector(index.codebook_ids[g])
        sim[sel] = index.global_desc[rows[sel], : len(q)] @ q
    return sim


def rank_order(sim: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """Positions sorted by cosine within one codebook (`groups`: codebook per position); across codebooks by the
    rank within their own codebook, then by cosine (see the module docstring)."""
    order = np.argsort(-sim, kind="stable")
    groups = np.asarray(groups)
    if len(np.unique(groups)) <= 1:
        return order
    rank = np.empty(len(sim), np.int64)
    for g in np.unique(groups):
        mine = order[groups[order] == g]
        rank[mine] = np.arange(len(mine))
    return np.lexsort((-sim, rank))


def top_k(
    index: ViewIndex, mask: np.ndarray, query_global: QueryGlobal | np.ndarray, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """Rows of the k most similar viewpoints among `mask`, each scored with its own tile's codebook."""
    rows = np.flatnonzero(mask)
    if len(rows) == 0:
        return rows, np.zeros(0, np.float32)
    sim = similarities(index, rows, query_global)
    order = rank_order(sim, index.codebook[rows])[:k]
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
