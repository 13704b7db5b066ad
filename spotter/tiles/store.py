"""Tile files on disk: one Zarr v3 group per tile in a single `<tile_id>.zarr.zip` (ZipStore).

Arrays are zstd-compressed (Blosc) and each is one shard, so a tile is a handful of zip members that a
device reads straight out of the file or out of a bundle member (bytes) without unpacking. Writes go to
a hidden temporary name in the destination folder and are renamed only once complete and checksummed.
"""

from __future__ import annotations

import io
import json
import struct
import zipfile
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.codecs import BloscCodec
from zarr.core.buffer import cpu
from zarr.storage import MemoryStore, ZipStore

from spotter.errors import InputError
from spotter.fileio import atomic_path, sha256_file
from spotter.tiles import geometry, pq
from spotter.tiles.schema import (
    SCHEMA_VERSION,
    VIEWPOINT_FIELDS,
    TileData,
    TileGraph,
    readable_schema,
    readable_schemas_text,
)

TILE_SUFFIX = ".zarr.zip"
DESCRIPTOR_DTYPES = ("float16", "int8", "pq8", "pq16", "pq32", "opq8", "opq16", "opq32")
# Rows per chunk for the per-keypoint arrays; each array is then a single shard (one zip member).
KEYPOINT_CHUNK_ROWS = 8192
_NUMERIC_SHUFFLE = {1: "bitshuffle", 2: "shuffle", 4: "shuffle", 8: "shuffle"}
# What a corrupt or truncated tile can raise inside zipfile, json, zarr (BaseZarrError is a ValueError) and the
# codecs (Blosc raises RuntimeError/TypeError on bad frames); all of them mean "not a readable tile".
_CORRUPT_TILE_ERRORS = (
    zipfile.BadZipFile,
    EOFError,
    OSError,
    ValueError,
    TypeError,
    KeyError,
    IndexError,
    RuntimeError,
    AttributeError,
    struct.error,
    zlib.error,
)


def tile_filename(tile_id: str) -> str:
    """File name a tile is stored under, e.g. '32631_1234_5678_250.zarr.zip'."""
    return f"{tile_id}{TILE_SUFFIX}"


def write_tile(
    tile: TileData, path: Path, descriptor_dtype: str | None = None, keypoint_geometry: str | None = None
) -> str:
    """Write a tile atomically and return the sha256 of the written file.

    `path` is the destination file, or an existing folder (the file is then `<tile_id>.zarr.zip` in it).
    `descriptor_dtype` is float16 (default, or `tile.attrs["descriptor_dtype"]`), int8 (quantised with
    one scale per tile, stored in the attributes) or pqM (M bytes per descriptor with the tile's own product
    quantiser, opqM the same after a rotation learned on the tile, see `spotter.tiles.pq`; a tile with too few
    descriptors to train one is stored int8).
    `keypoint_geometry` is float32 (default, or `tile.attrs["keypoint_geometry"]`) or compact (fixed point, see
    `spotter.tiles.geometry`; a tile whose values do not fit is stored float32).
    """
    path = Path(path)
    if path.is_dir():
        path = path / tile_filename(tile.tile_id)
    dtype = descriptor_dtype or tile.attrs.get("descriptor_dtype", "float16")
    if dtype not in DESCRIPTOR_DTYPES:
        raise InputError(f"descriptor dtype must be one of {', '.join(DESCRIPTOR_DTYPES)}, got '{dtype}'")
    geom = keypoint_geometry or tile.attrs.get("keypoint_geometry", "float32")
    geometry.check_geometry(geom)
    _check_shapes(tile)
    stored = geometry.encode(geom, tile.kp_xy, tile.kp_xyz, tile.kp_conf, tile.kp_offsets, tile.viewpoints, tile.origin)
    if pq.subvectors(dtype) and len(tile.kp_desc) < pq.MIN_TRAINING:
        dtype = "int8"
    desc, scale, centroids, rotation = _encode_descriptors(tile.kp_desc, dtype)
    attrs = _structural_attrs(tile, desc, dtype, scale, stored.geometry)
    with atomic_path(path) as tmp:
        tmp.unlink()  # ZipStore creates the file itself
        store = ZipStore(tmp, mode="w")
        try:
            _write_group(store, tile, desc, (centroids, rotation), stored, attrs)
        finally:
            store.close()
        digest = sha256_file(tmp)
    return digest


