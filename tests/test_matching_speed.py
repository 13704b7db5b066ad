"""The fast matching stage gives the results of mutual nearest neighbours by their definition (issue 19: speed,
results unchanged).

`_mnn_reference` is mutual nearest neighbours as defined: one similarity product, the forward argmax along its rows,
the reverse argmax down its columns (numpy's first index on ties). The matcher before issue 19 took the reverse
argmax from a second, transposed product. Where the BLAS kernel makes the two products agree bitwise (OpenBLAS on
the Intel machines these tests were first run on) the two are the same; on others (OpenBLAS's AMD Zen kernels)
`d1 @ d0.T` differs from `(d0 @ d1.T).T` in the last bit and a near-tie can flip, so the reference is the
definition, not that code. The new matcher, and the candidate verification built on it, must return the
reference's pairs, confidences and homography inliers on XFeat features of the synthetic images, on quantised
descriptors full of exact ties and on duplicated rows.
"""

from __future__ import annotations

import threading

import cv2
import numpy as np
import pytest
from synthetic import H, W, textured

from spotter.config import LocalizerConfig
from spotter.localize import verify
from spotter.vision import matching
from spotter.vision.features import get_extractor
from spotter.vision.features.base import Features, Matches
from spotter.vision.matching import MNN_MIN_COSINE, MutualNearestNeighbour


def _mnn_reference(f0: Features, f1: Features, min_cosine: float = MNN_MIN_COSINE) -> Matches:
    """Mutual nearest neighbours from one product: both argmaxes over the same similarities."""
    if len(f0) == 0 or len(f1) == 0:
        return Matches(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32))
    d0, d1 = np.asarray(f0.descriptors, np.float32), np.asarray(f1.descriptors, np.float32)
    sim = d0 @ d1.T
    nn01 = sim.argmax(axis=1)
    nn10 = sim.argmax(axis=0)
    idx0 = np.arange(len(nn01))
    best = sim[idx0, nn01]
    keep = (nn10[nn01] == idx0) & (best > min_cosine)
    conf = np.clip((best[keep] - min_cosine) / (1.0 - min_cosine), 0.0, 1.0)
    return Matches(idx0[keep].astype(np.int64), nn01[keep].astype(np.int64), conf.astype(np.float32))


class _Reference:
    name = "mnn"

    def __init__(self, min_cosine: float = MNN_MIN_COSINE) -> None:
        self.min_cosine = min_cosine

    def match(self, f0, f1, size0, size1):
        return _mnn_reference(f0, f1, self.min_cosine)


