"""Where a localizer gets its tiles: a catalog folder or a bundle file, behind one small protocol."""

from __future__ import annotations

from typing import Any, Protocol

from spotter.tiles.schema import TileData


class TileSource(Protocol):
    """Read-only access to published tiles and the codebooks they were built with."""

    def tile_ids(self) -> list[str]:
        """Ids of every tile this source holds."""
        ...

    def tile_header(self, tile_id: str) -> dict[str, Any]:
        """The tile's attributes without loading its arrays."""
        ...

    def read_tile(self, tile_id: str) -> TileData:
        """Load one tile, verified (checksum / schema) before it is returned."""
        ...

    def codebook_bytes(self, codebook_id: str) -> bytes:
        """The stored global-descriptor codebook (.npz content) with that id."""
        ...
