"""Benchmark: query extraction (640x360, 1024 keypoints) in eager PyTorch against onnxruntime, XFeat or SuperPoint.

Times both runtimes in one run on the same frames, at 1 and 2 threads, and writes the raw output to
docs/bench/feature-runtime.json (--backend superpoint: feature-runtime-superpoint.json). SuperPoint takes the
user's weights (--weights) or, without them, a randomly initialised checkpoint in the released layout: the
network's cost does not depend on its weights' values, though the number of detections NMS handles does.
Usage: python benchmarks/bench_runtime.py [--backend xfeat|superpoint] [--weights PATH] [--rounds 30] [--out PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from spotter.bench.machine import write_raw_report
from spotter.vision.features import get_extractor
from spotter.vision.features.runtime import torch_threads

BENCH = Path(__file__).resolve().parent.parent / "docs" / "bench"
OUT = {"xfeat": BENCH / "feature-runtime.json", "superpoint": BENCH / "feature-runtime-superpoint.json"}


def frames(count: int = 4) -> list[np.ndarray]:
    """Facade-like 640x360 test frames from the benchmark scene of bench_features."""
    import cv2
    from bench_features import scene

    return [cv2.resize(scene(seed), (640, 360)) for seed in range(count)]


def time_runtime(backend: str, weights: str, runtime: str, images: list[np.ndarray], rounds: int) -> dict[str, float]:
    """Median and p90 ms per frame of one runtime, after a warm-up pass over every frame."""
    extractor = get_extractor(backend, runtime=runtime, **({"weights_path": weights} if weights else {}))
    for img in images:
        extractor.extract(img, 1024)
    times = []
    for k in range(rounds):
        img = images[k % len(images)]
        tic = time.perf_counter()
        extractor.extract(img, 1024)
        times.append((time.perf_counter() - tic) * 1000.0)
    return {"median_ms": float(np.median(times)), "p90_ms": float(np.percentile(times, 90)), "rounds": rounds}


def in_subprocess(backend: str, weights: str, runtime: str, threads: int, rounds: int) -> dict[str, float]:
    """One runtime at one thread count in a fresh process (both runtimes fix their thread pools at start)."""
    env = os.environ | {"SPOTTER_TORCH_THREADS": str(threads)}
    cmd = [sys.executable, __file__, "--worker", runtime, "--rounds", str(rounds), "--backend", backend]
    cmd += ["--weights", weights] if weights else []
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backend", choices=tuple(OUT), default="xfeat")
    ap.add_argument("--weights", default="", help="SuperPoint weights (default: a random checkpoint)")
    ap.add_argument("--rounds", type=int, default=30)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--worker", choices=("torch", "onnx"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        torch.set_num_threads(torch_threads())
        print(json.dumps(time_runtime(args.backend, args.weights, args.worker, frames(), args.rounds)))
        return
    with tempfile.TemporaryDirectory(prefix="spotter-runtime-") as tmp:
        weights = args.weights
        if args.backend == "superpoint" and not weights:
            from spotter.vision.features.superpoint import superpoint_net

            torch.manual_seed(0)
            weights = str(Path(tmp) / "superpoint_random.pth")
            torch.save(superpoint_net().state_dict(), weights)
        results: dict[str, dict[str, dict[str, float]]] = {}
        for threads in (1, 2):
            per = results.setdefault(f"{threads}_threads", {})
            for runtime in ("torch", "onnx"):
                per[runtime] = r = in_subprocess(args.backend, weights, runtime, threads, args.rounds)
                print(f"{threads} thread(s) {runtime:>5}: median {r['median_ms']:.1f} ms, p90 {r['p90_ms']:.1f} ms")
            per["speedup"] = {"median": per["torch"]["median_ms"] / per["onnx"]["median_ms"]}
    out = args.out or OUT[args.backend]
    payload = {f"{args.backend}_640x360_1024kp": results}
    if args.backend == "superpoint":
        payload["weights"] = args.weights or "random checkpoint (released layout)"
    write_raw_report(out, " ".join(["python", *sys.argv]), payload)


if __name__ == "__main__":
    main()
