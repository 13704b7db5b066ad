"""Where a catalog's bytes live: a local folder, or object storage (`s3://`, `gs://`, `file://`) through obstore.

The catalog needs five operations of its storage: get, overwrite, create-if-absent (the atomic switch of a
versioned manifest and the upload of immutable tile objects), list and delete. A local folder does them with the
standard library (create-if-absent is a hard link of a complete temp file, which fails if the name exists), so
the device runtime needs no object-store library; URLs go through obstore, imported lazily (the `objstore`
extra), whose create mode is S3's `If-None-Match: *` conditional PUT (GCS: `ifGenerationMatch=0`).
Object storage is configured by the standard variables (`AWS_ENDPOINT_URL`, `AWS_ACCESS_KEY_ID`, ...).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any, Protocol

from spotter.errors import InputError
from spotter.fileio import atomic_write_bytes, temp_path

URL_SCHEMES = ("s3://", "gs://", "file://")
_RAISE = object()  # ObjectStore._call: no stand-in value for a missing object


def is_url(location: str | Path) -> bool:
    """Whether `location` names object storage (an s3/gs/file URL) rather than a local folder."""
    text = str(location)
    if "://" in text and not text.startswith(URL_SCHEMES):
        raise InputError(f"unsupported catalog URL '{text}' (use a folder, s3://, gs:// or file://)")
    return text.startswith(URL_SCHEMES)


class Store(Protocol):
    """Byte storage under one root, addressed by '/'-separated keys relative to it."""

    location: str

    def get(self, key: str) -> bytes | None:
        """The object's bytes, or None if there is none."""
        ...

    def put(self, key: str, data: bytes) -> None:
        """Write (or replace) an object atomically: readers see the old bytes or the new, never half."""
        ...

    def create(self, key: str, data: bytes) -> bool:
        """Write an object only if none has that key; False if one exists (another writer got there first)."""
        ...

    def create_from_file(self, key: str, path: Path) -> bool:
        """`create` with the content of a local file (streamed, not read whole where the store allows)."""
        ...

    def size(self, key: str) -> int | None:
        """The object's size in bytes, or None if there is none."""
        ...

    def modified(self, key: str) -> float | None:
        """When the object was last written (POSIX seconds), or None if there is none."""
        ...

    def list(self, prefix: str) -> list[str]:
        """Keys under the folder `prefix` (no trailing slash), sorted."""
        ...

    def delete(self, key: str) -> None:
        """Remove an object (no error if it is gone)."""
        ...


