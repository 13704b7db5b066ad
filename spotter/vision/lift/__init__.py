"""3D lifting backends keyed by name: raycast (map walls), multiview (triangulation), depthmap, sim."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from spotter.config import SpotterConfig
from spotter.errors import InputError
from spotter.vision.features.base import Matcher
from spotter.vision.lift.base import Lifted, Lifter, LiftView
from spotter.vision.lift.depth_lifter import DepthMapLifter, SimDepthLifter
from spotter.vision.lift.multiview import MultiviewLifter
from spotter.vision.lift.raycast import WallIndex
from spotter.vision.lift.raycast_lifter import RaycastLifter

__all__ = ["LIFTERS", "Lifted", "Lifter", "LiftView", "WallIndex", "get_lifter"]


def _raycast(cfg: SpotterConfig, walls: WallIndex | None, matcher: Matcher | None, **_: Any) -> Lifter:
    if walls is None:
        raise InputError("lifting 'raycast' needs a map (OSM buildings); use 'multiview' for a folder with no map")
    return RaycastLifter(walls, cfg.lift.max_depth_m)


def _multiview(cfg: SpotterConfig, walls: WallIndex | None, matcher: Matcher | None, **_: Any) -> Lifter:
    if matcher is None:
        raise InputError("lifting 'multiview' needs a matcher")
    lc = cfg.lift
    return MultiviewLifter(matcher, lc.max_depth_m, lc.max_reproj_px, lc.min_parallax_deg, lc.multiview_max_deviation_m)


def _depthmap(cfg: SpotterConfig, walls: WallIndex | None, matcher: Matcher | None, **options: Any) -> Lifter:
    return DepthMapLifter(cfg.lift.max_depth_m, folder=options.get("folder"), model=options.get("model"))


def _sim(cfg: SpotterConfig, walls: WallIndex | None, matcher: Matcher | None, **_: Any) -> Lifter:
    return SimDepthLifter(cfg.lift.max_depth_m)


LIFTERS: dict[str, Callable[..., Lifter]] = {
    "raycast": _raycast,
    "multiview": _multiview,
    "depthmap": _depthmap,
    "sim": _sim,
}


def get_lifter(
    name: str, cfg: SpotterConfig, walls: WallIndex | None = None, matcher: Matcher | None = None, **options: Any
) -> Lifter:
    """A lifting backend by name; `options` reach backends that take extra inputs (depthmap: folder= or model=)."""
    if name not in LIFTERS:
        raise InputError(f"unknown lifting backend '{name}' (choose from {', '.join(sorted(LIFTERS))})")
    return LIFTERS[name](cfg, walls, matcher, **options)
