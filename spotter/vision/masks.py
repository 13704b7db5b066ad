"""Facade masks keyed by name: which pixels of a crop are building facade, so features land on facades.

`map` (default) rasterises the OSM walls of known height within range into the crop; `sim` uses the
simulator's instance labels; `none` keeps everything; `langsam` segments what a text prompt ("building") names:
GroundingDINO + SAM from local transformers folders (`spotter.vision.grounded_sam`), or a user's model object
with a local checkpoint (no weights ship).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np
import shapely

from spotter.camera import Camera
from spotter.errors import InputError
from spotter.imagery.base import Crop
from spotter.registry import Registry
from spotter.vision.lift.raycast import WallIndex

NEAR_M = 0.3
_SUBPIXEL_BITS = 4


class FacadeMasker(Protocol):
    """A facade-mask backend."""

    name: str

    def mask(self, crop: Crop) -> np.ndarray | None:
        """HxW bool facade mask of a crop, or None for 'the whole image'."""
        ...


def _clip_near(poly: np.ndarray, near: float) -> np.ndarray:
    """Clip a camera-frame polygon [K,3] to z >= near (one Sutherland-Hodgman pass; OpenCV has no 3D clipper)."""
    if (poly[:, 2] >= near).all():  # wholly in front (most walls): the loop would copy every vertex in order
        return poly
    out = []
    for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True):
        ina, inb = a[2] >= near, b[2] >= near
        if ina:
            out.append(a)
        if ina != inb:
            out.append(a + (b - a) * (near - a[2]) / (b[2] - a[2]))
    return np.asarray(out).reshape(-1, 3)


def wall_mask(camera: Camera, walls: WallIndex, max_depth_m: float) -> np.ndarray:
    """Pixels whose ray meets a wall within max_depth_m (horizontal range): the union of the projected wall quads."""
    h, w = camera.K.height, camera.K.width
    out = np.zeros((h, w), np.uint8)
    c = camera.pose.C
    ids = walls.near(c[:2], max_depth_m)
    if len(ids) == 0:
        return out.astype(bool)
    disc = shapely.Point(c[:2]).buffer(max_depth_m, quad_segs=32)
    clipped = shapely.intersection(walls.lines[ids], disc)
    scale = 1 << _SUBPIXEL_BITS
    polys = []
    for geom, height in zip(clipped, walls.walls.height[ids], strict=True):
        if geom.is_empty:
            continue
        for part in getattr(geom, "geoms", [geom]):
            xy = np.asarray(part.coords)[[0, -1], :2]
            quad = np.array([[*xy[0], 0.0], [*xy[1], 0.0], [*xy[1], height], [*xy[0], height]])
            cam = _clip_near(camera.pose.world_to_camera(quad), NEAR_M)
            if len(cam) < 3:
                continue
            uv = camera.K.K @ cam.T
            px = (uv[:2] / uv[2]).T
            polys.append(np.round(px * scale).astype(np.int32))
    for poly in polys:  # one call each: a single fillPoly over several polygons cancels their overlaps
        cv2.fillPoly(out, [poly], 1, lineType=cv2.LINE_8, shift=_SUBPIXEL_BITS)
    return out.astype(bool)


class MapMask:
    """OSM walls of known height projected with the crop's camera; removes sky, road and far buildings."""

    name = "map"

    def __init__(self, walls: WallIndex, max_depth_m: float) -> None:
        self.walls = walls
        self.max_depth_m = max_depth_m

    def mask(self, crop: Crop) -> np.ndarray:
        return wall_mask(crop.camera, self.walls, self.max_depth_m)


class SimMask:
    """Ground-truth building pixels of simulator crops (instance id >= 0)."""

    name = "sim"

    def mask(self, crop: Crop) -> np.ndarray:
        if crop.instance is None:
            raise InputError(
                f"viewpoint {crop.viewpoint.id}: mask 'sim' needs crops with instance labels (imagery sim)"
            )
        return crop.instance >= 0


class NoMask:
    """Every pixel counts."""

    name = "none"

    def mask(self, crop: Crop) -> None:
        return None


class LangSamMask:
    """Text-prompted segmentation (LangSAM-style) with user-supplied weights; needs a local checkpoint.

    `model` is the user's model object: either with `predict(images, prompts)` returning one dict per
    image holding "masks" (the lang-sam API), or a callable `model(rgb, prompt) -> masks`. When it has
    `load_state_dict`, the checkpoint is loaded into it (torch, weights only, on the CPU).
    """

    name = "langsam"

    def __init__(self, checkpoint: str | Path, model: Any, prompt: str = "building", threshold: float = 0.5) -> None:
        path = Path(checkpoint) if checkpoint else None
        if path is None or not path.is_file():
            raise InputError(f"mask 'langsam' needs user-supplied weights: checkpoint not found: {checkpoint}")
        if model is None:
            raise InputError("mask 'langsam' needs a model object to load the checkpoint into")
        if hasattr(model, "load_state_dict"):
            import torch

            model.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
            if hasattr(model, "eval"):
                model.eval()
        self.model = model
        self.prompt = prompt
        self.threshold = threshold

    def mask(self, crop: Crop) -> np.ndarray:
        if hasattr(self.model, "predict"):
            masks = self.model.predict([crop.image], [self.prompt])[0]["masks"]
        else:
            masks = self.model(crop.image, self.prompt)
        masks = np.asarray(masks.detach().cpu().numpy() if hasattr(masks, "detach") else masks, dtype=np.float32)
        h, w = crop.image.shape[:2]
        if masks.size == 0:
            return np.zeros((h, w), bool)
        if masks.ndim == 2:
            masks = masks[None]
        if masks.shape[1:] != (h, w):
            raise InputError(f"mask 'langsam': model returned masks of shape {masks.shape[1:]}, image is {(h, w)}")
        return (masks > self.threshold).any(axis=0)


def _map(walls: WallIndex | None, max_depth_m: float) -> FacadeMasker:
    if walls is None:
        raise InputError("mask 'map' needs a map (OSM buildings); use 'none' or 'langsam' for a folder with no map")
    return MapMask(walls, max_depth_m)


def _sim(walls: WallIndex | None, max_depth_m: float) -> FacadeMasker:
    return SimMask()


def _none(walls: WallIndex | None, max_depth_m: float) -> FacadeMasker:
    return NoMask()


def _langsam(
    walls: WallIndex | None,
    max_depth_m: float,
    checkpoint: str | Path = "",
    model: Any = None,
    prompt: str = "building",
    detector: str | Path = "",
    segmenter: str | Path = "",
) -> FacadeMasker:
    """GroundingDINO + SAM from local model folders (`detector`, `segmenter`), else the user's model object."""
    if detector or segmenter or not (checkpoint or model):
        from spotter.vision.grounded_sam import GroundedSamMask

        return GroundedSamMask(detector, segmenter, prompt)
    return LangSamMask(checkpoint, model, prompt)


# each factory takes (walls, max_depth_m), then the backend's options
MASKS: Registry[FacadeMasker] = Registry("mask")
MASKS.add("map", _map)
MASKS.add("sim", _sim)
MASKS.add("none", _none)
MASKS.add("langsam", _langsam)


def get_masker(name: str, walls: WallIndex | None = None, max_depth_m: float = 80.0, **options: Any) -> FacadeMasker:
    """A facade-mask backend by name; `options` reach langsam (detector= and segmenter= model folders, or
    checkpoint= and model=; prompt=)."""
    return MASKS.get(name, walls, max_depth_m, **options)
