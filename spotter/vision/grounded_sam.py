"""The `langsam` facade mask from local model folders: GroundingDINO boxes for a text prompt, SAM masks in them.

LangSAM is GroundingDINO (open-vocabulary detection from a prompt such as "building") followed by SAM (a mask per
box). Both are transformers' model definitions, loaded from folders written by `save_pretrained` (model weights,
config, processor) with `local_files_only=True`: nothing is downloaded; weights that do not fit the folder's config
(missing, unexpected or mis-shaped keys, which transformers would re-initialise) are refused in one line naming them.
Needs the `models` extra (transformers).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from spotter.errors import InputError, NotBuiltError
from spotter.imagery.base import Crop
from spotter.vision.checkpoints import load_pretrained
from spotter.vision.features.runtime import cached_model


def _transformers() -> Any:
    try:
        import transformers
    except ImportError as exc:
        raise NotBuiltError("mask 'langsam' needs transformers: pip install -e \".[models]\"") from exc
    return transformers


def _load(kind: str, folder: str) -> tuple[Any, Any]:
    """(model, processor) of a GroundingDINO ('detector') or SAM ('segmenter') folder, in eval mode."""
    tf = _transformers()
    model_cls = tf.GroundingDinoForObjectDetection if kind == "detector" else tf.SamModel
    try:
        found = tf.AutoConfig.from_pretrained(folder, local_files_only=True).model_type
        if found != model_cls.config_class.model_type:
            raise ValueError(f"its config.json holds a {found} model")
        model, misfit = load_pretrained(model_cls, folder)
        processor = tf.AutoProcessor.from_pretrained(folder, local_files_only=True)
    except (OSError, ValueError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InputError(f"mask 'langsam': {folder} is not a {model_cls.__name__} folder: {first}") from exc
    if misfit:
        raise InputError(f"mask 'langsam': the weights in {folder} do not fit {model_cls.__name__}: {misfit}")
    return model.eval(), processor


def prompt_text(prompt: str) -> str:
    """GroundingDINO's text form of a prompt: lower case, ending in a period."""
    text = prompt.strip().lower()
    if not text:
        raise InputError("mask 'langsam' needs a non-empty text prompt")
    return text if text.endswith(".") else text + "."


class GroundedSamMask:
    """Union of SAM's masks of the boxes GroundingDINO finds for `prompt` (scores above the thresholds)."""

    name = "langsam"

    def __init__(
        self,
        detector: str | Path,
        segmenter: str | Path,
        prompt: str = "building",
        box_threshold: float = 0.3,
        text_threshold: float = 0.25,
    ) -> None:
        for what, folder in (("lift.langsam_detector", detector), ("lift.langsam_segmenter", segmenter)):
            if not folder or not Path(folder).is_dir():
                raise InputError(f"mask 'langsam' needs a local model folder in {what}: not found: {folder}")
        self.prompt = prompt_text(prompt)
        self.box_threshold = float(box_threshold)
        self.text_threshold = float(text_threshold)
        det, seg = str(Path(detector).resolve()), str(Path(segmenter).resolve())
        self._detector = cached_model(("grounding-dino", det), lambda: _load("detector", det))
        self._segmenter = cached_model(("sam", seg), lambda: _load("segmenter", seg))

    def boxes(self, image: np.ndarray) -> np.ndarray:
        """[B,4] x0,y0,x1,y1 pixel boxes of the prompt in an RGB uint8 image."""
        import torch

        model, processor = self._detector
        h, w = image.shape[:2]
        inputs = processor(images=image, text=self.prompt, return_tensors="pt")
        with torch.inference_mode():
            out = model(**inputs)
        found = processor.post_process_grounded_object_detection(
            out,
            inputs["input_ids"],
            threshold=self.box_threshold,
            text_threshold=self.text_threshold,
            target_sizes=[(h, w)],
        )[0]
        return found["boxes"].numpy().astype(np.float32).reshape(-1, 4)

    def mask(self, crop: Crop) -> np.ndarray:
        """HxW bool: pixels inside any of SAM's masks of the prompt's boxes (none found: an empty mask)."""
        import torch

        h, w = crop.image.shape[:2]
        boxes = self.boxes(crop.image)
        if len(boxes) == 0:
            return np.zeros((h, w), bool)
        model, processor = self._segmenter
        inputs = processor(images=crop.image, input_boxes=[boxes.tolist()], return_tensors="pt")
        with torch.inference_mode():
            out = model(**inputs, multimask_output=False)
        masks = processor.post_process_masks(out.pred_masks, inputs["original_sizes"], inputs["reshaped_input_sizes"])
        return masks[0].numpy().reshape(-1, h, w).any(axis=0)