def read_tile(source: Path | bytes, dequantize: bool = True) -> TileData:
    """Load a tile from its file or from the file's bytes; int8 descriptors come back as float16 by default.

    Compact keypoint geometry always comes back as float32 (kp_xyz relative to the tile origin), as built.

    A corrupt or truncated tile is bad input: whatever zip, JSON, zarr or codec error it causes becomes InputError.
    """
    with _corrupt_is_input_error(source):
        return _read_tile(source, dequantize)


@contextmanager
def _corrupt_is_input_error(source: Path | bytes) -> Iterator[None]:
    try:
        yield
    except InputError:
        raise
    except _CORRUPT_TILE_ERRORS as exc:
        what = "the tile bytes" if isinstance(source, bytes | bytearray) else str(source)
        raise InputError(f"{what}: not a readable tile (corrupt or truncated: {type(exc).__name__})") from None


def _read_tile(source: Path | bytes, dequantize: bool) -> TileData:
    group = _open_group(source)
    try:
        return _read_group(group, dequantize)
    finally:
        group.store.close()


def _read_group(group: zarr.Group, dequantize: bool) -> TileData:
    attrs = _checked_attrs(group)
    vp = group["viewpoints"]
    viewpoints = {name: _load(vp[name]) for name in VIEWPOINT_FIELDS}
    desc = _load(group["kp_desc"])
    if dequantize and attrs["descriptor_dtype"] == "int8":
        desc = (desc.astype(np.float32) * np.float32(attrs["descriptor_scale"])).astype(np.float16)
    elif dequantize and pq.subvectors(attrs["descriptor_dtype"]):
        centroids = _load(group["pq_centroids"]).astype(np.float32)
        rotation = _load(group["pq_rotation"]).astype(np.float32) if pq.rotated(attrs["descriptor_dtype"]) else None
        desc = pq.decode(desc, centroids, rotation).astype(np.float16)
    kp_offsets = _load(group["kp_offsets"])
    origin = (float(attrs["origin"][0]), float(attrs["origin"][1]))
    stored = geometry.StoredGeometry(
        attrs.get("keypoint_geometry", "float32"),  # schema 1 and 2 tiles are float32
        _load(group["kp_xy"]),
        _load(group["kp_xyz"]),
        _load(group["kp_conf"]),
    )
    kp_xy, kp_xyz, kp_conf = geometry.decode(stored, kp_offsets, viewpoints, origin)
    gr = group["graph"]
    graph = TileGraph(
        node_id=_load(gr["node_id"]),
        node_xy=_load(gr["node_xy"]),
        edges=_load(gr["edges"]),
        edge_length=_load(gr["edge_length"]),
    )
    return TileData(
        tile_id=attrs["tile_id"],
        epsg=int(attrs["epsg"]),
        origin=origin,
        size_m=float(attrs["size_m"]),
        viewpoints=viewpoints,
        global_desc=_load(group["global"]),
        kp_offsets=kp_offsets,
        kp_xy=kp_xy,
        kp_desc=desc,
        kp_xyz=kp_xyz,
        kp_conf=kp_conf,
        graph=graph,
        attrs=attrs,
    )


def read_tile_header(source: Path | bytes) -> dict[str, Any]:
    """The tile's attributes only (reads the root metadata member, no array data)."""
    with _corrupt_is_input_error(source):
        return _read_header(source)


