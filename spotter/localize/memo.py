"""A memo of the per-frame work that depends only on a frame's image and the database, for several runs over the
same frames.

The bench's GPS-σ variants of a sequence link the very same images: their features, candidate verifications and
pose solutions are the native run's, only the priors differ. Like hloc's feature and match files, one memo per
(sequence, database, settings) lets every variant reuse that work instead of repeating it; a run that uses one is
not timed (its frames cost what the first run paid).
"""

from __future__ import annotations

from collections.abc import Callable, Hashable
from typing import Any, TypeVar

T = TypeVar("T")


class FrameMemo:
    """Results keyed by (stage, frame id, what else the stage depends on); `hits` and `misses` count lookups."""

    def __init__(self) -> None:
        self._results: dict[Hashable, Any] = {}
        self.hits = 0
        self.misses = 0

    def get(self, key: Hashable, compute: Callable[[], T]) -> T:
        """The result stored under `key`, computed (and stored) on first use."""
        if key in self._results:
            self.hits += 1
            return self._results[key]
        self.misses += 1
        value = compute()
        self._results[key] = value
        return value

    def __len__(self) -> int:
        return len(self._results)
