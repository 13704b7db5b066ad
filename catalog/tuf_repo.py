"""The catalog as a TUF repository (python-tuf Metadata API): signed tiles and codebooks for devices.

Under the catalog folder, `tuf/` holds the metadata a device verifies (consistent snapshots: `N.root.json`,
`N.targets.json`, `N.region-<name>.json`, `N.snapshot.json`, and `timestamp.json`); the targets are the
catalog's own files (`records.json`, `tiles/<id>.zarr.zip`, `codebooks/<id>.npz`), fetched by their plain
path. Top-level `targets` lists `records.json` (the tile index a device selects from) and delegates each
region's tiles and codebooks to a role `region-<name>`; every tile target carries custom fields (tile id,
bbox as a "W,S,E,N" string, region, schema version, config hash, codebook id, catalog version).

Keys (ed25519, securesystemslib signers): the root key is generated into a file the operator keeps offline
(never inside the catalog); the online keys for targets (also signing the region roles), snapshot and
timestamp live in `<catalog>/.tuf-keys/`, which `serve_repository` never serves. Every publish re-signs
snapshot and timestamp (and the target roles whose content changed); `refresh_timestamp` re-signs only the
timestamp (a cron job, before it expires). Key ceremony and rotation: docs/devices.md.
"""

from __future__ import annotations

import contextlib
import http.server
import json
import os
import re
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from cryptography.hazmat.primitives.serialization import load_pem_private_key
from securesystemslib.signer import CryptoSigner
from tuf.api.metadata import (
    DelegatedRole,
    Delegations,
    Metadata,
    MetaFile,
    Root,
    Snapshot,
    TargetFile,
    Targets,
    Timestamp,
)
from tuf.api.serialization.json import JSONSerializer

from spotter.catalog.lock import file_lock
from spotter.errors import InputError
from spotter.fileio import atomic_write_bytes, sha256_file
from spotter.httpserve import serve_in_thread
from spotter.tiles.layout import RECORDS_JSON, CatalogLayout, codebook_relpath, tile_relpath

TUF_DIR = "tuf"
KEYS_DIR = ".tuf-keys"
ONLINE_ROLES = ("targets", "snapshot", "timestamp")
EXPIRY = {
    "root": timedelta(days=365),
    "targets": timedelta(days=365),
    "snapshot": timedelta(days=7),
    "timestamp": timedelta(days=1),
}
_SERIALIZER = JSONSerializer(compact=False)


def _now(now: datetime | None) -> datetime:
    return (now or datetime.now(UTC)).replace(microsecond=0)


def tuf_dir(catalog_root: str | Path) -> Path:
    """Where the catalog's TUF metadata lives (served at <url>/tuf/)."""
    return Path(catalog_root) / TUF_DIR


def keys_dir(catalog_root: str | Path) -> Path:
    """The online keys (targets, snapshot, timestamp); never served."""
    return Path(catalog_root) / KEYS_DIR


def is_initialised(catalog_root: str | Path) -> bool:
    """Whether `spotter keys init` made this catalog a TUF repository."""
    return (tuf_dir(catalog_root) / "root.json").is_file()


def region_role(region: str) -> str:
    """The delegated role name of a region (characters safe in a file name and a URL)."""
    return "region-" + re.sub(r"[^A-Za-z0-9_.-]", "_", region)


