"""A build worker keeps freed memory for reuse (full-frame temporaries stop costing page faults) and gives OpenCV its
share of the cores."""

from __future__ import annotations

import subprocess
import sys
import textwrap

# In a fresh interpreter (the allocator's settings are per process): page faults of 10 rounds of eight 4 MB arrays
# made, touched and freed, before and after keep_freed_memory().
SCRIPT = textwrap.dedent(
    """
    import resource
    import numpy as np
    from spotter.worker_settings import keep_freed_memory

    def faults():
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        for _ in range(10):
            arrays = [np.ones(2**19) for _ in range(8)]
            del arrays
        return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before

    faults()
    plain = faults()
    applied = keep_freed_memory()
    faults()
    print(applied, plain, faults(), keep_freed_memory())
    """
)


def test_keep_freed_memory_stops_the_page_faults_of_reallocated_blocks():
    out = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, check=True).stdout.split()
    applied, plain, kept, again = out[0] == "True", int(out[1]), int(out[2]), out[3] == "True"
    assert applied and again  # glibc takes both settings; a second call is the cached first
    # by default the 32 MB freed at the heap's top goes back to the kernel and is faulted in again: of the 10 rounds'
    # 8 x 1024 pages, half were here (some blocks come from memory still held); kept, none
    assert plain > 10 * 8 * 1024 / 4
    assert kept < 100


def test_opencv_gets_the_workers_share_of_the_cores(monkeypatch):
    import cv2

    from spotter.worker_settings import opencv_threads

    before = cv2.getNumThreads()
    try:
        for share in (1, 3):
            monkeypatch.setenv("SPOTTER_TORCH_THREADS", str(share))
            assert opencv_threads() == share == cv2.getNumThreads()
    finally:
        cv2.setNumThreads(before)
