"""Device-side reader of an offline bundle: one zip exporting the catalog's TUF repository for an area, verified
in full against a root the device already trusts before anything is loaded.

A bundle (written by `spotter bundle`, spotter.catalog.bundle) holds the repository's metadata exactly as it is
served (`tuf/N.root.json` for every root version, `tuf/timestamp.json`, `tuf/N.snapshot.json`,
`tuf/N.targets.json`, `tuf/N.region-<name>.json`) and the bundled target files under their catalog paths
(the tiles, stored uncompressed, and their `codebooks/<id>.npz`). The device walks the root chain from
its trusted root, checks timestamp -> snapshot -> targets -> region roles (signatures by the trusted keys, the
versions and hashes each names), refuses versions older than those it has seen (rollback), and checks every member
against its signed length and sha256. Members are read as bytes straight from the zip; nothing is unpacked.

python-tuf's `ngclient` runs this workflow only against a remote repository (its trusted-metadata set is
internal), so the steps over zip members are written here with python-tuf's public Metadata API. A bundle
travels offline, so the timestamp's and snapshot's expiry (freshness, which `spotter sync` checks) are not
checked; root and targets expiry are.
"""

from __future__ import annotations

import re
import struct
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any
from urllib import parse

from spotter.errors import InputError
from spotter.fileio import atomic_write_bytes
from spotter.tiles.layout import CODEBOOKS_DIR, TILES_DIR, codebook_relpath
from spotter.tiles.schema import SCHEMA_VERSION, TileData, readable_schema, readable_schemas_text

# Everything a corrupt or truncated zip can raise while its directory or a member is read.
_ZIP_ERRORS = (zipfile.BadZipFile, EOFError, OSError, ValueError, NotImplementedError, struct.error, zlib.error)
METADATA_PREFIX = "tuf/"
TIMESTAMP = METADATA_PREFIX + "timestamp.json"
MAX_ROOT_ROTATIONS = 32  # python-tuf's ngclient default
_OLDER_ROOT = re.compile(re.escape(METADATA_PREFIX) + r"[0-9]+\.root\.json")


def codebook_member(codebook_id: str) -> str:
    """Name of a codebook inside a bundle: its path in a catalog folder (and its TUF target path)."""
    return codebook_relpath(codebook_id)


@dataclass(frozen=True)
class BundleTrust:
    """What a device verifies a bundle against: the repository's root.json (given out of band) and/or a folder
    of the TUF metadata it trusts (root.json, and the timestamp and snapshot it has seen: a bundle older than
    those is a rollback). A folder without root.json is initialised from `root`; after a bundle verifies, its
    newer root, timestamp and snapshot are stored there."""

    root: Path | None = None
    trusted_dir: Path | None = None


def _verify_by(delegator: Any, role: str, md: Any) -> None:
    """python-tuf's check that `md` carries a threshold of signatures by the keys `delegator` trusts for `role`."""
    delegator.signed.verify_delegate(role, md.signed_bytes, md.signatures)


def _safe_name(name: str) -> bool:
    """A member name that stays inside the bundle: relative, POSIX, no '..', no drive or backslash."""
    if not name or "\\" in name or name.startswith("/") or ":" in name:
        return False
    return all(part not in ("", ".", "..") for part in PurePosixPath(name).parts) and not name.endswith("/")


