"""The mnn matcher's int8 filter (localizer.match_precision int8): quantisation by hand, the padded product against
exact integer products, the filter's error bound, mutual pairs equal to float32's, the one-thread limit, and the
errors for a bad precision."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from spotter.config import SpotterConfig
from spotter.errors import InputError
from spotter.vision.features.base import Features
from spotter.vision.matching import (
    MutualNearestNeighbour,
    int8_codes,
    matcher_from_config,
    mutual_nearest,
    mutual_nearest_int8,
    quantize,
    similarity_int8,
)


def feats(desc: np.ndarray) -> Features:
    d = np.asarray(desc, np.float32)
    return Features(np.zeros((len(d), 2), np.float32), d, np.ones(len(d), np.float32))


def unit(rng: np.random.Generator, n: int, dim: int = 64) -> np.ndarray:
    d = rng.standard_normal((n, dim)).astype(np.float32)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def test_quantize_by_hand():
    codes, scale = quantize(np.array([[0.5, -0.25], [0.8, 0.0]], np.float32))
    # largest magnitude 0.8: scale 127 / 0.8 = 158.75; 0.5 -> 79.375 -> 79, -0.25 -> -39.6875 -> -40, 0.8 -> 127
    assert scale == pytest.approx(158.75)
    assert codes.dtype == np.int8 and codes.tolist() == [[79, -40], [127, 0]]


@pytest.mark.parametrize("n0,n1", [(1, 1), (5, 70), (64, 64), (130, 17), (1024, 1436)])
def test_padded_product_is_the_exact_integer_product(n0, n1):
    rng = np.random.default_rng(n0 * 7 + n1)
    (q0, _), (q1, _) = quantize(unit(rng, n0)), quantize(unit(rng, n1))
    sim = similarity_int8(q0, q1)
    assert sim.shape[0] % 64 == 0 and sim.shape[1] % 64 == 0 and sim.shape[0] >= n0 and sim.shape[1] >= n1
    exact = q0.astype(np.int64) @ q1.astype(np.int64).T
    np.testing.assert_array_equal(sim[:n0, :n1], exact)
    # the padding repeats the first row and column: maxima and argmaxima (first of ties) are the exact product's
    np.testing.assert_array_equal(sim[n0:, :n1], np.broadcast_to(exact[0], (sim.shape[0] - n0, n1)))
    np.testing.assert_array_equal(sim[:n0, n1:], np.broadcast_to(exact[:, :1], (n0, sim.shape[1] - n1)))
    np.testing.assert_array_equal(sim.max(axis=1)[:n0], exact.max(axis=1))


def _near_matches(rng: np.random.Generator, n0: int, n1: int, noise: float) -> tuple[np.ndarray, np.ndarray]:
    """Database rows, and query rows that are noisy copies of some (cosines spread around 0.82), exact copies of two
    and unrelated ones. No database row twice: which of two equal columns float32 picks depends on BLAS's summation
    order, which differs by the last bit between a product and its rows' (the int8 path multiplies rows alone)."""
    db = unit(rng, n1)
    k = n0 // 2
    q = np.concatenate([db[rng.integers(0, n1, k)] + noise * unit(rng, k), db[:2], unit(rng, n0 - k - 2)])
    return (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32), db


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("noise", [0.3, 0.6, 0.9])
def test_int8_mutual_pairs_are_the_float32_pairs(seed, noise):
    rng = np.random.default_rng(seed)
    d0, d1 = _near_matches(rng, int(rng.integers(8, 700)), int(rng.integers(8, 900)), noise)
    want = mutual_nearest(d0 @ d1.T, 0.82)
    got = mutual_nearest_int8(d0, d1, 0.82)
    assert len(want[0]) > 0
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])
    np.testing.assert_allclose(got[2], want[2], atol=1e-6)


