"""The published checkpoints' parameter names and shapes, written down from their architecture definitions, against
the networks that load them; a checkpoint that does not fit is refused in one line naming the keys.

SuperPoint: MagicLeap's SuperPointPretrainedNetwork `superpoint_v1.pth`. NetVLAD: the Pitts30k VGG16 checkpoints
(pytorch-NetVlad: `encoder.<i>` = VGG16 features up to conv5_3, `pool.conv` / `pool.centroids` for 64 clusters,
`WPCA.0` a 1x1 conv to 4096). LightGlue: cvg's `superpoint_lightglue.pth` (9 layers, `self_attn.<i>` /
`cross_attn.<i>` naming, 256-D). The shapes are built on torch's meta device: nothing is allocated.
"""

from __future__ import annotations

import pytest
import torch

from spotter.errors import InputError
from spotter.vision.features import get_extractor
from spotter.vision.globaldesc import get_global
from spotter.vision.globaldesc.netvlad import netvlad_net
from spotter.vision.matching import get_matcher

SUPERPOINT_V1 = {
    "conv1a": (64, 1),
    "conv1b": (64, 64),
    "conv2a": (64, 64),
    "conv2b": (64, 64),
    "conv3a": (128, 64),
    "conv3b": (128, 128),
    "conv4a": (128, 128),
    "conv4b": (128, 128),
    "convPa": (256, 128),
    "convPb": (65, 256),
    "convDa": (256, 128),
    "convDb": (256, 256),
}
# VGG16 conv layers as indices of torchvision's `features` (ReLUs and pools between them), up to conv5_3
VGG16_CONVS = {0: (64, 3), 2: (64, 64), 5: (128, 64), 7: (128, 128), 10: (256, 128), 12: (256, 256), 14: (256, 256)}
VGG16_CONVS |= {17: (512, 256), 19: (512, 512), 21: (512, 512), 24: (512, 512), 26: (512, 512), 28: (512, 512)}


def superpoint_v1_shapes() -> dict[str, tuple[int, ...]]:
    out = {}
    for name, (cout, cin) in SUPERPOINT_V1.items():
        k = 1 if name in ("convPb", "convDb") else 3
        out[f"{name}.weight"], out[f"{name}.bias"] = (cout, cin, k, k), (cout,)
    return out


def netvlad_pitts30k_shapes(clusters: int = 64, pca_dim: int = 4096) -> dict[str, tuple[int, ...]]:
    out = {}
    for i, (cout, cin) in VGG16_CONVS.items():
        out[f"encoder.{i}.weight"], out[f"encoder.{i}.bias"] = (cout, cin, 3, 3), (cout,)
    out["pool.conv.weight"], out["pool.centroids"] = (clusters, 512, 1, 1), (clusters, 512)
    out["WPCA.0.weight"], out["WPCA.0.bias"] = (pca_dim, clusters * 512, 1, 1), (pca_dim,)
    return out


def lightglue_superpoint_shapes(layers: int = 9, d: int = 256) -> dict[str, tuple[int, ...]]:
    out: dict[str, tuple[int, ...]] = {"posenc.Wr.weight": (d // 8, 2)}
    for i in range(layers):
        s, c = f"self_attn.{i}.", f"cross_attn.{i}."
        out |= {s + "Wqkv.weight": (3 * d, d), s + "Wqkv.bias": (3 * d,), s + "out_proj.weight": (d, d)}
        out |= {c + "to_qk.weight": (d, d), c + "to_v.weight": (d, d), c + "to_out.weight": (d, d)}
        for p in (s, c):
            out |= {p + "ffn.0.weight": (2 * d, 2 * d), p + "ffn.1.weight": (2 * d,), p + "ffn.3.weight": (d, 2 * d)}
        out |= {f"log_assignment.{i}.matchability.weight": (1, d), f"log_assignment.{i}.final_proj.weight": (d, d)}
        if i < layers - 1:
            out[f"token_confidence.{i}.token.0.weight"] = (1, d)
    return out


def _shapes(state) -> dict[str, tuple[int, ...]]:
    return {k: tuple(v.shape) for k, v in state.items()}


def test_superpoint_v1_layout_loads(tmp_path):
    from spotter.vision.features.superpoint import superpoint_net

    assert _shapes(superpoint_net().state_dict()) == superpoint_v1_shapes()
    path = tmp_path / "superpoint_v1.pth"
    torch.save({k: torch.randn(s) * 0.05 for k, s in superpoint_v1_shapes().items()}, path)
    assert get_extractor("superpoint", weights_path=str(path)).dim == 256


def test_netvlad_pitts30k_layout_loads(tmp_path):
    with torch.device("meta"):
        assert _shapes(netvlad_net(64, 4096).state_dict()) == netvlad_pitts30k_shapes()
    small = netvlad_pitts30k_shapes(clusters=4, pca_dim=16)
    path = tmp_path / "pitts30k_small.pth.tar"
    torch.save({"state_dict": {k: torch.randn(s) * 0.01 for k, s in small.items()}}, path)
    assert get_global("netvlad", weights_path=str(path)).dim == 16


def test_lightglue_superpoint_layout_loads(tmp_path):
    from kornia.feature import LightGlue

    preset = {k: v for k, v in LightGlue.features["superpoint"].items() if k != "weights"}
    with torch.device("meta"):
        own = _shapes(LightGlue(features=None, **preset).state_dict())
    published = lightglue_superpoint_shapes()
    renamed = {}
    for name, shape in published.items():
        part, i, rest = name.split(".", 2) if name.split(".")[0] in ("self_attn", "cross_attn") else (None, 0, name)
        renamed[f"transformers.{i}.{part}.{rest}" if part else name] = shape
    assert {k: own[k] for k in renamed} == renamed
    path = tmp_path / "superpoint_lightglue.pth"
    full = {k: torch.randn(s) * 0.02 for k, s in published.items()}
    # biases and norms of the layers above, which the table leaves out, with their kornia shapes
    for k, s in own.items():
        parts = k.split(".")
        name = ".".join([parts[2], parts[1], *parts[3:]]) if parts[0] == "transformers" else k
        if name not in full and k != "confidence_thresholds":
            full[name] = torch.randn(s) * 0.02
    torch.save(full, path)
    assert get_matcher("lightglue", "superpoint", weights_path=str(path)).features == "superpoint"


def test_a_checkpoint_that_does_not_fit_names_its_keys(tmp_path):
    state = {k: torch.zeros(s) for k, s in superpoint_v1_shapes().items()}
    state["conv1a.weight"] = torch.zeros(64, 3, 3, 3)  # an RGB first layer
    del state["convDb.bias"]
    state["extra.weight"] = torch.zeros(1)
    path = tmp_path / "other.pth"
    torch.save(state, path)
    with pytest.raises(
        InputError,
        match=r"^.*other.pth is not a SuperPoint state dict: missing convDb.bias; unexpected extra.weight; "
        r"conv1a.weight is \(64, 3, 3, 3\), expected \(64, 1, 3, 3\)$",
    ):
        get_extractor("superpoint", weights_path=str(path))
    small = netvlad_pitts30k_shapes(clusters=4, pca_dim=16)
    del small["encoder.28.bias"]
    bad = tmp_path / "netvlad.pth"
    torch.save({k: torch.zeros(s) for k, s in small.items()}, bad)
    with pytest.raises(InputError, match=r"^.*netvlad.pth does not fit NetVLAD-VGG16: missing encoder.28.bias$"):
        get_global("netvlad", weights_path=str(bad))