# ---- keys ------------------------------------------------------------------------------------------
def _write_key(signer: CryptoSigner, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as fh:
        fh.write(signer.private_bytes)


def load_signer(path: str | Path) -> CryptoSigner:
    """A signer from an unencrypted PEM private key file (as `init_repository` writes them)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"key file not found: {path}")
    try:
        return CryptoSigner(load_pem_private_key(path.read_bytes(), password=None))
    except (ValueError, TypeError) as exc:
        raise InputError(f"key file {path} is not an unencrypted PEM private key: {exc}") from None


def _online_signer(catalog_root: Path, role: str) -> CryptoSigner:
    return load_signer(keys_dir(catalog_root) / f"{role}.pem")


def _outside(path: Path, root: Path) -> bool:
    try:
        path.resolve().relative_to(root.resolve())
    except ValueError:
        return True
    return False


# ---- reading the published state ------------------------------------------------------------------
def _read(path: Path) -> Metadata:
    return Metadata.from_bytes(path.read_bytes())


def current_root(catalog_root: str | Path) -> Metadata[Root]:
    """The newest published root metadata."""
    return _read(tuf_dir(catalog_root) / "root.json")


def _published(catalog_root: Path) -> tuple[Metadata | None, dict[str, Metadata]]:
    """The published snapshot and the target roles it lists (by name), or (None, {}) before the first."""
    tdir = tuf_dir(catalog_root)
    ts_path = tdir / "timestamp.json"
    if not ts_path.is_file():
        return None, {}
    snap_version = _read(ts_path).signed.snapshot_meta.version
    snapshot = _read(tdir / f"{snap_version}.snapshot.json")
    roles = {}
    for name, meta in snapshot.signed.meta.items():
        role = name.removesuffix(".json")
        roles[role] = _read(tdir / f"{meta.version}.{name}")
    return snapshot, roles


def _write(md: Metadata, path: Path) -> bytes:
    data = md.to_bytes(_SERIALIZER)
    atomic_write_bytes(path, data)
    return data


# ---- building --------------------------------------------------------------------------------------
def _tile_targets(layout: CatalogLayout) -> dict[str, dict[str, TargetFile]]:
    """Tile and codebook targets per region, from records.json (sha256 and size checked at publish)."""
    if not layout.records_json_path.is_file():
        return {}
    records = json.loads(layout.records_json_path.read_text())["tiles"]
    by_region: dict[str, dict[str, TargetFile]] = {}
    for tid, rec in sorted(records.items()):
        custom = {
            "tile_id": tid,
            "bbox": ",".join(f"{v:.7f}" for v in rec["bbox"]),  # W,S,E,N; canonical JSON has no floats
            "region": rec["region"],
            "epsg": rec["epsg"],
            "schema_version": rec["schema_version"],
            "config_hash": rec["config_hash"],
            "codebook_id": rec["codebook_id"],
            "catalog_version": rec["version"],
        }
        path = tile_relpath(tid)
        targets = by_region.setdefault(rec["region"], {})
        targets[path] = TargetFile(rec["bytes"], {"sha256": rec["sha256"]}, path, {"custom": custom})
        cb = rec["codebook_id"]
        if cb and codebook_relpath(cb) not in targets:
            cb_path = layout.codebook_path(cb)
            if cb_path.is_file():
                rel = codebook_relpath(cb)
                custom_cb = {"codebook_id": cb}
                targets[rel] = TargetFile(
                    cb_path.stat().st_size, {"sha256": sha256_file(cb_path)}, rel, {"custom": custom_cb}
                )
    return by_region


def _next(
    old: Metadata | None, signed: Targets, now: datetime, expiry: timedelta, force: bool
) -> tuple[Metadata[Targets], bool]:
    """`signed` at the old version when its content is unchanged (and not forced), else one version up."""
    if old is not None:
        same = old.signed.targets == signed.targets and old.signed.delegations == signed.delegations
        if same and not force and old.signed.expires > now + expiry / 2:
            return old, False
        signed.version = old.signed.version + 1
    signed.expires = now + expiry
    return Metadata(signed), True


def publish_metadata(catalog_root: str | Path, now: datetime | None = None, force: bool = False) -> int:
    """Re-sign the repository for the catalog's current records: changed target roles get a new version,
    snapshot and timestamp always do. The caller holds the catalog lock. Returns the new snapshot version.

    `now` is the signing time the expiries count from (tests publish in the past); `force` bumps every
    role (after a key rotation, so all metadata carries the new keys' signatures).
    """
    root_dir = Path(catalog_root)
    layout = CatalogLayout(root_dir)
    tdir = tuf_dir(root_dir)
    now = _now(now)
    targets_signer = _online_signer(root_dir, "targets")
    snapshot, old_roles = _published(root_dir)
    per_region = _tile_targets(layout)

    written: dict[str, Metadata] = {}
    delegated = {}
    for region, targets in sorted(per_region.items()):
        name = region_role(region)
        md, changed = _next(old_roles.get(name), Targets(targets=targets), now, EXPIRY["targets"], force)
        if changed:
            md.signatures.clear()
            md.sign(targets_signer)
            written[name] = md
        delegated[name] = md
    keyid = targets_signer.public_key.keyid
    roles = {
        name: DelegatedRole(name, [keyid], 1, True, paths=sorted(md.signed.targets)) for name, md in delegated.items()
    }
    top_targets: dict[str, TargetFile] = {}
    if layout.records_json_path.is_file():
        top_targets[RECORDS_JSON] = TargetFile.from_file(RECORDS_JSON, str(layout.records_json_path), ["sha256"])
    delegations = Delegations({keyid: targets_signer.public_key}, roles) if roles else None
    top, changed = _next(
        old_roles.get("targets"), Targets(targets=top_targets, delegations=delegations), now, EXPIRY["targets"], force
    )
    if changed:
        top.signatures.clear()
        top.sign(targets_signer)
        written["targets"] = top
    for name, md in written.items():
        _write(md, tdir / f"{md.signed.version}.{name}.json")

    meta = {"targets.json": MetaFile(top.signed.version)}
    meta.update({f"{name}.json": MetaFile(md.signed.version) for name, md in delegated.items()})
    snap_version = snapshot.signed.version + 1 if snapshot is not None else 1
    snap = Metadata(Snapshot(version=snap_version, expires=now + EXPIRY["snapshot"], meta=meta))
    snap.sign(_online_signer(root_dir, "snapshot"))
    snap_bytes = _write(snap, tdir / f"{snap_version}.snapshot.json")
    _write_timestamp(root_dir, snap_version, snap_bytes, now)
    return snap_version


def _write_timestamp(root_dir: Path, snap_version: int, snap_bytes: bytes, now: datetime) -> None:
    ts_path = tuf_dir(root_dir) / "timestamp.json"
    version = _read(ts_path).signed.version + 1 if ts_path.is_file() else 1
    snap_meta = MetaFile(snap_version, length=len(snap_bytes), hashes={"sha256": _sha256(snap_bytes)})
    ts = Metadata(Timestamp(version=version, expires=now + EXPIRY["timestamp"], snapshot_meta=snap_meta))
    ts.sign(_online_signer(root_dir, "timestamp"))
    _write(ts, ts_path)  # last: the one file a client reads first


def _sha256(data: bytes) -> str:
    from spotter.fileio import sha256_bytes

    return sha256_bytes(data)


def refresh_timestamp(catalog_root: str | Path, now: datetime | None = None) -> int:
    """Re-sign timestamp.json for the current snapshot with a fresh expiry (the online timestamp key's job).
    Returns the new timestamp version."""
    root_dir = Path(catalog_root)
    require_repository(root_dir)
    with file_lock(CatalogLayout(root_dir).lock_path):
        tdir = tuf_dir(root_dir)
        snap_version = _read(tdir / "timestamp.json").signed.snapshot_meta.version
        snap_bytes = (tdir / f"{snap_version}.snapshot.json").read_bytes()
        _write_timestamp(root_dir, snap_version, snap_bytes, _now(now))
        return _read(tdir / "timestamp.json").signed.version


def require_repository(root_dir: str | Path) -> None:
    """A catalog folder that `spotter keys init` made a TUF repository, else a one-line InputError."""
    root_dir = Path(root_dir)
    CatalogLayout(root_dir).require()
    if not is_initialised(root_dir):
        raise InputError(f"catalog {root_dir} is not a TUF repository yet: run `spotter keys init` first")


# ---- key ceremony and rotation ---------------------------------------------------------------------
def _write_root(root_dir: Path, root: Metadata[Root]) -> None:
    tdir = tuf_dir(root_dir)
    data = _write(root, tdir / f"{root.signed.version}.root.json")
    atomic_write_bytes(tdir / "root.json", data)


def init_repository(catalog_root: str | Path, root_key_out: str | Path, now: datetime | None = None) -> Path:
    """The key ceremony: a new root key written to `root_key_out` (keep it offline, outside the catalog),
    online targets/snapshot/timestamp keys in <catalog>/.tuf-keys/, root v1, and the first signed metadata.
    Returns the path of root.json, the file devices are provisioned with."""
    root_dir = Path(catalog_root)
    CatalogLayout(root_dir).require()
    root_key_out = Path(root_key_out)
    if is_initialised(root_dir):
        raise InputError(f"catalog {root_dir} is already a TUF repository (rotate keys instead)")
    if not _outside(root_key_out, root_dir):
        raise InputError(f"the root key must be kept outside the catalog folder, not at {root_key_out}")
    if root_key_out.exists():
        raise InputError(f"refusing to overwrite an existing key file: {root_key_out}")
    now = _now(now)
    root_signer = CryptoSigner.generate_ed25519()
    root = Root(expires=now + EXPIRY["root"], consistent_snapshot=True)
    root.add_key(root_signer.public_key, "root")
    for role in ONLINE_ROLES:
        signer = CryptoSigner.generate_ed25519()
        _write_key(signer, keys_dir(root_dir) / f"{role}.pem")
        root.add_key(signer.public_key, role)
    _write_key(root_signer, root_key_out)
    md = Metadata(root)
    md.sign(root_signer)
    tuf_dir(root_dir).mkdir(parents=True, exist_ok=True)
    with file_lock(CatalogLayout(root_dir).lock_path):
        _write_root(root_dir, md)
        publish_metadata(root_dir, now)
    return tuf_dir(root_dir) / "root.json"


def rotate_key(
    catalog_root: str | Path,
    role: str,
    root_key: str | Path,
    new_root_key_out: str | Path | None = None,
    now: datetime | None = None,
) -> int:
    """Replace `role`'s key with a new one: a new root version signed by the current root key (and, when the
    root key itself rotates, by the new one, written to `new_root_key_out`), then every role re-signed.
    Devices follow the chain of roots on their next sync. Returns the new root version."""
    root_dir = Path(catalog_root)
    require_repository(root_dir)
    if role not in ("root", *ONLINE_ROLES):
        raise InputError(f"--role must be one of root, {', '.join(ONLINE_ROLES)}, got '{role}'")
    if (role == "root") != (new_root_key_out is not None):
        raise InputError("rotating the root key needs --new-root-key-out (and only then)")
    old_signer = load_signer(root_key)
    now = _now(now)
    with file_lock(CatalogLayout(root_dir).lock_path):
        md = current_root(root_dir)
        root = md.signed
        if old_signer.public_key.keyid not in root.roles["root"].keyids:
            raise InputError(f"{root_key} is not the current root key of {root_dir}")
        new_signer = CryptoSigner.generate_ed25519()
        for keyid in list(root.roles[role].keyids):
            root.revoke_key(keyid, role)
        root.add_key(new_signer.public_key, role)
        root.version += 1
        root.expires = now + EXPIRY["root"]
        new_md = Metadata(root)
        new_md.sign(old_signer)
        if role == "root":
            out = Path(new_root_key_out)
            if not _outside(out, root_dir) or out.exists():
                raise InputError(f"the new root key must go to a new file outside the catalog, not {out}")
            new_md.sign(new_signer, append=True)
            _write_key(new_signer, out)
        else:
            _write_key(new_signer, keys_dir(root_dir) / f"{role}.pem")
        _write_root(root_dir, new_md)
        publish_metadata(root_dir, now, force=True)
        return root.version


# ---- serving ---------------------------------------------------------------------------------------
_SERVED = re.compile(r"^/(tuf/[A-Za-z0-9_.-]+\.json|records\.json|tiles/[A-Za-z0-9_.-]+|codebooks/[A-Za-z0-9_.-]+)$")


class _Handler(http.server.SimpleHTTPRequestHandler):
    """GET of the repository's public files only (metadata, records.json, tiles, codebooks); never the keys."""

    def __init__(self, *args: Any, directory: str, **kwargs: Any) -> None:
        super().__init__(*args, directory=directory, **kwargs)

    def send_head(self):  # noqa: ANN201 - http.server's own signature
        path = self.path.split("?", 1)[0]
        if not _SERVED.match(path) or ".." in path or not (Path(self.directory) / path[1:]).is_file():
            self.send_error(404, "not in the repository")
            return None
        return super().send_head()

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - http.server's own signature
        pass


@contextlib.contextmanager
def serve_repository(catalog_dir: str | Path, host: str = "127.0.0.1", port: int = 0) -> Iterator[str]:
    """Serve the catalog's TUF repository over HTTP in a background thread; yields the base URL
    (`http://host:port/`, the real port when `port` is 0). The server stops when the block ends."""
    root_dir = Path(catalog_dir)
    require_repository(root_dir)

    def handler(*args: Any, **kwargs: Any) -> _Handler:
        return _Handler(*args, directory=str(root_dir), **kwargs)

    with serve_in_thread(handler, host, port, "spotter-serve") as bound:
        yield f"http://{host}:{bound}/"
