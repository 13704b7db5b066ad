"""Pinhole renderer for a SimCity: RGB, z-depth, instance ids and building mask from any camera pose.

Every surface is a plane, so each wall piece is a homography of its texture (cv2.warpPerspective into the
piece's bounding box) and 1/z is affine in pixel coordinates on it: depth is analytic per piece and a
z-buffer composites walls, ground and occluders. Geometry is kept relative to a local origin because
UTM coordinates are too large for float32 pixels maths.
"""

from __future__ import annotations

import json
import math
import threading
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import shapely

from spotter.camera import Camera
from spotter.fileio import atomic_path, atomic_write_json, file_lock, sha256_bytes, user_cache_dir
from spotter.mapdata import MapData
from spotter.sim.appearance import NEUTRAL, Appearance
from spotter.sim.city import SimCity
from spotter.sim.facadecache import FacadeDiskCache, texture_name
from spotter.sim.occluders import Occluder, occluder_quads
from spotter.sim.textures import facade_texture, ground_texture, texture_shape

SKY, GROUND = -1, -2
GroundLevels = tuple[list[np.ndarray], tuple[float, float, float, float], float]
_GROUND_KEEP = 2  # ground pyramids kept per process: each is up to 4096x4096 RGBA plus two smaller levels
_ground: OrderedDict[str, GroundLevels] = OrderedDict()
_ground_lock = threading.Lock()
_GROUND_DISK_KEEP = 4  # grounds kept on disk (each up to ~85 MB), the least recently used go first


def _roads_key(mapdata: MapData, origin: np.ndarray, seed: int) -> str:
    """What the ground texture depends on: every road's geometry and tag, the junctions, origin and seed."""
    parts = [np.asarray(origin, np.float64).tobytes(), str(seed).encode()]
    for _, _, d in mapdata.roads.edges(data=True):
        parts += [shapely.to_wkb(d["geometry"]), str(d.get("highway")).encode()]
    for n, d in mapdata.roads.nodes(data=True):
        parts.append(f"{d['x']!r},{d['y']!r},{mapdata.roads.degree(n)}".encode())
    return sha256_bytes(b"|".join(parts))


def ground_cache_dir() -> Path:
    """Where ground textures are kept between processes: $SPOTTER_CACHE_DIR/sim-ground, else the user's cache."""
    return user_cache_dir() / "sim-ground"


def _make_levels(mapdata: MapData, origin: np.ndarray, seed: int) -> GroundLevels:
    tex, ext, ppm = ground_texture(mapdata, origin, seed)
    return [tex, cv2.pyrDown(tex), cv2.pyrDown(cv2.pyrDown(tex))], ext, ppm


def _cached_levels(mapdata: MapData, origin: np.ndarray, seed: int, key: str) -> GroundLevels:
    """The levels from the disk cache (memory-mapped, read-only), made and stored first if missing.

    Every build worker and every build of a city renders the same ground: one process makes it, the others map
    the files (shared pages, no seconds of CPU each). The JSON holding extent and scale is written last, so its
    presence means the levels are complete; it is touched on each use, and beyond `_GROUND_DISK_KEEP` grounds
    the least recently used are removed (a process that has mapped them keeps its mapping).
    """
    folder = ground_cache_dir()
    folder.mkdir(parents=True, exist_ok=True)
    meta = folder / f"{key}.json"
    with file_lock(folder / f"{key}.lock"):  # two workers starting together make it once
        if not meta.is_file():
            levels, ext, ppm = _make_levels(mapdata, origin, seed)
            for i, level in enumerate(levels):
                with atomic_path(folder / f"{key}-{i}.npy") as tmp, open(tmp, "wb") as fh:
                    np.save(fh, level)
            atomic_write_json(meta, {"extent": list(ext), "ppm": ppm, "levels": len(levels)})
        meta.touch()
        info = json.loads(meta.read_text())
        levels = [np.load(folder / f"{key}-{i}.npy", mmap_mode="r") for i in range(info["levels"])]
    _prune_grounds(folder, keep=key)
    return levels, tuple(info["extent"]), float(info["ppm"])


