"""The catalog: GeoParquet records, published tiles, codebooks, versions; publish by one atomic manifest switch.

The layout (see docs/operations.md) is `spotter.tiles.layout`, shared with the device reader. A catalog is a
local folder or an object-store URL (`s3://bucket/prefix`, `gs://`, `file://`). Publishing needs no lock: tile
objects are uploaded first under content-addressed names (create-if-absent), then the next manifest is created
if absent; a writer that loses that race to another re-reads the newer manifest and tries the next seq, so two
writers lose no record and never share a version. The views (catalog.json, catalog.parquet, records.json) are
rewritten after each switch; in a local folder under an fcntl lock, so they never step back.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from spotter.catalog.geometry import tile_polygon_wkb
from spotter.catalog.geoparquet import read_records, write_records
from spotter.catalog.lock import file_lock
from spotter.catalog.records import STATUS_PUBLISHED, TileRecord
from spotter.errors import InputError
from spotter.fileio import sha256_bytes, sha256_file, temp_path
from spotter.geo import TileKey
from spotter.tiles.layout import (
    CATALOG_JSON,
    CATALOG_PARQUET,
    MANIFESTS_DIR,
    RECORDS_JSON,
    TILES_DIR,
    CatalogLayout,
    codebook_relpath,
    manifest_relpath,
    tile_object_relpath,
)
from spotter.tiles.store import TILE_SUFFIX, tile_filename

CATALOG_FORMAT = 2  # 1: tiles replaced in place under a lock; 2: content-addressed tiles + versioned manifests
KEEP_MANIFESTS = 16  # older manifests are pruned after a publish (their tiles stay until `prune_objects`)


def utc_now() -> str:
    """The current time as ISO 8601 UTC with seconds."""
    return datetime.now(UTC).isoformat(timespec="seconds")


@dataclass
class StagedTile:
    """A tile file written under staging/ and the record to publish it with."""

    path: Path
    record: TileRecord


def _bbox(tile_id: str) -> list[float]:
    import shapely

    return [float(v) for v in shapely.from_wkb(tile_polygon_wkb(tile_id)).bounds]


def records_json(records: list[TileRecord], version: int, seq: int) -> dict[str, Any]:
    """records.json: every record without its WKB geometry, plus its object key and lon/lat bbox (W,S,E,N)."""
    tiles = {}
    for rec in sorted(records, key=lambda r: r.tile_id):
        tiles[rec.tile_id] = {
            **rec.summary(),
            "bbox": _bbox(rec.tile_id),
            "object": tile_object_relpath(rec.tile_id, rec.sha256),
        }
    return {"version": version, "seq": seq, "tiles": tiles}


class Catalog(CatalogLayout):
    """One catalog, a folder or a URL. Reads take the newest manifest; writes create the next one."""

    @classmethod
    def create(cls, root: str | Path) -> Catalog:
        """Open a catalog, creating it if it does not exist yet (and rewriting views a crash left behind)."""
        cat = cls(root)
        for sub in (cat.root, cat.staging_dir, cat.codebooks_dir):
            sub.mkdir(parents=True, exist_ok=True)
        cat._migrate_format1()
        if cat.latest_manifest() is None:
            empty = {"format": CATALOG_FORMAT, "seq": 0, "version": 0, "regions": {}, "history": [], "tiles": {}}
            cat.store.create(manifest_relpath(0), json.dumps(empty).encode())  # lost to another creator: fine
        cat._write_views()
        return cat

    @classmethod
    def open(cls, root: str | Path) -> Catalog:
        """Open an existing catalog; a missing one is bad input."""
        cat = cls(root)
        cat.require()
        cat.root.mkdir(parents=True, exist_ok=True)
        cat._migrate_format1()
        return cat

    def _migrate_format1(self) -> None:
        """A format-1 folder (tiles/<id>.zarr.zip replaced in place, no manifests) becomes format 2: each tile
        hard-linked under its content-addressed name, manifest 0 from catalog.json and catalog.parquet."""
        if self.is_remote or not self.json_path.is_file() or self.store.list(MANIFESTS_DIR):
            return
        info = json.loads(self.json_path.read_text())
        if "seq" in info:
            return
        with file_lock(self.lock_path):
            records = read_records(self.parquet_path) if self.parquet_path.is_file() else []
            for rec in records:
                old = self.tiles_dir / f"{rec.tile_id}{TILE_SUFFIX}"
                new = self.root / tile_object_relpath(rec.tile_id, rec.sha256)
                if old.is_file() and not new.exists():
                    os.link(old, new)
            manifest = {**info, "format": CATALOG_FORMAT, "seq": 0, "tiles": {r.tile_id: r.summary() for r in records}}
            self.store.create(manifest_relpath(0), json.dumps(manifest, sort_keys=True).encode())
        self._write_views()

    # ---- reads -------------------------------------------------------------------------------------
    def manifest(self) -> dict[str, Any]:
        """The newest manifest; a location with none is not a catalog (bad input)."""
        manifest = self.latest_manifest()
        if manifest is None:
            self.require()
            raise InputError(f"catalog {self.location} has no manifest (written by an older spotter)")
        return manifest

    def info(self) -> dict[str, Any]:
        """The catalog state without its records: format, seq, version, regions, history."""
        return {k: v for k, v in self.manifest().items() if k != "tiles"}

    @property
    def version(self) -> int:
        """The current catalog version (incremented by every publish)."""
        return int(self.manifest()["version"])

    @staticmethod
    def _records_of(manifest: dict[str, Any]) -> list[TileRecord]:
        return [TileRecord(geometry=tile_polygon_wkb(tid), **rec) for tid, rec in sorted(manifest["tiles"].items())]

    def records(self) -> list[TileRecord]:
        """All tile records (sorted by tile id); empty before the first publish."""
        return self._records_of(self.manifest())

    def record(self, tile_id: str) -> TileRecord:
        """One tile's record; an unknown or malformed id is bad input."""
        rec = self.manifest()["tiles"].get(TileKey.parse(tile_id).id)
        if rec is None:
            raise InputError(f"tile {tile_id} is not in the catalog {self.location}")
        return TileRecord(geometry=tile_polygon_wkb(tile_id), **rec)

    def region(self, name: str) -> dict[str, Any]:
        """A region's entry; an unknown name is bad input."""
        regions = self.info()["regions"]
        if name not in regions:
            raise InputError(f"region '{name}' is not in the catalog {self.location}")
        return regions[name]

    def records_since(self, version: int) -> list[TileRecord]:
        """Tiles published after catalog version `version` (what a delta bundle carries)."""
        return [r for r in self.records() if r.version > version]

    def tile_key(self, tile_id: str) -> str:
        """The object key of a published tile's current bytes."""
        return tile_object_relpath(tile_id, self.record(tile_id).sha256)

    def tile_path(self, tile_id: str) -> Path:
        """The local file of a published tile (a folder catalog; an object-store catalog has no such file)."""
        if self.is_remote:
            raise InputError(f"catalog {self.location} is on object storage: its tiles have no local path")
        return self.root / self.tile_key(tile_id)

    def tile_bytes(self, tile_id: str) -> bytes:
        """A published tile's bytes, from wherever the catalog lives."""
        data = self.store.get(self.tile_key(tile_id))
        if data is None:
            raise InputError(f"tile {tile_id}: object missing in {self.location}")
        return data

    def object_intact(self, rec: TileRecord) -> bool:
        """Whether the record's tile object is there with its bytes: size and sha256 in a folder; size on object
        storage, whose objects are immutable and were checked on upload (`verify` reads them all)."""
        key = tile_object_relpath(rec.tile_id, rec.sha256)
        if self.store.size(key) != rec.bytes:
            return False
        return self.is_remote or sha256_file(self.root / key) == rec.sha256

    def verify(self) -> list[str]:
        """Problems between records and objects: missing tiles, checksum or size mismatches, objects of tiles
        not in the catalog. (Superseded objects of listed tiles are not problems: `prune_objects` removes them.)"""
        problems = []
        records = self.records()
        for rec in records:
            key = tile_object_relpath(rec.tile_id, rec.sha256)
            data = self.store.get(key)
            if data is None:
                problems.append(f"{rec.tile_id}: file missing")
            elif len(data) != rec.bytes or sha256_bytes(data) != rec.sha256:
                problems.append(f"{rec.tile_id}: checksum mismatch")
        listed = {r.tile_id for r in records}
        for key in self.store.list(TILES_DIR):
            name = key.rsplit("/", 1)[-1]
            if name.split(".", 1)[0] not in listed and name.endswith(TILE_SUFFIX):
                problems.append(f"{name}: not in the catalog")
        return problems

    def garbage(self) -> list[str]:
        """Tile objects no record of the newest manifest names (superseded versions, crashed publishes)."""
        keep = {tile_object_relpath(r.tile_id, r.sha256) for r in self.records()}
        return [k for k in _objects(self.store.list(TILES_DIR)) if k not in keep]

    # ---- writes ------------------------------------------------------------------------------------
    def _switch(self, change: Any) -> dict[str, Any]:
        """Create the manifest after the newest one with `change(manifest) -> new manifest`; on losing the race
        to another writer, re-read and apply the change again. Returns the manifest that was created."""
        while True:
            current = self.manifest()
            new = change(json.loads(json.dumps(current)))
            new["format"], new["seq"] = CATALOG_FORMAT, int(current["seq"]) + 1
            if self.store.create(manifest_relpath(new["seq"]), json.dumps(new, sort_keys=True).encode()):
                self._after_switch(new["seq"])
                return new
            time.sleep(0.01)

    def _after_switch(self, seq: int) -> None:
        self._write_views()
        for key in self.store.list(MANIFESTS_DIR):
            if int(Path(key).stem) < seq - KEEP_MANIFESTS:
                self.store.delete(key)

    def _link_aliases(self, records: list[TileRecord]) -> None:
        """A folder's fixed-name view of its current tiles: `tiles/<id>.zarr.zip` hard-linked to the object, so
        the TUF repository serves (and a bundle packs) a tile by its logical name as a static file."""
        for rec in records:
            obj = self.object_path(rec.tile_id, rec.sha256)
            alias = self.tiles_dir / tile_filename(rec.tile_id)
            if not obj.is_file() or (alias.is_file() and os.path.samefile(obj, alias)):
                continue
            tmp = temp_path(alias)
            tmp.unlink()
            os.link(obj, tmp)
            os.replace(tmp, alias)

    def _render_views(self, manifest: dict[str, Any]) -> None:
        records = self._records_of(manifest)
        if not self.is_remote:
            self._link_aliases(records)
        sink = io.BytesIO()
        write_records(records, sink)
        self.store.put(CATALOG_PARQUET, sink.getvalue())
        data = records_json(records, int(manifest["version"]), int(manifest["seq"]))
        self.store.put(RECORDS_JSON, json.dumps(data, indent=1, sort_keys=True).encode())
        info = {k: v for k, v in manifest.items() if k != "tiles"}
        self.store.put(CATALOG_JSON, json.dumps(info, indent=1, sort_keys=True).encode())  # last: the hint

    def _write_views(self) -> None:
        """Rewrite the views from the newest manifest, unless they show it already.

        A local folder does it under its lock (and then re-signs the TUF repository, if there is one), so two
        writers never put an older view over a newer one. On object storage a writer re-renders until no
        newer manifest appeared meanwhile; a view may still lag for a moment, never the manifests."""
        if not self.is_remote:
            with file_lock(self.lock_path):
                manifest = self.manifest()
                shown = self._json(CATALOG_JSON) or {}
                if shown.get("seq") != manifest["seq"] or not self.records_json_path.is_file():
                    self._render_views(manifest)
                    from spotter.catalog import tuf_repo

                    if tuf_repo.is_initialised(self.root):
                        tuf_repo.publish_metadata(self.root)
            return
        while True:
            manifest = self.manifest()
            if (self._json(CATALOG_JSON) or {}).get("seq") == manifest["seq"]:
                return
            self._render_views(manifest)
            if self.manifest()["seq"] == manifest["seq"]:
                return

    def set_region(self, name: str, entry: dict[str, Any]) -> None:
        """Record (or replace) a region's build settings: spec, epsg, config snapshot + hash, codebook, OSM."""

        def change(m: dict[str, Any]) -> dict[str, Any]:
            m["regions"][name] = entry
            return m

        self._switch(change)

    def add_codebook(self, codebook_id: str, src: Path) -> Path:
        """Store a codebook .npz under codebooks/ (a no-op if that id is already there); returns its local path."""
        self.store.create_from_file(codebook_relpath(codebook_id), Path(src))
        return self.codebook_path(codebook_id)

    def codebook_path(self, codebook_id: str) -> Path:
        """The local file of a codebook; for an object-store catalog a cached download (absent if the catalog
        has no such codebook)."""
        path = super().codebook_path(codebook_id)
        if self.is_remote and not path.is_file():
            data = self.store.get(codebook_relpath(codebook_id))
            if data is not None:
                from spotter.fileio import atomic_write_bytes

                atomic_write_bytes(path, data)
        return path

    def _upload_tile(self, item: StagedTile) -> None:
        """The staged tile as its content-addressed object; an object already there under that name is kept
        only if its bytes are the record's (a damaged one is replaced)."""
        rec = item.record
        key = tile_object_relpath(rec.tile_id, rec.sha256)
        if self.store.create_from_file(key, item.path):
            return
        data = self.store.get(key)
        if data is None or len(data) != rec.bytes or sha256_bytes(data) != rec.sha256:
            self.store.put(key, item.path.read_bytes())

    def publish(self, staged: list[StagedTile]) -> int:
        """Publish staged tiles and their records as one new catalog version; returns it.

        Each staged file is checked against its record's sha256 and uploaded as an immutable object; only then
        is the next manifest created, naming them. A failure (disk full, network, a kill) before that switch
        leaves the previous version as it was; the staging files are removed after it.
        """
        if not staged:
            return self.version
        for item in staged:
            if item.path.stat().st_size != item.record.bytes or sha256_file(item.path) != item.record.sha256:
                raise InputError(f"staged tile {item.record.tile_id} does not match its checksum")
        for item in staged:
            self._upload_tile(item)

        def change(m: dict[str, Any]) -> dict[str, Any]:
            version = int(m["version"]) + 1
            for item in staged:
                rec = dataclasses.replace(item.record, version=version, status=STATUS_PUBLISHED)
                m["tiles"][rec.tile_id] = rec.summary()
            m["version"] = version
            tiles = sorted(s.record.tile_id for s in staged)
            m["history"].append({"version": version, "published_at": utc_now(), "tiles": tiles})
            return m

        version = int(self._switch(change)["version"])
        for item in staged:
            item.record.version, item.record.status = version, STATUS_PUBLISHED
            item.path.unlink(missing_ok=True)
        return version

    def update_records(self, records: list[TileRecord]) -> None:
        """Replace the metadata of listed tiles (same objects, same version): for repairs, and tests that age a
        tile. A record of a tile not in the catalog is bad input."""

        def change(m: dict[str, Any]) -> dict[str, Any]:
            for rec in records:
                if rec.tile_id not in m["tiles"]:
                    raise InputError(f"tile {rec.tile_id} is not in the catalog {self.location}")
                m["tiles"][rec.tile_id] = rec.summary()
            return m

        self._switch(change)

    def clean_staging(self, older_than_s: float = 3600.0) -> int:
        """Remove staging files left by crashed attempts (older than `older_than_s`, so live builds keep theirs):
        staged tiles never published and the hidden temp files of writes killed midway."""
        removed = 0
        cutoff = datetime.now(UTC).timestamp() - older_than_s
        for path in [*self.staging_dir.glob("*.zarr.zip"), *self.staging_dir.glob(".*.tmp")]:
            if path.stat().st_mtime < cutoff:
                path.unlink(missing_ok=True)
                removed += 1
        return removed

    def prune_objects(self, older_than_s: float = 3600.0) -> list[str]:
        """Delete the tile objects no kept manifest names (superseded tiles, uploads of crashed publishes) and
        older than `older_than_s` (a publish in flight uploads its objects before its manifest names them), so
        a reader of any kept manifest still finds its tiles; returns the deleted keys."""
        cutoff = time.time() - older_than_s
        keep = set()
        for key in self.store.list(MANIFESTS_DIR):
            manifest = self._json(key) or {"tiles": {}}
            keep |= {tile_object_relpath(t, r["sha256"]) for t, r in manifest["tiles"].items()}
        gone = [
            k for k in _objects(self.store.list(TILES_DIR)) if k not in keep and (self.store.modified(k) or 0) < cutoff
        ]
        for key in gone:
            self.store.delete(key)
        return gone

    def stac(self, out_dir: str | Path) -> Path:
        """Export the catalog as a static STAC catalog (see catalog.stac); returns the root JSON path."""
        from spotter.catalog.stac import write_stac

        manifest = self.manifest()
        return write_stac(self._records_of(manifest), self, int(manifest["version"]), Path(out_dir))


def _objects(keys: list[str]) -> list[str]:
    """The content-addressed tile objects among `keys` (`<id>.<sha256>.zarr.zip`, not the folder's aliases)."""
    return [k for k in keys if k.endswith(TILE_SUFFIX) and len(k.rsplit("/", 1)[-1].split(".")) == 4]


def read_parquet_view(cat: CatalogLayout) -> list[TileRecord]:
    """The records in catalog.parquet (the view for GIS tools; the manifest is the truth)."""
    data = cat.store.get(CATALOG_PARQUET)
    return [] if data is None else read_records(io.BytesIO(data))
