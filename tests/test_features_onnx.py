"""XFeat and SuperPoint in onnxruntime give PyTorch's keypoints, scores and descriptors; the runtime setting is
checked."""

from __future__ import annotations

import re

import cv2
import numpy as np
import pytest
from checkpoints import superpoint_checkpoint
from scipy.spatial import cKDTree

from spotter.config import FeatureConfig
from spotter.errors import InputError
from spotter.vision.features import extractor_from_config
from spotter.vision.features.onnxnet import build_runtime, onnx_available, resolve_runtime

pytest.importorskip("kornia")
needs_onnx = pytest.mark.skipif(not onnx_available(), reason="onnxruntime and onnx are not installed")


def _image(h: int, w: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.integers(0, 255, (h, w, 3), dtype=np.uint8), (5, 5), 0)
    cv2.rectangle(img, (w // 4, h // 4), (w // 2, h // 2), (250, 250, 250), -1)
    return img


def _torch_and_onnx(cfg: FeatureConfig, img: np.ndarray, max_keypoints: int, mask: bool) -> None:
    """Both runtimes' features of `img` (with a mask over its left half when `mask`) are the same: keypoints,
    scores within 1e-4 and descriptors within 1e-3."""
    m = np.zeros(img.shape[:2], bool)
    m[:, : img.shape[1] // 2] = True
    ref = extractor_from_config(cfg, runtime="torch").extract(img, max_keypoints, m if mask else None)
    onnx = extractor_from_config(cfg, runtime="onnx")
    assert onnx.runtime == "onnx"
    out = onnx.extract(img, max_keypoints, m if mask else None)
    assert len(ref) > 100 and abs(len(out) - len(ref)) <= 2
    dist, idx = cKDTree(ref.keypoints).query(out.keypoints)
    same = dist < 1e-3
    # ties in the score ranking may swap a keypoint or two at the cap; everything else is the same point
    assert same.mean() >= 0.99
    assert np.abs(out.scores[same] - ref.scores[idx[same]]).max() < 1e-4
    assert np.abs(out.descriptors[same] - ref.descriptors[idx[same]]).max() < 1e-3


@needs_onnx
@pytest.mark.parametrize("max_keypoints, mask", [(512, False), (1024, True)])
def test_onnx_xfeat_matches_torch_keypoints_scores_and_descriptors(tmp_path, monkeypatch, max_keypoints, mask):
    monkeypatch.setenv("SPOTTER_CACHE_DIR", str(tmp_path))
    _torch_and_onnx(FeatureConfig(), _image(200, 328), max_keypoints, mask)


@needs_onnx
@pytest.mark.parametrize("max_keypoints, mask", [(512, False), (1024, True)])
def test_onnx_superpoint_matches_torch_keypoints_scores_and_descriptors(tmp_path, monkeypatch, max_keypoints, mask):
    monkeypatch.setenv("SPOTTER_CACHE_DIR", str(tmp_path))
    cfg = FeatureConfig(backend="superpoint", weights_path=str(superpoint_checkpoint(tmp_path / "sp.pth", seed=3)))
    _torch_and_onnx(cfg, _image(203, 330), max_keypoints, mask)  # not whole 8-px cells: padded to 208 x 336
    (cached,) = (tmp_path / "onnx").glob("superpoint-*.onnx")
    assert re.fullmatch(r"superpoint-[0-9a-f]{16}-1x1x208x336\.onnx", cached.name), cached.name


@needs_onnx
def test_the_exported_network_is_cached_per_weights_and_input_shape(tmp_path, monkeypatch):
    monkeypatch.setenv("SPOTTER_CACHE_DIR", str(tmp_path))
    extractor = extractor_from_config(FeatureConfig(), runtime="onnx")
    extractor.extract(_image(130, 250), 256)  # kornia resizes to multiples of 32, rounding down: 128 x 224
    (cached,) = (tmp_path / "onnx").glob("*.onnx")
    assert re.fullmatch(r"xfeat-[0-9a-f]{16}-1x3x128x224\.onnx", cached.name), cached.name
    before = cached.stat().st_mtime_ns
    extractor.extract(_image(130, 250, seed=1), 256)
    assert cached.stat().st_mtime_ns == before and len(list((tmp_path / "onnx").glob("*.onnx"))) == 1


def test_feature_runtime_names_are_checked():
    with pytest.raises(InputError, match="^feature runtime must be one of auto, onnx, torch, got 'tensorrt'$"):
        resolve_runtime("tensorrt")
    expected = "^feature runtime 'onnx' supports xfeat, superpoint, not 'sift'$"
    with pytest.raises(InputError, match=expected):
        extractor_from_config(FeatureConfig(backend="sift"), runtime="onnx")
    assert type(extractor_from_config(FeatureConfig(backend="sift"), runtime="auto")).__name__ == "SiftExtractor"


def test_auto_takes_onnx_exactly_when_it_is_installed():
    assert resolve_runtime("auto") == ("onnx" if onnx_available() else "torch")
    assert resolve_runtime("torch") == "torch"


def test_a_build_runs_onnx_on_one_thread_and_torch_on_more(monkeypatch):
    monkeypatch.setenv("SPOTTER_TORCH_THREADS", "1")
    assert build_runtime() == "auto"
    assert extractor_from_config(FeatureConfig(), runtime=build_runtime()).runtime == (
        "onnx" if onnx_available() else "torch"
    )
    monkeypatch.setenv("SPOTTER_TORCH_THREADS", "2")
    assert build_runtime() == "torch"