def _read_header(source: Path | bytes) -> dict[str, Any]:
    if isinstance(source, bytes | bytearray):
        zf = zipfile.ZipFile(io.BytesIO(source))
    else:
        path = Path(source)
        if not path.is_file():
            raise InputError(f"tile file not found: {path}")
        zf = zipfile.ZipFile(path)
    with zf:
        try:
            meta = json.loads(zf.read("zarr.json"))
        except KeyError:
            raise InputError("not a tile: no zarr.json at the root of the zip") from None
    attrs = meta.get("attributes", {})
    _check_version(attrs)
    return attrs


def _open_group(source: Path | bytes) -> zarr.Group:
    if isinstance(source, bytes | bytearray):
        try:
            zf = zipfile.ZipFile(io.BytesIO(source))
        except zipfile.BadZipFile:
            raise InputError("not a tile: the bytes are not a zip file") from None
        with zf:
            members = {n: cpu.Buffer.from_bytes(zf.read(n)) for n in zf.namelist()}
        store = MemoryStore(members, read_only=True)
    else:
        path = Path(source)
        if not path.is_file():
            raise InputError(f"tile file not found: {path}")
        if not zipfile.is_zipfile(path):
            raise InputError(f"not a tile: {path} is not a zip file")
        store = ZipStore(path, mode="r")
    return zarr.open_group(store, mode="r", zarr_format=3)


def _checked_attrs(group: zarr.Group) -> dict[str, Any]:
    attrs = dict(group.attrs)
    _check_version(attrs)
    return attrs


def _check_version(attrs: dict[str, Any]) -> None:
    version = attrs.get("schema_version")
    if not readable_schema(version):
        tid = attrs.get("tile_id", "?")
        readable = readable_schemas_text()
        raise InputError(f"tile {tid}: unknown schema_version {version} (this reader supports {readable})")


def _load(arr: zarr.Array) -> np.ndarray:
    data = arr[...]
    if data.dtype.kind == "T":  # numpy StringDType from zarr's variable-length strings
        return np.array(data.tolist(), dtype=str)
    return np.asarray(data)


def _check_shapes(tile: TileData) -> None:
    v = tile.n_viewpoints
    n = len(tile.kp_xy)
    if tile.kp_offsets[0] != 0 or tile.kp_offsets[-1] != n or np.any(np.diff(tile.kp_offsets) < 0):
        raise InputError(f"tile {tile.tile_id}: kp_offsets is not a CSR index over {n} keypoints")
    for name in ("kp_desc", "kp_xyz", "kp_conf"):
        if len(getattr(tile, name)) != n:
            raise InputError(f"tile {tile.tile_id}: {name} has {len(getattr(tile, name))} rows, kp_xy has {n}")
    if len(tile.global_desc) != v:
        raise InputError(f"tile {tile.tile_id}: global has {len(tile.global_desc)} rows for {v} viewpoints")
    for name in VIEWPOINT_FIELDS:
        if name not in tile.viewpoints or len(tile.viewpoints[name]) != v:
            raise InputError(f"tile {tile.tile_id}: viewpoint field '{name}' missing or not {v} long")


def _encode_descriptors(desc: np.ndarray, dtype: str) -> tuple[np.ndarray, float, np.ndarray | None, np.ndarray | None]:
    """(stored descriptors, int8 scale, pq centroids or None, opq rotation or None) of the tile's descriptors in
    `dtype`; centroids and rotation float16."""
    if dtype == "float16":
        return np.asarray(desc, dtype=np.float16), 1.0, None, None
    m = pq.subvectors(dtype)
    if m:
        codes, centroids, rotation = pq.train_and_encode(desc, m, rotate=pq.rotated(dtype))
        return codes, 1.0, centroids.astype(np.float16), None if rotation is None else rotation.astype(np.float16)
    d = np.asarray(desc, dtype=np.float32)
    peak = float(np.abs(d).max()) if d.size else 0.0
    scale = peak / 127.0 if peak > 0 else 1.0
    return np.clip(np.round(d / scale), -127, 127).astype(np.int8), scale, None, None