def _prune_grounds(folder: Path, keep: str) -> None:
    """Remove the least recently used grounds beyond `_GROUND_DISK_KEEP` (never `keep`), each under its lock."""
    metas = sorted(folder.glob("*.json"), key=_mtime, reverse=True)
    for meta in metas[_GROUND_DISK_KEEP:]:
        key = meta.stem
        if key == keep:
            continue
        with file_lock(folder / f"{key}.lock"):
            meta.unlink(missing_ok=True)  # first: a half-removed ground is never taken for a complete one
            for npy in folder.glob(f"{key}-*.npy"):
                npy.unlink(missing_ok=True)


def _mtime(path: Path) -> float:
    """A file's modification time, 0 for one another process has just removed."""
    try:
        return path.stat().st_mtime
    except FileNotFoundError:
        return 0.0


def ground_levels(mapdata: MapData, origin: np.ndarray, seed: int) -> GroundLevels:
    """The ground texture (full, 1/2 and 1/4 scale, read-only), its extent and pixels per metre, made once per
    map and kept per process and on disk (`ground_cache_dir`): it takes seconds of CPU, and every tile a build
    worker renders needs the same one."""
    key = _roads_key(mapdata, origin, seed)
    with _ground_lock:
        if key in _ground:
            _ground.move_to_end(key)
            return _ground[key]
    levels, ext, ppm = _cached_levels(mapdata, origin, seed, key)
    for level in levels:
        level.flags.writeable = False
    with _ground_lock:
        _ground[key] = (levels, ext, ppm)
        while len(_ground) > _GROUND_KEEP:
            _ground.popitem(last=False)
    return levels, ext, ppm


@dataclass
class Render:
    """A rendered view: RGB uint8, z-depth (m, inf for sky), instance ids, and the building mask."""

    rgb: np.ndarray
    depth: np.ndarray
    instance: np.ndarray
    mask: np.ndarray


@dataclass
class _Target:
    """Per-render buffers and camera terms shared by every surface drawn into it."""

    K: np.ndarray
    R: np.ndarray
    C: np.ndarray
    width: int
    height: int
    rgb: np.ndarray
    inv_z: np.ndarray
    instance: np.ndarray
    surface: np.ndarray


