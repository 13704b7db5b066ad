"""Write offline bundles: the tiles of an area (optionally only those changed since a catalog version) with the
catalog's TUF metadata, exported into one zip that `spotter.tiles.bundle.BundleSource` verifies.

A bundle is signed by the repository itself: it carries the published metadata byte for byte (every root
version, timestamp, the snapshot it names and the target roles that snapshot lists) and the target files, so the
device verifies it with the same keys, versions and hashes as `spotter sync`. A catalog that is not a TUF
repository yet (`spotter keys init`) has nothing to sign bundles with: writing one is refused.
"""

from __future__ import annotations

import zipfile
from pathlib import Path
from typing import Any

import shapely
from tuf.api.metadata import Metadata, TargetFile

from spotter.catalog.folder import Catalog
from spotter.catalog.lock import file_lock
from spotter.catalog.records import TileRecord
from spotter.catalog.tuf_repo import require_repository, tuf_dir
from spotter.errors import InputError
from spotter.fileio import atomic_path, sha256_file
from spotter.geo import Projector, TileKey
from spotter.tiles.bundle import METADATA_PREFIX, TIMESTAMP, codebook_member


def select_bbox(records: list[TileRecord], bbox: tuple[float, float, float, float]) -> list[TileRecord]:
    """Tiles whose WGS84 polygon intersects a W,S,E,N box."""
    box = shapely.box(*bbox)
    return [r for r in records if shapely.from_wkb(r.geometry).intersects(box)]


def select_around(records: list[TileRecord], lat: float, lon: float, radius_m: float) -> list[TileRecord]:
    """Tiles whose square comes within `radius_m` of a point (measured in each tile's UTM zone)."""
    if radius_m <= 0:
        raise InputError(f"radius must be positive, got {radius_m}")
    out = []
    for rec in records:
        key = TileKey.parse(rec.tile_id)
        e, n = Projector(key.epsg).to_utm(lat, lon)
        if shapely.box(*key.bounds).distance(shapely.Point(float(e), float(n))) <= radius_m:
            out.append(rec)
    return out


def write_bundle(cat: Catalog, records: list[TileRecord], out: Path, since: int | None = None) -> dict[str, Any]:
    """Pack `records` (filtered to those published after `since`) and the repository's metadata into the bundle
    `out`; returns {snapshot_version, catalog_version, since_version, tiles, codebooks}.

    Holds the catalog lock while packing, so no publish changes a tile or the metadata between the checks and
    the copy; the records are re-read under the lock (a tile republished since the selection goes in at its
    latest).
    """
    require_repository(cat.root)
    with file_lock(cat.lock_path):
        current = {r.tile_id: r for r in cat.records()}
        records = [current[r.tile_id] for r in records if r.tile_id in current]
        return _write_locked(cat, records, Path(out), since)


def _published_metadata(cat: Catalog) -> tuple[dict[str, bytes], dict[str, TargetFile], int]:
    """The metadata files as served (bundle member name -> bytes), every delegated target by path, and the
    snapshot version."""
    tdir = tuf_dir(cat.root)
    members = {f"{METADATA_PREFIX}{p.name}": p.read_bytes() for p in sorted(tdir.glob("[0-9]*.root.json"))}
    members[TIMESTAMP] = (tdir / "timestamp.json").read_bytes()
    snap_version = Metadata.from_bytes(members[TIMESTAMP]).signed.snapshot_meta.version
    snap_name = f"{snap_version}.snapshot.json"
    members[METADATA_PREFIX + snap_name] = (tdir / snap_name).read_bytes()
    targets: dict[str, TargetFile] = {}
    for role_file, meta in Metadata.from_bytes(members[METADATA_PREFIX + snap_name]).signed.meta.items():
        name = f"{meta.version}.{role_file}"
        members[METADATA_PREFIX + name] = (tdir / name).read_bytes()
        if role_file != "targets.json":
            targets.update(Metadata.from_bytes(members[METADATA_PREFIX + name]).signed.targets)
    return members, targets, snap_version


def _signed_file(target: TargetFile | None, path: Path, what: str) -> Path:
    """`path`, after checking that the repository signs exactly its bytes."""
    if target is None or sha256_file(path) != target.hashes.get("sha256") or path.stat().st_size != target.length:
        raise InputError(f"{what} in the catalog does not match its signed TUF target; not bundled")
    return path


def _write_locked(cat: Catalog, records: list[TileRecord], out: Path, since: int | None) -> dict[str, Any]:
    if since is not None:
        records = [r for r in records if r.version > since]
    if not records:
        raise InputError("no tiles to bundle in that area" + (f" since version {since}" if since else ""))
    metadata, targets, snap_version = _published_metadata(cat)
    tile_targets = {t.custom["tile_id"]: p for p, t in targets.items() if "tile_id" in t.custom}
    files: dict[str, Path] = {}  # members are named by their target paths, streamed from disk into the zip
    for rec in records:
        path = cat.tile_path(rec.tile_id)
        if sha256_file(path) != rec.sha256:
            raise InputError(f"tile {rec.tile_id} in the catalog does not match its checksum; not bundled")
        name = tile_targets.get(rec.tile_id, "")
        files[name] = _signed_file(targets.get(name), path, f"tile {rec.tile_id}")
    codebooks = sorted({r.codebook_id for r in records if r.codebook_id})
    for cb in codebooks:
        name = codebook_member(cb)
        files[name] = _signed_file(targets.get(name), cat.codebook_path(cb), f"codebook {cb}")
    with atomic_path(out) as tmp, zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as zf:
        for name, data in sorted(metadata.items()):
            zf.writestr(name, data)
        for name, path in sorted(files.items()):
            zf.write(path, name)
    return {
        "snapshot_version": snap_version,
        "catalog_version": cat.version,
        "since_version": since,
        "tiles": sorted(r.tile_id for r in records),
        "codebooks": codebooks,
    }