def _homography(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.array(
        [
            [1.0 + rng.uniform(-0.15, 0.1), rng.uniform(-0.06, 0.06), rng.uniform(-15, 15)],
            [rng.uniform(-0.06, 0.06), 1.0 + rng.uniform(-0.15, 0.1), rng.uniform(-10, 10)],
            [rng.uniform(-3e-4, 3e-4), rng.uniform(-3e-4, 3e-4), 1.0],
        ]
    )


@pytest.fixture(scope="module")
def xfeat_sets() -> list[Features]:
    """XFeat features (1024 keypoints) of three synthetic images and of three warps of each."""
    ex = get_extractor("xfeat")
    out = []
    for seed in range(3):
        img = textured(seed)
        out.append(ex.extract(img, 1024))
        for k in range(3):
            warped = cv2.warpPerspective(img, _homography(10 * seed + k), (W, H), flags=cv2.INTER_LINEAR)
            out.append(ex.extract(warped, 1024))
    return out


def _quantised(f: Features) -> Features:
    """The descriptors as the database stores them (int8 codes back to float32): many exactly equal cosines."""
    q = np.clip(np.round(f.descriptors * 12.0), -127, 127) / 12.0
    return Features(f.keypoints, (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32), f.scores)


def _same(a: Matches, b: Matches) -> bool:
    return (
        np.array_equal(a.idx0, b.idx0)
        and np.array_equal(a.idx1, b.idx1)
        and np.array_equal(a.confidence, b.confidence)
        and a.idx0.dtype == b.idx0.dtype == np.int64
        and a.confidence.dtype == b.confidence.dtype == np.float32
    )


def _pairs(sets: list[Features]) -> list[tuple[Features, Features]]:
    return [(a, b) for i, a in enumerate(sets) for b in sets[i:]]


def test_the_reference_and_the_matcher_on_a_hand_computed_case():
    """sim = [[0.8, 0], [0, 1], [0.96, 0.8]]: row 0's best column 0 prefers row 2, so only rows 1 and 2 are mutual."""
    d0 = np.array([[1.0, 0.0], [0.0, 1.0], [0.6, 0.8]], np.float32)
    d1 = np.array([[0.8, 0.6], [0.0, 1.0]], np.float32)
    f0, f1 = (Features(np.zeros((len(d), 2), np.float32), d, np.ones(len(d), np.float32)) for d in (d0, d1))
    for m in (_mnn_reference(f0, f1, 0.5), MutualNearestNeighbour(0.5).match(f0, f1, (W, H), (W, H))):
        assert m.idx0.tolist() == [1, 2] and m.idx1.tolist() == [1, 0]
        assert np.allclose(m.confidence, [1.0, 0.92], atol=1e-6)  # (0.96 - 0.5) / (1 - 0.5)


@pytest.mark.parametrize("min_cosine", [MNN_MIN_COSINE, 0.5, -1.0])
def test_mnn_equals_the_reference_on_xfeat_features(xfeat_sets, min_cosine):
    new = MutualNearestNeighbour(min_cosine)
    quantised = [_quantised(f) for f in xfeat_sets]
    matched = 0
    for f0, f1 in [*_pairs(xfeat_sets), *_pairs(quantised), *zip(xfeat_sets, quantised, strict=True)]:
        old = _mnn_reference(f0, f1, min_cosine)
        assert _same(new.match(f0, f1, (W, H), (W, H)), old)
        matched += len(old)
    assert matched > 10_000  # the pairs are real matches, not empty sets


def test_mnn_equals_the_reference_on_ties_and_duplicates():
    rng = np.random.default_rng(7)
    for _ in range(20):
        n0, n1, dim = int(rng.integers(1, 300)), int(rng.integers(1, 300)), int(rng.choice([2, 4, 64]))
        codes = rng.integers(-3, 4, (n0 + n1, dim)).astype(np.float32)  # a few distinct values: many exact ties
        codes[np.all(codes == 0, axis=1), 0] = 1.0
        d = codes / np.linalg.norm(codes, axis=1, keepdims=True)
        d0, d1 = d[:n0].copy(), d[n0:].copy()
        d0[n0 // 2 :] = d0[: n0 - n0 // 2]  # duplicated query rows: ties down a column
        d1[::3] = d1[0]  # duplicated database rows: ties along a row
        f0, f1 = (Features(np.zeros((len(x), 2), np.float32), x, np.ones(len(x), np.float32)) for x in (d0, d1))
        for min_cosine in (-1.0, 0.0, 0.6):
            new = MutualNearestNeighbour(min_cosine).match(f0, f1, (W, H), (W, H))
            assert _same(new, _mnn_reference(f0, f1, min_cosine))


def test_products_beyond_the_scratch_buffer_and_in_threads_give_the_same_matches(xfeat_sets, monkeypatch):
    """A product too large for the scratch buffer allocates its own; each thread has its own buffer; a later call
    never changes an earlier result (nothing returned is a view of the buffer)."""
    m = MutualNearestNeighbour()
    pairs = _pairs(xfeat_sets[:5])
    want = [_mnn_reference(a, b) for a, b in pairs]
    first = m.match(*pairs[0], (W, H), (W, H))
    kept = Matches(first.idx0.copy(), first.idx1.copy(), first.confidence.copy())
    for (a, b), w in zip(pairs, want, strict=True):
        assert _same(m.match(a, b, (W, H), (W, H)), w)
    assert _same(first, kept)
    monkeypatch.setattr(matching, "_SCRATCH_MAX", 1000)
    assert all(_same(m.match(a, b, (W, H), (W, H)), w) for (a, b), w in zip(pairs, want, strict=True))
    monkeypatch.undo()
    failures = []

    def work(offset: int) -> None:
        for k in range(3 * len(pairs)):
            i = (k + offset) % len(pairs)
            if not _same(m.match(*pairs[i], (W, H), (W, H)), want[i]):
                failures.append(i)

    threads = [threading.Thread(target=work, args=(o,)) for o in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert failures == []


def test_verification_keeps_the_same_inliers(xfeat_sets):
    """Candidate verification (matching + homography MAGSAC) gives the same Verified as with the reference."""
    cfg = LocalizerConfig()
    inliers = 0
    quantised = [_quantised(f) for f in xfeat_sets]
    for q, db in [*_pairs(xfeat_sets), *zip(xfeat_sets, quantised, strict=True)]:
        old = verify.verify(cfg, _Reference(), q, (W, H), db, (W, H), 3, 0.5)
        new = verify.verify(cfg, MutualNearestNeighbour(), q, (W, H), db, (W, H), 3, 0.5)
        assert (old.row, old.similarity, old.matches) == (new.row, new.similarity, new.matches)
        assert np.array_equal(old.query_idx, new.query_idx) and np.array_equal(old.db_idx, new.db_idx)
        assert np.array_equal(old.confidence, new.confidence)
        inliers += old.inliers
    assert inliers > 5_000
