"""Small tiles (issue 19): the stored-keypoint cap and what an opq16 + ray tile costs on disk per keypoint."""

from __future__ import annotations

import zipfile

import numpy as np

from spotter.pipeline import best_kept
from spotter.tiles.geometry import anchors, unit_rays
from spotter.tiles.store import read_tile, write_tile
from tests.test_tiles import make_tile


def test_best_kept_keeps_the_first_passing_keypoints():
    keep = np.array([True, False, True, True, False, True])
    assert best_kept(keep, 2).tolist() == [True, False, True, False, False, False]
    assert best_kept(keep, 0).tolist() == keep.tolist()  # 0: every one that passes
    assert best_kept(keep, 9).tolist() == keep.tolist()
    assert keep.tolist() == [True, False, True, True, False, True]  # the input is left as it was


def _member_bytes(path) -> dict[str, int]:
    out: dict[str, int] = {}
    with zipfile.ZipFile(path) as z:
        for info in z.infolist():
            name = info.filename.split("/")[0]
            out[name] = out.get(name, 0) + info.compress_size
    return out


def test_opq16_ray_tile_costs_about_23_bytes_per_keypoint(tmp_path):
    # 4000 keypoints on integer pixels of 640x480 crops, each on its pixel's ray 3-80 m out
    tile = make_tile(per_vp=(1500, 1000, 1500))
    rng = np.random.default_rng(4)
    tile.kp_xy = np.stack([rng.integers(0, 640, 4000), rng.integers(0, 480, 4000)], axis=1).astype(np.float32)
    dirs = unit_rays(tile.kp_xy.astype(np.float64), tile.kp_offsets, tile.viewpoints)
    cams = anchors(tile.kp_offsets, tile.viewpoints, tile.origin)
    tile.kp_xyz = (cams + dirs * rng.uniform(3.0, 80.0, 4000)[:, None]).astype(np.float32)
    path = tmp_path / "small.zarr.zip"
    write_tile(tile, path, descriptor_dtype="opq16", keypoint_geometry="ray")
    back = read_tile(path)
    assert back.attrs["descriptor_dtype"] == "opq16" and back.attrs["keypoint_geometry"] == "ray"
    size = _member_bytes(path)
    n, meta = 4000, 1300  # each array's zarr.json and shard index: about 1.2 KB
    # codes: 16 bytes a keypoint, incompressible; the codebook 16 x 256 x 4 float16 = 32 KiB (a little less
    # compressed) and the rotation 64 x 64 float16 = 8 KiB, once per tile; a range: 2 bytes (uint16 cm, random
    # here); a pixel: 4 bytes raw (2 x uint16), about 2.4 compressed (18.2 bits of entropy on 640 x 480); a
    # confidence: 1 byte (uniform here); measured 65201, 31403, 8883, 8548, 11907 and 5167 bytes
    assert 16 * n <= size["kp_desc"] <= 16 * n + meta
    assert size["pq_centroids"] <= 32 * 1024 + meta and size["pq_rotation"] <= 8 * 1024 + meta
    assert size["kp_xyz"] <= 2 * n + meta and size["kp_xy"] <= 2.7 * n + meta and size["kp_conf"] <= n + meta
    per_kp = sum(size[k] for k in ("kp_desc", "kp_xyz", "kp_xy", "kp_conf")) / n
    assert 21.0 <= per_kp <= 23.0  # measured 22.7, against 80 bytes raw as int8 with float32 geometry
    assert np.linalg.norm(back.kp_xyz - tile.kp_xyz, axis=1).max() <= 0.01
