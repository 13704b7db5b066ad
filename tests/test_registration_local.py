"""The local field of the map-to-imagery registration (`lift.register_local_sigma_m`): the Gaussian-process posterior
on hand-computed single-pano cases, a map whose offset varies across it recovered from panos on the true roads, and a
tile build that moves each building by the field at its centroid."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import shapely

from spotter.pipeline import building_shifts
from spotter.vision.lift.registration import LocalField, RoadIndex, estimate_field, estimate_offset, register_crops
from tests.test_lifting_registration import DEFAULT, MAP_SHIFT, grid_build, grid_map, panos_on

LINES = (0.0, 100.0, 200.0, 300.0, 400.0)  # 4 x 4 blocks, 40 road edges


def field(xy: np.ndarray) -> np.ndarray:
    """Mapped minus true position: (0.8, -0.6) m at x = 200 m, changing by (-1.2, 1.0) m per 200 m eastwards."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    return np.array([0.8, -0.6]) + (xy[:, :1] - 200.0) / 200.0 * np.array([-1.2, 1.0])


def sheared_grid():
    """The 4 x 4 block grid as mapped: every road vertex moved by `field` (an affine field keeps roads straight)."""
    mapped = grid_map(lines=LINES)
    for _, d in mapped.roads.nodes(data=True):
        d["x"], d["y"] = (float(v) for v in np.array([d["x"], d["y"]]) + field([d["x"], d["y"]])[0])
    for _, _, d in mapped.roads.edges(data=True):
        d["geometry"] = shapely.transform(d["geometry"], lambda p: p + field(p))
    return mapped


def test_single_pano_posterior_by_hand():
    """One pano at the origin, road normal north, 1 m offset, as the tile's shift predicts (full weight). Its
    variance: prior 1.5² + field 1² + run 1.5² + lane 0.9² = 6.31, so α = 1/6.31; the shift there is (2.25 + 1) α =
    0.515 m north, 120 m away (field correlation exp(-2)) (2.25 + exp(-2)) α = 0.378 m, and far away the tile's part
    alone, 2.25 α = 0.357 m. A pano 4 m off the tile's shift (r = 4 m) has weight 1 / (1 + (4 / (2 √3.06))²) and its
    lane variance grows by 3.06 (1 / weight - 1): 0.81 + 4 = 4.81, so α = 1/10.31."""
    north = np.array([0.0, 1.0])
    f = estimate_field(np.zeros((1, 2)), north[None], np.array([1.0]), ["r"], north, DEFAULT)
    at = f.at(np.array([[0.0, 0.0], [120.0, 0.0], [1e5, 0.0]]))
    np.testing.assert_allclose(at[:, 0], 0.0, atol=1e-12)
    np.testing.assert_allclose(at[:, 1], [3.25 / 6.31, (2.25 + np.exp(-2.0)) / 6.31, 2.25 / 6.31], rtol=1e-9)
    far_off = estimate_field(np.zeros((1, 2)), north[None], np.array([1.0]), ["r"], -3.0 * north, DEFAULT)
    assert far_off.at(np.zeros((1, 2)))[0, 1] == pytest.approx(3.25 / 10.31, rel=1e-9)


def test_two_panos_of_one_run_share_their_pose_error():
    """Two panos 10 m apart with 1 m offsets: within one run their pose errors correlate (exp(-0.1)), so together
    they count for less than two independent runs and the shift between them is smaller."""
    xy, n, y = np.array([[0.0, 0.0], [10.0, 0.0]]), np.array([[0.0, 1.0]] * 2), np.ones(2)
    mid, c = np.array([[5.0, 0.0]]), np.array([0.0, 1.0])  # the tile's shift predicts the offsets: full weights
    one_run = estimate_field(xy, n, y, ["r", "r"], c, DEFAULT).at(mid)[0, 1]
    two_runs = estimate_field(xy, n, y, ["r", "s"], c, DEFAULT).at(mid)[0, 1]
    k = 2.25 + np.exp(-(5.0**2) / (2 * 60.0**2))  # cov(c(5, 0), c(pano))
    c01 = 2.25 + np.exp(-(10.0**2) / (2 * 60.0**2))  # field covariance between the panos
    var = 6.31
    assert one_run == pytest.approx(2 * k / (var + c01 + 2.25 * np.exp(-0.1)), rel=1e-9)
    assert two_runs == pytest.approx(2 * k / (var + c01), rel=1e-9)
    assert one_run < two_runs


