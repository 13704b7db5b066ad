"""3D lifting backends keyed by name: raycast (map walls), multiview (triangulation), depthmap, sim."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from spotter.config import SpotterConfig
from spotter.errors import InputError
from spotter.registry import Registry
from spotter.vision.features.base import Matcher
from spotter.vision.lift.base import Lifted, Lifter, LiftView
from spotter.vision.lift.depth_lifter import DepthMapLifter, DepthModel, SimDepthLifter
from spotter.vision.lift.multiview import MultiviewLifter
from spotter.vision.lift.raycast import WallIndex
from spotter.vision.lift.raycast_lifter import RaycastLifter

__all__ = ["LIFTERS", "Lifted", "Lifter", "LiftView", "WallIndex", "get_lifter"]


def _raycast(cfg: SpotterConfig, walls: WallIndex | None, matcher: Matcher | None) -> Lifter:
    if walls is None:
        raise InputError("lifting 'raycast' needs a map (OSM buildings); use 'multiview' for a folder with no map")
    return RaycastLifter(walls, cfg.lift.max_depth_m)


def _multiview(cfg: SpotterConfig, walls: WallIndex | None, matcher: Matcher | None) -> Lifter:
    if matcher is None:
        raise InputError("lifting 'multiview' needs a matcher")
    lc = cfg.lift
    return MultiviewLifter(matcher, lc.max_depth_m, lc.max_reproj_px, lc.min_parallax_deg, lc.multiview_max_deviation_m)


def _depthmap(
    cfg: SpotterConfig,
    walls: WallIndex | None,
    matcher: Matcher | None,
    folder: str | Path | None = None,
    model: DepthModel | None = None,
) -> Lifter:
    """Depth from `folder`/`model` when given, else from the config (lift.depth_folder or lift.depth_model)."""
    if folder is None and model is None:
        if cfg.lift.depth_model and cfg.lift.depth_folder:
            raise InputError("lifting 'depthmap' takes one of lift.depth_model or lift.depth_folder, not both")
        if cfg.lift.depth_model:
            from spotter.vision.lift.depth_model import TransformersDepth

            model = TransformersDepth(cfg.lift.depth_model)
        elif cfg.lift.depth_folder:
            folder = cfg.lift.depth_folder
    return DepthMapLifter(cfg.lift.max_depth_m, folder=folder, model=model)


def _sim(cfg: SpotterConfig, walls: WallIndex | None, matcher: Matcher | None) -> Lifter:
    return SimDepthLifter(cfg.lift.max_depth_m)


# each factory takes (cfg, walls, matcher), then the backend's options
LIFTERS: Registry[Lifter] = Registry("lifting")
LIFTERS.add("raycast", _raycast)
LIFTERS.add("multiview", _multiview)
LIFTERS.add("depthmap", _depthmap)
LIFTERS.add("sim", _sim)


def get_lifter(
    name: str, cfg: SpotterConfig, walls: WallIndex | None = None, matcher: Matcher | None = None, **options: Any
) -> Lifter:
    """A lifting backend by name; `options` reach backends that take extra inputs (depthmap: folder= or model=,
    else the config's lift.depth_folder / lift.depth_model)."""
    return LIFTERS.get(name, cfg, walls, matcher, **options)
