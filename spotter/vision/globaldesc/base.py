"""Global-descriptor contract: one L2-normalised vector per image, for retrieval by cosine similarity."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from spotter.vision.features.base import Features


class GlobalDescriptor(Protocol):
    """`id` names the exact model (codebook or weights) so tiles built with another one can be told apart."""

    name: str
    dim: int
    id: str

    def describe(self, image: np.ndarray, features: Features) -> np.ndarray:
        """[dim] float32 of unit L2 norm (zero when the image gives nothing) for an HxWx3 uint8 image."""
        ...
