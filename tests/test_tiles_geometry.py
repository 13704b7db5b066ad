"""Compact keypoint geometry: the fixed point stored, its round-trip precision, the float32 fallback, old tiles."""

from __future__ import annotations

import numpy as np
import pytest
import zarr
from zarr.storage import ZipStore

from spotter.config import SpotterConfig
from spotter.errors import InputError
from spotter.tiles.geometry import RAY_TOLERANCE_M, anchors, unit_rays
from spotter.tiles.schema import SCHEMA_VERSION
from spotter.tiles.store import read_tile, read_tile_header, tile_filename, write_tile
from tests.test_tiles import assert_same_tile, make_tile, with_root_attributes

# the stated quanta: half a step each way, plus float32's rounding of a value below 512 m (2^-15 m) for xyz
XY_TOL, XYZ_TOL, CONF_TOL = 1 / 64, 0.005 + 2**-15, 1 / 510


def _raw(path) -> dict[str, np.ndarray]:
    store = ZipStore(path, mode="r")
    try:
        group = zarr.open_group(store, mode="r", zarr_format=3)
        return {name: np.asarray(group[name][...]) for name in ("kp_xy", "kp_xyz", "kp_conf")}
    finally:
        store.close()


def _one_point_tile(xy, xyz, conf):
    """make_tile's tile with one keypoint in viewpoint 0, whose camera is at origin + (100, 50, 2.5)."""
    tile = make_tile(per_vp=(1, 0, 0))
    tile.viewpoints["easting"][0] = tile.origin[0] + 100.0
    tile.viewpoints["northing"][0] = tile.origin[1] + 50.0
    tile.kp_xy = np.array([xy], np.float32)
    tile.kp_xyz = np.array([xyz], np.float32)
    tile.kp_conf = np.array([conf], np.float32)
    return tile


def test_compact_stores_fixed_point_relative_to_the_camera(tmp_path):
    # camera (100, 50, 2.5): offset (3.004, -9.9951, 9.8456) m -> 300, -1000, 985 cm; 12.34 px * 32 = 394.88 -> 395
    tile = _one_point_tile((12.34, 600.0), (103.004, 40.0049, 12.3456), 0.2)
    path = tmp_path / "c.zarr.zip"
    write_tile(tile, path, keypoint_geometry="compact")
    raw = _raw(path)
    assert raw["kp_xy"].dtype == np.uint16 and raw["kp_xy"].tolist() == [[395, 19200]]
    assert raw["kp_xyz"].dtype == np.int16 and raw["kp_xyz"].tolist() == [[300, -1000, 985]]
    assert raw["kp_conf"].dtype == np.uint8 and raw["kp_conf"].tolist() == [51]
    back = read_tile(path)
    assert back.attrs["keypoint_geometry"] == "compact" and back.attrs["schema_version"] == SCHEMA_VERSION
    assert back.kp_xy.dtype == back.kp_xyz.dtype == back.kp_conf.dtype == np.float32
    np.testing.assert_allclose(back.kp_xy, [[12.34375, 600.0]], rtol=0, atol=1e-6)
    np.testing.assert_allclose(back.kp_xyz, [[103.0, 40.0, 12.35]], rtol=0, atol=1e-5)
    np.testing.assert_allclose(back.kp_conf, [0.2], rtol=0, atol=1e-7)


def test_compact_round_trip_is_within_the_stated_quanta(tmp_path):
    tile = make_tile(per_vp=(300, 200, 100))
    plain, compact = tmp_path / "f.zarr.zip", tmp_path / "c.zarr.zip"
    write_tile(tile, plain, keypoint_geometry="float32")
    write_tile(tile, compact, keypoint_geometry="compact")
    back = read_tile(compact)
    assert np.abs(back.kp_xy - tile.kp_xy).max() <= XY_TOL
    assert np.abs(back.kp_xyz - tile.kp_xyz).max() <= XYZ_TOL
    assert np.abs(back.kp_conf - tile.kp_conf).max() <= CONF_TOL
    # the errors use the quanta: random values do not all land on a step
    assert np.abs(back.kp_xyz - tile.kp_xyz).max() > 0.004 and np.abs(back.kp_xy - tile.kp_xy).max() > 0.01
    np.testing.assert_array_equal(back.kp_desc, read_tile(plain).kp_desc)
    assert compact.stat().st_size < plain.stat().st_size
    # re-writing a read compact tile keeps it compact (the attribute travels with the tile)
    write_tile(back, tmp_path / "again.zarr.zip")
    assert read_tile_header(tmp_path / "again.zarr.zip")["keypoint_geometry"] == "compact"


@pytest.mark.parametrize(
    ("xy", "xyz", "conf"),
    [
        ((10.0, 20.0), (100.0 + 400.0, 50.0, 2.5), 0.5),  # 400 m from its camera: beyond int16 centimetres
        ((2100.0, 20.0), (101.0, 50.0, 2.5), 0.5),  # beyond 2047 px
        ((10.0, 20.0), (101.0, 50.0, 2.5), 1.5),  # a confidence above 1
    ],
)
def test_values_that_do_not_fit_keep_the_whole_tile_float32(tmp_path, xy, xyz, conf):
    tile = _one_point_tile(xy, xyz, conf)
    path = tmp_path / "c.zarr.zip"
    write_tile(tile, path, keypoint_geometry="compact")
    assert read_tile_header(path)["keypoint_geometry"] == "float32"
    assert _raw(path)["kp_xyz"].dtype == np.float32
    assert_same_tile(tile, read_tile(path))