class BundleSource:
    """TileSource over a bundle file. The constructor verifies everything (zip structure and member paths, the
    TUF metadata against the trusted root, rollback against the versions seen, every member's length and hash)
    and raises a one-line InputError on the first refusal."""

    def __init__(self, path: str | Path, trust: BundleTrust | None = None) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise InputError(f"bundle not found: {self.path}")
        trust = trust or BundleTrust()
        trusted_root = self._trusted_root(trust)
        self._zip = self._open_zip()
        try:
            self._members = self._check_names()
            self._verify(trusted_root, trust.trusted_dir)
        except BaseException:
            self._zip.close()
            raise

    # ---- trust ---------------------------------------------------------------------------------------
    def _refused(self, kind: str, detail: Any) -> InputError:
        return InputError(f"bundle {self.path.name} refused: {kind}: {' '.join(str(detail).split())}")

    def _trusted_root(self, trust: BundleTrust) -> bytes:
        if trust.trusted_dir is not None and (trust.trusted_dir / "root.json").is_file():
            return (trust.trusted_dir / "root.json").read_bytes()
        if trust.root is None:
            where = f" ({trust.trusted_dir} holds no root.json yet)" if trust.trusted_dir is not None else ""
            raise InputError(
                f"bundle {self.path.name}: no trusted root{where}: pass --root ROOT_JSON "
                "(the catalog's tuf/root.json, handed to the device out of band)"
            )
        if not Path(trust.root).is_file():
            raise InputError(f"root metadata not found: {trust.root}")
        return Path(trust.root).read_bytes()

    # ---- zip -----------------------------------------------------------------------------------------
    def _open_zip(self) -> zipfile.ZipFile:
        try:
            return zipfile.ZipFile(self.path)
        except _ZIP_ERRORS as exc:
            raise InputError(f"bundle {self.path.name} is not a readable zip (truncated?): {exc}") from None

    def _check_names(self) -> set[str]:
        names = self._zip.namelist()
        for name in names:
            if not _safe_name(name):
                raise InputError(f"bundle {self.path.name}: unsafe member path '{name}' refused")
        if len(set(names)) != len(names):
            raise InputError(f"bundle {self.path.name}: duplicate member names")
        if TIMESTAMP not in names:
            raise InputError(f"bundle {self.path.name}: no {TIMESTAMP} (truncated or not a bundle)")
        return set(names)

    def _read_raw(self, name: str) -> bytes:
        if name not in self._members:
            raise InputError(f"bundle {self.path.name}: no member {name}")
        try:
            return self._zip.read(name)
        except (*_ZIP_ERRORS, KeyError) as exc:
            raise InputError(f"bundle {self.path.name}: member {name} is unreadable (truncated?): {exc}") from None

    # ---- TUF verification ----------------------------------------------------------------------------
    def _metadata(self, data: bytes, role_type: str, name: str) -> Any:
        from tuf.api.metadata import Metadata
        from tuf.api.serialization import DeserializationError

        try:
            md = Metadata.from_bytes(data)
        except DeserializationError as exc:
            raise self._refused("bad metadata", f"{name}: {exc}") from None
        if md.signed.type != role_type:
            raise self._refused("bad metadata", f"{name} is {md.signed.type} metadata, expected {role_type}")
        return md

    def _member_metadata(self, name: str, role_type: str) -> tuple[Any, bytes]:
        data = self._read_raw(name)
        return self._metadata(data, role_type, name), data

    def _checked(self, step: Callable[[], None]) -> None:
        """Run one python-tuf check, turning its exceptions into the one-line refusal."""
        from tuf.api import exceptions as ex

        kinds = [
            (ex.UnsignedMetadataError, "not signed by the trusted keys"),
            (ex.LengthOrHashMismatchError, "length or hash mismatch (tampered)"),
            (ex.BadVersionNumberError, "version mismatch (rollback or mix-and-match)"),
            (ex.ExpiredMetadataError, "expired metadata"),
            (ValueError, "bad metadata"),
        ]
        try:
            step()
        except tuple(cls for cls, _ in kinds) as exc:
            raise self._refused(next(k for cls, k in kinds if isinstance(exc, cls)), exc) from None

    def _verify(self, trusted_root: bytes, trusted_dir: Path | None) -> None:
        root = self._metadata(trusted_root, "root", "the trusted root")
        self._read_metadata: set[str] = set()
        new_roots = []
        for version in range(root.signed.version + 1, root.signed.version + 1 + MAX_ROOT_ROTATIONS):
            name = f"{METADATA_PREFIX}{version}.root.json"
            if name not in self._members:
                break
            new, data = self._member_metadata(name, "root")
            self._checked(lambda r=root, n=new: _verify_by(r, "root", n))  # signed by the old root's keys
            self._checked(lambda n=new: _verify_by(n, "root", n))  # and by its own
            if new.signed.version != version:
                raise self._refused("version mismatch (rollback or mix-and-match)", f"{name} is v{new.signed.version}")
            root = new
            new_roots.append(data)
            self._read_metadata.add(name)
        if root.signed.is_expired():
            raise self._refused("expired metadata", f"root v{root.signed.version} expired {root.signed.expires}")

        seen_ts, seen_snap = self._seen(trusted_dir, "timestamp"), self._seen(trusted_dir, "snapshot")
        timestamp, ts_bytes = self._member_metadata(TIMESTAMP, "timestamp")
        self._checked(lambda: _verify_by(root, "timestamp", timestamp))
        snap_meta = timestamp.signed.snapshot_meta
        if seen_ts is not None:
            self._no_rollback("timestamp", timestamp.signed.version, seen_ts.signed.version)
            self._no_rollback("snapshot", snap_meta.version, seen_ts.signed.snapshot_meta.version)
        snap_name = f"{METADATA_PREFIX}{snap_meta.version}.snapshot.json"
        snap_bytes = self._read_raw(snap_name)
        self._checked(lambda: snap_meta.verify_length_and_hashes(snap_bytes))
        snapshot = self._metadata(snap_bytes, "snapshot", snap_name)
        self._checked(lambda: _verify_by(root, "snapshot", snapshot))
        self._expect_version("snapshot", snapshot, snap_meta.version)
        if seen_snap is not None:
            for role_file, meta in seen_snap.signed.meta.items():
                new_meta = snapshot.signed.meta.get(role_file)
                if new_meta is None:
                    raise self._refused("version mismatch (rollback or mix-and-match)", f"{role_file} was removed")
                self._no_rollback(role_file.removesuffix(".json"), new_meta.version, meta.version)

        targets = self._role(snapshot, "targets", lambda md: _verify_by(root, "targets", md))
        self._roles = {"targets": targets}
        if targets.signed.delegations is not None:
            for name in targets.signed.delegations.roles or {}:
                self._roles[name] = self._role(snapshot, name, lambda md, n=name: _verify_by(targets, n, md))
        self.snapshot_version = snap_meta.version
        self._read_metadata |= {TIMESTAMP, snap_name}
        self._targets = self._check_members()
        if trusted_dir is not None:
            try:
                self._remember(trusted_dir, new_roots, root, trusted_root, ts_bytes, snap_bytes)
            except OSError as exc:
                raise InputError(f"cannot store trusted metadata in {trusted_dir}: {exc.strerror or exc}") from None

    def _seen(self, trusted_dir: Path | None, role: str) -> Any:
        if trusted_dir is None or not (trusted_dir / f"{role}.json").is_file():
            return None
        return self._metadata((trusted_dir / f"{role}.json").read_bytes(), role, f"the trusted {role}")

    def _no_rollback(self, role: str, version: int, seen: int) -> None:
        if version < seen:
            raise self._refused("rollback", f"{role} v{version} is older than the v{seen} this device has seen")

    def _expect_version(self, role: str, md: Any, version: int) -> None:
        if md.signed.version != version:
            raise self._refused(
                "version mismatch (rollback or mix-and-match)", f"expected {role} v{version}, got v{md.signed.version}"
            )

    def _role(self, snapshot: Any, role: str, verify: Callable[[Any], None]) -> Any:
        """A targets role named by the snapshot: its version and hashes as listed, signed, not expired."""
        meta = snapshot.signed.meta.get(f"{role}.json")
        if meta is None:
            raise self._refused("bad metadata", f"the snapshot lists no {role}")
        name = f"{METADATA_PREFIX}{meta.version}.{parse.quote(role, '')}.json"
        data = self._read_raw(name)
        self._read_metadata.add(name)
        self._checked(lambda: meta.verify_length_and_hashes(data))
        md = self._metadata(data, "targets", name)
        self._checked(lambda: verify(md))
        self._expect_version(role, md, meta.version)
        if md.signed.is_expired():
            raise self._refused("expired metadata", f"{role} v{md.signed.version} expired {md.signed.expires}")
        return md

    def _target(self, path: str) -> Any:
        """The TargetFile for `path`: from the top-level targets or a region role delegated that path, or None."""
        top = self._roles["targets"].signed
        if path in top.targets:
            return top.targets[path]
        for role, _terminating in top.delegations.get_roles_for_target(path) if top.delegations else ():
            md = self._roles.get(role)
            if md is not None and path in md.signed.targets:
                return md.signed.targets[path]
        return None

    def _check_members(self) -> dict[str, Any]:
        """Every payload member is a signed target at its signed length and hashes; tiles of a known schema."""
        older_roots = {n for n in self._members if _OLDER_ROOT.fullmatch(n)}  # before the trusted root: unread
        out = {}
        for name in sorted(self._members - self._read_metadata - older_roots):
            target = self._target(name)
            if target is None or not name.startswith((f"{TILES_DIR}/", f"{CODEBOOKS_DIR}/")):
                raise self._refused("not signed by the repository", name)
            schema = target.custom.get("schema_version", SCHEMA_VERSION) if name.startswith(TILES_DIR) else None
            if schema is not None and not readable_schema(schema):
                tid = target.custom.get("tile_id")
                raise InputError(
                    f"bundle {self.path.name}: tile {tid} has unknown schema_version {schema} "
                    f"(this reader supports {readable_schemas_text()})"
                )
            try:
                with self._zip.open(name) as fh:
                    self._checked(lambda t=target, f=fh: t.verify_length_and_hashes(f))
            except InputError:
                raise
            except _ZIP_ERRORS as exc:
                raise InputError(f"bundle {self.path.name}: member {name} is unreadable (truncated?): {exc}") from None
            out[name] = target
        tiles = {t.custom.get("tile_id"): n for n, t in out.items() if n.startswith(f"{TILES_DIR}/")}
        if None in tiles or len(tiles) != sum(n.startswith(f"{TILES_DIR}/") for n in out):
            raise self._refused("bad metadata", "a tile target without a tile id, or one tile under two paths")
        self._tile_members = tiles  # tile id -> member name (its signed target path)
        return out

    def _remember(
        self, trusted_dir: Path, new_roots: list[bytes], root: Any, trusted_root: bytes, ts: bytes, snap: bytes
    ) -> None:
        """Store the verified root, timestamp and snapshot as the device's trusted metadata (newer ones only)."""
        trusted_dir.mkdir(parents=True, exist_ok=True)
        if new_roots or not (trusted_dir / "root.json").is_file():
            atomic_write_bytes(trusted_dir / "root.json", new_roots[-1] if new_roots else trusted_root)
        for role, data in (("timestamp", ts), ("snapshot", snap)):
            seen = self._seen(trusted_dir, role)
            if seen is None or self._metadata(data, role, role).signed.version > seen.signed.version:
                atomic_write_bytes(trusted_dir / f"{role}.json", data)

    # ---- TileSource --------------------------------------------------------------------------------
    @property
    def version(self) -> int:
        """The repository snapshot version the bundle was exported at."""
        return self.snapshot_version

    def tile_ids(self) -> list[str]:
        """Ids of the tiles in the bundle."""
        return sorted(self._tile_members)

    def _member(self, name: str) -> bytes:
        """A payload member's bytes, checked against its signed length and hashes again (the file may change)."""
        data = self._read_raw(name)
        self._checked(lambda: self._targets[name].verify_length_and_hashes(data))
        return data

    def _tile_bytes(self, tile_id: str) -> bytes:
        name = self._tile_members.get(tile_id)
        if name is None:
            raise InputError(f"tile {tile_id} is not in bundle {self.path.name}")
        return self._member(name)

    def tile_header(self, tile_id: str) -> dict[str, Any]:
        """The tile's attributes, read from its member bytes."""
        from spotter.tiles.store import read_tile_header

        return read_tile_header(self._tile_bytes(tile_id))

    def read_tile(self, tile_id: str) -> TileData:
        """Load one tile from its member bytes (length and hashes checked again)."""
        from spotter.tiles.store import read_tile

        return read_tile(self._tile_bytes(tile_id))

    def codebook_bytes(self, codebook_id: str) -> bytes:
        """The .npz content of a codebook in the bundle."""
        name = codebook_member(codebook_id)
        if name not in self._targets:
            raise InputError(f"codebook {codebook_id} is not in bundle {self.path.name}")
        return self._member(name)

    def close(self) -> None:
        """Close the bundle file."""
        self._zip.close()

    def __enter__(self) -> BundleSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
