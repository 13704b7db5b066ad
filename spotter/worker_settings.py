"""Per-process settings of a build worker: the C allocator keeps freed memory, OpenCV gets the worker's share of the
cores. Each is set once per process, at the start of the worker's first tile."""

from __future__ import annotations

import ctypes
import ctypes.util
from functools import lru_cache

# glibc's mallopt parameters (malloc.h) and the values a build worker runs with
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
KEEP_FREED_BYTES = 256 * 2**20
MMAP_THRESHOLD_BYTES = 32 * 2**20


@lru_cache(maxsize=1)
def keep_freed_memory() -> bool:
    """Have glibc's malloc keep freed memory for reuse (trim above 256 MB, mmap only above 32 MB), once per process;
    False where the C library has no mallopt or refuses.

    A tile's stages allocate and free full-frame arrays by the dozen per crop (render buffers, shading, masks,
    heatmaps: 1-3 MB each). By default glibc hands such blocks back to the kernel on free, and every new one is
    mapped afresh and page-faulted in, which on the build machines cost more than the arithmetic: the renderer's
    shading took 21.8 against 9.9 ms per crop with the memory kept. A worker's resident size may stay up to
    256 MB above what it uses.
    """
    try:
        mallopt = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(M_TRIM_THRESHOLD, KEEP_FREED_BYTES)) & bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES))


def opencv_threads() -> int:
    """Give OpenCV the worker's share of the cores, the threads torch runs on (one each with 2 workers on 2 cores),
    and return it.

    OpenCV's default pool has a thread per core in every worker, so the renderer's warps, resizes and masked copies
    (small images, many calls) paid for waking and joining threads that only compete with the other worker: 16
    Eixample crops took 50.9 against 63.2 CPU ms each to render on one thread than on two (medians of 10
    alternating rounds in one process), pixel for pixel the same.
    """
    import cv2

    from spotter.vision.features.runtime import torch_threads

    cv2.setNumThreads(torch_threads())
    return cv2.getNumThreads()
