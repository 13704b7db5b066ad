"""Input checks and keypoint selection shared by every extractor: mask filtering, score ranking, the cap."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from spotter.errors import InputError
from spotter.vision.features.base import Features, LocalFeatureExtractor


def check_inputs(image: np.ndarray, max_keypoints: int, mask: np.ndarray | None) -> None:
    """Raise InputError unless image is HxWx3 uint8, the cap is positive and the mask is HxW matching the image."""
    if not isinstance(image, np.ndarray) or image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        shape = getattr(image, "shape", None)
        dtype = getattr(image, "dtype", type(image).__name__)
        raise InputError(f"image must be an HxWx3 uint8 RGB array, got shape {shape} dtype {dtype}")
    if int(max_keypoints) < 1:
        raise InputError(f"max_keypoints must be at least 1, got {max_keypoints}")
    if mask is not None and (not isinstance(mask, np.ndarray) or mask.shape != image.shape[:2]):
        raise InputError(
            f"mask must be an HxW array matching the image {image.shape[:2]}, got {getattr(mask, 'shape', None)}"
        )


def inside_mask(keypoints: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Boolean [N]: the keypoint's nearest pixel lies inside `mask` (and inside the image)."""
    h, w = mask.shape
    col = np.rint(keypoints[:, 0]).astype(np.int64)
    row = np.rint(keypoints[:, 1]).astype(np.int64)
    ok = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    keep = np.zeros(len(keypoints), dtype=bool)
    keep[ok] = mask[row[ok], col[ok]].astype(bool)
    return keep


def l2_normalise(desc: np.ndarray) -> np.ndarray:
    """Rows scaled to unit length; an all-zero row stays zero instead of becoming NaN."""
    norm = np.linalg.norm(desc, axis=1, keepdims=True)
    return (desc / np.maximum(norm, 1e-12)).astype(np.float32)


def select(
    keypoints: np.ndarray,
    descriptors: np.ndarray,
    scores: np.ndarray,
    dim: int,
    max_keypoints: int,
    mask: np.ndarray | None = None,
) -> Features:
    """Keep the keypoints inside `mask`, then the `max_keypoints` best by score, best first, as float32 Features."""
    kp = np.asarray(keypoints, dtype=np.float32).reshape(-1, 2)
    desc = np.asarray(descriptors, dtype=np.float32).reshape(len(kp), dim)
    sc = np.asarray(scores, dtype=np.float32).reshape(-1)
    if mask is not None:
        keep = inside_mask(kp, mask)
        kp, desc, sc = kp[keep], desc[keep], sc[keep]
    order = np.argsort(-sc, kind="stable")[: int(max_keypoints)]
    return Features(kp[order], l2_normalise(desc[order]), sc[order])


def extract_sets(
    extractor: LocalFeatureExtractor, image: np.ndarray, choose: Callable[[np.ndarray], Sequence[np.ndarray]]
) -> list[Features]:
    """Subsets of an image's every detection, best first: `choose(keypoints)` gives the index arrays and each becomes
    the Features at those indices. An extractor with its own `extract_sets` (xfeat) describes only the detections
    chosen; the others describe every one (`extract` with no cap and an all-true mask) and subset."""
    own = getattr(extractor, "extract_sets", None)
    if own is not None:
        return own(image, choose)
    full = extractor.extract(image, image.shape[0] * image.shape[1], np.ones(image.shape[:2], dtype=bool))
    return [full.subset(idx) for idx in choose(full.keypoints)]
