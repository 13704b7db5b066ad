"""A feature network run by onnxruntime in place of eager PyTorch: same outputs (within 1e-4), faster on CPUs.

The network is exported with torch.onnx once per input shape (its Unfold layers do not export with dynamic
sizes) and cached on disk under a name that carries the weights' hash, so a process pays the ~1 s export once
per camera size and machine. The wrapper is a `torch.nn.Module` that keeps the eager network as a child, so
callers that read its parameters (kornia's XFeat reads their dtype) or fall back to it keep working.
"""

from __future__ import annotations

import importlib.util
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from spotter.errors import InputError, NotBuiltError
from spotter.fileio import atomic_path, file_lock, user_cache_dir
from spotter.vision.features.runtime import torch_threads

RUNTIMES = ("auto", "onnx", "torch")


def onnx_available() -> bool:
    """Whether onnxruntime and the exporter's `onnx` package are installed."""
    return all(importlib.util.find_spec(m) is not None for m in ("onnxruntime", "onnx"))


def resolve_runtime(runtime: str) -> str:
    """'onnx' or 'torch' for a configured runtime: 'auto' takes onnx where it is installed."""
    if runtime not in RUNTIMES:
        raise InputError(f"feature runtime must be one of {', '.join(RUNTIMES)}, got '{runtime}'")
    if runtime == "auto":
        return "onnx" if onnx_available() else "torch"
    if runtime == "onnx" and not onnx_available():
        raise NotBuiltError("feature runtime 'onnx' needs onnxruntime and onnx: pip install onnxruntime onnx")
    return runtime


def build_runtime() -> str:
    """The runtime a database build asks for: 'auto' (onnxruntime for the backends that have it) on one thread,
    where it ran faster than eager PyTorch, 'torch' on more, where it did not (docs/bench/feature-runtime.json)."""
    return "auto" if torch_threads() == 1 else "torch"


def onnx_cache_dir() -> Path:
    """Where exported networks are kept: $SPOTTER_CACHE_DIR/onnx, else the user's cache folder."""
    return user_cache_dir() / "onnx"


def _session(path: Path) -> Any:
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = torch_threads()
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.log_severity_level = 3  # warnings about unused initialisers are noise to a user
    # idle pool threads sleep instead of spinning, for the reason OMP_WAIT_POLICY is passive (spotter/__init__.py)
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


class OnnxNet(torch.nn.Module):
    """Calls an exported copy of `net` (one per input shape) and returns torch tensors, as `net` does."""

    def __init__(self, net: torch.nn.Module, name: str, output_names: tuple[str, ...]) -> None:
        super().__init__()
        self.net = net
        self.name, self.output_names = name, output_names
        self._sessions: dict[tuple[int, ...], Any] = {}

    def _session_for(self, shape: tuple[int, ...]) -> Any:
        if shape not in self._sessions:
            path = onnx_cache_dir() / f"{self.name}-{'x'.join(map(str, shape))}.onnx"
            path.parent.mkdir(parents=True, exist_ok=True)
            with file_lock(path.with_suffix(".lock")):  # two processes export one shape once
                if not path.is_file():
                    self._export(shape, path)
            self._sessions[shape] = _session(path)
        return self._sessions[shape]

    def _export(self, shape: tuple[int, ...], path: Path) -> None:
        with atomic_path(path) as tmp, torch.inference_mode(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the tracer's warnings are about Python control flow it freezes
            torch.onnx.export(
                self.net,
                (torch.zeros(shape),),
                str(tmp),
                opset_version=17,
                dynamo=False,
                input_names=["image"],
                output_names=list(self.output_names),
            )

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        image = np.ascontiguousarray(x.detach().float().numpy())
        outputs = self._session_for(tuple(x.shape)).run(None, {"image": image})
        return tuple(torch.from_numpy(o) for o in outputs)
