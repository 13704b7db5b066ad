"""Checksums, atomic file writes and an inter-process file lock, one of each for the whole tree.

An atomic write goes to a uniquely named temp file beside the target (`.<name>.<random>.tmp`, so two
processes never share one), is fsynced, then lands by `os.replace`: readers see the old file or the new
one, never half. On any failure the temp file is removed and the old content stays.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, BinaryIO

BLOCK = 1 << 20  # files are hashed in 1 MiB blocks, so no file is held in memory whole


def user_cache_dir() -> Path:
    """The folder for caches that outlive a process (exported networks, ground textures): $SPOTTER_CACHE_DIR,
    else $XDG_CACHE_HOME/spotter or ~/.cache/spotter."""
    base = os.environ.get("SPOTTER_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "spotter"
    )
    return Path(base)


def sha256_bytes(data: bytes) -> str:
    """Hex sha256 of `data`."""
    return hashlib.sha256(data).hexdigest()


def sha256_stream(stream: BinaryIO) -> tuple[str, int]:
    """Hex sha256 and byte count of what is left in a binary stream, read in blocks."""
    digest, size = hashlib.sha256(), 0
    for block in iter(lambda: stream.read(BLOCK), b""):
        digest.update(block)
        size += len(block)
    return digest.hexdigest(), size


def sha256_file(path: str | Path) -> str:
    """Hex sha256 of a file."""
    with open(path, "rb") as fh:
        return sha256_stream(fh)[0]


def temp_path(path: Path) -> Path:
    """A new, empty temp file beside `path` whose name no other writer uses (created exclusively)."""
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:12]}.tmp")
    os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
    return tmp


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temp path to write `path`'s new content to; on leaving, fsync it and replace `path` with it.

    If the block raises, the temp file is removed and `path` keeps its old content.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path)
    try:
        yield tmp
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())  # on disk before it becomes visible under its name
        os.replace(tmp, path)
    except BaseException:  # disk full, interrupted: leave no half-written temp file behind
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Replace `path` with `data` atomically."""
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(data)


def atomic_write_text(path: str | Path, text: str) -> None:
    """Replace `path` with UTF-8 `text` atomically."""
    atomic_write_bytes(path, text.encode())


def atomic_write_json(path: str | Path, obj: Any, *, indent: int | None = None, sort_keys: bool = False) -> None:
    """Replace `path` with `obj` as JSON atomically."""
    atomic_write_text(path, json.dumps(obj, indent=indent, sort_keys=sort_keys))


@contextmanager
def file_lock(path: str | Path) -> Iterator[None]:
    """Hold an exclusive flock on `path` (created if missing) for the duration of the block."""
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)
