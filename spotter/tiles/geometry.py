"""Keypoint geometry on disk: float32 as built, 'compact' fixed point at about half the bytes, or 'ray' smaller still.

'compact' (schema 3) stores, per keypoint:
- kp_xy as uint16 in 1/32 pixel (rounding error at most 1/64 px; images up to 2047 px);
- kp_xyz as int16 centimetres relative to its own viewpoint's camera position (easting, northing, up), so a
  point within 327 m of the camera that saw it fits (error at most 5 mm per axis); the reader adds the camera
  position back, relative to the tile origin as float32 kp_xyz always is;
- kp_conf (in [0, 1]) as uint8 in 1/255 (error at most 1/510).

'ray' (schema 4) stores kp_xy and kp_conf as 'compact' does, and in place of the three coordinates one range per
keypoint: kp_xyz holds [N] uint16 centimetres from its viewpoint's camera along the ray through its pixel, the ray
of the pinhole camera the viewpoint's fields describe (`Intrinsics.from_fov(width, height, fov)`, `Pose.from_heading`
at (easting, northing, up) with heading and pitch). A landmark lifted by ray casting lies on that ray, so the reader
rebuilds it from the pixel and the range; the writer checks every rebuilt point against the built one (within
RAY_TOLERANCE_M) and stores the tile 'compact' where one is off its ray (a multi-view or folder-imagery build).
A tile whose values do not fit compact (a point farther than 327 m, an image that large, a NaN) is stored float32 whole,
as a pq tile with too few descriptors is stored int8. Fixed point by hand rather than numcodecs'
FixedScaleOffset: the xyz anchor differs per viewpoint, which no codec's single offset expresses, and plain
integer arrays keep the tile readable by any Zarr v3 reader without numcodecs' codec adapters.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spotter.camera import Camera, Intrinsics, Pose
from spotter.errors import InputError

GEOMETRIES = ("float32", "compact", "ray")
XY_STEPS_PER_PX = 32  # kp_xy quantum 1/32 px
XYZ_STEPS_PER_M = 100  # kp_xyz quantum 1 cm
CONF_STEPS = 255  # kp_conf quantum 1/255
RANGE_STEPS_PER_M = 100  # 'ray' range quantum 1 cm
RAY_TOLERANCE_M = 0.01  # 'ray': the largest distance of a rebuilt point from the built one


@dataclass
class StoredGeometry:
    """The three per-keypoint arrays as written, and the geometry they are written in."""

    geometry: str
    kp_xy: np.ndarray
    kp_xyz: np.ndarray
    kp_conf: np.ndarray


def check_geometry(geometry: str) -> None:
    """InputError (one line) unless `geometry` is a known keypoint geometry encoding."""
    if geometry not in GEOMETRIES:
        raise InputError(f"keypoint geometry must be one of {', '.join(GEOMETRIES)}, got '{geometry}'")


def anchors(offsets: np.ndarray, viewpoints: dict[str, np.ndarray], origin: tuple[float, float]) -> np.ndarray:
    """[N,3] float64: each keypoint's viewpoint camera position relative to the tile origin, as stored."""
    counts = np.diff(np.asarray(offsets, dtype=np.int64))
    cam = np.stack(
        [
            np.asarray(viewpoints["easting"], np.float64) - origin[0],
            np.asarray(viewpoints["northing"], np.float64) - origin[1],
            np.asarray(viewpoints["up"], np.float32).astype(np.float64),  # the stored precision of `up`
        ],
        axis=1,
    )
    return np.repeat(cam.reshape(-1, 3), counts, axis=0)


