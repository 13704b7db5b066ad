"""The landmark-error metric on hand-built walls, and the filter shares, against hand-computed values."""

import numpy as np
import pytest

from spotter.eval.landmarks import (
    _rectangle_distance,
    error_histogram,
    filtered_share,
    summarise,
    summarise_histograms,
    surface_distance,
)
from spotter.mapdata import Walls


def _walls(segments, heights):
    seg = np.asarray(segments, dtype=float)
    return Walls(seg[:, 0], seg[:, 1], np.asarray(heights, dtype=float), np.arange(len(seg)))


def test_distance_to_one_wall_in_front_behind_above_below_and_past_its_end():
    walls = _walls([[[0, 0], [10, 0]]], [10.0])
    pts = [[5, 2, 5], [5, -3, 5], [5, 0, 12], [13, 4, 5], [5, 0, -1], [2, 0, 3]]
    np.testing.assert_allclose(surface_distance(pts, walls), [2.0, 3.0, 2.0, 5.0, 1.0, 0.0], atol=1e-9)


def test_a_taller_wall_behind_a_low_one_is_the_nearer_surface():
    # low wall (3 m) at y = 0, tall wall (20 m) at y = 5; the point is 1 m from the low one's line, 7 m above it
    walls = _walls([[[0, 0], [10, 0]], [[0, 5], [10, 5]]], [3.0, 20.0])
    assert surface_distance([[5, 1, 10]], walls)[0] == pytest.approx(4.0)
    assert surface_distance([[5, 1, 2]], walls)[0] == pytest.approx(1.0)


def test_nearest_surface_equals_brute_force_over_every_wall():
    rng = np.random.default_rng(3)
    a = rng.uniform(0, 200, (300, 2))
    seg = np.stack([a, a + rng.uniform(-15, 15, (300, 2))], axis=1)
    walls = _walls(seg, rng.uniform(3, 30, 300))
    pts = np.c_[rng.uniform(-20, 220, (500, 2)), rng.uniform(-5, 45, 500)]
    every = _rectangle_distance(np.repeat(pts, 300, axis=0), walls, np.tile(np.arange(300), len(pts)))
    brute = every.reshape(len(pts), 300).min(axis=1)
    np.testing.assert_allclose(surface_distance(pts, walls), brute, atol=1e-9)


def test_no_walls_or_no_points():
    assert np.isinf(surface_distance([[0, 0, 0]], _walls(np.zeros((0, 2, 2)), []))).all()
    assert surface_distance(np.zeros((0, 3)), _walls([[[0, 0], [1, 0]]], [5.0])).shape == (0,)


def test_summary_median_p90_and_empty():
    s = summarise(np.array([0.0, 1.0, 2.0, 3.0, np.inf, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0]))
    assert (s.median, s.p90, s.points) == (5.0, 9.0, 11)
    assert summarise(np.array([np.nan])).to_dict() == {"median": None, "p90": None, "points": 0}


def test_filtered_share_pools_tiles():
    counts = [{"lifted": 100, "facade": 80, "consistent": 60}, {"lifted": 300, "facade": 240, "consistent": 220}]
    assert filtered_share(counts) == {"facade": pytest.approx(0.2), "consistent": pytest.approx(40 / 320)}
    assert filtered_share([]) == {"facade": None, "consistent": None}


def test_histograms_pool_to_the_quantiles_within_a_bin():
    rng = np.random.default_rng(0)
    a, b = rng.exponential(0.6, 5000), rng.exponential(1.5, 3000)
    pooled = summarise_histograms([error_histogram(a), error_histogram(b), error_histogram(np.array([np.inf]))])
    exact = summarise(np.concatenate([a, b]))
    assert pooled.points == 8000
    assert abs(pooled.median - exact.median) <= 0.02 and abs(pooled.p90 - exact.p90) <= 0.02
    # beyond 20 m everything lands in the overflow bin
    assert error_histogram(np.array([25.0, 0.01]))[-1] == 1 and error_histogram(np.array([0.01]))[0] == 1
    assert summarise_histograms([]).points == 0