def test_field_is_capped_at_the_plausible_shift():
    f = LocalField(np.zeros((1, 2)), np.array([[1.0, 0.0]]), np.array([10.0]), 1.5, 1.0, 60.0, 6.0)
    np.testing.assert_allclose(f.at(np.zeros((1, 2))), [[6.0, 0.0]])


def test_recovers_an_offset_that_varies_across_the_map():
    """Panos every 10 m on the true roads of a map sheared by `field` (2.6 m at the west edge, 0.6 m at the east):
    the local field brings each block's building to within 0.65 m (mean 0.37 m) of its true place, where the tile's
    one shift leaves up to 1.23 m (mean 0.78 m)."""
    xy, dates = panos_on(grid_map(lines=LINES), at=tuple(np.arange(10.0, 91.0, 10.0)))
    roads = RoadIndex.from_map(sheared_grid())
    true_c = np.array([b.footprint.centroid.coords[0] for b in grid_map(lines=LINES).buildings])
    centres, want = true_c + field(true_c), -field(true_c)  # where each building is mapped; what moves it back
    local = estimate_offset(xy, dates, roads, DEFAULT)
    tile = estimate_offset(xy, dates, roads, replace(DEFAULT, local_sigma_m=0.0))
    assert local.applied and local.local is not None and tile.local is None
    np.testing.assert_array_equal(local.shift, tile.shift)  # the tile's offset and its gates are the same fit
    err_local = np.linalg.norm(local.shift_at(centres) - want, axis=1)
    err_tile = np.linalg.norm(tile.shift_at(centres) - want, axis=1)
    np.testing.assert_array_equal(tile.shift_at(centres), np.broadcast_to(tile.shift, centres.shape))
    assert err_local.max() < 0.65 and err_local.mean() < 0.40
    assert err_tile.max() > 1.2 and err_tile.mean() > 0.75


def test_uniform_offset_gives_a_nearly_uniform_field():
    """The 2 x 2 grid shifted by (0.8, -0.6) m everywhere: the field differs from the tile's shift by under 0.1 m."""
    xy, dates = panos_on(grid_map())
    off = estimate_offset(xy, dates, RoadIndex.from_map(grid_map(MAP_SHIFT)), DEFAULT)
    centres = np.array([b.footprint.centroid.coords[0] for b in grid_map(MAP_SHIFT).buildings])
    assert np.max(np.linalg.norm(off.shift_at(centres) - off.shift, axis=1)) < 0.1


def test_tile_lifts_each_building_onto_its_field_shift():
    """A tile built with the local field (the default): every landmark lies on its building's wall moved by the
    field at the building's centroid, and the tile records the field's settings."""
    res, mapped_walls, crops = grid_build(register=True, local=True)
    reg = res.tile.attrs["map_registration"]
    assert reg["applied"] and reg["local"] == {"sigma_m": 1.0, "corr_m": 60.0, "panos": 36}
    mapped = grid_map(MAP_SHIFT)
    shifts = building_shifts(register_crops(crops, mapped, DEFAULT), mapped)
    xyz = res.tile.kp_xyz.astype(np.float64) + np.array([*res.tile.origin, 0.0])
    assert len(xyz) > 200
    on_field = mapped_walls.shifted(shifts[mapped_walls.walls.building]).distance_to(xyz[:, :2])
    assert np.max(on_field) < 0.01
    # and not on the walls moved by the tile's one shift: the field there is 0.02 m from it (its own fit of the run
    # and lane noise, where the tile's shift is the per-run robust fit under the prior)
    assert np.median(mapped_walls.shifted(np.array(reg["shift_m"])).distance_to(xyz[:, :2])) > 0.015
