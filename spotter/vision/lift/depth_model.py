"""A metric monocular depth model from a local transformers folder (e.g. Depth Anything metric) for `depthmap`.

The stand-in for the paper's MapAnything: `model(rgb) -> HxW metres`, loaded with `local_files_only=True` from a
folder written by `save_pretrained` (weights, config, image processor). Relative-depth models are refused, since
lifting needs metres, and so are weights that do not fit the model the folder's config names (missing, unexpected or
mis-shaped keys, which transformers would re-initialise), in one line naming them. Needs the `models` extra
(transformers).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from spotter.errors import InputError, NotBuiltError
from spotter.vision.checkpoints import load_pretrained
from spotter.vision.features.runtime import cached_model


def _load(folder: str) -> tuple[Any, Any]:
    try:
        import transformers as tf
    except ImportError as exc:
        raise NotBuiltError('lift.depth_model needs transformers: pip install -e ".[models]"') from exc
    try:
        model, misfit = load_pretrained(tf.AutoModelForDepthEstimation, folder)
        processor = tf.AutoImageProcessor.from_pretrained(folder, local_files_only=True)
    except (OSError, ValueError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InputError(f"lift.depth_model {folder} is not a depth-estimation model folder: {first}") from exc
    if misfit:
        raise InputError(f"lift.depth_model: the weights in {folder} do not fit {type(model).__name__}: {misfit}")
    kind = getattr(model.config, "depth_estimation_type", "metric")
    if kind != "metric":
        raise InputError(f"lift.depth_model {folder} predicts {kind} depth; lifting needs a metric depth model")
    return model.eval(), processor


class TransformersDepth:
    """Callable depth model: RGB uint8 HxWx3 -> float32 HxW metres at the image's own size."""

    def __init__(self, folder: str | Path) -> None:
        if not folder or not Path(folder).is_dir():
            raise InputError(f"lift.depth_model: model folder not found: {folder}")
        key = str(Path(folder).resolve())
        self._model, self._processor = cached_model(("depth-model", key), lambda: _load(key))

    def __call__(self, image: np.ndarray) -> np.ndarray:
        import torch

        h, w = image.shape[:2]
        inputs = self._processor(images=image, return_tensors="pt")
        with torch.inference_mode():
            out = self._model(**inputs)
        depth = self._processor.post_process_depth_estimation(out, target_sizes=[(h, w)])[0]["predicted_depth"]
        return depth.numpy().astype(np.float32)
