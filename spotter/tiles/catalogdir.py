"""Device-side reader of a catalog (layout in `spotter.tiles.layout`): tiles verified against their sha256.

Reads the tile records from `records.json` (plain JSON, written by every publish) and the content-addressed
tiles under `tiles/`, from a folder or (with the `objstore` extra) an s3://, gs:// or file:// URL; no pyarrow,
Prefect, Dask, osmnx or geopandas.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from spotter.errors import InputError
from spotter.fileio import sha256_bytes
from spotter.tiles.layout import (
    CATALOG_PARQUET,
    RECORDS_JSON,
    TILES_DIR,
    CatalogLayout,
    check_codebook_id,
    codebook_relpath,
    tile_object_relpath,
)
from spotter.tiles.schema import TileData


class CatalogDirSource:
    """TileSource over a catalog (DIR or URL: catalog.json, records.json, tiles/, codebooks/)."""

    def __init__(self, path: str | Path) -> None:
        self.layout = CatalogLayout(path)
        self.layout.require()
        self.root = self.layout.root
        self.location = self.layout.location
        self.info = self.layout.info()
        self._records = self._load_records()

    def _load_records(self) -> dict[str, dict[str, Any]]:
        data = self.layout.store.get(RECORDS_JSON)
        if data is None:
            if self.layout.store.size(CATALOG_PARQUET) is not None:
                raise InputError(
                    f"catalog {self.location} has no {RECORDS_JSON} (published by an older spotter): publish it again"
                )
            return {}
        try:
            tiles = json.loads(data)["tiles"]
        except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError):
            raise InputError(f"catalog {self.location}: {RECORDS_JSON} is not a records file") from None
        return {tid: dict(rec) for tid, rec in tiles.items()}

    @property
    def version(self) -> int:
        """The catalog version this reader opened."""
        return int(self.info["version"])

    def tile_ids(self) -> list[str]:
        """Ids of the published tiles."""
        return sorted(self._records)

    def _key(self, tile_id: str) -> str:
        rec = self._records.get(tile_id)
        if rec is None:
            raise InputError(f"tile {tile_id} is not in the catalog {self.location}")
        return tile_object_relpath(tile_id, rec["sha256"])

    def _tile_bytes(self, tile_id: str) -> bytes:
        rec = self._records.get(tile_id)
        data = self.layout.store.get(self._key(tile_id))
        if data is None:
            raise InputError(f"tile {tile_id}: file missing in {self.location}/{TILES_DIR}")
        if len(data) != rec["bytes"] or sha256_bytes(data) != rec["sha256"]:
            raise InputError(f"tile {tile_id}: checksum mismatch with the catalog")
        return data

    def tile_header(self, tile_id: str) -> dict[str, Any]:
        """The tile's attributes: from a local file's root metadata only, else from the verified bytes."""
        from spotter.tiles.store import read_tile_header

        if self.layout.is_remote:
            return read_tile_header(self._tile_bytes(tile_id))
        path = self.root / self._key(tile_id)
        if not path.is_file():
            raise InputError(f"tile {tile_id}: file missing in {self.location}/{TILES_DIR}")
        return read_tile_header(path)

    def read_tile(self, tile_id: str) -> TileData:
        """Load one tile after checking its bytes against the catalog's sha256."""
        from spotter.tiles.store import read_tile

        return read_tile(self._tile_bytes(tile_id))

    def codebook_bytes(self, codebook_id: str) -> bytes:
        """The .npz content of a codebook in codebooks/."""
        data = self.layout.store.get(codebook_relpath(check_codebook_id(codebook_id)))
        if data is None:
            raise InputError(f"codebook {codebook_id} is not in the catalog {self.location}")
        return data
