"""Local-feature contract: keypoints + descriptors, extractors and matchers keyed by name."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass
class Features:
    """Keypoints [N,2] (x, y pixels), descriptors [N,D] float32 (L2-normalised), scores [N]."""

    keypoints: np.ndarray
    descriptors: np.ndarray
    scores: np.ndarray

    def __len__(self) -> int:
        return len(self.keypoints)

    def subset(self, idx: np.ndarray) -> Features:
        """The features at `idx` (indices or a boolean mask)."""
        return Features(self.keypoints[idx], self.descriptors[idx], self.scores[idx])


@dataclass
class Matches:
    """Index pairs into two Features and a confidence in [0, 1] per match."""

    idx0: np.ndarray
    idx1: np.ndarray
    confidence: np.ndarray

    def __len__(self) -> int:
        return len(self.idx0)


class LocalFeatureExtractor(Protocol):
    """A named detector+descriptor producing `dim`-D L2-normalised descriptors."""

    name: str
    dim: int

    def extract(self, image: np.ndarray, max_keypoints: int, mask: np.ndarray | None = None) -> Features:
        """Features of an HxWx3 uint8 RGB image, only inside `mask` (HxW bool) when given."""
        ...


class Matcher(Protocol):
    """A named matcher between two Features sets."""

    name: str

    def match(self, f0: Features, f1: Features, size0: tuple[int, int], size1: tuple[int, int]) -> Matches:
        """Match two feature sets; sizes are (width, height) of the images they came from."""
        ...
