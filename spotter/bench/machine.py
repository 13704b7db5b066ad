"""The machine a benchmark ran on: CPU model, cores, RAM, torch threads, load (numbers mean little without it)."""

from __future__ import annotations

import os
import platform
from pathlib import Path
from typing import Any


def _proc_field(path: str, name: str) -> str | None:
    """The value of the first `name: value` line of a /proc file (None where /proc is not there)."""
    try:
        for line in Path(path).read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == name:
                return value.strip()
    except OSError:
        return None
    return None


def machine_info() -> dict[str, Any]:
    """CPU model, logical cores, RAM in GiB, torch intra-op threads, OS, Python and the 1-minute load average."""
    import torch

    mem_kb = _proc_field("/proc/meminfo", "MemTotal")
    return {
        "cpu": _proc_field("/proc/cpuinfo", "model name") or platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "ram_gib": round(int(mem_kb.split()[0]) / 2**20, 1) if mem_kb else None,
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "os": f"{platform.system()} {platform.release()}",
        "load_avg_1m": round(os.getloadavg()[0], 2),
    }


def write_raw_report(path: Path, command: str, payload: dict[str, Any]) -> None:
    """A benchmark script's raw output: the command that made it, when, on what machine, and its numbers."""
    from datetime import UTC, datetime

    from spotter.fileio import atomic_write_json

    path.parent.mkdir(parents=True, exist_ok=True)
    report = {"command": command, "date": datetime.now(UTC).isoformat(timespec="seconds"), "machine": machine_info()}
    atomic_write_json(path, {**report, **payload}, indent=1)
    print(f"wrote {path}")


REFERENCE = "eager-PyTorch XFeat (kornia), 1024 keypoints, 2 threads, one 640x360 frame"


def reference_ms(rounds: int = 10) -> float | None:
    """Median ms of the reference extraction on this machine now (issue 19's yardstick); None without XFeat.

    Absolute speed varies about 2x between machines, so the localizer's speed is reported as a ratio to this.
    """
    import time

    import numpy as np
    import torch

    from spotter.errors import NotBuiltError
    from spotter.vision.features.xfeat import XFeatExtractor

    try:
        extractor = XFeatExtractor(runtime="torch")
    except NotBuiltError:
        return None
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (360, 640, 3), dtype=np.uint8)
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        times = []
        for k in range(rounds + 2):  # two warm-up rounds
            tic = time.perf_counter()
            extractor.extract(image, 1024)
            if k >= 2:
                times.append((time.perf_counter() - tic) * 1000.0)
    finally:
        torch.set_num_threads(threads)
    return float(np.median(times))