class Renderer:
    """Renders a SimCity; facade textures are generated lazily and kept in a bounded LRU cache in memory and, with
    `disk_cache`, on disk for every process and later build (`spotter.sim.facadecache`)."""

    def __init__(
        self,
        city: SimCity,
        ppm: float = 32.0,
        piece_m: float = 8.0,
        near_m: float = 0.1,
        far_m: float = 400.0,
        cache_mb: float = 384.0,
        disk_cache: bool = True,
    ) -> None:
        self.city = city
        self.ppm, self.piece_m, self.near, self.far = ppm, piece_m, near_m, far_m
        x0, y0, _, _ = city.map.bounds()
        self.origin = np.array([np.floor(x0 / 100.0) * 100.0, np.floor(y0 / 100.0) * 100.0, 0.0])
        walls = city.map.walls()
        self.p0 = walls.p0 - self.origin[:2]
        self.p1 = walls.p1 - self.origin[:2]
        self.wall_height = walls.height.astype(float)
        self.wall_building = walls.building.astype(int)
        d = self.p1 - self.p0
        self.wall_len = np.linalg.norm(d, axis=1)
        self.wall_dir = d / np.maximum(self.wall_len, 1e-9)[:, None]
        self.wall_normal = np.stack([self.wall_dir[:, 1], -self.wall_dir[:, 0]], 1)  # outward for CCW rings
        first = np.r_[0, np.flatnonzero(np.diff(self.wall_building)) + 1]
        starts = np.repeat(first, np.diff(np.r_[first, len(self.wall_building)]))
        self.wall_key = np.arange(len(self.wall_building)) - starts  # wall index within its building
        self.party = _party_walls(city, walls.p0, walls.p1, self.wall_normal, self.wall_building)
        self.ground_levels, self.ground_extent, self.ground_ppm = ground_levels(city.map, self.origin, city.seed)
        self._cache: OrderedDict[tuple[int, int], np.ndarray] = OrderedDict()
        self._cache_bytes, self._cache_limit = 0, int(cache_mb * 2**20)
        self._lock = threading.Lock()
        self.disk = FacadeDiskCache() if disk_cache else None
        self.textures_drawn = 0

    @property
    def texture_cache(self) -> tuple[int, int]:
        """(bytes, count) of the facade textures held in the cache."""
        return self._cache_bytes, len(self._cache)

    @property
    def texture_stats(self) -> dict[str, int]:
        """Facade textures this renderer drew, and read from the disk cache (the memory cache's hits not counted)."""
        return {"drawn": self.textures_drawn, "read": self.disk.hits if self.disk else 0}

    def wall_texture(self, wall: int, level: int = 0) -> np.ndarray:
        """RGBA texture of a wall at level of detail `level` (ppm / 2**level pixels per metre), cached (LRU)."""
        key = (wall, level)
        with self._lock:  # providers may render from several threads; the LRU cache is the shared state
            tex = self._cache.get(key)
            if tex is not None:
                self._cache.move_to_end(key)
                return tex
        tex = self._facade(wall, self.ppm / 2**level)
        with self._lock:
            if key not in self._cache:
                self._cache[key] = tex
                self._cache_bytes += tex.nbytes
            while self._cache_bytes > self._cache_limit and len(self._cache) > 1:
                _, old = self._cache.popitem(last=False)
                self._cache_bytes -= old.nbytes
        return tex

    def _facade(self, wall: int, ppm: float) -> np.ndarray:
        """A wall's texture at `ppm`: read from the disk cache, else drawn (and stored there)."""
        args = (
            self.city.facades[int(self.wall_building[wall])],
            float(self.wall_len[wall]),
            float(self.wall_height[wall]),
            int(self.wall_key[wall]),
            ppm,
            bool(self.party[wall]),
        )
        name = texture_name(*args) if self.disk else ""
        tex = self.disk.load(name, (*texture_shape(args[1], args[2], ppm), 4)) if self.disk else None
        if tex is None:
            tex = facade_texture(*args)
            with self._lock:
                self.textures_drawn += 1
            if self.disk:
                self.disk.store(name, tex)
        return tex

    def render(
        self, camera: Camera, appearance: Appearance | None = None, occluders: Sequence[Occluder] = ()
    ) -> Render:
        """Render one view; `occluders` get instance ids -3 - k in the order given."""
        app = appearance or NEUTRAL
        W, H = camera.K.width, camera.K.height
        R = camera.pose.R
        C = camera.pose.C - self.origin
        tgt = _Target(
            camera.K.K,
            R,
            C,
            W,
            H,
            np.empty((H, W, 3), np.uint8),
            np.zeros((H, W), np.float32),
            np.full((H, W), SKY, np.int32),
            np.full((H, W), -1, np.int32),
        )
        normals: list[np.ndarray] = []
        shadow_h: list[float] = []
        self._draw_ground(tgt, normals, shadow_h)
        self._draw_walls(tgt, normals, shadow_h, app)
        for k, occ in enumerate(occluders):
            if not self._may_see(tgt, occ):
                continue
            for q in occluder_quads(occ):
                n = _cross(q.down, q.right)
                n = n / max(np.linalg.norm(n), 1e-9)
                if np.dot(n, C - (q.top_left - self.origin)) < 0:
                    n = -n
                normals.append(n)
                shadow_h.append(0.0)
                self._draw_quad(tgt, q.top_left - self.origin, q.right, q.down, q.texture, -3 - k, len(normals) - 1)
        with np.errstate(divide="ignore"):
            depth = np.where(tgt.inv_z > 0, 1.0 / tgt.inv_z, np.inf).astype(np.float32)
        rgb = self._shade(tgt, depth, np.asarray(normals).reshape(-1, 3), np.asarray(shadow_h), app)
        return Render(app.finish(rgb), depth, tgt.instance, tgt.instance >= 0)

    def _may_see(self, tgt: _Target, occ: Occluder) -> bool:
        """Conservative frustum test of an occluder's bounding sphere (skips its quads when surely off-screen)."""
        r = 0.5 * float(np.linalg.norm([occ.length, occ.width, occ.height]))
        c = tgt.R @ (np.array([occ.x, occ.y, occ.height / 2]) - self.origin - tgt.C)
        if c[2] + r < self.near:
            return False
        K = tgt.K
        tan_x = max(K[0, 2], tgt.width - K[0, 2]) / K[0, 0]
        tan_y = max(K[1, 2], tgt.height - K[1, 2]) / K[1, 1]
        slack = r * float(np.hypot(1.0, max(tan_x, tan_y)))
        return abs(c[0]) <= (c[2] * tan_x + slack) and abs(c[1]) <= (c[2] * tan_y + slack)

    def _draw_ground(self, tgt: _Target, normals: list, shadow_h: list) -> None:
        x0, y0, x1, y1 = self.ground_extent
        normals.append(np.array([0.0, 0.0, 1.0]))
        shadow_h.append(0.0)
        # Three distance bands with coarser pyramid levels far away, so the far ground does not alias.
        f = float(tgt.K[0, 0])
        bands = [
            (0.0, 1.5 * f / self.ground_ppm),
            (1.5 * f / self.ground_ppm, 3.0 * f / self.ground_ppm),
            (3.0 * f / self.ground_ppm, self.far),
        ]
        for level, (zmin, zmax) in enumerate(bands):
            tex = self.ground_levels[level]
            self._draw_quad(
                tgt,
                np.array([x0, y1, 0.0]),
                np.array([x1 - x0, 0.0, 0.0]),
                np.array([0.0, -(y1 - y0), 0.0]),
                tex,
                GROUND,
                0,
                z_range=(zmin, zmax),
            )

    def _draw_walls(self, tgt: _Target, normals: list, shadow_h: list, app: Appearance) -> None:
        C = tgt.C
        rel = C[:2] - self.p0
        facing = (rel * self.wall_normal).sum(1) > 1e-6
        t = np.clip((rel * self.wall_dir).sum(1), 0, self.wall_len)
        dist = np.linalg.norm(C[:2] - (self.p0 + self.wall_dir * t[:, None]), axis=1)
        walls = np.flatnonzero(facing & (dist < self.far))
        walls = walls[np.argsort(dist[walls], kind="stable")]  # front to back: hidden pieces fail the depth test
        # split walls into pieces of at most piece_m (own bbox and level of detail each), then cull them all at once
        piece_len = np.maximum(self.piece_m, 0.5 * dist[walls])  # far walls need fewer pieces: LOD varies little
        n_pieces = np.maximum(1, np.ceil(self.wall_len[walls] / piece_len).astype(int))
        pw = np.repeat(walls, n_pieces)
        k = np.arange(len(pw)) - np.repeat(np.cumsum(n_pieces) - n_pieces, n_pieces)
        n_of = np.repeat(n_pieces, n_pieces)
        s0 = self.wall_len[pw] * k / n_of
        s1 = self.wall_len[pw] * (k + 1) / n_of
        a = self.p0[pw] + self.wall_dir[pw] * s0[:, None]
        b = self.p0[pw] + self.wall_dir[pw] * s1[:, None]
        keep = self._in_frustum(tgt, a, b, self.wall_height[pw])
        pw, s0, s1 = pw[keep], s0[keep], s1[keep]
        mid = np.c_[(a[keep] + b[keep]) / 2, self.wall_height[pw] / 2] - C
        z_mid = mid @ tgt.R[2]
        f = float(tgt.K[0, 0])
        levels = np.clip(np.floor(np.log2(np.maximum(self.ppm * np.maximum(z_mid, 0.5) / (1.3 * f), 1.0))), 0, 4)
        rng = np.random.default_rng(app.seed)
        shadow_frac = rng.uniform(0.0, 0.7, len(self.wall_height))
        surface: dict[int, int] = {}
        for w, s0_, s1_, lv in zip(pw.tolist(), s0.tolist(), s1.tolist(), levels.astype(int).tolist(), strict=True):
            normal = np.array([self.wall_normal[w, 0], self.wall_normal[w, 1], 0.0])
            if w not in surface:
                normals.append(normal)
                shadow_h.append(float(shadow_frac[w] * self.wall_height[w]) if app.shadow_strength > 0 else 0.0)
                surface[w] = len(normals) - 1
            length, height = float(self.wall_len[w]), float(self.wall_height[w])
            along = np.array([self.wall_dir[w, 0], self.wall_dir[w, 1], 0.0])
            tw = max(2, int(round(length * self.ppm / 2**lv)))
            c0 = int(s0_ / length * tw)
            c1 = min(tw, int(np.ceil(s1_ / length * tw)) + 1)
            top_left = np.array([self.p0[w, 0], self.p0[w, 1], height]) + along * (length * c0 / tw)
            right = along * (length * (c1 - c0) / tw)

            def texture(w=w, level=lv, c0=c0, c1=c1):
                """The piece's texture columns, generated only if the piece turns out visible."""
                return self.wall_texture(w, level)[:, c0:c1]

            self._draw_quad(
                tgt,
                top_left,
                right,
                np.array([0.0, 0.0, -height]),
                texture,
                int(self.wall_building[w]),
                surface[w],
                normal=-normal,
            )

    def _in_frustum(self, tgt: _Target, p0: np.ndarray, p1: np.ndarray, h: np.ndarray) -> np.ndarray:
        """Vectorised culling of vertical rectangles (ground segment p0-p1, height h): False when wholly
        behind the near plane, or wholly in front of it and off one side of the image."""
        zero = np.zeros(len(p0))
        corners = np.stack([np.c_[p0, zero], np.c_[p1, zero], np.c_[p1, h], np.c_[p0, h]], 1) - tgt.C
        cam = corners @ tgt.R.T
        z = cam[:, :, 2]
        behind = (z <= self.near).all(1)
        front = (z > self.near).all(1)
        with np.errstate(divide="ignore", invalid="ignore"):
            u = tgt.K[0, 0] * cam[:, :, 0] / z + tgt.K[0, 2]
            v = tgt.K[1, 1] * cam[:, :, 1] / z + tgt.K[1, 2]
        off = (u < 0).all(1) | (u > tgt.width).all(1) | (v < 0).all(1) | (v > tgt.height).all(1)
        return ~behind & ~(front & off)

    def _draw_quad(
        self,
        tgt: _Target,
        top_left: np.ndarray,
        right: np.ndarray,
        down: np.ndarray,
        tex,
        instance: int,
        surface: int,
        z_range: tuple[float, float] | None = None,
        normal: np.ndarray | None = None,
    ) -> None:
        """Warp one textured plane rectangle into the target with a per-pixel depth test.

        `tex` is an RGBA array or a callable returning one: it is called only if some pixel of the piece
        passes the depth test, so hidden walls never have their textures generated.
        """
        R, C, K = tgt.R, tgt.C, tgt.K
        corners = np.array([top_left, top_left + right, top_left + right + down, top_left + down]) - C
        cam = corners @ R.T
        near = max(self.near, z_range[0]) if z_range else self.near
        poly = _clip_near(cam, near)
        if len(poly) < 3:
            return
        if z_range is not None:
            poly = _clip_far(poly, z_range[1])
            if len(poly) < 3:
                return
        uv = poly[:, :2] / poly[:, 2:3] * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])
        (u0, v0), (u1, v1) = uv.min(0).tolist(), uv.max(0).tolist()  # Python's floor and ceil: no small arrays
        bx0, by0, bx1, by1 = math.floor(u0), math.floor(v0), math.ceil(u1) + 1, math.ceil(v1) + 1
        bx0, by0, bx1, by1 = max(bx0, 0), max(by0, 0), min(bx1, tgt.width), min(by1, tgt.height)
        if bx1 <= bx0 or by1 <= by0:
            return
        n_world = _cross(right, down) if normal is None else normal  # any scale: only n/d enters 1/z
        n_cam = R @ n_world
        d = float(n_world @ (top_left - C))
        if abs(d) < 1e-9:
            return
        fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
        a, b, c = n_cam[0] / d, n_cam[1] / d, np.float32(n_cam[2] / d)
        zmax = z_range[1] if z_range else self.far
        buf = tgt.inv_z[by0:by1, bx0:bx1]
        # the bounds from the pixel grid's first and last rays (the float64 values us and vs below hold there), so
        # that a hidden quad (about half of them) is skipped before any per-pixel array is made
        u_ends, v_ends = ((bx0 - cx) / fx, (bx1 - 1 - cx) / fx), ((by0 - cy) / fy, (by1 - 1 - cy) / fy)
        low, top = _plane_range(float(a), float(b), float(c), u_ends, v_ends)
        if top < 1.0 / zmax or top <= float(buf.min()):  # no pixel can pass the tests below: skip their passes
            return
        us = (np.arange(bx0, bx1, dtype=np.float32) - K[0, 2]) / K[0, 0]
        vs = (np.arange(by0, by1, dtype=np.float32) - K[1, 2]) / K[1, 1]
        inv = a * us[None, :] + b * vs[:, None]
        inv += c  # in place: the same sums as (a u + b v) + c, one [h, w] float64 temporary fewer
        m = inv > buf
        if top > 1.0 / near:  # the range tests only where some pixel may fail them (most quads: none can)
            m &= inv <= 1.0 / near
        if low < 1.0 / zmax:
            m &= inv >= 1.0 / zmax
        if not m.any():
            return
        if callable(tex):
            tex = tex()
        th, tw = tex.shape[:2]
        # texture pixel centre (a, b) -> plane coords (s, t) in [0, 1] -> camera -> image (bbox offset)
        T = np.array([[1.0 / tw, 0, 0.5 / tw], [0, 1.0 / th, 0.5 / th], [0, 0, 1.0]])
        M = K @ R @ np.stack([right, down, top_left - C], axis=1) @ T
        B = np.array([[1.0, 0, -bx0], [0, 1.0, -by0], [0, 0, 1.0]])
        patch = cv2.warpPerspective(
            tex,
            B @ M,
            (bx1 - bx0, by1 - by0),
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=(0, 0, 0, 0),
        )
        m &= patch[:, :, 3] > 127
        if not m.any():
            return
        # masked copies in place with OpenCV (cv2.copyTo writes into the views): about 4 times faster than
        # np.copyto(where=), which is itself faster than boolean fancy indexing
        mask = m.view(np.uint8)
        cv2.copyTo(inv.astype(np.float32), mask, buf)
        # the colour channels by cvtColor: a strided view of them would be copied more slowly on its way into OpenCV
        cv2.copyTo(cv2.cvtColor(patch, cv2.COLOR_RGBA2RGB), mask, tgt.rgb[by0:by1, bx0:bx1])
        cv2.copyTo(np.full(m.shape, instance, np.int32), mask, tgt.instance[by0:by1, bx0:bx1])
        cv2.copyTo(np.full(m.shape, surface, np.int32), mask, tgt.surface[by0:by1, bx0:bx1])

    def _shade(
        self, tgt: _Target, depth: np.ndarray, normals: np.ndarray, shadow_h: np.ndarray, app: Appearance
    ) -> np.ndarray:
        """Sky gradient, Lambert shading with ambient light, and cast-shadow bands on the lower facades."""
        H, W = tgt.height, tgt.width
        K, R = tgt.K, tgt.R
        # the sky gradient is smooth: evaluate the ray elevation on a coarse grid and upsample
        gw, gh = max(2, W // 8), max(2, H // 8)
        us = ((np.arange(gw, dtype=np.float32) + 0.5) * (W / gw) - 0.5 - K[0, 2]) / K[0, 0]
        vs = ((np.arange(gh, dtype=np.float32) + 0.5) * (H / gh) - 0.5 - K[1, 2]) / K[1, 1]
        rays = np.stack(np.broadcast_arrays(us[None, :], vs[:, None], np.ones((1, 1), np.float32)), -1) @ R
        elev = np.clip(rays[..., 2] / np.linalg.norm(rays, axis=-1), 0, 1).astype(np.float32)
        top, hor = np.asarray(app.sky_top, np.float32), np.asarray(app.sky_horizon, np.float32)
        sky_small = np.clip(hor + (top - hor) * np.sqrt(elev)[:, :, None], 0, 255).astype(np.uint8)
        sky = cv2.resize(sky_small, (W, H), interpolation=cv2.INTER_LINEAR)
        surf = tgt.surface
        hit = surf >= 0
        if not len(normals):
            return sky
        lam = np.clip(normals @ app.sun, 0, None)
        factor = (app.ambient + app.diffuse * lam).astype(np.float32)
        idx = np.maximum(surf, 0)
        f = np.take(factor, idx)  # full-frame gathers: faster than boolean fancy indexing
        if app.shadow_strength > 0:
            us_f = (np.arange(W, dtype=np.float32) - K[0, 2]) / K[0, 0]
            vs_f = (np.arange(H, dtype=np.float32) - K[1, 2]) / K[1, 1]
            ray_z = R[0, 2] * us_f[None, :] + R[1, 2] * vs_f[:, None] + np.float32(R[2, 2])
            # world height of each surface point (the camera's where no surface is hit), in place: the same float64
            # values as C_z + where(hit, depth, 0) * ray_z with two full-frame temporaries fewer
            height = np.multiply(depth, ray_z, out=np.zeros(ray_z.shape), where=hit)
            height += tgt.C[2]
            band = np.take(shadow_h.astype(np.float32), idx)
            shadowed = hit & (band > 0) & (height < band)
            dark = np.take((app.diffuse * lam * app.shadow_strength).astype(np.float32), idx)
            np.subtract(f, dark, out=f, where=shadowed)  # f is np.take's own array: darkened in place
        out = cv2.multiply(tgt.rgb, cv2.merge([f, f, f]), dtype=cv2.CV_8U)  # saturating, in one pass
        cv2.copyTo(sky, (surf < 0).view(np.uint8), out)
        return out


def _party_walls(city: SimCity, p0: np.ndarray, p1: np.ndarray, normal: np.ndarray, building: np.ndarray) -> np.ndarray:
    """Walls that touch a neighbouring building (a point just outside the wall lies in another footprint)."""
    import shapely

    probe = (p0 + p1) / 2 + normal * 0.3
    polys = [b.footprint for b in city.map.buildings]
    tree = shapely.STRtree(polys)
    hit_pt, hit_poly = tree.query(shapely.points(probe), predicate="within")
    party = np.zeros(len(p0), bool)
    party[hit_pt[building[hit_pt] != hit_poly]] = True
    return party


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """np.cross of two 3-vectors with the same float64 operations, without its per-call array overhead."""
    a0, a1, a2 = a.tolist()
    b0, b1, b2 = b.tolist()
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def _plane_range(
    a: float, b: float, c: float, u_ends: tuple[float, float], v_ends: tuple[float, float]
) -> tuple[float, float]:
    """Lower and upper bounds of a * u + b * v + c over a grid of u from u_ends[0] to u_ends[1] and v likewise: the
    affine extremes lie at corners; padded by 1e-9 of the terms' size, far above the rounding of the per-pixel
    float64 sums they bound."""
    au = (a * u_ends[0], a * u_ends[1])
    bv = (b * v_ends[0], b * v_ends[1])
    size = abs(c) + abs(a) * max(abs(u_ends[0]), abs(u_ends[1])) + abs(b) * max(abs(v_ends[0]), abs(v_ends[1]))
    return c + min(au) + min(bv) - 1e-9 * size, c + max(au) + max(bv) + 1e-9 * size


def _clip_near(cam: np.ndarray, near: float) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-frame polygon against z >= near (only the bbox needs it)."""
    if (cam[:, 2] >= near).all():  # wholly in front (most quads): the loop would copy every vertex in order
        return cam
    out = []
    n = len(cam)
    for i in range(n):
        a, b = cam[i], cam[(i + 1) % n]
        ina, inb = a[2] >= near, b[2] >= near
        if ina:
            out.append(a)
        if ina != inb:
            t = (near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.asarray(out, float).reshape(-1, 3)


def _clip_far(cam: np.ndarray, far: float) -> np.ndarray:
    """Clip a camera-frame polygon against z <= far."""
    flipped = cam * np.array([1.0, 1.0, -1.0])
    return _clip_near(flipped, -far) * np.array([1.0, 1.0, -1.0])
