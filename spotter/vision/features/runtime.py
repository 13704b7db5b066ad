"""Torch runtime shared by the learned extractors and matchers: thread count, a per-process model cache, tensors.

Models are built once per process (lazily, on first use) because loading weights costs far more than one image.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from typing import Any

import numpy as np

_MODELS: dict[tuple[Any, ...], Any] = {}
_LOCK = threading.Lock()
_THREADS_SET = False


def torch_threads() -> int:
    """Threads torch should use: SPOTTER_TORCH_THREADS if set, else the CPUs this process may run on."""
    env = os.environ.get("SPOTTER_TORCH_THREADS", "").strip()
    if env.isdigit() and int(env) > 0:
        return int(env)
    return max(1, len(os.sched_getaffinity(0)))


def configure_torch() -> None:
    """Set torch's intra-op thread count once per process (Dask workers each set their own via the env var), and
    BLAS (numpy's OpenBLAS) to one thread.

    The BLAS calls here are small products between torch calls (mutual nearest neighbours, VLAD): BLAS threads of
    their own only compete with torch's for the same cores, and on busy cores they made each product several
    times slower (1024x2048x64: 33 ms on one thread, 89 ms on two, at load 16 on 2 cores).
    """
    global _THREADS_SET
    if _THREADS_SET:
        return
    import torch
    from threadpoolctl import threadpool_limits

    torch.set_num_threads(torch_threads())
    threadpool_limits(1, user_api="blas")
    _THREADS_SET = True


def cached_model(key: tuple[Any, ...], build: Callable[[], Any]) -> Any:
    """The model for `key`, built by `build()` on first use and kept for the life of the process."""
    with _LOCK:
        if key not in _MODELS:
            configure_torch()
            _MODELS[key] = build()
        return _MODELS[key]


def image_tensor(image: np.ndarray) -> Any:
    """HxWx3 uint8 RGB -> float tensor [1,3,H,W] in [0, 1], the input range of kornia's networks."""
    import torch

    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].float().div_(255.0)


def load_state_dict(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A checkpoint's tensors on CPU, refusing pickled objects (weights_only)."""
    import torch

    return torch.load(str(path), map_location="cpu", weights_only=True)
