"""Facade textures kept on disk between processes and builds, so each one is drawn once per machine.

A facade texture is a pure function of its inputs (the building's `FacadeParams`, the wall's size and index,
pixels per metre, party wall or not) and of the drawing code, and it costs about 60 ns of CPU per pixel to draw
(15 ms for a 20 x 15 m wall at full detail), while reading it back costs a copy. Every build worker renders the
walls its neighbours render too, and every build of a city (profiles, worlds, rebuilds) renders the same walls.

Key: a file's name hashes every input with `code_digest()` (the source of `spotter.sim.textures` and
`spotter.sim.styles`, the NumPy and OpenCV versions), so an edit of the drawing code or a library upgrade misses
instead of reading stale pixels. Bound: `DISK_BYTES` in all; beyond it the least recently used files (by
modification time, touched on each read) are removed. Files land by rename and are not fsynced (it is a cache):
a file that does not load as the expected shape and dtype counts as a miss and is drawn and written again.
"""

from __future__ import annotations

import hashlib
import inspect
import os
import threading
from functools import cache
from pathlib import Path

import cv2
import numpy as np

from spotter.fileio import temp_path, user_cache_dir
from spotter.sim import styles, textures
from spotter.sim.styles import FacadeParams

DISK_BYTES = 4 * 2**30  # every wall of the built-in Eixample city at all five levels of detail is about 2 GiB
_PRUNE_TO = 0.75  # a prune removes files down to this share of the bound, so it runs rarely


def facade_cache_dir() -> Path:
    """Where facade textures are kept between processes: $SPOTTER_CACHE_DIR/sim-facades, else the user's cache."""
    return user_cache_dir() / "sim-facades"


@cache
def code_digest() -> str:
    """Hash of what a texture's pixels depend on besides its inputs: the drawing code and its libraries."""
    parts = [inspect.getsource(textures), inspect.getsource(styles), np.__version__, cv2.__version__]
    return hashlib.sha256("|".join(parts).encode()).hexdigest()


def texture_name(fac: FacadeParams, width_m: float, height_m: float, wall_key: int, ppm: float, blank: bool) -> str:
    """The cache file name of `facade_texture(fac, width_m, height_m, wall_key, ppm, blank)`."""
    key = f"{code_digest()}|{fac!r}|{width_m!r}|{height_m!r}|{wall_key}|{ppm!r}|{blank}"
    return hashlib.sha256(key.encode()).hexdigest()[:40] + ".npy"


class FacadeDiskCache:
    """Texture files in one folder shared by every process, bounded by `limit_bytes` (least recently used go)."""

    def __init__(self, folder: Path | None = None, limit_bytes: int = DISK_BYTES) -> None:
        self.folder = folder or facade_cache_dir()
        self.folder.mkdir(parents=True, exist_ok=True)
        self.limit = limit_bytes
        self._lock = threading.Lock()
        self._bytes = sum(size for _, size, _ in self._files())  # this process's estimate; a prune re-counts
        self.hits = self.misses = 0

    def load(self, name: str, shape: tuple[int, ...]) -> np.ndarray | None:
        """The stored texture `name` if it is there and has `shape` (uint8), else None; marks it used."""
        path = self.folder / name
        try:
            tex = np.load(path)
            os.utime(path)
        except (OSError, ValueError, EOFError):  # absent, removed by another process's prune, or torn
            tex = None
        ok = tex is not None and tex.shape == shape and tex.dtype == np.uint8
        with self._lock:
            self.hits += ok
            self.misses += not ok
        return tex if ok else None

    def store(self, name: str, tex: np.ndarray) -> None:
        """Write `tex` under `name` (temp file, then rename: readers never see half a file); prune if over."""
        path = self.folder / name
        tmp: Path | None = None
        try:
            tmp = temp_path(path)
            with open(tmp, "wb") as fh:
                np.save(fh, tex)
            os.replace(tmp, path)
        except BaseException as exc:  # a full disk loses the cached copy, never the render; no temp file stays
            if tmp is not None:
                tmp.unlink(missing_ok=True)
            if isinstance(exc, OSError):
                return
            raise
        with self._lock:
            self._bytes += path.stat().st_size
            over = self._bytes > self.limit
        if over:
            self.prune()

    def prune(self) -> None:
        """Remove the least recently used files until the folder holds at most `_PRUNE_TO` of the bound."""
        files = sorted(self._files(), key=lambda f: f[2])
        total = sum(size for _, size, _ in files)
        for path, size, _ in files:
            if total <= self.limit * _PRUNE_TO:
                break
            path.unlink(missing_ok=True)
            total -= size
        with self._lock:
            self._bytes = total

    def _files(self) -> list[tuple[Path, int, float]]:
        """(path, bytes, modification time) of every texture file (temp files of running writers excluded)."""
        out = []
        with os.scandir(self.folder) as it:
            for entry in it:
                if entry.name.endswith(".npy") and not entry.name.startswith("."):
                    try:
                        st = entry.stat()
                    except FileNotFoundError:
                        continue
                    out.append((Path(entry.path), st.st_size, st.st_mtime))
        return out
