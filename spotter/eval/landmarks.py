"""Landmark error: how far each stored 3D landmark lies from the true building surface, and filter shares.

The surface is every true wall extruded from the ground to its building's height (the same walls the
simulator renders). A point's error is its 3D distance to the nearest such wall rectangle, so a landmark
lifted onto a shifted map wall, or triangulated from a mis-posed crop, scores the offset a user would get.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass

import numpy as np
import shapely

from spotter.mapdata import Walls
from spotter.tiles.schema import TileData


def _rectangle_distance(pts: np.ndarray, walls: Walls, wi: np.ndarray) -> np.ndarray:
    """3D distance from each point [N,3] to the rectangle of wall wi[n] (its ground segment up to its height)."""
    a, b = walls.p0[wi], walls.p1[wi]
    ab = b - a
    t = np.clip(((pts[:, :2] - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-12), 0.0, 1.0)
    horizontal = np.linalg.norm(pts[:, :2] - (a + t[:, None] * ab), axis=1)
    z = pts[:, 2]
    vertical = np.maximum(z - walls.height[wi], 0.0) + np.maximum(-z, 0.0)
    return np.hypot(horizontal, vertical)


def surface_distance(xyz: np.ndarray, walls: Walls) -> np.ndarray:
    """3D distance [N] from each point [N,3] (UTM metres, z above ground) to the nearest wall rectangle.

    The distance to the wall nearest on the ground bounds the answer, and a wall farther than that on the ground
    is farther in 3D too, so only the walls within that bound are candidates (a point above a low wall can be
    nearer to a taller wall behind it).
    """
    pts = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    out = np.full(len(pts), np.inf)
    if len(walls) == 0 or len(pts) == 0:
        return out
    lines = shapely.linestrings(np.stack([walls.p0, walls.p1], axis=1))
    tree = shapely.STRtree(lines)
    ground = shapely.points(pts[:, :2])
    pn, wn = tree.query_nearest(ground, all_matches=False)
    bound = np.full(len(pts), np.inf)
    bound[pn] = _rectangle_distance(pts[pn], walls, wn)
    pi, wi = tree.query(ground, predicate="dwithin", distance=bound + 1e-6)
    np.minimum.at(out, pi, _rectangle_distance(pts[pi], walls, wi))
    return out


def tile_landmark_errors(tile: TileData, walls: Walls) -> np.ndarray:
    """`surface_distance` of every landmark stored in a tile (its kp_xyz are relative to the tile origin)."""
    origin = np.array([tile.origin[0], tile.origin[1], 0.0])
    return surface_distance(np.asarray(tile.kp_xyz, dtype=np.float64) + origin, walls)


@dataclass(frozen=True)
class LandmarkError:
    """Median and 90th percentile of the landmark error in metres, over `points` landmarks."""

    median: float | None
    p90: float | None
    points: int

    def to_dict(self) -> dict:
        """{"median", "p90", "points"} for results.json and build summaries."""
        return asdict(self)


def summarise(errors: np.ndarray) -> LandmarkError:
    """Median and p90 of finite errors (None for both when there are none)."""
    e = np.asarray(errors, dtype=np.float64)
    e = e[np.isfinite(e)]
    if len(e) == 0:
        return LandmarkError(None, None, 0)
    return LandmarkError(float(np.median(e)), float(np.percentile(e, 90)), int(len(e)))


# Build-stage point counts (spotter.pipeline): lifted -> after the facade filter -> after the multi-view check.
FILTER_STAGES = (("facade", "lifted"), ("consistent", "facade"))


def filtered_share(counts: Iterable[Mapping[str, int]]) -> dict[str, float | None]:
    """Share of points each filter removes, pooled over tiles: {"facade": .., "consistent": ..}."""
    rows = list(counts)
    out: dict[str, float | None] = {}
    for stage, before in FILTER_STAGES:
        total = sum(int(c.get(before, 0)) for c in rows)
        kept = sum(int(c.get(stage, 0)) for c in rows)
        out[stage] = (total - kept) / total if total else None
    return out


# Pooling across tiles and worker processes: a fixed histogram of 2 cm bins up to 20 m (plus one overflow
# bin) adds up exactly and travels as a short list in a task result; its quantiles are within 1 cm.
HIST_BIN_M = 0.02
HIST_BINS = 1000


def error_histogram(errors: np.ndarray) -> list[int]:
    """Counts of finite errors in 2 cm bins from 0 to 20 m, the last entry counting everything beyond."""
    e = np.asarray(errors, dtype=np.float64)
    e = e[np.isfinite(e)]
    idx = np.minimum((e / HIST_BIN_M).astype(np.int64), HIST_BINS)
    return np.bincount(idx, minlength=HIST_BINS + 1).astype(int).tolist()


def summarise_histograms(histograms: Iterable[list[int]]) -> LandmarkError:
    """Pooled median and p90 (bin centres) of histograms made by `error_histogram`."""
    total = np.zeros(HIST_BINS + 1, dtype=np.int64)
    for h in histograms:
        total += np.asarray(h, dtype=np.int64)
    n = int(total.sum())
    if n == 0:
        return LandmarkError(None, None, 0)
    cum = np.cumsum(total)

    def quantile(q: float) -> float:
        return (int(np.searchsorted(cum, q * n)) + 0.5) * HIST_BIN_M

    return LandmarkError(quantile(0.5), quantile(0.9), n)