def test_schema_2_tiles_still_read(tmp_path):
    tile = make_tile()
    write_tile(tile, tmp_path)
    # schema 2 wrote the same float32 arrays, with version 2 and no keypoint_geometry
    blob = with_root_attributes(tmp_path / tile_filename(tile.tile_id), schema_version=2, keypoint_geometry=None)
    back = read_tile(blob)
    assert back.attrs["schema_version"] == 2 and "keypoint_geometry" not in back.attrs
    assert_same_tile(tile, back)


def test_unknown_geometry_is_a_one_line_input_error(tmp_path):
    with pytest.raises(InputError) as e:
        SpotterConfig().override({"features": {"keypoint_geometry": "int4"}})
    assert str(e.value) == "config key 'features.keypoint_geometry' must be one of float32, compact, ray, got 'int4'"
    with pytest.raises(InputError) as e:
        write_tile(make_tile(), tmp_path, keypoint_geometry="int4")
    assert str(e.value) == "keypoint geometry must be one of float32, compact, ray, got 'int4'"
    assert not list(tmp_path.iterdir())
    assert SpotterConfig().override({"features": {"keypoint_geometry": "compact"}}).features.keypoint_geometry == (
        "compact"
    )


def _on_rays(tile, ranges):
    """Put each keypoint of the tile on the ray of its pixel through its viewpoint's camera, `ranges` metres out."""
    dirs = unit_rays(tile.kp_xy.astype(np.float64), tile.kp_offsets, tile.viewpoints)
    cams = anchors(tile.kp_offsets, tile.viewpoints, tile.origin)
    tile.kp_xyz = (cams + dirs * np.asarray(ranges, np.float64)[:, None]).astype(np.float32)


def test_ray_stores_one_range_per_keypoint_and_rebuilds_the_point(tmp_path):
    # camera at (100, 50, 2.5), heading 0 (north), pitch 0, 640x480 at 90 degrees: f = 320, centre (320, 240).
    # pixel (480, 240) looks along (0.5, 1, 0) / |.|; the point 11.1803 m out is (105, 60, 2.5) -> 1118 cm; the
    # reader rebuilds 11.18 x (0.44721, 0.89443, 0) = (4.99985, 9.99970, 0) from the camera
    tile = _one_point_tile((480.0, 240.0), (105.0, 60.0, 2.5), 0.2)
    tile.viewpoints["heading"][0], tile.viewpoints["pitch"][0] = 0.0, 0.0
    path = tmp_path / "r.zarr.zip"
    write_tile(tile, path, keypoint_geometry="ray")
    raw = _raw(path)
    assert raw["kp_xy"].tolist() == [[15360, 7680]] and raw["kp_conf"].tolist() == [51]
    assert raw["kp_xyz"].dtype == np.uint16 and raw["kp_xyz"].tolist() == [1118]
    back = read_tile(path)
    assert back.attrs["keypoint_geometry"] == "ray" and back.attrs["schema_version"] == 4
    np.testing.assert_allclose(back.kp_xyz, [[104.99985, 59.9997, 2.5]], rtol=0, atol=2e-5)


def test_ray_round_trip_is_within_a_centimetre_and_smaller_than_compact(tmp_path):
    tile = make_tile(per_vp=(300, 200, 100))
    _on_rays(tile, np.random.default_rng(5).uniform(3.0, 120.0, 600))
    compact, ray = tmp_path / "c.zarr.zip", tmp_path / "r.zarr.zip"
    write_tile(tile, compact, keypoint_geometry="compact")
    write_tile(tile, ray, keypoint_geometry="ray")
    back = read_tile(ray)
    assert back.attrs["keypoint_geometry"] == "ray"
    err = np.linalg.norm(back.kp_xyz - tile.kp_xyz, axis=1)
    # half a centimetre of range and 1/64 px of pixel (at most 120 m x 1/64 / 320 = 5.9 mm), plus float32
    assert err.max() <= RAY_TOLERANCE_M and err.max() > 0.003
    assert np.abs(back.kp_xy - tile.kp_xy).max() <= XY_TOL
    assert ray.stat().st_size < compact.stat().st_size


def test_a_point_off_its_ray_keeps_the_tile_compact(tmp_path):
    tile = make_tile(per_vp=(300, 200, 100))
    _on_rays(tile, np.full(600, 20.0))
    tile.kp_xyz[7] += np.float32(0.05)  # 8.7 cm off its ray (a point triangulated from several views)
    path = tmp_path / "r.zarr.zip"
    write_tile(tile, path, keypoint_geometry="ray")
    assert read_tile_header(path)["keypoint_geometry"] == "compact"
    assert np.abs(read_tile(path).kp_xyz - tile.kp_xyz).max() <= XYZ_TOL
