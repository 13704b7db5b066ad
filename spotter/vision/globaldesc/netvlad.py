"""NetVLAD (Arandjelovic et al. 2016) with user-supplied weights: VGG16 conv5_3 + NetVLAD layer (+ optional WPCA).

No NetVLAD weights exist offline, and torchvision does not import beside this torch, so the network is written
here in torch, with the parameter names of the widely used Pitts30k checkpoints (`encoder.*`, `pool.conv`,
`pool.centroids`, `WPCA.0`), so those state dicts load as is. Cluster count and PCA size come from the file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from spotter.errors import InputError
from spotter.fileio import sha256_file
from spotter.vision.features.base import Features
from spotter.vision.features.runtime import cached_model, image_tensor, load_state_dict

# VGG16 "D" configuration up to conv5_3 (numbers are conv widths, "M" a 2x2 max-pool)
VGG16_CONV5 = (64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def netvlad_net(clusters: int = 64, pca_dim: int | None = None) -> Any:
    """A randomly initialised NetVLAD network (torch module): image [B,3,H,W] in [0,1] -> [B, dim], unit norm."""
    import torch
    import torch.nn.functional as F
    from torch import nn

    layers: list[nn.Module] = []
    channels = 3
    for spec in VGG16_CONV5:
        if spec == "M":
            layers.append(nn.MaxPool2d(2, 2))
        else:
            layers += [nn.Conv2d(channels, int(spec), 3, padding=1), nn.ReLU(inplace=True)]
            channels = int(spec)
    layers.pop()  # NetVLAD reads conv5_3 before its ReLU, as in the paper

    class NetVladPool(nn.Module):
        """Soft-assignment VLAD over a [B,D,H,W] map: 1x1 conv logits, residuals to learned centroids, norms."""

        def __init__(self, k: int, dim: int) -> None:
            super().__init__()
            self.conv = nn.Conv2d(dim, k, kernel_size=1, bias=False)
            self.centroids = nn.Parameter(torch.rand(k, dim))

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            """[B,D,H,W] features -> [B,K*D] intra- and L2-normalised VLAD."""
            b, d = x.shape[:2]
            x = F.normalize(x, dim=1)
            soft = F.softmax(self.conv(x).view(b, -1, x.shape[2] * x.shape[3]), dim=1)  # [B,K,HW]
            flat = x.view(b, d, -1)  # [B,D,HW]
            vlad = soft @ flat.transpose(1, 2) - soft.sum(-1, keepdim=True) * self.centroids[None]  # [B,K,D]
            vlad = F.normalize(vlad, dim=2)
            return F.normalize(vlad.reshape(b, -1), dim=1)

    class NetVlad(nn.Module):
        """ImageNet-normalised VGG16 conv5_3 -> NetVLAD pooling -> optional whitening PCA (1x1 conv) + L2."""

        def __init__(self) -> None:
            super().__init__()
            self.encoder = nn.Sequential(*layers)
            self.pool = NetVladPool(clusters, channels)
            if pca_dim is not None:
                self.WPCA = nn.Sequential(nn.Conv2d(clusters * channels, pca_dim, kernel_size=1))
            self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
            self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

        def forward(self, image: torch.Tensor) -> torch.Tensor:
            """RGB [B,3,H,W] in [0,1] -> [B, dim] global vectors of unit norm."""
            v = self.pool(self.encoder((image - self.mean) / self.std))
            if pca_dim is not None:
                v = F.normalize(self.WPCA(v[..., None, None]).flatten(1), dim=1)
            return v

    return NetVlad()


def _build(path: Path) -> Any:
    state = load_state_dict(path)
    state = state.get("state_dict", state)
    if "pool.centroids" not in state:
        raise InputError(f"{path} is not a NetVLAD state dict (no pool.centroids)")
    clusters = int(state["pool.centroids"].shape[0])
    pca_dim = int(state["WPCA.0.weight"].shape[0]) if "WPCA.0.weight" in state else None
    from spotter.vision.checkpoints import state_dict_mismatch

    net = netvlad_net(clusters, pca_dim)
    problem = state_dict_mismatch(net, state)
    if problem:
        raise InputError(f"{path} does not fit NetVLAD-VGG16: {problem}")
    net.load_state_dict(state)
    return net.eval()


class NetVladDescriptor:
    """NetVLAD global vector of the image (local features unused); images are shrunk to `max_side` first."""

    name = "netvlad"

    def __init__(self, weights_path: str | Path | None = None, max_side: int = 640) -> None:
        if not weights_path:
            raise InputError("netvlad needs user-supplied weights: pass weights_path (global_desc.weights_path)")
        path = Path(weights_path)
        if not path.is_file():
            raise InputError(f"NetVLAD weights file not found: {path}")
        self.max_side = int(max_side)
        self.id = sha256_file(path)[:16]
        self._net = cached_model(("netvlad", self.id), lambda: _build(path))
        wpca = getattr(self._net, "WPCA", None)
        self.dim = int(wpca[0].out_channels) if wpca is not None else int(self._net.pool.centroids.numel())

    def describe(self, image: np.ndarray, features: Features | None = None) -> np.ndarray:
        """[dim] float32, unit L2 norm, of an HxWx3 uint8 RGB image."""
        import torch
        import torch.nn.functional as F

        if not isinstance(image, np.ndarray) or image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise InputError(f"image must be an HxWx3 uint8 RGB array, got shape {getattr(image, 'shape', None)}")
        x = image_tensor(image)
        scale = self.max_side / max(image.shape[:2])
        if scale < 1.0:
            x = F.interpolate(x, scale_factor=scale, mode="bilinear", align_corners=False, antialias=True)
        with torch.inference_mode():
            return self._net(x)[0].numpy().astype(np.float32)
