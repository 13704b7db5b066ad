"""Local-feature backends keyed by name: `get_extractor("xfeat")` (default), sift, aliked, disk, superpoint.

Each registry entry imports its backend lazily, so `sift` runs without torch and a device loads only what it uses.
"""

from __future__ import annotations

from typing import Any

from spotter.errors import InputError
from spotter.registry import Registry
from spotter.vision.features.base import Features, LocalFeatureExtractor, Matcher, Matches

# each backend's class, imported on first use
EXTRACTORS: Registry[LocalFeatureExtractor] = Registry("local-feature")
EXTRACTORS.add("xfeat", "spotter.vision.features.xfeat:XFeatExtractor")
EXTRACTORS.add("sift", "spotter.vision.features.sift:SiftExtractor")
EXTRACTORS.add("aliked", "spotter.vision.features.aliked:AlikedExtractor")
EXTRACTORS.add("disk", "spotter.vision.features.disk:DiskExtractor")
EXTRACTORS.add("superpoint", "spotter.vision.features.superpoint:SuperPointExtractor")


def get_extractor(name: str, **kwargs: Any) -> LocalFeatureExtractor:
    """The extractor registered as `name`, built with backend options `kwargs` (e.g. weights_path)."""
    return EXTRACTORS.get(name, **kwargs)


# backends whose network can run in onnxruntime (the localizer's `feature_runtime`)
ONNX_BACKENDS = ("xfeat", "superpoint")


def extractor_from_config(cfg: Any, runtime: str = "torch") -> LocalFeatureExtractor:
    """The extractor a FeatureConfig names; its `weights_path` is passed on only when set.

    `runtime` ('torch', 'onnx' or 'auto') picks where the network runs for the backends that support onnx;
    'auto' leaves the others on their own runtime, an explicit 'onnx' for them is refused.
    """
    kwargs: dict[str, Any] = {"weights_path": cfg.weights_path} if getattr(cfg, "weights_path", "") else {}
    if cfg.backend in ONNX_BACKENDS:
        kwargs["runtime"] = runtime
    elif runtime == "onnx":
        raise InputError(f"feature runtime 'onnx' supports {', '.join(ONNX_BACKENDS)}, not '{cfg.backend}'")
    return get_extractor(cfg.backend, **kwargs)


__all__ = [
    "EXTRACTORS",
    "Features",
    "LocalFeatureExtractor",
    "Matcher",
    "Matches",
    "extractor_from_config",
    "get_extractor",
]
