"""Tiles for the localizer: opened from a catalog folder or a bundle, loaded lazily around the prior, LRU-bounded.

The store hands the engine stacked arrays (positions, headings, global descriptors) of the viewpoints in the
tiles around a point, so spatial / heading / cosine filtering is a few vectorised numpy operations.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from spotter.errors import InputError
from spotter.geo import TileKey
from spotter.tiles.bundle import BundleTrust
from spotter.tiles.identity import check_tile_identity
from spotter.tiles.schema import TileData
from spotter.tiles.source import TileSource
from spotter.vision.features.base import Features
from spotter.vision.globaldesc.vlad import VladCodebook


def open_source(path: str | Path, trust: BundleTrust | None = None) -> TileSource:
    """A catalog folder or a device store written by `spotter sync` (directories), or a bundle (file), chosen
    by what the path is.

    A bundle is verified with TUF against `trust` (the repository's root.json and/or the device's trusted
    metadata folder); without one it is refused. An s3://, gs:// or file:// URL is a catalog on object storage
    (read through obstore, the `objstore` extra).
    """
    from spotter.tiles.objstore import is_url

    given = trust is not None and (trust.root is not None or trust.trusted_dir is not None)
    if is_url(path):
        from spotter.tiles.catalogdir import CatalogDirSource

        if given:
            raise InputError(f"--root and --trusted verify bundles; {path} is a catalog, not a bundle file")
        return CatalogDirSource(str(path))
    path = Path(path)
    if path.is_dir():
        from spotter.tiles.catalogdir import CatalogDirSource
        from spotter.tiles.devicestore import DeviceStoreSource, is_device_store

        if given:
            raise InputError(f"--root and --trusted verify bundles; {path} is a folder, not a bundle file")
        if is_device_store(path):
            return DeviceStoreSource(path)

        return CatalogDirSource(path)
    if path.is_file():
        from spotter.tiles.bundle import BundleSource

        return BundleSource(path, trust)
    raise InputError(f"database not found: {path} (expected a catalog folder or a bundle file)")


@dataclass
class ViewIndex:
    """Viewpoints of a set of loaded tiles as flat arrays; row i is viewpoint `local[i]` of `tiles[tile[i]]`."""

    tiles: list[TileData]
    tile: np.ndarray  # [V] int index into tiles
    local: np.ndarray  # [V] int viewpoint index inside its tile
    easting: np.ndarray  # [V] float64
    northing: np.ndarray  # [V] float64
    heading: np.ndarray  # [V] float32 degrees
    global_desc: np.ndarray  # [V,D] float32 (zero-padded to the widest codebook's dimension)
    n_keypoints: np.ndarray  # [V] int, 3D landmarks per viewpoint
    codebook: np.ndarray  # [V] int index into codebook_ids: the codebook that described the row
    codebook_ids: list[str]  # distinct codebook ids of the tiles ('' for a codebook-free backend such as netvlad)

    def __len__(self) -> int:
        return len(self.tile)

    @property
    def xy(self) -> np.ndarray:
        """[V,2] easting, northing."""
        return np.stack([self.easting, self.northing], axis=1)

    @classmethod
    def stack(cls, tiles: list[TileData]) -> ViewIndex:
        """Concatenate the tiles' viewpoint arrays."""
        if not tiles:
            e = np.zeros(0)
            z = np.zeros(0, int)
            empty = np.zeros(0, np.float32)
            return cls([], z, z.copy(), e, e.copy(), empty, np.zeros((0, 0)), z.copy(), z.copy(), [])
        vp = [t.viewpoints for t in tiles]
        n = [t.n_viewpoints for t in tiles]
        cids = [str(t.attrs.get("codebook_id") or "") for t in tiles]
        ids = sorted(set(cids))
        dim = max(t.global_desc.shape[1] for t in tiles)
        glob = [np.pad(t.global_desc.astype(np.float32), ((0, 0), (0, dim - t.global_desc.shape[1]))) for t in tiles]
        return cls(
            tiles,
            np.repeat(np.arange(len(tiles)), n),
            np.concatenate([np.arange(k) for k in n]),
            np.concatenate([v["easting"] for v in vp]).astype(np.float64),
            np.concatenate([v["northing"] for v in vp]).astype(np.float64),
            np.concatenate([v["heading"] for v in vp]).astype(np.float32),
            np.concatenate(glob),
            np.concatenate([np.diff(t.kp_offsets) for t in tiles]).astype(np.int64),
            np.repeat([ids.index(c) for c in cids], n).astype(np.int64),
            ids,
        )


