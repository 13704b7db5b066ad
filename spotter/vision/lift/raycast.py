"""Ray casting against extruded OSM walls: each keypoint ray meets the nearest vertical wall rectangle.

Walls are the map's footprint edges extruded from the ground (z = 0) to the building height. The
intersection is vectorised numpy over (rays x walls) after a shapely STRtree prefilter to the walls
within range of the camera; the same index rasterises walls for the `map` facade mask.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from spotter.camera import Camera
from spotter.mapdata import MapData, Walls

# Rays per vectorised block: keeps the [rays, walls] temporaries to a few MB.
RAY_BLOCK = 2048
NEAR_M = 0.2


@dataclass
class RayHits:
    """Per ray: z-depth t (camera units, inf when no hit), range in metres, wall index (-1) and |cos incidence|."""

    depth: np.ndarray
    range_m: np.ndarray
    wall: np.ndarray
    cos_incidence: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        """Which rays met a wall."""
        return np.isfinite(self.depth)


class WallIndex:
    """The map's walls with a spatial index, built once per map and shared by masks, lifting and filters."""

    def __init__(self, walls: Walls) -> None:
        self.walls = walls
        self.lines = shapely.linestrings(np.stack([walls.p0, walls.p1], axis=1)) if len(walls) else np.array([])
        self.tree = shapely.STRtree(self.lines)

    @classmethod
    def from_map(cls, map_data: MapData) -> WallIndex:
        """Index the walls of a map."""
        return cls(map_data.walls())

    def shifted(self, shift: np.ndarray) -> WallIndex:
        """The same walls translated by a ground shift (east, north), one for all [2] or one per wall [W,2]: the map
        registered onto the imagery."""
        w = self.walls
        d = np.asarray(shift, dtype=np.float64)
        d = d.reshape(2) if d.size == 2 and d.ndim == 1 else d.reshape(len(w), 2)
        return WallIndex(Walls(w.p0 + d, w.p1 + d, w.height, w.building))

    def near(self, xy: np.ndarray, radius: float) -> np.ndarray:
        """Indices of walls whose segment passes within `radius` metres of the ground point xy."""
        if len(self.walls) == 0:
            return np.zeros(0, dtype=int)
        cand = self.tree.query(shapely.points(xy).buffer(radius))
        return np.sort(cand)

    def distance_to(self, xy: np.ndarray) -> np.ndarray:
        """Ground distance of each point [N,2] to the nearest wall (inf with no walls)."""
        if len(self.walls) == 0 or len(xy) == 0:
            return np.full(len(xy), np.inf)
        _, dist = self.tree.query_nearest(shapely.points(xy), return_distance=True, all_matches=False)
        return np.asarray(dist, dtype=np.float64)

    def within(self, xy: np.ndarray, radius: float) -> np.ndarray:
        """Which ground points [N,2] lie within `radius` metres of some wall (distance <= radius, as distance_to).

        One bounded STRtree query (GEOS dwithin): about 3 times faster than the nearest-wall search, whose
        distance it needs only compared with `radius`."""
        keep = np.zeros(len(xy), dtype=bool)
        if len(self.walls) == 0 or len(xy) == 0:
            return keep
        hit, _ = self.tree.query(shapely.points(xy), predicate="dwithin", distance=float(radius))
        keep[hit] = True
        return keep

    def cast(self, origin: np.ndarray, dirs: np.ndarray, max_range: float) -> RayHits:
        """Nearest wall hit for rays origin + t*dirs (t > 0), only walls within max_range of the origin."""
        origin = np.asarray(origin, dtype=np.float64)
        dirs = np.asarray(dirs, dtype=np.float64)
        n = len(dirs)
        out = RayHits(np.full(n, np.inf), np.full(n, np.inf), np.full(n, -1), np.zeros(n))
        ids = self.near(origin[:2], max_range)
        if n == 0 or len(ids) == 0:
            return out
        a = self.walls.p0[ids]
        e = self.walls.p1[ids] - a
        h = self.walls.height[ids]
        elen = np.linalg.norm(e, axis=1)
        normal = np.stack([e[:, 1], -e[:, 0]], axis=1) / np.maximum(elen, 1e-12)[:, None]
        ac = a - origin[:2]  # [W,2]
        ac_x_e = ac[:, 0] * e[:, 1] - ac[:, 1] * e[:, 0]  # [W]
        for lo in range(0, n, RAY_BLOCK):
            d = dirs[lo : lo + RAY_BLOCK]
            dn = np.linalg.norm(d, axis=1)
            denom = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]  # cross(d_xy, e)
            with np.errstate(divide="ignore", invalid="ignore"):
                t = ac_x_e[None, :] / denom
                s = (ac[None, :, 0] * d[:, None, 1] - ac[None, :, 1] * d[:, None, 0]) / denom
                z = origin[2] + t * d[:, None, 2]
            ok = (np.abs(denom) > 1e-12) & (t * dn[:, None] > NEAR_M) & (s >= 0) & (s <= 1) & (z >= 0) & (z <= h)
            ok &= t * dn[:, None] <= max_range
            t = np.where(ok, t, np.inf)
            best = np.argmin(t, axis=1)
            tb = t[np.arange(len(d)), best]
            hit = np.isfinite(tb)
            sl = slice(lo, lo + len(d))
            out.depth[sl] = tb
            out.range_m[sl] = np.where(hit, tb * dn, np.inf)
            out.wall[sl] = np.where(hit, ids[best], -1)
            cos = np.abs(d[:, 0] * normal[best, 0] + d[:, 1] * normal[best, 1]) / np.maximum(dn, 1e-12)
            out.cos_incidence[sl] = np.where(hit, cos, 0.0)
        return out

    def cast_pixels(self, camera: Camera, uv: np.ndarray, max_range: float) -> RayHits:
        """Cast the rays of pixels uv [N,2] of a camera."""
        return self.cast(camera.pose.C, camera.rays(np.asarray(uv, dtype=np.float64).reshape(-1, 2)), max_range)


def hit_confidence(hits: RayHits, max_range: float) -> np.ndarray:
    """Confidence in [0, 1]: grazing rays and far hits are less certain (|cos incidence| x range falloff)."""
    falloff = np.clip(1.0 - hits.range_m / max_range, 0.0, 1.0)
    return np.where(hits.hit, hits.cos_incidence * falloff, 0.0)
