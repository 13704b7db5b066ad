"""Lifting from per-pixel metric depth: `sim` (the simulator's ground-truth depth) and `depthmap`.

`depthmap` reads z-depth maps from a folder (`<viewpoint id>.npy` float metres, or `.png` 16-bit
millimetres) or calls a user-given model (e.g. MapAnything with user weights) as `model(rgb) -> HxW
metres` or `model(rgb) -> (depth, confidence)`. Nothing is downloaded.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np

from spotter.errors import InputError
from spotter.vision.lift.base import Lifted, LiftView, sample_depth

DepthModel = Callable[[np.ndarray], "np.ndarray | tuple[np.ndarray, np.ndarray]"]


def lift_with_depth(view: LiftView, depth: np.ndarray, conf_map: np.ndarray | None, max_depth_m: float) -> Lifted:
    """Unproject keypoints with a z-depth map; confidence from the map when given, else a range falloff."""
    uv = view.features.keypoints
    h, w = view.crop.image.shape[:2]
    if depth.shape[:2] != (h, w):
        depth = cv2.resize(depth.astype(np.float32), (w, h), interpolation=cv2.INTER_NEAREST)
        if conf_map is not None:
            conf_map = cv2.resize(conf_map.astype(np.float32), (w, h), interpolation=cv2.INTER_NEAREST)
    z = sample_depth(depth, uv)
    valid = np.isfinite(z) & (z > 0) & (z <= max_depth_m)
    xyz = np.full((len(uv), 3), np.nan)
    if valid.any():
        xyz[valid] = view.crop.camera.unproject(uv[valid], z[valid])
    if conf_map is not None:
        conf = np.clip(sample_depth(conf_map, uv), 0.0, 1.0)
    else:
        conf = np.clip(1.0 - np.where(valid, z, max_depth_m) / max_depth_m, 0.0, 1.0)
    return Lifted(xyz, np.where(valid, conf, 0.0), valid)


class SimDepthLifter:
    """Ground-truth depth carried by simulator crops (Crop.depth)."""

    name = "sim"

    def __init__(self, max_depth_m: float) -> None:
        self.max_depth_m = max_depth_m

    def lift(self, view: LiftView, neighbours: Sequence[LiftView] = ()) -> Lifted:
        if view.crop.depth is None:
            raise InputError(f"viewpoint {view.crop.viewpoint.id}: lifting 'sim' needs crops with depth (imagery sim)")
        return lift_with_depth(view, view.crop.depth, None, self.max_depth_m)


class DepthMapLifter:
    """Metric depth per pixel from files in a folder or from a user-supplied model."""

    name = "depthmap"

    def __init__(self, max_depth_m: float, folder: str | Path | None = None, model: DepthModel | None = None) -> None:
        if (folder is None) == (model is None):
            raise InputError("lifting 'depthmap' needs exactly one of a depth folder or a depth model")
        if folder is not None and not Path(folder).is_dir():
            raise InputError(f"depth folder not found: {folder}")
        self.folder = Path(folder) if folder is not None else None
        self.model = model
        self.max_depth_m = max_depth_m

    def lift(self, view: LiftView, neighbours: Sequence[LiftView] = ()) -> Lifted:
        depth, conf = self._depth(view)
        return lift_with_depth(view, depth, conf, self.max_depth_m)

    def _depth(self, view: LiftView) -> tuple[np.ndarray, np.ndarray | None]:
        if self.model is not None:
            out = self.model(view.crop.image)
            if isinstance(out, tuple):
                return np.asarray(out[0], dtype=np.float32), np.asarray(out[1], dtype=np.float32)
            return np.asarray(out, dtype=np.float32), None
        vid = view.crop.viewpoint.id
        npy = self.folder / f"{vid}.npy"
        png = self.folder / f"{vid}.png"
        if npy.is_file():
            return np.load(npy, allow_pickle=False).astype(np.float32), None
        if png.is_file():
            mm = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
            if mm is None or mm.dtype != np.uint16:
                raise InputError(f"{png}: depth PNG must be 16-bit millimetres")
            depth = mm.astype(np.float32) / 1000.0
            depth[mm == 0] = np.nan
            return depth, None
        raise InputError(f"no depth map for viewpoint {vid} in {self.folder} (expected {vid}.npy or {vid}.png)")
