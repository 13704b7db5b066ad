"""The `models` extra's backends on tiny random transformers folders: langsam (GroundingDINO + SAM) and a metric
depth model for `depthmap`, loaded offline from `save_pretrained` folders, and reached from the configuration."""

from __future__ import annotations

import numpy as np
import pytest

from spotter.config import SpotterConfig
from spotter.errors import InputError
from spotter.imagery.base import Crop
from spotter.pipeline import config_mask_options
from spotter.vision.grounded_sam import GroundedSamMask, prompt_text
from spotter.vision.lift import get_lifter
from spotter.vision.lift.depth_model import TransformersDepth
from spotter.vision.masks import get_masker
from tests.checkpoints import depth_anything_folder, grounding_dino_folder, sam_folder
from tests.test_lift import E0, N0, K, make_crop

H, W = K.height, K.width


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    root = tmp_path_factory.mktemp("models")
    return {
        "detector": grounding_dino_folder(root / "gdino"),
        "segmenter": sam_folder(root / "sam"),
        "depth": depth_anything_folder(root / "depth"),
        "relative": depth_anything_folder(root / "relative", kind="relative"),
    }


def _crop(seed: int = 0) -> Crop:
    """A crop with a random image (the networks are random too: only shapes and types are checked)."""
    crop = make_crop((E0, N0, 2.5), 0.0)
    crop.image = np.random.default_rng(seed).integers(0, 255, crop.image.shape, dtype=np.uint8)
    return crop


def test_langsam_from_config_segments_the_prompts_boxes(folders):
    cfg = SpotterConfig().override(
        {
            "lift": {
                "mask": "langsam",
                "langsam_detector": str(folders["detector"]),
                "langsam_segmenter": str(folders["segmenter"]),
            }
        }
    )
    masker = get_masker("langsam", None, 80.0, **config_mask_options(cfg))
    assert isinstance(masker, GroundedSamMask) and masker.prompt == "building."
    crop = _crop()
    boxes = masker.boxes(crop.image)
    assert boxes.ndim == 2 and boxes.shape[1] == 4 and len(boxes) > 0  # random weights score boxes anyway
    mask = masker.mask(crop)
    assert mask.shape == (H, W) and mask.dtype == bool and mask.any()
    strict = GroundedSamMask(folders["detector"], folders["segmenter"], box_threshold=1.01)
    assert not strict.mask(crop).any()  # no box passes: nothing is facade


def test_langsam_errors(folders, tmp_path):
    with pytest.raises(InputError, match="^mask 'langsam' needs a local model folder in lift.langsam_detector: not"):
        get_masker(
            "langsam", None, 80.0, **config_mask_options(SpotterConfig().override({"lift": {"mask": "langsam"}}))
        )
    with pytest.raises(
        InputError,
        match="^mask 'langsam': .* is not a GroundingDinoForObjectDetection folder: its config.json holds a sam model$",
    ):
        GroundedSamMask(folders["segmenter"], folders["segmenter"])
    with pytest.raises(InputError, match="^mask 'langsam' needs a non-empty text prompt$"):
        prompt_text("  ")
    assert prompt_text("Building Facade") == "building facade."


def test_depthmap_from_a_metric_depth_model_folder(folders):
    cfg = SpotterConfig().override({"lift": {"depth": "depthmap", "depth_model": str(folders["depth"])}})
    lifter = get_lifter("depthmap", cfg)
    depth = TransformersDepth(folders["depth"])(_crop().image)
    assert depth.shape == (H, W) and depth.dtype == np.float32 and np.isfinite(depth).all() and (depth > 0).all()
    assert lifter.model is not None and lifter.folder is None


def test_depthmap_errors(folders, tmp_path):
    with pytest.raises(InputError, match="predicts relative depth; lifting needs a metric depth model$"):
        TransformersDepth(folders["relative"])
    with pytest.raises(InputError, match="^lift.depth_model: model folder not found: .*nowhere$"):
        TransformersDepth(tmp_path / "nowhere")
    both = {"depth": "depthmap", "depth_model": str(folders["depth"]), "depth_folder": str(tmp_path)}
    with pytest.raises(InputError, match="^lifting 'depthmap' takes one of lift.depth_model or lift.depth_folder"):
        get_lifter("depthmap", SpotterConfig().override({"lift": both}))
    folder_cfg = SpotterConfig().override({"lift": {"depth": "depthmap", "depth_folder": str(tmp_path)}})
    assert get_lifter("depthmap", folder_cfg).folder == tmp_path
