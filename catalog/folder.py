"""The catalog folder: GeoParquet records, published tiles, codebooks, versions; atomic, lock-guarded publish.

Layout (see docs/operations.md): catalog.parquet, catalog.json (version, regions, config snapshots, version
history), tiles/<tile_id>.zarr.zip (published tiles only), staging/ (builds write here), codebooks/<id>.npz.
Every write happens under an fcntl lock, re-reads the current state first, and lands by os.replace.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from catalog.geoparquet import read_records, write_records
from catalog.lock import file_lock, write_atomic
from catalog.records import STATUS_PUBLISHED, TileRecord
from spotter.errors import InputError
from spotter.geo import TileKey

CATALOG_FORMAT = 1


def sha256_file(path: Path) -> str:
    """Hex sha256 of a file, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def utc_now() -> str:
    """The current time as ISO 8601 UTC with seconds."""
    return datetime.now(UTC).isoformat(timespec="seconds")


@dataclass
class StagedTile:
    """A tile file written under staging/ and the record to publish it with."""

    path: Path
    record: TileRecord


class Catalog:
    """One catalog folder on disk. Reads are lock-free (files are replaced atomically); writes take the lock."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    @classmethod
    def create(cls, root: str | Path) -> Catalog:
        """Open a catalog folder, creating its layout if it does not exist yet."""
        cat = cls(root)
        for sub in (cat.root, cat.tiles_dir, cat.staging_dir, cat.codebooks_dir):
            sub.mkdir(parents=True, exist_ok=True)
        with file_lock(cat.lock_path):
            if not cat.json_path.exists():
                cat._write_info({"format": CATALOG_FORMAT, "version": 0, "regions": {}, "history": []})
        return cat

    @classmethod
    def open(cls, root: str | Path) -> Catalog:
        """Open an existing catalog folder; a missing one is bad input."""
        cat = cls(root)
        if not cat.json_path.is_file():
            raise InputError(f"catalog folder not found (no catalog.json): {cat.root}")
        return cat

    @property
    def json_path(self) -> Path:
        """catalog.json: version, regions, history."""
        return self.root / "catalog.json"

    @property
    def parquet_path(self) -> Path:
        """catalog.parquet: the GeoParquet tile records."""
        return self.root / "catalog.parquet"

    @property
    def lock_path(self) -> Path:
        """The lock file every writer holds while it changes the catalog."""
        return self.root / ".catalog.lock"

    @property
    def tiles_dir(self) -> Path:
        """Published tiles only."""
        return self.root / "tiles"

    @property
    def staging_dir(self) -> Path:
        """Tiles being built; publish moves them into tiles/."""
        return self.root / "staging"

    @property
    def codebooks_dir(self) -> Path:
        """VLAD codebooks, one .npz per id."""
        return self.root / "codebooks"

    def tile_path(self, tile_id: str) -> Path:
        """Where a published tile lives; the id is parsed first so it can never name another folder."""
        return self.tiles_dir / f"{TileKey.parse(tile_id).id}.zarr.zip"

    def staging_path(self, tile_id: str, token: str) -> Path:
        """A per-attempt staging file for a tile build (token keeps concurrent attempts apart)."""
        return self.staging_dir / f"{TileKey.parse(tile_id).id}.{token}.zarr.zip"

    def codebook_path(self, codebook_id: str) -> Path:
        """Where a codebook lives; the id is checked so it cannot name another folder."""
        if not codebook_id or not all(c.isalnum() or c in "-_." for c in codebook_id) or ".." in codebook_id:
            raise InputError(f"not a codebook id: '{codebook_id}'")
        return self.codebooks_dir / f"{codebook_id}.npz"

    # ---- reads -------------------------------------------------------------------------------------
    def info(self) -> dict[str, Any]:
        """catalog.json: format, current version, regions (config snapshot, hash, codebook, source), history."""
        return json.loads(self.json_path.read_text())

    @property
    def version(self) -> int:
        """The current catalog version (incremented by every publish)."""
        return int(self.info()["version"])

    def records(self) -> list[TileRecord]:
        """All tile records (sorted by tile id); empty before the first publish."""
        if not self.parquet_path.exists():
            return []
        return read_records(self.parquet_path)

    def record(self, tile_id: str) -> TileRecord:
        """One tile's record; an unknown id is bad input."""
        for rec in self.records():
            if rec.tile_id == tile_id:
                return rec
        raise InputError(f"tile {tile_id} is not in the catalog {self.root}")

    def region(self, name: str) -> dict[str, Any]:
        """A region's entry in catalog.json; an unknown name is bad input."""
        regions = self.info()["regions"]
        if name not in regions:
            raise InputError(f"region '{name}' is not in the catalog {self.root}")
        return regions[name]

    def records_since(self, version: int) -> list[TileRecord]:
        """Tiles published after catalog version `version` (what a delta bundle carries)."""
        return [r for r in self.records() if r.version > version]

    def verify(self) -> list[str]:
        """Problems between records and files: missing tiles, checksum or size mismatches, unlisted tiles."""
        problems = []
        listed = set()
        for rec in self.records():
            path = self.tile_path(rec.tile_id)
            listed.add(path.name)
            if not path.is_file():
                problems.append(f"{rec.tile_id}: file missing")
            elif path.stat().st_size != rec.bytes or sha256_file(path) != rec.sha256:
                problems.append(f"{rec.tile_id}: checksum mismatch")
        for path in sorted(self.tiles_dir.glob("*.zarr.zip")):
            if path.name not in listed:
                problems.append(f"{path.name}: not in the catalog")
        return problems

    # ---- writes ------------------------------------------------------------------------------------
    def _write_info(self, info: dict[str, Any]) -> None:
        write_atomic(self.json_path, json.dumps(info, indent=1, sort_keys=True).encode())

    def set_region(self, name: str, entry: dict[str, Any]) -> None:
        """Record (or replace) a region's build settings: spec, epsg, config snapshot + hash, codebook, OSM."""
        with file_lock(self.lock_path):
            info = self.info()
            info["regions"][name] = entry
            self._write_info(info)

    def add_codebook(self, codebook_id: str, src: Path) -> Path:
        """Copy a codebook .npz into codebooks/ atomically (a no-op if that id is already there)."""
        dest = self.codebook_path(codebook_id)
        if not dest.exists():
            tmp = dest.with_name(f".{dest.name}.{os.getpid()}.tmp")
            shutil.copyfile(src, tmp)
            os.replace(tmp, dest)
        return dest

    def publish(self, staged: list[StagedTile]) -> int:
        """Move staged tiles into tiles/ and their records into the catalog as one new version.

        Under the lock: re-read the records, check each staged file against its record's sha256, bump the
        version, write the new catalog.parquet to a temp file, and only then os.replace the files, the parquet
        and catalog.json. A write error (disk full) therefore happens before any published file changes.
        Returns the new version.
        """
        if not staged:
            return self.version
        with file_lock(self.lock_path):
            info = self.info()
            by_id = {r.tile_id: r for r in self.records()}
            version = int(info["version"]) + 1
            for item in staged:
                size = item.path.stat().st_size
                if size != item.record.bytes or sha256_file(item.path) != item.record.sha256:
                    raise InputError(f"staged tile {item.record.tile_id} does not match its checksum")
            new = [dataclasses.replace(s.record, version=version, status=STATUS_PUBLISHED) for s in staged]
            by_id.update({r.tile_id: r for r in new})
            tmp = self.parquet_path.with_name(f".catalog.parquet.{os.getpid()}.tmp")
            try:
                write_records(list(by_id.values()), tmp)
            except BaseException:
                tmp.unlink(missing_ok=True)
                raise
            for item, rec in zip(staged, new, strict=True):
                os.replace(item.path, self.tile_path(rec.tile_id))
                item.record.version, item.record.status = version, STATUS_PUBLISHED
            os.replace(tmp, self.parquet_path)
            info["version"] = version
            info["history"].append(
                {"version": version, "published_at": utc_now(), "tiles": sorted(s.record.tile_id for s in staged)}
            )
            self._write_info(info)
        return version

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

    def stac(self, out_dir: str | Path) -> Path:
        """Export the catalog as a static STAC catalog (see catalog.stac); returns the root JSON path."""
        from catalog.stac import write_stac

        return write_stac(self, Path(out_dir))
