"""The renderer's speed-ups change no pixel: fingerprints of crops and query frames against the original code.

`render_fingerprints` renders street-view crops (every level of detail, parked cars, several appearances) and a
short query sequence (people, cars, shadows, blur, noise, JPEG) in two procedural cities, and hashes every output
array. `RECORDED` holds the hashes the renderer gave before its texture caches and batching existed (commit
568f288, recorded by `python tests/test_sim_render_cache.py`, which prints them): the simulator's images are the
inputs of every benchmark, so they must stay bit-identical. OpenCV's and NumPy's kernels can round differently
on another CPU or library version; `ENVIRONMENT` names the one the hashes come from, and the test says so when it
runs elsewhere.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from spotter.sim import facadecache
from spotter.sim.capture import StreetViewSim
from spotter.sim.city import SimCity
from spotter.sim.render import Renderer
from spotter.sim.sequences import QueryCamera, write_sequences

# (pano index, heading, pitch, fov, width, height): default-size crops, a wide one, a narrow zoom, a tilt
CROPS = [
    (0, 0.0, 0.0, 90.0, 640, 640),
    (3, 90.0, 0.0, 90.0, 640, 640),
    (17, 180.0, 10.0, 90.0, 640, 640),
    (40, 270.0, 0.0, 90.0, 640, 640),
    (61, 45.0, -5.0, 120.0, 320, 240),
    (90, 135.0, 20.0, 30.0, 480, 320),
]


def _digest(*arrays: np.ndarray) -> str:
    h = hashlib.sha256()
    for a in arrays:
        h.update(str((a.dtype, a.shape)).encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


def render_fingerprints(stats: dict[str, int] | None = None) -> dict[str, str]:
    """Hash of every render output for the fixed scenes (name -> 16 hex digits); adds each renderer's
    `texture_stats` (textures drawn and read from disk) into `stats`."""
    out: dict[str, str] = {}
    for layout in ("eixample", "oldtown"):
        city = SimCity.build(layout, seed=0, map_error="typical")
        sim = StreetViewSim(city, seed=0, renderer=Renderer(city))
        for i, (k, heading, pitch, fov, w, h) in enumerate(CROPS):
            pano = sim.panos[k * 7 % len(sim.panos)]
            r, _ = sim.render_crop(pano.pano_id, heading, pitch, fov, w, h)
            out[f"{layout}/crop{i}"] = _digest(r.rgb, r.depth, r.instance, r.mask)
        with tempfile.TemporaryDirectory() as tmp:
            cam = QueryCamera(width=480, height=270, fps=2.0)
            (folder,) = write_sequences(city, tmp, count=1, seconds=3.0, seed=5, camera=cam, renderer=sim.renderer)
            for jpg in sorted((Path(folder) / "frames").glob("*.jpg")):
                out[f"{layout}/seq/{jpg.stem}"] = _digest(cv2.imread(str(jpg)))
        for key, n in getattr(sim.renderer, "texture_stats", {}).items():
            if stats is not None:
                stats[key] = stats.get(key, 0) + n
    return out


RECORDED: dict[str, str] = {
    "eixample/crop0": "2b42c3d3e74018eb",
    "eixample/crop1": "0224f2208f2131d6",
    "eixample/crop2": "da4d65db77553714",
    "eixample/crop3": "5ea9a34ba64b622f",
    "eixample/crop4": "579a1da85e0cb37b",
    "eixample/crop5": "defa6e35ba055f7a",
    "eixample/seq/000000": "5e504200add4fa9f",
    "eixample/seq/000001": "048894d65445251f",
    "eixample/seq/000002": "0e0e9f95cc6610bf",
    "eixample/seq/000003": "f5cdda255399298b",
    "eixample/seq/000004": "210376a59669529d",
    "eixample/seq/000005": "6917e45e1c67b225",
    "oldtown/crop0": "88a5c7818875a300",
    "oldtown/crop1": "c76dd4b46ddf0dc4",
    "oldtown/crop2": "fd39e54ca9c32ad0",
    "oldtown/crop3": "abf6ce5f515d2665",
    "oldtown/crop4": "d9c0383985688221",
    "oldtown/crop5": "6acfb11a29902a43",
    "oldtown/seq/000000": "9929e633b9e6628d",
    "oldtown/seq/000001": "ad61c2d59dc81ff5",
    "oldtown/seq/000002": "ec1704261bb024c9",
    "oldtown/seq/000003": "18915177dc789f17",
    "oldtown/seq/000004": "e95d7339d976f09f",
    "oldtown/seq/000005": "2c6bd435a9187806",
}
ENVIRONMENT = (
    "numpy 2.4.6, opencv 5.1.0, SSE SSE2 SSE3 *SSE4.1 *SSE4.2 *AVX *FP16 *AVX2 *AVX_VNNI *AVX512-SKX *AVX512-CLX"
)


def environment() -> str:
    """The library versions and CPU features the hashes depend on."""
    return f"numpy {np.__version__}, opencv {cv2.__version__}, {cv2.getCPUFeaturesLine()}"


@pytest.fixture(scope="module")
def facade_dir(tmp_path_factory) -> Iterator[Path]:
    """An empty facade disk cache for this module's renderers."""
    folder = tmp_path_factory.mktemp("sim-facades")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(facadecache, "facade_cache_dir", lambda: folder)
        yield folder