@pytest.mark.parametrize("seed", range(3))
def test_the_filter_bound_holds_for_every_pair(seed):
    rng = np.random.default_rng(seed)
    d0, d1 = _near_matches(rng, 300, 500, 0.5)
    (q0, s0), (q1, s1) = quantize(d0), quantize(d1)
    approx = (q0.astype(np.int64) @ q1.astype(np.int64).T) / (s0 * s1)
    l1_0, l1_1 = np.abs(q0.astype(np.int64)).sum(axis=1), np.abs(q1.astype(np.int64)).sum(axis=1)
    bound = (0.5 * (l1_0[:, None] + l1_1[None, :]) + 0.25 * d0.shape[1]) / (s0 * s1)
    err = np.abs(d0.astype(np.float64) @ d1.astype(np.float64).T - approx)
    assert (err <= bound).all() and err.max() > 0.1 * bound.min()  # a bound, and not a vacuous one


def test_int8_matches_equal_float32_on_a_localizer_sized_pair():
    rng = np.random.default_rng(3)
    d0, d1 = _near_matches(rng, 1024, 1436, 0.55)
    f0, f1 = feats(d0), feats(d1)
    m32 = MutualNearestNeighbour(0.82, "float32").match(f0, f1, (1, 1), (1, 1))
    m8 = MutualNearestNeighbour(0.82, "int8").match(f0, f1, (1, 1), (1, 1))
    assert len(m32) > 100
    np.testing.assert_array_equal(m8.idx0, m32.idx0)
    np.testing.assert_array_equal(m8.idx1, m32.idx1)
    np.testing.assert_allclose(m8.confidence, m32.confidence, atol=1e-5)


def test_int8_matching_is_symmetric():
    rng = np.random.default_rng(5)
    d0, d1 = unit(rng, 200), unit(rng, 150)
    d0[:100] = d1[:100] + 0.03 * unit(rng, 100)
    d0 /= np.linalg.norm(d0, axis=1, keepdims=True)
    mnn = MutualNearestNeighbour(0.82, "int8")
    ab, ba = mnn.match(feats(d0), feats(d1), (1, 1), (1, 1)), mnn.match(feats(d1), feats(d0), (1, 1), (1, 1))
    assert len(ab) >= 90
    assert sorted(zip(ab.idx0.tolist(), ab.idx1.tolist(), strict=True)) == sorted(
        zip(ba.idx1.tolist(), ba.idx0.tolist(), strict=True)
    )


def test_the_product_runs_on_one_thread_and_leaves_torch_as_it_was():
    before = torch.get_num_threads()
    seen = []
    real = torch._int_mm

    def spy(a, b, **kw):
        seen.append(torch.get_num_threads())
        return real(a, b, **kw)

    torch._int_mm = spy
    try:
        similarity_int8(np.eye(3, 8, dtype=np.int8), np.eye(2, 8, dtype=np.int8))
    finally:
        torch._int_mm = real
    assert seen == [1] and torch.get_num_threads() == before


def test_bad_precision_is_refused():
    with pytest.raises(InputError, match=r"^mnn precision must be one of float32, int8, got 'int4'$"):
        MutualNearestNeighbour(0.82, "int4")
    with pytest.raises(InputError, match=r"^config key 'localizer.match_precision' must be one of float32, int8"):
        SpotterConfig().override({"localizer": {"match_precision": "fp16"}})


def test_the_localizer_matches_in_int8_by_default_and_the_build_in_float32():
    cfg = SpotterConfig()
    assert cfg.localizer.match_precision == "int8"
    assert matcher_from_config(cfg.features).precision == "float32"
    assert matcher_from_config(cfg.features, cfg.localizer.match_precision).precision == "int8"


def test_codes_are_cached_per_array_and_made_anew_for_another():
    rng = np.random.default_rng(9)
    d = unit(rng, 100)
    first = int8_codes(d)
    q, scale = quantize(d)
    assert first.codes.shape == (128, 64) and first.scale == scale
    np.testing.assert_array_equal(first.codes[:100], q)
    np.testing.assert_array_equal(first.l1, np.abs(q.astype(np.int64)).sum(axis=1))
    assert int8_codes(d) is first  # the same array: no second quantisation
    other = d * 0.5
    assert int8_codes(other) is not first and int8_codes(other).scale == pytest.approx(2 * scale)
