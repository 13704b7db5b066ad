"""Global descriptors: VLAD by hand, norms, empty input, PCA-whitening, save/load, retrieval; NetVLAD adapter."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from synthetic import textured

from spotter.errors import InputError
from spotter.vision.features import get_extractor
from spotter.vision.features.base import Features
from spotter.vision.globaldesc import VladCodebook, get_global
from spotter.vision.globaldesc.netvlad import netvlad_net

H, W = 240, 320


def unit_rows(n: int, d: int, seed: int) -> np.ndarray:
    x = np.random.default_rng(seed).normal(size=(n, d)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_vlad_two_cluster_toy_example_by_hand():
    cb = VladCodebook(np.array([[1.0, 0.0], [0.0, 1.0]], np.float32))
    # (2, .5) is nearest c0 (residual (1, .5)); (-1, 1.5) is nearest c1 (residual (-1, .5)).
    # intra-norm: (2, 1)/sqrt5 and (-2, 1)/sqrt5; signed sqrt; L2 over sum |.| = 6/sqrt5 -> [sqrt2, 1, -sqrt2, 1]/sqrt6
    v = cb.describe(np.array([[2.0, 0.5], [-1.0, 1.5]]))
    np.testing.assert_allclose(v, np.array([np.sqrt(2), 1, -np.sqrt(2), 1]) / np.sqrt(6), atol=1e-6)
    assert v.dtype == np.float32 and cb.dim == 4
    # a second descriptor in a cluster adds its residual before the intra-normalisation
    v2 = cb.describe(np.array([[2.0, 0.5], [1.0, 0.5], [-1.0, 1.5]]))  # c0 residuals (1,.5)+(0,.5) = (1, 1)
    b0 = np.sqrt(np.array([1.0, 1.0]) / np.sqrt(2))
    b1 = np.sign([-2, 1]) * np.sqrt(np.abs([-2.0, 1.0]) / np.sqrt(5))
    expected = np.concatenate([b0, b1])
    np.testing.assert_allclose(v2, expected / np.linalg.norm(expected), atol=1e-6)


def test_vlad_norm_empty_set_and_bad_shapes():
    d = unit_rows(3000, 64, 0)
    cb = VladCodebook.train(d, 16, None, seed=0)
    assert cb.k == 16 and cb.dim == 16 * 64
    np.testing.assert_allclose(np.linalg.norm(cb.describe(d[:200])), 1.0, atol=1e-6)
    empty = cb.describe(np.zeros((0, 64), np.float32))
    assert empty.shape == (1024,) and np.all(empty == 0) and not np.isnan(empty).any()
    with pytest.raises(InputError, match=r"^VLAD needs descriptors shaped \[N, 64\], got \(5, 32\)$"):
        cb.describe(np.zeros((5, 32)))
    with pytest.raises(InputError, match="^VLAD codebook with k=16 needs at least 16 descriptors, got 3$"):
        VladCodebook.train(d[:3], 16)


def test_codebook_training_is_deterministic_per_seed():
    d = unit_rows(2000, 32, 1)
    a, b, c = VladCodebook.train(d, 8, seed=3), VladCodebook.train(d, 8, seed=3), VladCodebook.train(d, 8, seed=4)
    assert a.id == b.id and len(a.id) == 16 and int(a.id, 16) >= 0
    assert a.id != c.id


def test_pca_whitening_has_identity_covariance_on_training_images():
    d = unit_rows(6000, 32, 2)
    offsets = np.arange(0, 6001, 100)  # 60 images of 100 descriptors
    cb = VladCodebook.train(d, 8, pca_dim=24, seed=0, offsets=offsets)
    assert cb.dim == 24
    raw = np.stack(
        [VladCodebook(cb.centroids).describe(d[a:b]) for a, b in zip(offsets[:-1], offsets[1:], strict=True)]
    )
    white = (raw - cb.pca_mean) @ cb.pca_components.T * cb.pca_scale
    np.testing.assert_allclose(np.cov(white.T), np.eye(24), atol=1e-3)
    v = cb.describe(d[:100])
    np.testing.assert_allclose(v, white[0] / np.linalg.norm(white[0]), atol=1e-5)
    assert cb.describe(np.zeros((0, 32))).tolist() == [0.0] * 24
    # 60 images span at most 59 centred dimensions: a larger request is clipped to the rank
    assert VladCodebook.train(d, 8, pca_dim=500, seed=0, offsets=offsets).dim == 59
    with pytest.raises(InputError, match=r"^VLAD PCA is learned on per-image VLAD vectors: pass offsets"):
        VladCodebook.train(d, 8, pca_dim=24)


def test_codebook_save_load_round_trip(tmp_path):
    d = unit_rows(3000, 32, 3)
    cb = VladCodebook.train(d, 8, pca_dim=10, seed=0, offsets=np.arange(0, 3001, 150))
    path = cb.save(tmp_path / "codebook")
    assert path.name == "codebook.npz"
    back = VladCodebook.load(path)
    assert back.id == cb.id
    np.testing.assert_array_equal(back.describe(d[:150]), cb.describe(d[:150]))
    assert VladCodebook.from_bytes(cb.to_bytes()).id == cb.id
    assert path.read_bytes() == cb.to_bytes()
    with pytest.raises(InputError, match=r"^codebook bytes is not a VLAD codebook \(.npz\)"):
        VladCodebook.from_bytes(b"not an npz")
    plain = VladCodebook.load(VladCodebook(cb.centroids).save(tmp_path / "plain.npz"))
    assert plain.pca_components is None and plain.dim == 8 * 32
    with pytest.raises(InputError, match="^VLAD codebook not found: .*missing.npz$"):
        VladCodebook.load(tmp_path / "missing.npz")
    np.savez(tmp_path / "pickled.npz", centroids=np.array([{"a": 1}], dtype=object), format_version=np.array(1))
    with pytest.raises(InputError, match="is not a VLAD codebook"):
        VladCodebook.load(tmp_path / "pickled.npz")


@pytest.fixture(scope="module")
def scenes():
    ex = get_extractor("xfeat")
    imgs = [textured(s) for s in range(6)]
    return ex, imgs, [ex.extract(im, 512) for im in imgs]


def test_vlad_same_image_cosine_one_and_retrieval_ranks_the_right_image_first(scenes):
    ex, imgs, db = scenes
    descs = np.concatenate([f.descriptors for f in db])
    offsets = np.cumsum([0] + [len(f) for f in db])
    vlad = get_global("vlad", codebook=VladCodebook.train(descs, 16, None, seed=0, offsets=offsets))
    gdb = np.stack([vlad.describe(im, f) for im, f in zip(imgs, db, strict=True)])
    again = vlad.describe(imgs[2], ex.extract(imgs[2], 512))
    assert float(again @ gdb[2]) == pytest.approx(1.0, abs=1e-6)
    homography = np.array([[0.92, 0.04, 12.0], [-0.03, 0.95, 6.0], [1e-4, -1e-4, 1.0]])
    own, others = [], []
    for target in range(len(imgs)):
        query = cv2.warpPerspective(imgs[target], homography, (W, H))
        query = cv2.convertScaleAbs(query, alpha=0.8, beta=20)  # lighting change
        q = vlad.describe(query, ex.extract(query, 512))
        sims = gdb @ q
        assert int(np.argmax(sims)) == target
        assert sims[target] - np.sort(sims)[-2] > 0.02
        own.append(sims[target])
        others.extend(np.delete(sims, target))
    # measured: own 0.19-0.49, distractors -0.25-0.22
    assert np.mean(own) - np.mean(others) > 0.2


def test_get_global_registry_and_options(tmp_path):
    with pytest.raises(InputError, match=r"^unknown global-descriptor backend 'gem' \(choose from vlad, netvlad\)$"):
        get_global("gem")
    with pytest.raises(InputError, match="^vlad needs exactly one of codebook"):
        get_global("vlad")
    cb = VladCodebook(np.eye(4, dtype=np.float32))
    g = get_global("vlad", codebook_path=str(cb.save(tmp_path / "cb.npz")))
    assert g.name == "vlad" and g.dim == 16 and g.id == cb.id
    f = Features(np.zeros((1, 2), np.float32), np.array([[2, 0, 0, 0]], np.float32), np.ones(1, np.float32))
    np.testing.assert_allclose(g.describe(np.zeros((8, 8, 3), np.uint8), f), [1.0] + [0.0] * 15)


@pytest.fixture(scope="module")
def netvlad_weights(tmp_path_factory):
    torch.manual_seed(0)
    root = tmp_path_factory.mktemp("netvlad")
    plain, pca = root / "netvlad_k8.pth", root / "netvlad_k8_pca32.pth"
    torch.save(netvlad_net(clusters=8).state_dict(), plain)
    torch.save(netvlad_net(clusters=8, pca_dim=32).state_dict(), pca)
    return str(plain), str(pca)


def test_netvlad_adapter_with_random_weights(netvlad_weights):
    plain, pca = netvlad_weights
    img = textured(0)[:96, :128]
    g = get_global("netvlad", weights_path=plain)
    v = g.describe(img, None)
    assert g.dim == 8 * 512 and v.shape == (4096,) and v.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(v), 1.0, atol=1e-5)
    np.testing.assert_array_equal(v, g.describe(img, None))
    gp = get_global("netvlad", weights_path=pca, max_side=64)
    vp = gp.describe(img, None)
    assert gp.dim == 32 and vp.shape == (32,) and gp.id != g.id and len(gp.id) == 16
    np.testing.assert_allclose(np.linalg.norm(vp), 1.0, atol=1e-5)


def test_netvlad_weight_errors(tmp_path):
    with pytest.raises(InputError, match=r"^netvlad needs user-supplied weights: pass weights_path"):
        get_global("netvlad")
    with pytest.raises(InputError, match="^NetVLAD weights file not found: .*absent.pth$"):
        get_global("netvlad", weights_path=str(tmp_path / "absent.pth"))
    other = tmp_path / "other.pth"
    torch.save({"conv.weight": torch.zeros(1)}, other)
    with pytest.raises(InputError, match=r"is not a NetVLAD state dict \(no pool.centroids\)$"):
        get_global("netvlad", weights_path=str(other))
