"""Local-feature backends keyed by name: `get_extractor("xfeat")` (default), sift, aliked, disk, superpoint.

Each registry entry imports its backend lazily, so `sift` runs without torch and a device loads only what it uses.
"""

from __future__ import annotations

import importlib
import inspect
from typing import Any

from spotter.errors import InputError
from spotter.vision.features.base import Features, LocalFeatureExtractor, Matcher, Matches

# name -> (module, class) of the extractor, imported on first use
EXTRACTORS: dict[str, tuple[str, str]] = {
    "xfeat": ("spotter.vision.features.xfeat", "XFeatExtractor"),
    "sift": ("spotter.vision.features.sift", "SiftExtractor"),
    "aliked": ("spotter.vision.features.aliked", "AlikedExtractor"),
    "disk": ("spotter.vision.features.disk", "DiskExtractor"),
    "superpoint": ("spotter.vision.features.superpoint", "SuperPointExtractor"),
}


def build_registered(kind: str, registry: dict[str, tuple[str, str]], name: str, kwargs: dict[str, Any]) -> Any:
    """Instantiate `registry[name]` with `kwargs`; an unknown name or option is an InputError naming the choices."""
    if name not in registry:
        raise InputError(f"unknown {kind} backend '{name}' (choose from {', '.join(registry)})")
    module, attr = registry[name]
    cls = getattr(importlib.import_module(module), attr)
    accepted = inspect.signature(cls).parameters
    for key in kwargs:
        if key not in accepted:
            raise InputError(f"{kind} backend '{name}' takes no option '{key}' (it takes: {', '.join(accepted)})")
    return cls(**kwargs)


def get_extractor(name: str, **kwargs: Any) -> LocalFeatureExtractor:
    """The extractor registered as `name`, built with backend options `kwargs` (e.g. weights_path)."""
    return build_registered("local-feature", EXTRACTORS, name, kwargs)


def extractor_from_config(cfg: Any) -> LocalFeatureExtractor:
    """The extractor a FeatureConfig names; its `weights_path` is passed on only when set."""
    kwargs = {"weights_path": cfg.weights_path} if getattr(cfg, "weights_path", "") else {}
    return get_extractor(cfg.backend, **kwargs)


__all__ = [
    "EXTRACTORS",
    "Features",
    "LocalFeatureExtractor",
    "Matcher",
    "Matches",
    "build_registered",
    "extractor_from_config",
    "get_extractor",
]
