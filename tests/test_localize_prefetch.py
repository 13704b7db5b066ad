"""Prefetching the next frame's features (`localizer.prefetch_features`): the same features, extracted one frame
ahead in a background thread while the engine matches the current frame."""

from __future__ import annotations

import threading
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from synthetic import W, textured

from spotter.config import SpotterConfig
from spotter.localize import run
from spotter.localize.engine import FrameInput
from spotter.localize.run import PrefetchingExtractor
from spotter.vision.features import get_extractor
from spotter.vision.features.base import Features


class _Recording:
    """An extractor that records which thread extracted which image; features encode the image's first pixel."""

    name, dim = "fake", 4

    def __init__(self, fail_on: int | None = None) -> None:
        self.calls: list[tuple[int, str]] = []
        self.fail_on = fail_on

    def extract(self, image, max_keypoints, mask=None):
        value = int(image[0, 0, 0])
        self.calls.append((value, threading.current_thread().name))
        if value == self.fail_on:
            raise ValueError(f"cannot extract image {value}")
        n = max_keypoints
        return Features(np.full((n, 2), value, np.float32), np.full((n, 4), value, np.float32), np.ones(n, np.float32))


def _image(value: int) -> np.ndarray:
    img = np.zeros((8, 8, 3), np.uint8)
    img[0, 0, 0], img[1, 1, 1] = value, 255  # never flat
    return img


def test_the_queued_image_is_extracted_in_the_background_and_handed_over():
    inner = _Recording()
    ex = PrefetchingExtractor(inner)
    images = [_image(v) for v in (10, 20, 30)]
    ex.queue(images[1], 5)
    first = ex.extract(images[0], 5)  # not queued: extracted here, then the thread starts on image 20
    second = ex.extract(images[1], 5)  # the thread's result
    ex.queue(images[2], 5)
    third = ex.extract(_image(30), 5)  # an equal image but another object: extracted here
    ex.close()
    assert [int(f.keypoints[0, 0]) for f in (first, second, third)] == [10, 20, 30] and ex.prefetched == 1
    assert inner.calls[0] == (10, threading.current_thread().name)
    assert inner.calls[1][0] == 20 and inner.calls[1][1].startswith("spotter-prefetch")
    # image 30's object was queued after the handover, submitted after `third` returned (never used), and the
    # call for the other object ran here
    assert (30, threading.current_thread().name) in inner.calls


def test_blank_images_are_not_queued_and_a_background_error_reaches_the_caller():
    inner = _Recording(fail_on=20)
    ex = PrefetchingExtractor(inner)
    ex.queue(np.zeros((8, 8, 3), np.uint8), 5)  # flat: the engine does not extract it
    ex.extract(_image(10), 5)
    assert ex._pending is None
    ex.queue(_image(20), 5)
    image = ex._queued[0]
    ex.extract(_image(11), 5)
    with pytest.raises(ValueError, match="^cannot extract image 20$"):
        ex.extract(image, 5)
    ex.close()


def test_prefetched_xfeat_features_equal_those_extracted_inline():
    inner = get_extractor("xfeat")
    ex = PrefetchingExtractor(inner)
    images = [textured(seed) for seed in range(4)]
    got = []
    for k, img in enumerate(images):
        if k + 1 < len(images):
            ex.queue(images[k + 1], 512)
        got.append(ex.extract(img, 512))
    ex.close()
    assert ex.prefetched == 3
    for img, f in zip(images, got, strict=True):
        want = inner.extract(img, 512)
        assert np.array_equal(f.keypoints, want.keypoints) and np.array_equal(f.descriptors, want.descriptors)
        assert np.array_equal(f.scores, want.scores)


class _Engine:
    """What localize_sequence needs of a Localizer: the engine's own `extractor.extract(image, k)` call per frame."""

    def __init__(self, extractor) -> None:
        self.extractor, self.max_keypoints = extractor, 7
        self.K = SimpleNamespace(width=W, height=240)
        self.seen: list[int] = []

    def process(self, fin: FrameInput):
        self.seen.append(int(self.extractor.extract(fin.image, self.max_keypoints).keypoints[0, 0]))
        return SimpleNamespace(frame=fin.frame)


@pytest.mark.parametrize("prefetch", [True, False])
def test_localize_sequence_prefetches_every_frame_after_the_first_and_restores_the_extractor(monkeypatch, prefetch):
    inner = _Recording()
    engine = _Engine(inner)
    frames = [FrameInput(str(k), 0.2 * k, _image(10 + k)) for k in range(6)]
    monkeypatch.setattr(run, "read_sequence", lambda path: SimpleNamespace(has_gps=True))
    monkeypatch.setattr(run.TileStore, "open", staticmethod(lambda *a: SimpleNamespace(epsg=32631)))
    monkeypatch.setattr(run, "build_localizer", lambda *a: engine)
    monkeypatch.setattr(run, "frame_inputs", lambda *a: iter(frames))
    cfg = SpotterConfig().override({"localizer": {"prefetch_features": prefetch}})
    results, epsg = run.localize_sequence("db", "seq", "gps", cfg)
    assert [r.frame for r in results] == [f.frame for f in frames] and epsg == 32631
    assert engine.seen == [10 + k for k in range(6)] and engine.extractor is inner
    background = [v for v, name in inner.calls if name.startswith("spotter-prefetch")]
    assert background == ([11, 12, 13, 14, 15] if prefetch else [])
    assert len(inner.calls) == 6


def test_real_frames_keep_their_features_through_the_prefetcher(tmp_path):
    """cv2-decoded frames as frame_inputs yields them, through the wrapper: bitwise the inline features."""
    inner = get_extractor("xfeat")
    paths = []
    for seed in range(3):
        paths.append(tmp_path / f"{seed}.png")
        cv2.imwrite(str(paths[-1]), textured(seed))
    images = [cv2.imread(str(p)) for p in paths]
    ex = PrefetchingExtractor(inner)
    out = []
    for k, img in enumerate(images):
        if k + 1 < len(images):
            ex.queue(images[k + 1], 256)
        out.append(ex.extract(img, 256))
    ex.close()
    assert all(
        np.array_equal(f.descriptors, inner.extract(img, 256).descriptors) for f, img in zip(out, images, strict=True)
    )