@pytest.fixture(scope="module")
def cold(facade_dir) -> tuple[dict[str, str], dict[str, int]]:
    stats: dict[str, int] = {}
    return render_fingerprints(stats), stats


def _check_environment() -> None:
    if environment() != ENVIRONMENT:
        pytest.xfail(f"hashes were recorded with {ENVIRONMENT}, this is {environment()}")


def test_renders_with_an_empty_disk_cache_are_bit_identical_to_the_original_renderer(cold):
    _check_environment()
    fingerprints, stats = cold
    assert fingerprints == RECORDED
    assert stats["drawn"] > 100 and stats["read"] == 0


def test_renders_from_textures_read_back_from_disk_are_bit_identical(cold, facade_dir):
    _check_environment()
    stats: dict[str, int] = {}
    assert render_fingerprints(stats) == RECORDED  # new renderers: every texture comes from the files
    assert stats == {"drawn": 0, "read": cold[1]["drawn"]}
    assert len(list(facade_dir.glob("*.npy"))) == cold[1]["drawn"]


def test_a_torn_or_misshapen_file_is_a_miss(tmp_path):
    cache = facadecache.FacadeDiskCache(tmp_path)
    tex = np.arange(2 * 3 * 4, dtype=np.uint8).reshape(2, 3, 4)
    cache.store("a.npy", tex)
    np.testing.assert_array_equal(cache.load("a.npy", (2, 3, 4)), tex)
    assert cache.load("a.npy", (3, 2, 4)) is None
    (tmp_path / "a.npy").write_bytes((tmp_path / "a.npy").read_bytes()[:-5])
    assert cache.load("a.npy", (2, 3, 4)) is None
    assert cache.load("absent.npy", (2, 3, 4)) is None
    assert (cache.hits, cache.misses) == (1, 3)
    assert [p.name for p in tmp_path.iterdir()] == ["a.npy"]  # no temp file left behind


def test_the_disk_keeps_the_most_recently_used_textures_within_its_bound(tmp_path):
    tex = np.zeros((100, 100, 4), np.uint8)  # 40 000 bytes plus a 128-byte header
    cache = facadecache.FacadeDiskCache(tmp_path, limit_bytes=5 * 40_128)
    for k in range(5):
        cache.store(f"{k}.npy", tex)
        os.utime(tmp_path / f"{k}.npy", (1000.0 + k, 1000.0 + k))
    cache.load("0.npy", tex.shape)  # used last: kept
    cache.store("5.npy", tex)  # over the bound: down to 75 % of it, the least recently used first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["0.npy", "4.npy", "5.npy"]
    assert cache.load("1.npy", tex.shape) is None


def test_a_texture_name_depends_on_every_input_and_on_the_drawing_code(monkeypatch):
    city = SimCity.build("eixample", seed=0, map_error="none")
    fac, other = city.facades[0], city.facades[1]
    base = facadecache.texture_name(fac, 20.0, 15.0, 2, 32.0, False)
    variants = [
        facadecache.texture_name(other, 20.0, 15.0, 2, 32.0, False),
        facadecache.texture_name(fac, 20.5, 15.0, 2, 32.0, False),
        facadecache.texture_name(fac, 20.0, 15.5, 2, 32.0, False),
        facadecache.texture_name(fac, 20.0, 15.0, 3, 32.0, False),
        facadecache.texture_name(fac, 20.0, 15.0, 2, 16.0, False),
        facadecache.texture_name(fac, 20.0, 15.0, 2, 32.0, True),
    ]
    monkeypatch.setattr(facadecache, "code_digest", lambda: "edited drawing code")
    variants.append(facadecache.texture_name(fac, 20.0, 15.0, 2, 32.0, False))
    assert len({base, *variants}) == 8


if __name__ == "__main__":
    print(f"ENVIRONMENT = {environment()!r}")
    print("RECORDED = {")
    for name, digest in render_fingerprints().items():
        print(f'    "{name}": "{digest}",')
    print("}")
