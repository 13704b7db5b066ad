"""Synthetic test images shared by the feature, matching and global-descriptor tests."""

from __future__ import annotations

import cv2
import numpy as np

H, W = 240, 320


def textured(seed: int = 0) -> np.ndarray:
    """320x240 multi-scale noise with random rectangles, discs and lines."""
    rng = np.random.default_rng(seed)
    img = np.zeros((H, W, 3), np.float32)
    for cell, weight in ((16, 0.5), (4, 0.35), (1, 0.15)):
        layer = rng.random((H // cell + 1, W // cell + 1, 3)).astype(np.float32)
        img += weight * cv2.resize(layer, (W, H), interpolation=cv2.INTER_LINEAR)
    img = (img * 255).clip(0, 255).astype(np.uint8)
    for _ in range(60):
        x, y = int(rng.integers(0, W)), int(rng.integers(0, H))
        colour = tuple(int(v) for v in rng.integers(0, 256, 3))
        shape = rng.integers(0, 3)
        if shape == 0:
            cv2.rectangle(img, (x, y), (x + int(rng.integers(6, 40)), y + int(rng.integers(6, 40))), colour, -1)
        elif shape == 1:
            cv2.circle(img, (x, y), int(rng.integers(3, 20)), colour, -1)
        else:
            cv2.line(img, (x, y), (int(rng.integers(0, W)), int(rng.integers(0, H))), colour, 2)
    return img
