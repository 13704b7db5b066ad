"""SuperPoint (DeTone et al. 2018) with user-supplied weights: 256-D descriptors, the paper's local feature.

kornia ships no SuperPoint network and no weights can be had offline, so the standard architecture (MagicLeap's
SuperPointNet: shared VGG-style encoder, 65-channel detector head, 256-D descriptor head) is written here in torch
with the original parameter names, so the released `superpoint_v1.pth` state dict loads as is. With runtime "onnx"
the network runs in onnxruntime (spotter.vision.features.onnxnet); NMS and descriptor sampling stay in torch.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from spotter.errors import InputError
from spotter.fileio import sha256_file
from spotter.vision.features.base import Features
from spotter.vision.features.runtime import cached_model, load_state_dict
from spotter.vision.features.selection import check_inputs, select

CELL = 8


def superpoint_net() -> Any:
    """A randomly initialised SuperPointNet module (torch), parameter names as in the original release."""
    import torch
    from torch import nn

    class SuperPointNet(nn.Module):
        """Encoder to 1/8 resolution, then keypoint logits [B,65,H/8,W/8] and raw descriptors [B,256,H/8,W/8]."""

        def __init__(self) -> None:
            super().__init__()
            c1, c2, c3, c4, c5, d1 = 64, 64, 128, 128, 256, 256
            self.relu = nn.ReLU(inplace=True)
            self.pool = nn.MaxPool2d(kernel_size=2, stride=2)
            self.conv1a = nn.Conv2d(1, c1, 3, padding=1)
            self.conv1b = nn.Conv2d(c1, c1, 3, padding=1)
            self.conv2a = nn.Conv2d(c1, c2, 3, padding=1)
            self.conv2b = nn.Conv2d(c2, c2, 3, padding=1)
            self.conv3a = nn.Conv2d(c2, c3, 3, padding=1)
            self.conv3b = nn.Conv2d(c3, c3, 3, padding=1)
            self.conv4a = nn.Conv2d(c3, c4, 3, padding=1)
            self.conv4b = nn.Conv2d(c4, c4, 3, padding=1)
            self.convPa = nn.Conv2d(c4, c5, 3, padding=1)
            self.convPb = nn.Conv2d(c5, 65, 1)
            self.convDa = nn.Conv2d(c4, c5, 3, padding=1)
            self.convDb = nn.Conv2d(c5, d1, 1)

        def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            """Grayscale [B,1,H,W] in [0,1] (H, W multiples of 8) -> (keypoint logits, raw descriptors)."""
            for a, b in ((self.conv1a, self.conv1b), (self.conv2a, self.conv2b), (self.conv3a, self.conv3b)):
                x = self.pool(self.relu(b(self.relu(a(x)))))
            x = self.relu(self.conv4b(self.relu(self.conv4a(x))))
            logits = self.convPb(self.relu(self.convPa(x)))
            desc = self.convDb(self.relu(self.convDa(x)))
            return logits, desc

    return SuperPointNet()


def _build(weights: Path, runtime: str) -> Any:
    from spotter.vision.checkpoints import state_dict_mismatch

    net = superpoint_net()
    state = load_state_dict(weights)
    problem = state_dict_mismatch(net, state)
    if problem:
        raise InputError(f"{weights} is not a SuperPoint state dict: {problem}")
    net.load_state_dict(state)
    if runtime == "onnx":
        from spotter.vision.features.onnxnet import OnnxNet

        return OnnxNet(net.eval(), f"superpoint-{sha256_file(weights)[:16]}", ("logits", "descriptors")).eval()
    return net.eval()


class SuperPointExtractor:
    """SuperPoint keypoints: heatmap (masked before NMS), strict-max NMS, border removal, bilinear descriptors."""

    name = "superpoint"
    dim = 256

    def __init__(
        self,
        weights_path: str | Path | None = None,
        nms_radius: int = 4,
        detection_threshold: float = 0.005,
        remove_borders: int = 4,
        runtime: str = "torch",
    ) -> None:
        from spotter.vision.features.onnxnet import resolve_runtime

        if not weights_path:
            raise InputError("superpoint needs user-supplied weights: pass weights_path (features.weights_path)")
        path = Path(weights_path)
        if not path.is_file():
            raise InputError(f"SuperPoint weights file not found: {path}")
        self.nms_radius = int(nms_radius)
        self.detection_threshold = float(detection_threshold)
        self.remove_borders = int(remove_borders)
        self.runtime = resolve_runtime(runtime)
        key = ("superpoint", str(path.resolve()), path.stat().st_mtime_ns, self.runtime)
        self._net = cached_model(key, lambda: _build(path, self.runtime))

    def extract(self, image: np.ndarray, max_keypoints: int, mask: np.ndarray | None = None) -> Features:
        """SuperPoint features of an RGB uint8 image, at most `max_keypoints`, only inside `mask` when given."""
        import cv2
        import torch
        import torch.nn.functional as F
        from kornia.geometry.subpix import nms2d

        check_inputs(image, max_keypoints, mask)
        h, w = image.shape[:2]
        gray = torch.from_numpy(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)).float().div_(255.0)[None, None]
        # the 65-channel head tiles the image in 8x8 cells: pad bottom/right to whole cells, crop the heatmap back
        gray = F.pad(gray, (0, (-w) % CELL, 0, (-h) % CELL), mode="replicate")
        with torch.inference_mode():
            logits, desc = self._net(gray)
            prob = F.softmax(logits, dim=1)[:, :-1]
            hc, wc = prob.shape[-2:]
            heat = prob.permute(0, 2, 3, 1).reshape(1, hc, wc, CELL, CELL).permute(0, 1, 3, 2, 4)
            heat = heat.reshape(1, 1, hc * CELL, wc * CELL)[..., :h, :w].clone()
            b = self.remove_borders
            if b > 0:
                heat[..., :b, :] = heat[..., -b:, :] = heat[..., :, :b] = heat[..., :, -b:] = 0.0
            if mask is not None:
                heat = heat * torch.from_numpy(mask.astype(np.float32))[None, None]
            size = 2 * self.nms_radius + 1
            peaks = nms2d(heat, (size, size), mask_only=True) & (heat > self.detection_threshold)
            rows, cols = torch.nonzero(peaks[0, 0], as_tuple=True)
            scores = heat[0, 0, rows, cols]
            kp = torch.stack([cols, rows], dim=-1).float()
            desc_kp = _sample_descriptors(kp, F.normalize(desc, dim=1), CELL)
        return select(kp.numpy(), desc_kp.numpy(), scores.numpy(), self.dim, max_keypoints, mask)


def _sample_descriptors(kp: Any, desc: Any, s: int) -> Any:
    """Bilinear read of the 1/s descriptor map at pixel keypoints [N,2], L2-normalised (SuperPoint's convention)."""
    import torch
    import torch.nn.functional as F

    _, c, hc, wc = desc.shape
    if len(kp) == 0:
        return torch.zeros(0, c)
    grid = kp - s / 2 + 0.5
    grid = grid / torch.tensor([wc * s - s / 2 - 0.5, hc * s - s / 2 - 0.5])
    grid = (grid * 2 - 1).view(1, 1, -1, 2)
    out = F.grid_sample(desc, grid, mode="bilinear", align_corners=True)[0, :, 0].t()
    return F.normalize(out, dim=1)
