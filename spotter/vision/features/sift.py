"""OpenCV SIFT with RootSIFT normalisation (128-D float32): the backend that needs no torch."""

from __future__ import annotations

import cv2
import numpy as np

from spotter.vision.features.base import Features
from spotter.vision.features.selection import check_inputs, select


def root_sift(desc: np.ndarray) -> np.ndarray:
    """RootSIFT (Arandjelovic & Zisserman 2012): L1-normalise, then element-wise sqrt; the result has unit L2 norm."""
    d = np.asarray(desc, dtype=np.float32)
    d = d / np.maximum(np.abs(d).sum(axis=1, keepdims=True), 1e-12)
    return np.sqrt(np.maximum(d, 0.0)).astype(np.float32)


class SiftExtractor:
    """cv2.SIFT detector+descriptor; with a mask, every detection inside it competes for the cap."""

    name = "sift"
    dim = 128

    def __init__(self, contrast_threshold: float = 0.04, edge_threshold: float = 10.0) -> None:
        self.contrast_threshold = float(contrast_threshold)
        self.edge_threshold = float(edge_threshold)

    def extract(self, image: np.ndarray, max_keypoints: int, mask: np.ndarray | None = None) -> Features:
        """RootSIFT features of an RGB uint8 image, at most `max_keypoints`, only inside `mask` when given."""
        check_inputs(image, max_keypoints, mask)
        # OpenCV applies nfeatures before the mask (a cap of 80 kept 22 points inside a quarter mask), so with a
        # mask detect everything and let select() rank the points inside it.
        sift = cv2.SIFT_create(
            nfeatures=0 if mask is not None else int(max_keypoints),
            contrastThreshold=self.contrast_threshold,
            edgeThreshold=self.edge_threshold,
        )
        gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        cv_mask = mask.astype(np.uint8) * 255 if mask is not None else None
        kps, desc = sift.detectAndCompute(gray, cv_mask)
        if desc is None or not kps:
            return select(np.zeros((0, 2)), np.zeros((0, self.dim)), np.zeros(0), self.dim, max_keypoints, mask)
        xy = np.array([k.pt for k in kps], dtype=np.float32)
        response = np.array([k.response for k in kps], dtype=np.float32)
        # OpenCV keeps ties at the nfeatures cut and the mask test is repeated on the rounded pixel, so select()
        # enforces both exactly.
        return select(xy, root_sift(desc), response, self.dim, max_keypoints, mask)
