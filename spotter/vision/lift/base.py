"""Lifting contract: a view (crop + its keypoints) goes in, world points with confidences come out."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from spotter.imagery.base import Crop
from spotter.vision.features.base import Features


@dataclass
class LiftView:
    """One fetched crop and the local features extracted from it."""

    crop: Crop
    features: Features


@dataclass
class Lifted:
    """World points [N,3] (UTM metres, z = height above ground), confidence [N] in [0, 1], valid [N] bool."""

    xyz: np.ndarray
    conf: np.ndarray
    valid: np.ndarray

    @classmethod
    def empty(cls, n: int) -> Lifted:
        """n points, none valid."""
        return cls(np.full((n, 3), np.nan), np.zeros(n), np.zeros(n, dtype=bool))

    def __len__(self) -> int:
        return len(self.valid)


class Lifter(Protocol):
    """A 3D lifting backend."""

    name: str

    def lift(self, view: LiftView, neighbours: Sequence[LiftView]) -> Lifted:
        """3D points for every keypoint of `view`; `neighbours` are nearby posed views (used by multiview)."""
        ...


def sample_depth(depth: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Depth at keypoints by nearest pixel (bilinear would mix a facade with the sky behind its edge)."""
    h, w = depth.shape[:2]
    x = np.clip(np.round(uv[:, 0]).astype(int), 0, w - 1)
    y = np.clip(np.round(uv[:, 1]).astype(int), 0, h - 1)
    return depth[y, x].astype(np.float64)