class TileStore:
    """Lazy, bounded access to a TileSource's tiles, keyed by the tile grid encoded in tile ids."""

    def __init__(self, source: TileSource, cache_size: int = 9) -> None:
        if cache_size < 1:
            raise InputError(f"tile cache size must be >= 1, got {cache_size}")
        self.source = source
        self.cache_size = cache_size
        self.keys = {tid: TileKey.parse(tid) for tid in source.tile_ids()}
        if not self.keys:
            raise InputError("database holds no tiles")
        epsgs = {k.epsg for k in self.keys.values()}
        sizes = {k.size_m for k in self.keys.values()}
        if len(epsgs) != 1 or len(sizes) != 1:
            raise InputError(f"database mixes tile grids (EPSG {sorted(epsgs)}, sizes {sorted(sizes)})")
        self.epsg = epsgs.pop()
        self.size_m = sizes.pop()
        self._by_index = {(k.i, k.j): tid for tid, k in self.keys.items()}
        self._tiles: OrderedDict[str, TileData] = OrderedDict()
        self._features: dict[tuple[str, int], Features] = {}
        self._index: tuple[tuple[str, ...], ViewIndex] | None = None
        self.loads = 0
        self.weights: dict[str, str] = {}  # role -> sha256 of the localizer's own weights (see `require`)
        self.global_backend = ""  # set by `require`: "vlad" loads each tile's own codebook as the tile loads
        self._codebooks: dict[str, VladCodebook] = {}
        self._codebook_ids: list[str] | None = None

    def require(self, weights: dict[str, str], global_backend: str = "") -> None:
        """Refuse (InputError, one line) tiles built with other weights or another global descriptor backend than
        these, and with `vlad` tiles whose codebook the database lacks: the header tile now, every other tile as it
        loads."""
        self.weights, self.global_backend = dict(weights), global_backend
        self._check(self.header())

    @classmethod
    def open(cls, path: str | Path, cache_size: int = 9, trust: BundleTrust | None = None) -> TileStore:
        """A store over the catalog folder, device store or bundle at `path` (a bundle verified against `trust`)."""
        return cls(open_source(path, trust), cache_size)

    def header(self) -> dict[str, Any]:
        """Attributes of one tile (all tiles of a database share backends; each region has its own codebook)."""
        return {"tile_id": sorted(self.keys)[0], **self.source.tile_header(sorted(self.keys)[0])}

    def _check(self, attrs: dict[str, Any]) -> None:
        check_tile_identity(attrs, self.weights)
        tid, built = attrs.get("tile_id", "?"), str(attrs.get("global_backend") or "")
        if self.global_backend and built and built != self.global_backend:
            raise InputError(
                f"tile {tid} was built with global descriptor {built}, the localizer uses {self.global_backend}"
            )
        if self.global_backend == "vlad":
            cid = str(attrs.get("codebook_id") or "")
            if not cid:
                raise InputError(f"tile {tid} records no codebook_id")
            self.codebook(cid, tid)

    def codebook(self, codebook_id: str, tile_id: str = "?") -> VladCodebook:
        """The VLAD codebook with this id, read from the source once and cached; InputError (one line, naming the
        tile that needs it) when the source lacks it or its content does not hash to its id."""
        book = self._codebooks.get(codebook_id)
        if book is not None:
            return book
        try:
            data = self.source.codebook_bytes(codebook_id)
        except InputError as exc:
            raise InputError(f"tile {tile_id} was built with codebook {codebook_id}: {exc}") from None
        book = VladCodebook.from_bytes(data)
        if book.id != codebook_id:
            raise InputError(f"codebook {codebook_id} of tile {tile_id} holds another codebook (id {book.id})")
        self._codebooks[codebook_id] = book
        return book

    def single_codebook(self) -> str | None:
        """The one codebook id every tile of the database records, or None when they record several (reads every
        tile's header once)."""
        if self._codebook_ids is None:
            self._codebook_ids = sorted({str(self.source.tile_header(t).get("codebook_id") or "") for t in self.keys})
        return self._codebook_ids[0] if len(self._codebook_ids) == 1 else None

    def tile_ids_around(self, easting: float, northing: float, radius_m: float) -> list[str]:
        """Ids of stored tiles whose square intersects the disc (easting, northing, radius)."""
        s = self.size_m
        i0, i1 = math.floor((easting - radius_m) / s), math.floor((easting + radius_m) / s)
        j0, j1 = math.floor((northing - radius_m) / s), math.floor((northing + radius_m) / s)
        out = []
        for i in range(i0, i1 + 1):
            for j in range(j0, j1 + 1):
                tid = self._by_index.get((i, j))
                if tid is None:
                    continue
                dx = max(i * s - easting, 0.0, easting - (i + 1) * s)
                dy = max(j * s - northing, 0.0, northing - (j + 1) * s)
                if dx * dx + dy * dy <= radius_m * radius_m:
                    out.append(tid)
        return sorted(out)

    def tile(self, tile_id: str) -> TileData:
        """One tile through the LRU cache (evicting the least recently used beyond cache_size)."""
        if tile_id in self._tiles:
            self._tiles.move_to_end(tile_id)
            return self._tiles[tile_id]
        if tile_id not in self.keys:
            raise InputError(f"tile {tile_id} is not in the database")
        data = self.source.read_tile(tile_id)
        self._check({**data.attrs, "tile_id": tile_id})
        self.loads += 1
        self._tiles[tile_id] = data
        while len(self._tiles) > self.cache_size:
            old, _ = self._tiles.popitem(last=False)
            self._features = {k: v for k, v in self._features.items() if k[0] != old}
            if self._index is not None and old in self._index[0]:
                self._index = None
        return data

    def scan(self) -> Iterator[TileData]:
        """Every tile once, in id order (building a database-wide index): cached tiles as they are, the others read
        and checked without entering the bounded cache."""
        for tid in sorted(self.keys):
            if tid in self._tiles:
                yield self._tiles[tid]
                continue
            data = self.source.read_tile(tid)
            self._check({**data.attrs, "tile_id": tid})
            self.loads += 1
            yield data

    @property
    def cached_ids(self) -> list[str]:
        """Ids of the tiles held in memory, least recently used first."""
        return list(self._tiles)

    def index(self, tile_ids: list[str]) -> ViewIndex:
        """Stacked viewpoint arrays of these tiles (re-stacked only when the set changes)."""
        key = tuple(sorted(tile_ids))[: self.cache_size]
        tiles = [self.tile(t) for t in key]
        if self._index is None or self._index[0] != key:
            self._index = (key, ViewIndex.stack(tiles))
        return self._index[1]

    def index_around(self, easting: float, northing: float, radius_m: float) -> ViewIndex:
        """Stacked viewpoints of the tiles that the disc touches (loading them if needed)."""
        return self.index(self.tile_ids_around(easting, northing, radius_m))

    def features(self, tile: TileData, v: int) -> Features:
        """Keypoints/descriptors (float32) of one viewpoint, cached while its tile is cached."""
        key = (tile.tile_id, v)
        f = self._features.get(key)
        if f is None:
            sl = tile.keypoint_slice(v)
            f = Features(
                tile.kp_xy[sl].astype(np.float32),
                tile.kp_desc[sl].astype(np.float32),
                tile.kp_conf[sl].astype(np.float32),
            )
            self._features[key] = f
        return f
