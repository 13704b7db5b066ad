"""A device's local tile store, written by `spotter sync` (spotter.tiles.sync) and read by the localizer.

DEVICE_DIR/store.json lists what the store holds: {"format", "repo", "snapshot_version", "tiles": {tile_id:
{"file", "sha256", "bytes", "custom"}}, "codebooks": {id: {"file", "sha256", "bytes"}}}; the files live under
tiles/ and codebooks/ with the first 16 hex digits of their sha256 in the name, so a sync writes new files
beside the old ones and replaces store.json last (the one commit point). metadata/ holds the device's trusted
TUF metadata. Core dependencies only.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from spotter.errors import InputError
from spotter.fileio import sha256_bytes
from spotter.tiles.schema import SCHEMA_VERSION, TileData, readable_schema, readable_schemas_text

STORE_JSON = "store.json"
STORE_FORMAT = "spotter-device-store"
METADATA_DIR = "metadata"


def is_device_store(path: str | Path) -> bool:
    """Whether a folder is a device store (has store.json)."""
    return (Path(path) / STORE_JSON).is_file()


def read_store(root: str | Path) -> dict[str, Any]:
    """store.json of a device store, or an empty store when the folder has none yet."""
    path = Path(root) / STORE_JSON
    if not path.is_file():
        return {"format": STORE_FORMAT, "repo": None, "snapshot_version": 0, "tiles": {}, "codebooks": {}}
    try:
        store = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise InputError(f"device store {root}: {STORE_JSON} is not JSON") from None
    if not isinstance(store, dict) or store.get("format") != STORE_FORMAT:
        raise InputError(f"device store {root}: {STORE_JSON} is not a spotter device store")
    return store


class DeviceStoreSource:
    """TileSource over a device store; every file is checked against store.json's sha256 when read."""

    def __init__(self, path: str | Path) -> None:
        self.root = Path(path)
        if not is_device_store(self.root):
            raise InputError(f"device store not found (no {STORE_JSON}): {self.root}")
        self.store = read_store(self.root)

    @property
    def version(self) -> int:
        """The repository snapshot version of the last successful sync."""
        return int(self.store["snapshot_version"])

    def tile_ids(self) -> list[str]:
        """Ids of the tiles held."""
        return sorted(self.store["tiles"])

    def _read(self, kind: str, key: str) -> bytes:
        entry = self.store[kind].get(key)
        if entry is None:
            raise InputError(f"{kind[:-1]} {key} is not in the device store {self.root}")
        path = self.root / entry["file"]
        if not path.is_file():
            raise InputError(f"{kind[:-1]} {key}: file missing in the device store {self.root}")
        data = path.read_bytes()
        if len(data) != entry["bytes"] or sha256_bytes(data) != entry["sha256"]:
            raise InputError(f"{kind[:-1]} {key}: checksum mismatch in the device store {self.root}")
        return data

    def _tile_bytes(self, tile_id: str) -> bytes:
        schema = self.store["tiles"].get(tile_id, {}).get("custom", {}).get("schema_version", SCHEMA_VERSION)
        if not readable_schema(schema):
            readable = readable_schemas_text()
            raise InputError(f"tile {tile_id} has schema_version {schema} (this reader supports {readable})")
        return self._read("tiles", tile_id)

    def tile_header(self, tile_id: str) -> dict[str, Any]:
        """The tile's attributes, from its root metadata."""
        from spotter.tiles.store import read_tile_header

        return read_tile_header(self._tile_bytes(tile_id))

    def read_tile(self, tile_id: str) -> TileData:
        """Load one tile after checking its bytes against store.json."""
        from spotter.tiles.store import read_tile

        return read_tile(self._tile_bytes(tile_id))

    def codebook_bytes(self, codebook_id: str) -> bytes:
        """The .npz content of a codebook held."""
        return self._read("codebooks", codebook_id)