class LocalStore:
    """A local folder as a Store (standard library only)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.location = str(self.root)

    def _path(self, key: str) -> Path:
        return self.root / key

    def get(self, key: str) -> bytes | None:
        try:
            return self._path(key).read_bytes()
        except (FileNotFoundError, IsADirectoryError):
            return None

    def put(self, key: str, data: bytes) -> None:
        atomic_write_bytes(self._path(key), data)

    def _link_new(self, tmp: Path, path: Path) -> bool:
        try:
            with open(tmp, "rb") as fh:
                os.fsync(fh.fileno())
            os.link(tmp, path)  # atomic and fails if `path` exists: POSIX create-if-absent of a complete file
            return True
        except FileExistsError:
            return False
        finally:
            tmp.unlink(missing_ok=True)

    def create(self, key: str, data: bytes) -> bool:
        path = self._path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = temp_path(path)
        try:
            tmp.write_bytes(data)
        except BaseException:  # disk full: no temp file left behind
            tmp.unlink(missing_ok=True)
            raise
        return self._link_new(tmp, path)

    def create_from_file(self, key: str, path: Path) -> bool:
        dest = self._path(key)
        dest.parent.mkdir(parents=True, exist_ok=True)
        tmp = temp_path(dest)
        try:
            shutil.copyfile(path, tmp)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        return self._link_new(tmp, dest)

    def size(self, key: str) -> int | None:
        try:
            return self._path(key).stat().st_size
        except FileNotFoundError:
            return None

    def modified(self, key: str) -> float | None:
        try:
            return self._path(key).stat().st_mtime
        except FileNotFoundError:
            return None

    def list(self, prefix: str) -> list[str]:
        folder = self._path(prefix)
        if not folder.is_dir():
            return []
        return sorted(f"{prefix}/{p.name}" for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))

    def delete(self, key: str) -> None:
        self._path(key).unlink(missing_ok=True)


class StoreError(OSError):
    """Object storage failed in a way a retry may fix (network, server error); the message is one line."""


class ObjectStore:
    """An s3://, gs:// or file:// URL as a Store, through obstore (imported here only).

    obstore's errors become one line: a missing object is None, a missing bucket or denied access is bad input
    (InputError), anything else (network, 5xx after obstore's own retries) a StoreError."""

    def __init__(self, url: str) -> None:
        try:
            import obstore
            from obstore.store import from_url
        except ImportError:
            raise InputError(f"catalog {url} needs obstore: pip install 'spotter[objstore]'") from None
        self._ob = obstore
        self.location = url.rstrip("/")
        options = {"allow_http": True} if os.environ.get("AWS_ENDPOINT_URL", "").startswith("http://") else {}
        kwargs = {"mkdir": True} if url.startswith("file://") else {"client_options": options}
        self._store = from_url(self.location, **kwargs)

    def _call(self, what: str, fn: Any, *args: Any, missing: Any = _RAISE, **kwargs: Any) -> Any:
        """`fn(store, *args)`; a missing object gives `missing` (when given), other errors one line."""
        from obstore.exceptions import (
            AlreadyExistsError,
            BaseError,
            PermissionDeniedError,
            PreconditionError,
            UnauthenticatedError,
        )

        try:
            return fn(self._store, *args, **kwargs)
        except (AlreadyExistsError, PreconditionError):
            raise
        except FileNotFoundError as exc:
            if missing is not _RAISE:
                return missing
            raise InputError(f"{self.location}: no such bucket or object ({_first_line(exc)})") from None
        except (PermissionDeniedError, UnauthenticatedError) as exc:
            raise InputError(f"{self.location}: access denied to {what} ({_first_line(exc)})") from None
        except BaseError as exc:
            if "404 Not Found" in str(exc):  # S3 answers a listing of a missing bucket with a generic 404
                raise InputError(f"{self.location}: no such bucket ({_first_line(exc)})") from None
            raise StoreError(f"{self.location}: {what} failed: {_first_line(exc)}") from None

    def get(self, key: str) -> bytes | None:
        result = self._call(f"get {key}", self._ob.get, key, missing=None)
        return None if result is None else bytes(result.bytes())

    def put(self, key: str, data: bytes) -> None:
        self._call(f"put {key}", self._ob.put, key, data)  # one PUT: atomic on S3 and GCS

    def create(self, key: str, data: bytes) -> bool:
        return self._create(key, data)

    def create_from_file(self, key: str, path: Path) -> bool:
        return self._create(key, Path(path))

    def _create(self, key: str, data: bytes | Path) -> bool:
        from obstore.exceptions import AlreadyExistsError, PreconditionError

        try:
            self._call(f"create {key}", self._ob.put, key, data, mode="create")
            return True
        except (AlreadyExistsError, PreconditionError):
            return False

    def size(self, key: str) -> int | None:
        meta = self._call(f"head {key}", self._ob.head, key, missing=None)
        return None if meta is None else int(meta["size"])

    def modified(self, key: str) -> float | None:
        meta = self._call(f"head {key}", self._ob.head, key, missing=None)
        return None if meta is None else meta["last_modified"].timestamp()

    def list(self, prefix: str) -> list[str]:
        def listing(store: Any, pre: str) -> list[str]:
            return sorted(m["path"] for batch in self._ob.list(store, prefix=pre) for m in batch)

        return self._call(f"list {prefix}/", listing, f"{prefix}/")

    def delete(self, key: str) -> None:
        self._call(f"delete {key}", self._ob.delete, key, missing=None)


def _first_line(exc: BaseException) -> str:
    return (str(exc).splitlines() or [type(exc).__name__])[0][:300]


def open_store(location: str | Path) -> Store:
    """The Store for a catalog location: a URL through obstore, anything else a local folder."""
    return ObjectStore(str(location)) if is_url(location) else LocalStore(location)
