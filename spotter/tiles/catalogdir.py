"""Device-side reader of a catalog folder: published tiles verified against the catalog's sha256.

Reads `catalog.parquet` with pyarrow (imported lazily: only this reader needs it) and the tiles under
`tiles/`; no Prefect, Dask, osmnx or geopandas.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from spotter.errors import InputError
from spotter.geo import TileKey
from spotter.tiles.schema import TileData


class CatalogDirSource:
    """TileSource over a catalog folder (DIR/catalog.json, catalog.parquet, tiles/, codebooks/)."""

    def __init__(self, path: str | Path) -> None:
        self.root = Path(path)
        if not (self.root / "catalog.json").is_file():
            raise InputError(f"catalog folder not found (no catalog.json): {self.root}")
        self.info = json.loads((self.root / "catalog.json").read_text())
        self._records = self._load_records()

    def _load_records(self) -> dict[str, dict[str, Any]]:
        parquet = self.root / "catalog.parquet"
        if not parquet.is_file():
            return {}
        import pyarrow.parquet as pq

        cols = ["tile_id", "sha256", "bytes", "schema_version", "codebook_id", "version"]
        rows = pq.read_table(parquet, columns=cols).to_pylist()
        return {r["tile_id"]: r for r in rows}

    @property
    def version(self) -> int:
        """The catalog version this reader opened."""
        return int(self.info["version"])

    def tile_ids(self) -> list[str]:
        """Ids of the published tiles."""
        return sorted(self._records)

    def _tile_path(self, tile_id: str) -> Path:
        if tile_id not in self._records:
            raise InputError(f"tile {tile_id} is not in the catalog {self.root}")
        path = self.root / "tiles" / f"{TileKey.parse(tile_id).id}.zarr.zip"
        if not path.is_file():
            raise InputError(f"tile {tile_id}: file missing in {self.root / 'tiles'}")
        return path

    def _tile_bytes(self, tile_id: str) -> bytes:
        rec = self._records.get(tile_id)
        data = self._tile_path(tile_id).read_bytes()
        if len(data) != rec["bytes"] or hashlib.sha256(data).hexdigest() != rec["sha256"]:
            raise InputError(f"tile {tile_id}: checksum mismatch with the catalog")
        return data

    def tile_header(self, tile_id: str) -> dict[str, Any]:
        """The tile's attributes, from the file's root metadata only."""
        from spotter.tiles.store import read_tile_header

        return read_tile_header(self._tile_path(tile_id))

    def read_tile(self, tile_id: str) -> TileData:
        """Load one tile after checking its bytes against the catalog's sha256."""
        from spotter.tiles.store import read_tile

        return read_tile(self._tile_bytes(tile_id))

    def codebook_bytes(self, codebook_id: str) -> bytes:
        """The .npz content of a codebook in codebooks/."""
        if not codebook_id or not all(c.isalnum() or c in "-_." for c in codebook_id) or ".." in codebook_id:
            raise InputError(f"not a codebook id: '{codebook_id}'")
        path = self.root / "codebooks" / f"{codebook_id}.npz"
        if not path.is_file():
            raise InputError(f"codebook {codebook_id} is not in the catalog {self.root}")
        return path.read_bytes()
