"""The build's fast extraction paths give bitwise what they replace: OpenCV NMS, and describing chosen detections."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from kornia.feature import XFeat
from synthetic import textured

from spotter.config import SpotterConfig
from spotter.pipeline import extract_view
from spotter.vision.features import get_extractor
from spotter.vision.features.base import Features
from spotter.vision.features.runtime import image_tensor
from spotter.vision.features.selection import extract_sets
from spotter.vision.features.xfeat import nms_positions


def kornia_nms(heatmap: np.ndarray, threshold: float) -> np.ndarray:
    """kornia's own XFeat NMS (nms2d, 24 comparisons) as [N, 2] (x, y)."""
    return XFeat._nms(torch.from_numpy(heatmap)[None, None], threshold=threshold, kernel_size=5)[0].numpy()


def test_nms_positions_on_a_hand_built_map():
    heat = np.zeros((12, 14), np.float32)
    heat[5, 6] = 0.9  # a lone peak: kept
    heat[5, 8] = 0.5  # 2 columns away: a maximum of all but the 0.9 in its window, dropped
    heat[9, 3], heat[9, 4] = 0.7, 0.7  # a plateau of two: neither is strictly above the other, both dropped
    heat[1, 10] = 0.95  # within 2 pixels of the border: never a maximum
    heat[9, 11] = 0.04  # a strict maximum below the threshold: dropped
    np.testing.assert_array_equal(nms_positions(heat, 0.05), [[6, 5]])
    np.testing.assert_array_equal(kornia_nms(heat, 0.05), [[6, 5]])


@pytest.mark.parametrize("levels", [0, 5, 20])
def test_nms_positions_equal_kornias_on_random_maps_with_ties(levels):
    rng = np.random.default_rng(levels)
    for _ in range(5):
        heat = rng.random((64, 96)).astype(np.float32) ** 4
        if levels:  # few distinct values: many ties in every window
            heat = (np.floor(heat * levels) / levels).astype(np.float32)
        ours = nms_positions(heat, 0.05)
        assert len(ours) > 10
        np.testing.assert_array_equal(ours, kornia_nms(heat, 0.05))


def test_xfeat_detect_and_compute_is_kornias_bitwise():
    ex = get_extractor("xfeat")
    plain = XFeat(detection_threshold=ex.detection_threshold)
    plain.net.load_state_dict(ex._model.net.state_dict())
    plain.eval()
    for image in (textured(), textured(1)[:224]):  # 240 x 320 is resized to 224 x 320; 224 x 320 is not
        x = image_tensor(image)
        ours, theirs = ex._model.detectAndCompute(x, top_k=4096)[0], plain.detectAndCompute(x, top_k=4096)[0]
        assert len(ours["keypoints"]) > 500
        for key in ("keypoints", "scores", "descriptors"):
            assert torch.equal(ours[key], theirs[key]), key


def test_xfeat_extract_sets_are_subsets_of_extracting_everything_bitwise():
    ex = get_extractor("xfeat")
    for image in (textured(), textured(1)[:224]):
        h, w = image.shape[:2]
        full = ex.extract(image, h * w, np.ones((h, w), bool))
        chosen = [np.arange(50), np.array([3, 7, 7, 400, 2]), np.zeros(0, np.int64), np.arange(len(full))[::-9]]
        seen: list[int] = []

        def choose(keypoints: np.ndarray, chosen=chosen, seen=seen) -> list[np.ndarray]:
            seen.append(len(keypoints))
            return chosen

        sets = ex.extract_sets(image, choose)
        assert seen == [len(full)] and len(full) > 500
        for idx, got in zip(chosen, sets, strict=True):
            want = full.subset(idx)
            for key in ("keypoints", "descriptors", "scores"):
                a, b = getattr(want, key), getattr(got, key)
                assert a.dtype == b.dtype == np.float32 and a.shape == b.shape and a.tobytes() == b.tobytes(), key


class _Listed:
    """A hand-built extractor: six keypoints best first, descriptors one-hot by rank; no extract_sets of its own."""

    name, dim = "listed", 6

    def extract(self, image: np.ndarray, max_keypoints: int, mask: np.ndarray | None = None) -> Features:
        assert max_keypoints == image.shape[0] * image.shape[1] and mask is not None and mask.all()
        kp = np.array([[1, 1], [8, 1], [2, 6], [9, 9], [1, 8], [6, 3]], np.float32)
        return Features(kp, np.eye(6, dtype=np.float32), np.linspace(1.0, 0.5, 6, dtype=np.float32))


def test_extract_view_takes_the_cap_inside_the_mask_and_the_query_budget_everywhere():
    cfg = SpotterConfig().override({"features": {"db_max_keypoints": 2, "query_max_keypoints": 3}})
    image = np.zeros((10, 10, 3), np.uint8)
    mask = np.zeros((10, 10), bool)
    mask[:, 5:] = True  # the right half: ranks 1, 3 and 5 lie there
    feats, describe = extract_view(_Listed(), image, mask, cfg)
    np.testing.assert_array_equal(feats.descriptors.argmax(1), [1, 3])  # the two best inside the mask
    np.testing.assert_array_equal(describe.descriptors.argmax(1), [0, 1, 2])  # the three best anywhere
    feats, _ = extract_view(_Listed(), image, None, cfg)
    np.testing.assert_array_equal(feats.descriptors.argmax(1), [0, 1])
    sets = extract_sets(_Listed(), image, lambda kp: [np.array([5, 0])])
    np.testing.assert_array_equal(sets[0].keypoints, [[6, 3], [1, 1]])


def test_extract_view_with_xfeat_equals_the_generic_path_bitwise():
    ex = get_extractor("xfeat")

    class Generic:  # xfeat without its extract_sets: extract_view describes every detection, then subsets
        name, dim = ex.name, ex.dim
        extract = staticmethod(ex.extract)

    cfg = SpotterConfig().override({"features": {"db_max_keypoints": 300, "query_max_keypoints": 200}})
    image = textured(2)
    mask = np.zeros(image.shape[:2], bool)
    mask[30:200, 100:300] = True
    for m in (mask, None):
        fast, slow = extract_view(ex, image, m, cfg), extract_view(Generic(), image, m, cfg)
        for a, b in zip(fast, slow, strict=True):
            assert len(a) == len(b) > 150
            for key in ("keypoints", "descriptors", "scores"):
                assert getattr(a, key).tobytes() == getattr(b, key).tobytes(), key