def encode(
    geometry: str,
    xy: np.ndarray,
    xyz: np.ndarray,
    conf: np.ndarray,
    offsets: np.ndarray,
    viewpoints: dict[str, np.ndarray],
    origin: tuple[float, float],
) -> StoredGeometry:
    """The arrays to write for `geometry`; 'compact' falls back to float32 when any value does not fit, 'ray' to
    compact (or float32) when a point is off its ray or too far."""
    check_geometry(geometry)
    plain = StoredGeometry(
        "float32", np.asarray(xy, np.float32), np.asarray(xyz, np.float32), np.asarray(conf, np.float32)
    )
    if geometry == "float32":
        return plain
    qxy = np.round(np.asarray(xy, np.float64) * XY_STEPS_PER_PX)
    rel = np.asarray(xyz, np.float64) - anchors(offsets, viewpoints, origin)
    qxyz = np.round(rel * XYZ_STEPS_PER_M)
    qconf = np.round(np.asarray(conf, np.float64) * CONF_STEPS)
    u16, i16 = np.iinfo(np.uint16), np.iinfo(np.int16)
    fits = _within(qxy, 0, u16.max) and _within(qxyz, i16.min + 1, i16.max) and _within(qconf, 0, CONF_STEPS)
    if not fits:
        return plain
    compact = StoredGeometry("compact", qxy.astype(np.uint16), qxyz.astype(np.int16), qconf.astype(np.uint8))
    if geometry == "compact":
        return compact
    dirs = unit_rays(compact.kp_xy.astype(np.float64) / XY_STEPS_PER_PX, offsets, viewpoints)
    qrange = np.round(np.linalg.norm(rel, axis=1) * RANGE_STEPS_PER_M)
    if not _within(qrange, 0, u16.max):
        return compact
    rebuilt = dirs * (qrange / RANGE_STEPS_PER_M)[:, None]
    if len(rel) and float(np.linalg.norm(rebuilt - rel, axis=1).max()) > RAY_TOLERANCE_M:
        return compact
    return StoredGeometry("ray", compact.kp_xy, qrange.astype(np.uint16), compact.kp_conf)


def unit_rays(xy: np.ndarray, offsets: np.ndarray, viewpoints: dict[str, np.ndarray]) -> np.ndarray:
    """[N,3] float64 unit world directions of pixels xy [N,2] through their viewpoints' cameras (east-north-up)."""
    counts = np.diff(np.asarray(offsets, dtype=np.int64))
    out = np.zeros((len(xy), 3), np.float64)
    start = 0
    for v, n in enumerate(counts.tolist()):
        if n:
            cam = Camera(
                Intrinsics.from_fov(
                    int(viewpoints["width"][v]), int(viewpoints["height"][v]), float(viewpoints["fov"][v])
                ),
                Pose.from_heading(np.zeros(3), float(viewpoints["heading"][v]), float(viewpoints["pitch"][v])),
            )
            out[start : start + n] = cam.rays(xy[start : start + n])
        start += n
    return out / np.linalg.norm(out, axis=1, keepdims=True).clip(1e-300)


def _within(values: np.ndarray, lo: float, hi: float) -> bool:
    """All finite and inside [lo, hi] (an empty array fits)."""
    return bool(np.all(np.isfinite(values)) and np.all(values >= lo) and np.all(values <= hi))


def decode(
    stored: StoredGeometry, offsets: np.ndarray, viewpoints: dict[str, np.ndarray], origin: tuple[float, float]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(kp_xy, kp_xyz relative to the tile origin, kp_conf), float32, from the arrays as written."""
    if stored.geometry == "float32":
        return stored.kp_xy, stored.kp_xyz, stored.kp_conf
    check_geometry(stored.geometry)
    xy64 = stored.kp_xy.astype(np.float64).reshape(-1, 2) / XY_STEPS_PER_PX
    xy = xy64.astype(np.float32)
    if stored.geometry == "ray":
        rel = unit_rays(xy64, offsets, viewpoints) * (stored.kp_xyz.astype(np.float64) / RANGE_STEPS_PER_M)[:, None]
    else:
        rel = stored.kp_xyz.astype(np.float64).reshape(-1, 3) / XYZ_STEPS_PER_M
    xyz = (rel + anchors(offsets, viewpoints, origin)).astype(np.float32)
    conf = (stored.kp_conf.astype(np.float64) / CONF_STEPS).astype(np.float32)
    return xy, xyz, conf
