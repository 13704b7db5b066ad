"""The catalog layout, defined once for the writer (`catalog.folder`) and the device reader (`catalogdir`).

A catalog is a folder or an object-store prefix (`spotter.tiles.objstore`). The truth is the newest of
`manifests/<seq>.json` (seq zero-padded), each created once and never changed (create-if-absent: publishing is
one atomic switch, two writers never take the same seq). A manifest holds the whole catalog state: format,
seq, version (one per tile publish), regions, history and every tile's record. Tiles are immutable,
content-addressed objects `tiles/<tile_id>.<sha256>.zarr.zip`, uploaded before the manifest that names them, so
a crash at any point leaves the previous manifest and all its tiles readable.

Views written after each switch, for readers that want fixed names: catalog.json (the manifest without its
tiles; also the "is a catalog" marker and the hint of the newest seq), catalog.parquet (GeoParquet records) and
records.json (the records as plain JSON with each tile's lon/lat bbox, so a device reads them without pyarrow).
A local folder also has `tiles/<tile_id>.zarr.zip`, a hard link to each current object (what the TUF
repository serves as a static file and a bundle names its members by), staging/ (builds write here) and the
writers' lock; codebooks are codebooks/<id>.npz.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

from spotter.errors import InputError
from spotter.geo import TileKey
from spotter.tiles.objstore import is_url, open_store
from spotter.tiles.store import TILE_SUFFIX, tile_filename

CATALOG_JSON = "catalog.json"
CATALOG_PARQUET = "catalog.parquet"
RECORDS_JSON = "records.json"
LOCK_FILE = ".catalog.lock"
TILES_DIR = "tiles"
STAGING_DIR = "staging"
CODEBOOKS_DIR = "codebooks"
MANIFESTS_DIR = "manifests"
WORK_DIR_ENV = "SPOTTER_WORK_DIR"  # local working folders of object-store catalogs (cache, staging) go here


def check_codebook_id(codebook_id: str) -> str:
    """The id unchanged, or an InputError if it could name a file outside codebooks/."""
    if not codebook_id or not all(c.isalnum() or c in "-_." for c in codebook_id) or ".." in codebook_id:
        raise InputError(f"not a codebook id: '{codebook_id}'")
    return codebook_id


def tile_relpath(tile_id: str) -> str:
    """A tile's path relative to the catalog root (also its member name in a bundle)."""
    return f"{TILES_DIR}/{tile_filename(tile_id)}"


def tile_object_relpath(tile_id: str, sha256: str) -> str:
    """A published tile object's key: content-addressed, so a rebuilt tile never replaces the bytes of another."""
    if len(sha256) != 64 or not all(c in "0123456789abcdef" for c in sha256):
        raise InputError(f"not a sha256: '{sha256}'")
    return f"{TILES_DIR}/{TileKey.parse(tile_id).id}.{sha256}{TILE_SUFFIX}"


def manifest_relpath(seq: int) -> str:
    """The key of manifest number `seq`."""
    return f"{MANIFESTS_DIR}/{seq:010d}.json"


def work_dir(location: str) -> Path:
    """The local working folder of a catalog: the folder itself, or for a URL one under $SPOTTER_WORK_DIR
    (default ~/.cache/spotter/catalogs) named after the URL."""
    if not is_url(location):
        return Path(location)
    base = Path(os.environ.get(WORK_DIR_ENV) or Path.home() / ".cache" / "spotter" / "catalogs")
    scheme, _, rest = location.rstrip("/").partition("://")
    name = "".join(c if c.isalnum() or c in "-_." else "_" for c in rest)[:80]
    return base / f"{scheme}-{name}-{hashlib.sha256(location.encode()).hexdigest()[:8]}"


def codebook_relpath(codebook_id: str) -> str:
    """A codebook's path relative to the catalog root (also its member name in a bundle)."""
    return f"{CODEBOOKS_DIR}/{codebook_id}.npz"


class CatalogLayout:
    """Where everything lives in one catalog (folder or URL), the check that it is one, and its newest manifest.

    `location` is what the user named; `store` reads and writes it; `root` is a local folder: the catalog
    folder itself, or the local working folder of an object-store catalog (cache, staging, locks)."""

    def __init__(self, root: str | Path) -> None:
        self.location = str(root).rstrip("/") if is_url(root) else str(root)
        self.is_remote = is_url(root)
        self.store = open_store(self.location)
        self.root = work_dir(self.location)

    @property
    def json_path(self) -> Path:
        """catalog.json: version, regions, history."""
        return self.root / CATALOG_JSON

    @property
    def parquet_path(self) -> Path:
        """catalog.parquet: the GeoParquet tile records."""
        return self.root / CATALOG_PARQUET

    @property
    def records_json_path(self) -> Path:
        """records.json: {"version", "tiles": {tile_id: record without geometry, plus "bbox" W,S,E,N}}."""
        return self.root / RECORDS_JSON

    @property
    def lock_path(self) -> Path:
        """The lock file every writer holds while it changes the catalog."""
        return self.root / LOCK_FILE

    @property
    def tiles_dir(self) -> Path:
        """Published tiles only."""
        return self.root / TILES_DIR

    @property
    def staging_dir(self) -> Path:
        """Tiles being built; publish moves them into tiles/."""
        return self.root / STAGING_DIR

    @property
    def codebooks_dir(self) -> Path:
        """VLAD codebooks, one .npz per id."""
        return self.root / CODEBOOKS_DIR

    def object_path(self, tile_id: str, sha256: str) -> Path:
        """Where a published tile object lives in a local catalog folder."""
        return self.root / tile_object_relpath(tile_id, sha256)

    def staging_path(self, tile_id: str, token: str) -> Path:
        """A per-attempt staging file for a tile build (token keeps concurrent attempts apart)."""
        return self.staging_dir / f"{TileKey.parse(tile_id).id}.{token}{TILE_SUFFIX}"

    def codebook_path(self, codebook_id: str) -> Path:
        """Where a codebook lives; the id is checked so it cannot name another folder."""
        return self.root / codebook_relpath(check_codebook_id(codebook_id))

    def _json(self, key: str) -> dict[str, Any] | None:
        data = self.store.get(key)
        return None if data is None else json.loads(data)

    def require(self) -> None:
        """Refuse a location that is not a catalog (no catalog.json) as bad input."""
        if self.store.size(CATALOG_JSON) is None:
            kind = "catalog" if self.is_remote else "catalog folder"
            raise InputError(f"{kind} not found (no catalog.json): {self.location}")

    def info(self) -> dict[str, Any]:
        """catalog.json: format, current version, regions (config snapshot, hash, codebook, source), history."""
        info = self._json(CATALOG_JSON)
        if info is None:
            self.require()
        return info

    def latest_manifest(self) -> dict[str, Any] | None:
        """The newest manifest (None before the first): from the seq catalog.json hints at, probing forward
        (the hint may lag a publish in flight), or the highest listed if the hinted one was pruned."""
        for _ in range(5):  # a manifest pruned between the listing and its read: look again
            hint = self._json(CATALOG_JSON) or {}
            seq = int(hint.get("seq", 0))
            manifest = self._json(manifest_relpath(seq))
            if manifest is None:
                listed = self.store.list(MANIFESTS_DIR)
                if not listed:
                    return None
                seq = int(Path(listed[-1]).stem)
                manifest = self._json(manifest_relpath(seq))
                if manifest is None:
                    continue
            while (newer := self._json(manifest_relpath(seq + 1))) is not None:
                seq, manifest = seq + 1, newer
            return manifest
        raise InputError(f"catalog {self.location}: its manifests keep disappearing (pruned by another writer?)")
