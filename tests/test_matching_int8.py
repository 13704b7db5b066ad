"""The mnn matcher's int8 products (localizer.match_precision int8): quantisation by hand, the padded product against
exact integer products, the mutual pairs of the padded matrix against the unpadded one, agreement with float32,
the one-thread limit, and the errors for a bad precision."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from spotter.config import SpotterConfig
from spotter.errors import InputError
from spotter.vision.features.base import Features
from spotter.vision.matching import (
    MutualNearestNeighbour,
    matcher_from_config,
    mutual_nearest,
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
    d0, d1 = unit(rng, n0), unit(rng, n1)
    sim, to_cosine = similarity_int8(d0, d1)
    (q0, s0), (q1, s1) = quantize(d0), quantize(d1)
    assert sim.shape[0] % 64 == 0 and sim.shape[1] % 64 == 0 and sim.shape[0] >= n0 and sim.shape[1] >= n1
    exact = q0.astype(np.int64) @ q1.astype(np.int64).T
    np.testing.assert_array_equal(sim[:n0, :n1], exact)
    np.testing.assert_array_equal(sim[n0:, :n1], np.broadcast_to(exact[0], (sim.shape[0] - n0, n1)))
    np.testing.assert_array_equal(sim[:n0, n1:], np.broadcast_to(exact[:, :1], (n0, sim.shape[1] - n1)))
    assert to_cosine == pytest.approx(1.0 / (s0 * s1))
    # the quantised cosines stay within 0.01 of the float32 ones
    assert np.abs(sim[:n0, :n1] * to_cosine - d0 @ d1.T).max() < 0.01


@pytest.mark.parametrize("seed", range(4))
def test_mutual_pairs_of_the_padded_matrix_are_those_of_the_exact_one(seed):
    rng = np.random.default_rng(seed)
    n0, n1 = int(rng.integers(3, 300)), int(rng.integers(3, 300))
    base = unit(rng, n1)
    # noisy copies of database rows (matches), some exact duplicates (ties), and unrelated rows
    d0 = np.concatenate([base[rng.integers(0, n1, n0 // 2)] + 0.05 * unit(rng, n0 // 2), unit(rng, n0 - n0 // 2)])
    d0 /= np.linalg.norm(d0, axis=1, keepdims=True)
    d1 = np.concatenate([base, base[:3]])
    sim, to_cosine = similarity_int8(d0, d1)
    (q0, _), (q1, _) = quantize(d0), quantize(d1)
    exact = q0.astype(np.int64) @ q1.astype(np.int64).T
    threshold = 0.82 / to_cosine
    got, want = mutual_nearest(sim, threshold), mutual_nearest(exact, threshold)
    assert len(want[0]) > 0
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g, w)


def test_int8_matches_agree_with_float32():
    rng = np.random.default_rng(3)
    db = unit(rng, 1400)
    query = db[rng.permutation(1400)[:600]] + 0.04 * unit(rng, 600)
    query = np.concatenate([query / np.linalg.norm(query, axis=1, keepdims=True), unit(rng, 424)])
    f0, f1 = feats(query), feats(db)
    m32 = MutualNearestNeighbour(0.82, "float32").match(f0, f1, (1, 1), (1, 1))
    m8 = MutualNearestNeighbour(0.82, "int8").match(f0, f1, (1, 1), (1, 1))
    pairs32 = dict(zip(m32.idx0.tolist(), m32.idx1.tolist(), strict=True))
    common = [i for i, (a, b) in enumerate(zip(m8.idx0, m8.idx1, strict=True)) if pairs32.get(int(a)) == int(b)]
    assert len(m32) > 500 and len(common) >= 0.99 * len(m32)
    conf32 = dict(zip(m32.idx0.tolist(), m32.confidence.tolist(), strict=True))
    diff = [abs(m8.confidence[i] - conf32[int(m8.idx0[i])]) for i in common]
    assert max(diff) < 0.01 / (1 - 0.82)  # a cosine within 0.01, rescaled to the confidence's range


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
        similarity_int8(np.eye(3, 8, dtype=np.float32), np.eye(2, 8, dtype=np.float32))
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
