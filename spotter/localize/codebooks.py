"""Each tile ranked with its own region's VLAD codebook: the query described once per codebook a frame needs.

A catalog of several regions holds one codebook per region (trained on that region's crops), and a tile's viewpoint
descriptors are comparable only with a query described by the same codebook. So the query's global descriptor is a
`QueryGlobal`: computed on first request per codebook id, at most once per frame, for the codebooks of the
candidate tiles only (spotter.localize.retrieval asks for them).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from spotter.errors import InputError
from spotter.vision.features.base import Features

if TYPE_CHECKING:
    from spotter.localize.tilestore import TileStore


@dataclass
class QueryGlobal:
    """One frame's global descriptor per codebook id, each computed by `compute` on its first request.

    `only` is the database's single codebook id when it has exactly one (None otherwise): then the object also
    reads as that one plain vector (np.asarray), for callers that store a frame's descriptor.
    """

    compute: Callable[[str], np.ndarray]
    only: Callable[[], str | None]
    vectors: dict[str, np.ndarray] = field(default_factory=dict)

    def vector(self, codebook_id: str) -> np.ndarray:
        """The query described with codebook `codebook_id` ([dim] float32, unit L2 norm or zero)."""
        v = self.vectors.get(codebook_id)
        if v is None:
            v = self.vectors[codebook_id] = np.asarray(self.compute(codebook_id), np.float32)
        return v

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        cid = self.only()
        if cid is None:
            raise InputError("the database's tiles record several codebooks: a frame has one descriptor per codebook")
        return np.asarray(self.vector(cid), dtype)


class PerTileVlad:
    """The `vlad` global descriptor over a database of one or more regions: every codebook its tiles record, loaded
    by the tile store (lazily, cached by id); `described` counts the query descriptors computed per codebook."""

    name = "vlad"

    def __init__(self, store: TileStore) -> None:
        self.store = store
        self.described: Counter[str] = Counter()

    @property
    def id(self) -> str:
        """No single codebook: each tile's own one is used (see TileStore.codebook)."""
        return ""

    def describe(self, image: np.ndarray, features: Features) -> QueryGlobal:
        """The frame's lazy per-codebook descriptor (the image itself is not read: VLAD aggregates `features`)."""

        def compute(codebook_id: str) -> np.ndarray:
            self.described[codebook_id] += 1
            return self.store.codebook(codebook_id).describe(features.descriptors)

        return QueryGlobal(compute, self.store.single_codebook)
