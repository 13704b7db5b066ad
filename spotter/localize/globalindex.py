"""The database-wide retrieval index of a GPS-free cold start: every viewpoint's global descriptor, read once.

A kidnapped start or a lost track without a usable window ranks every viewpoint of the database. Streaming each
tile through the bounded tile cache on every such frame re-reads the whole database per frame; the index instead
keeps only the global descriptors (the database's 3D landmarks and local features stay on disk), built in one pass
over the tiles the first time it is needed: 2784 viewpoints of 256-D float32 are 2.9 MB.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from spotter.localize import retrieval
from spotter.localize.codebooks import QueryGlobal
from spotter.tiles.schema import TileData


@dataclass(frozen=True)
class GlobalIndex:
    """Row i is viewpoint `local[i]` of tile `tile_ids[tile[i]]`, described by codebook `codebook_ids[codebook[i]]`."""

    tile_ids: list[str]
    tile: np.ndarray  # [V] int index into tile_ids
    local: np.ndarray  # [V] int viewpoint index inside its tile
    global_desc: np.ndarray  # [V,D] float32, zero-padded to the widest codebook's dimension
    codebook: np.ndarray  # [V] int index into codebook_ids
    codebook_ids: list[str]

    def __len__(self) -> int:
        return len(self.tile)

    @classmethod
    def from_tiles(cls, tiles: Iterable[TileData]) -> GlobalIndex:
        """One pass over `tiles` (a generator is consumed once), keeping their global descriptors only."""
        ids, descs, books = [], [], []
        for t in tiles:
            ids.append(t.tile_id)
            descs.append(t.global_desc.astype(np.float32))
            books.append(str(t.attrs.get("codebook_id") or ""))
        n = [len(d) for d in descs]
        dim = max((d.shape[1] for d in descs), default=0)
        book_ids = sorted(set(books))
        return cls(
            ids,
            np.repeat(np.arange(len(ids)), n).astype(np.int64),
            np.concatenate([np.arange(k) for k in n]).astype(np.int64) if n else np.zeros(0, np.int64),
            np.concatenate([np.pad(d, ((0, 0), (0, dim - d.shape[1]))) for d in descs]) if descs else np.zeros((0, 0)),
            np.repeat([book_ids.index(b) for b in books], n).astype(np.int64),
            book_ids,
        )

    def top_k(self, query: QueryGlobal | np.ndarray, k: int) -> list[tuple[float, str, int]]:
        """The k best (cosine, tile id, viewpoint) over the whole database, each row scored with its own codebook and
        codebooks merged by rank (spotter.localize.retrieval)."""
        rows = np.arange(len(self))
        sim = retrieval.similarities(self, rows, query)
        order = retrieval.rank_order(sim, self.codebook)[:k]
        return [(float(sim[r]), self.tile_ids[self.tile[r]], int(self.local[r])) for r in order]
