"""Tile store: exact round trip, bytes source, cheap header, schema refusal, quantisation, atomic writes."""

from __future__ import annotations

import io
import json
import subprocess
import sys
import zipfile

import numpy as np
import pytest

from spotter.errors import InputError
from spotter.tiles import pq
from spotter.tiles.schema import SCHEMA_VERSION, VIEWPOINT_FIELDS, TileData, TileGraph
from spotter.tiles.store import read_tile, read_tile_header, tile_filename, write_tile


def make_tile(n_vp: int = 3, per_vp: tuple[int, ...] = (5, 0, 7), dim: int = 64, seed: int = 0) -> TileData:
    rng = np.random.default_rng(seed)
    n = sum(per_vp)
    desc = rng.normal(size=(n, dim)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    glob = rng.normal(size=(n_vp, 32)).astype(np.float32)
    glob /= np.linalg.norm(glob, axis=1, keepdims=True)
    vps = {
        "id": np.array([f"s{i}_h{90 * i:03d}" for i in range(n_vp)]),
        "sample_id": np.array([f"s{i}" for i in range(n_vp)]),
        "easting": 385000.0 + rng.uniform(0, 250, n_vp),
        "northing": 6672000.0 + rng.uniform(0, 250, n_vp),
        "up": np.full(n_vp, 2.5, np.float32),
        "heading": rng.uniform(0, 360, n_vp).astype(np.float32),
        "pitch": np.full(n_vp, 10.0, np.float32),
        "fov": np.full(n_vp, 90.0, np.float32),
        "width": np.full(n_vp, 640, np.int32),
        "height": np.full(n_vp, 480, np.int32),
        "pano_id": np.array(["pano-ä", "", "p3"][:n_vp]),
        "capture_date": np.array(["2024-05", "", "2023-11"][:n_vp]),
        "is_intersection": np.array([True, False, True][:n_vp]),
    }
    graph = TileGraph(
        node_id=np.array(["n1", "n2", "n3"]),
        node_xy=np.array([[385001.25, 6672001.5], [385100.0, 6672000.0], [385100.0, 6672100.0]]),
        edges=np.array([[0, 1], [1, 2]], np.int32),
        edge_length=np.array([98.75, 100.0], np.float32),
    )
    return TileData(
        tile_id="32635_1540_26688_250",
        epsg=32635,
        origin=(385000.0, 6672000.0),
        size_m=250.0,
        viewpoints=vps,
        global_desc=glob.astype(np.float16),
        kp_offsets=np.concatenate([[0], np.cumsum(per_vp)]).astype(np.int64),
        kp_xy=rng.uniform(0, 640, (n, 2)).astype(np.float32),
        kp_desc=desc.astype(np.float16),
        kp_xyz=rng.uniform(-10, 260, (n, 3)).astype(np.float32),
        kp_conf=rng.uniform(0, 1, n).astype(np.float32),
        graph=graph,
        attrs={"config_hash": "0123456789abcdef", "codebook_id": "cb1", "source": {"imagery": "sim"}},
    )


def assert_same_tile(a: TileData, b: TileData) -> None:
    assert (a.tile_id, a.epsg, a.origin, a.size_m) == (b.tile_id, b.epsg, b.origin, b.size_m)
    for name in VIEWPOINT_FIELDS:
        np.testing.assert_array_equal(a.viewpoints[name], b.viewpoints[name])
    for name in ("global_desc", "kp_offsets", "kp_xy", "kp_desc", "kp_xyz", "kp_conf"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype, name
        np.testing.assert_array_equal(x, y)
    for name in ("node_id", "node_xy", "edges", "edge_length"):
        np.testing.assert_array_equal(getattr(a.graph, name), getattr(b.graph, name))


def test_round_trip_is_exact(tmp_path):
    tile = make_tile()
    digest = write_tile(tile, tmp_path)
    path = tmp_path / tile_filename(tile.tile_id)
    assert path.name == "32635_1540_26688_250.zarr.zip"
    import hashlib

    assert digest == hashlib.sha256(path.read_bytes()).hexdigest()
    back = read_tile(path)
    assert_same_tile(tile, back)
    assert back.viewpoints["easting"].dtype == np.float64
    assert back.viewpoints["pano_id"][0] == "pano-ä"
    assert back.attrs["config_hash"] == "0123456789abcdef"
    assert back.attrs["source"] == {"imagery": "sim"}
    assert back.attrs["counts"] == {"viewpoints": 3, "keypoints": 12}
    assert back.attrs["local_dim"] == 64 and back.attrs["global_dim"] == 32
    np.testing.assert_array_equal(back.world_xyz(2)[:, 0], tile.kp_xyz[5:12, 0].astype(np.float64) + 385000.0)
    # the same bytes, read without touching the disk (a bundle member)
    assert_same_tile(tile, read_tile(path.read_bytes()))


def test_every_array_is_one_zip_member(tmp_path):
    tile = make_tile()
    write_tile(tile, tmp_path)
    names = zipfile.ZipFile(tmp_path / tile_filename(tile.tile_id)).namelist()
    data = [n for n in names if not n.endswith("zarr.json")]
    assert "kp_desc/c/0/0" in data and "kp_xyz/c/0/0" in data
    assert not any(n.startswith("kp_desc/c/1") for n in names)


def test_header_reads_only_attributes(tmp_path):
    tile = make_tile()
    write_tile(tile, tmp_path)
    path = tmp_path / tile_filename(tile.tile_id)
    # a zip holding only the root metadata still gives the header: no array data is read
    src = zipfile.ZipFile(path)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as out:
        out.writestr("zarr.json", src.read("zarr.json"))
    head = read_tile_header(buf.getvalue())
    assert head["tile_id"] == tile.tile_id and head["schema_version"] == SCHEMA_VERSION
    assert read_tile_header(path) == head


def with_root_attributes(path, **changes) -> bytes:
    """The tile's bytes with its root attributes changed (a value None removes the attribute), arrays as written."""
    src = zipfile.ZipFile(path)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as out:
        for name in src.namelist():
            data = src.read(name)
            if name == "zarr.json":
                meta = json.loads(data)
                for key, value in changes.items():
                    if value is None:
                        del meta["attributes"][key]
                    else:
                        meta["attributes"][key] = value
                data = json.dumps(meta).encode()
            out.writestr(name, data)
    return buf.getvalue()


def test_unknown_schema_version_is_refused(tmp_path):
    tile = make_tile()
    write_tile(tile, tmp_path)
    blob = with_root_attributes(tmp_path / tile_filename(tile.tile_id), schema_version=7)
    msg = "tile 32635_1540_26688_250: unknown schema_version 7 (this reader supports 1, 2, 3, 4)"
    with pytest.raises(InputError) as e1:
        read_tile(blob)
    assert str(e1.value) == msg
    with pytest.raises(InputError) as e2:
        read_tile_header(blob)
    assert str(e2.value) == msg


def test_int8_descriptors_quantise_within_half_a_step(tmp_path):
    tile = make_tile(per_vp=(300, 200, 100))
    f16 = tmp_path / "a.zarr.zip"
    q8 = tmp_path / "b.zarr.zip"
    write_tile(tile, f16)
    write_tile(tile, q8, descriptor_dtype="int8")
    head = read_tile_header(q8)
    scale = head["descriptor_scale"]
    assert head["descriptor_dtype"] == "int8"
    assert scale == pytest.approx(float(np.abs(tile.kp_desc.astype(np.float32)).max()) / 127.0)
    raw = read_tile(q8, dequantize=False).kp_desc
    assert raw.dtype == np.int8 and np.abs(raw).max() == 127
    back = read_tile(q8)
    assert back.kp_desc.dtype == np.float16
    err = np.abs(back.kp_desc.astype(np.float32) - tile.kp_desc.astype(np.float32)).max()
    assert err <= scale / 2 + 1e-3

    def desc_bytes(path):
        return zipfile.ZipFile(path).getinfo("kp_desc/c/0/0").file_size

    assert desc_bytes(q8) < 0.55 * desc_bytes(f16)


def test_failed_write_leaves_nothing(tmp_path):
    tile = make_tile()
    tile.attrs["bad"] = object()
    with pytest.raises(TypeError):
        write_tile(tile, tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_bad_csr_and_dtype_are_input_errors(tmp_path):
    tile = make_tile()
    tile.kp_offsets = tile.kp_offsets.copy()
    tile.kp_offsets[-1] = 99
    with pytest.raises(InputError, match="kp_offsets is not a CSR index over 12 keypoints"):
        write_tile(tile, tmp_path)
    with pytest.raises(
        InputError,
        match="descriptor dtype must be one of float16, int8, pq8, pq16, pq32, opq8, opq16, opq32, got 'int4'",
    ):
        write_tile(make_tile(), tmp_path, descriptor_dtype="int4")
    with pytest.raises(InputError, match="tile file not found"):
        read_tile(tmp_path / "missing.zarr.zip")


CRASH_SCRIPT = """
import os, sys
import zarr.core.group as G
from tests.test_tiles import make_tile
from spotter.tiles.store import write_tile
calls = []
original = G.Group.create_array
def crash(self, *a, **k):
    calls.append(1)
    if len(calls) == 8:
        os._exit(3)  # the process dies mid-write: no cleanup, no finally
    return original(self, *a, **k)
G.Group.create_array = crash
write_tile(make_tile(), sys.argv[1])
"""


def test_crash_mid_write_leaves_no_visible_tile(tmp_path):
    import pathlib

    root = pathlib.Path(__file__).resolve().parents[1]
    proc = subprocess.run(
        [sys.executable, "-c", CRASH_SCRIPT, str(tmp_path)], cwd=root, capture_output=True, timeout=240
    )
    assert proc.returncode == 3, proc.stderr.decode()
    assert not list(tmp_path.glob("*.zarr.zip"))
    leftovers = [p.name for p in tmp_path.iterdir()]
    assert leftovers and all(n.startswith(".") and n.endswith(".tmp") for n in leftovers)


def _clustered(tile: TileData, centres: int = 200, noise: float = 0.02, seed: int = 1) -> np.ndarray:
    """Give the tile descriptors drawn around a few hundred unit centres, as real descriptors cluster; returns
    each descriptor's centre."""
    rng = np.random.default_rng(seed)
    c = rng.normal(size=(centres, tile.kp_desc.shape[1]))
    c /= np.linalg.norm(c, axis=1, keepdims=True)
    label = rng.integers(0, centres, len(tile.kp_desc))
    d = c[label] + rng.normal(scale=noise, size=tile.kp_desc.shape)
    tile.kp_desc = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float16)
    return label


def test_pq_decode_concatenates_each_subvectors_centroid():
    centroids = np.arange(2 * 256 * 3, dtype=np.float32).reshape(2, 256, 3)
    codes = np.array([[0, 255], [7, 1]], dtype=np.uint8)
    want = np.array([[0, 1, 2, 768 + 765, 768 + 766, 768 + 767], [21, 22, 23, 768 + 3, 768 + 4, 768 + 5]])
    np.testing.assert_array_equal(pq.decode(codes, centroids), want)


def test_pq16_tile_stores_16_bytes_per_descriptor_and_keeps_nearest_neighbours(tmp_path):
    tile = make_tile(per_vp=(1500, 1000, 1500))
    label = _clustered(tile)
    q8, p16 = tmp_path / "a.zarr.zip", tmp_path / "b.zarr.zip"
    write_tile(tile, q8, descriptor_dtype="int8")
    write_tile(tile, p16, descriptor_dtype="pq16")
    assert read_tile_header(p16)["descriptor_dtype"] == "pq16"
    codes = read_tile(p16, dequantize=False).kp_desc
    assert codes.dtype == np.uint8 and codes.shape == (4000, 16)
    back = read_tile(p16).kp_desc.astype(np.float32)
    assert back.shape == (4000, 64)
    # a query near a stored descriptor still finds one of its cluster by the dot product with the decoded
    # descriptors (PQ's asymmetric distance), as it does in full precision
    rng = np.random.default_rng(2)
    idx = rng.choice(4000, 300, replace=False)
    q = tile.kp_desc[idx].astype(np.float32) + rng.normal(scale=0.02, size=(300, 64))
    found = label[np.argmax(q @ back.T, axis=1)]
    assert np.mean(found == label[idx]) >= 0.95

    def desc_bytes(path):
        z = zipfile.ZipFile(path)
        return sum(i.compress_size for i in z.infolist() if i.filename.startswith(("kp_desc/", "pq_centroids/")))

    assert desc_bytes(p16) < 0.4 * desc_bytes(q8)


def test_pq_on_too_few_descriptors_stores_int8(tmp_path):
    tile = make_tile()  # 12 descriptors: too few to learn 256 centroids
    write_tile(tile, tmp_path, descriptor_dtype="pq16")
    head = read_tile_header(tmp_path / tile_filename(tile.tile_id))
    assert head["descriptor_dtype"] == "int8"


def test_opq_decode_rotates_back_and_normalises():
    # codes (3, 4) pick y = (3, 4); x = y @ R with R a quarter turn = (-4, 3), length 5 -> (-0.8, 0.6)
    centroids = np.tile(np.arange(256, dtype=np.float32), (2, 1)).reshape(2, 256, 1)
    codes = np.array([[3, 4]], dtype=np.uint8)
    rotation = np.array([[0.0, 1.0], [-1.0, 0.0]], np.float32)
    np.testing.assert_allclose(pq.decode(codes, centroids, rotation), [[-0.8, 0.6]], rtol=0, atol=1e-7)
    assert pq.rotated("opq16") and not pq.rotated("pq16") and pq.subvectors("opq16") == 16


def _correlated(tile: TileData, seed: int = 3) -> None:
    """Give the tile unit descriptors whose variance lies in 8 directions mixed over all 64 dimensions, as a
    learned descriptor's does (plain PQ spends each sub-vector's 256 centroids on a share of it)."""
    rng = np.random.default_rng(seed)
    mix, _ = np.linalg.qr(rng.normal(size=(64, 64)))
    z = rng.normal(size=(len(tile.kp_desc), 64)) * np.r_[np.full(8, 1.0), np.full(56, 0.05)]
    d = z @ mix.T
    tile.kp_desc = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float16)


def test_opq16_tile_stores_codes_and_a_rotation_and_codes_closer_than_pq16(tmp_path):
    tile = make_tile(per_vp=(1500, 1000, 1500))
    _correlated(tile)
    p16, o16 = tmp_path / "p.zarr.zip", tmp_path / "o.zarr.zip"
    write_tile(tile, p16, descriptor_dtype="pq16")
    write_tile(tile, o16, descriptor_dtype="opq16")
    head = read_tile_header(o16)
    assert head["descriptor_dtype"] == "opq16" and head["schema_version"] == SCHEMA_VERSION == 4
    raw = read_tile(o16, dequantize=False).kp_desc
    assert raw.dtype == np.uint8 and raw.shape == (4000, 16)
    with zipfile.ZipFile(o16) as z:
        assert {n.split("/")[0] for n in z.namelist()} >= {"pq_centroids", "pq_rotation"}
    want = tile.kp_desc.astype(np.float32)
    cos = {p: np.sum(read_tile(p).kp_desc.astype(np.float32) * want, axis=1) for p in (p16, o16)}
    back = read_tile(o16).kp_desc.astype(np.float32)
    np.testing.assert_allclose(np.linalg.norm(back, axis=1), 1.0, atol=2e-3)  # unit length (float16)
    # measured: mean cosine to the built descriptor pq16 0.949, opq16 0.992 (a sixth of the loss)
    assert cos[o16].mean() >= 0.98 and 1.0 - cos[o16].mean() <= 0.3 * (1.0 - cos[p16].mean())