def _structural_attrs(
    tile: TileData, desc: np.ndarray, dtype: str, scale: float, keypoint_geometry: str
) -> dict[str, Any]:
    attrs = dict(tile.attrs)
    attrs.update(
        schema_version=SCHEMA_VERSION,
        tile_id=tile.tile_id,
        epsg=int(tile.epsg),
        origin=[float(tile.origin[0]), float(tile.origin[1])],
        size_m=float(tile.size_m),
        global_dim=int(tile.global_desc.shape[1]) if tile.global_desc.ndim == 2 else 0,
        local_dim=int(desc.shape[1]) if desc.ndim == 2 else 0,
        descriptor_dtype=dtype,
        descriptor_scale=scale,
        keypoint_geometry=keypoint_geometry,
        global_dtype="float16",
    )
    attrs.setdefault("counts", {})
    attrs["counts"] = {**attrs["counts"], "viewpoints": tile.n_viewpoints, "keypoints": int(len(tile.kp_xy))}
    return json.loads(json.dumps(attrs))  # fail early (here) on attributes that are not JSON


def _write_group(
    store: ZipStore,
    tile: TileData,
    desc: np.ndarray,
    codebook: tuple[np.ndarray | None, np.ndarray | None],
    stored: geometry.StoredGeometry,
    attrs: dict[str, Any],
) -> None:
    group = zarr.create_group(store, zarr_format=3, attributes=attrs)
    vp = group.create_group("viewpoints")
    for name, kind in VIEWPOINT_FIELDS.items():
        values = np.asarray(tile.viewpoints[name])
        _put(vp, name, values.astype(str) if kind == "U" else values.astype(kind))
    _put(group, "global", np.asarray(tile.global_desc, dtype=np.float16))
    _put(group, "kp_offsets", np.asarray(tile.kp_offsets, dtype=np.int64))
    _put(group, "kp_xy", stored.kp_xy)
    _put(group, "kp_desc", desc)
    centroids, rotation = codebook
    if centroids is not None:
        _put(group, "pq_centroids", centroids)
    if rotation is not None:
        _put(group, "pq_rotation", rotation)
    _put(group, "kp_xyz", stored.kp_xyz)
    _put(group, "kp_conf", stored.kp_conf)
    gr = group.create_group("graph")
    g = tile.graph
    _put(gr, "node_id", np.asarray(g.node_id).astype(str))
    _put(gr, "node_xy", np.asarray(g.node_xy, dtype=np.float64))
    _put(gr, "edges", np.asarray(g.edges, dtype=np.int32).reshape(-1, 2))
    _put(gr, "edge_length", np.asarray(g.edge_length, dtype=np.float32))


def _put(group: zarr.Group, name: str, values: np.ndarray) -> None:
    """One array, chunked by rows and stored as one shard; strings use zarr's variable-length type."""
    rows = max(1, min(len(values), KEYPOINT_CHUNK_ROWS))
    chunks = (rows, *values.shape[1:]) if values.ndim > 1 else (rows,)
    chunks = tuple(max(1, c) for c in chunks)
    if values.dtype.kind == "U":
        arr = group.create_array(name, shape=values.shape, dtype=str, chunks=chunks)
    else:
        n_chunks = -(-len(values) // rows) if len(values) else 1
        shards = (n_chunks * rows, *chunks[1:])
        shuffle = _NUMERIC_SHUFFLE.get(values.dtype.itemsize, "shuffle")
        codec = BloscCodec(cname="zstd", clevel=5, shuffle=shuffle)
        arr = group.create_array(
            name, shape=values.shape, dtype=values.dtype, chunks=chunks, shards=shards, compressors=codec
        )
    if values.size:
        arr[...] = values
