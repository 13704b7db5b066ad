"""PNG plots of a suite run: trajectories per sequence, mean APE vs GPS σ, and the APE CDF per method."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from spotter.bench.runner import NATIVE, BenchState
from spotter.bench.scoring import pooled_apes
from spotter.eval.metrics import frame_errors
from spotter.eval.trajectory import read_trajectory
from spotter.localize.sequence import read_ground_truth
from spotter.mapdata import MapData

POINT_METHODS = {"AnyLocGPS", "AnyLoc"}  # per-frame retrieval, no track: drawn as points, not joined


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_sequence(path: Path, runs: dict[str, Path], gt_csv: Path, footprints: list, title: str) -> None:
    """Ground truth, the GPS fixes and every method's estimate of one sequence over the city's footprints."""
    plt = _pyplot()
    truth = read_ground_truth(gt_csv)
    fig, ax = plt.subplots(figsize=(8, 8), dpi=100)
    gt_xy = None
    for k, (name, csv) in enumerate(runs.items()):
        rows = read_trajectory(csv)
        fe = frame_errors(rows, truth)
        gt_xy = fe.gt_xy
        style = "." if name in POINT_METHODS else ".-"
        ax.plot(fe.est_xy[:, 0], fe.est_xy[:, 1], style, markersize=3, linewidth=0.8, label=name, color=f"C{k}")
    if gt_xy is None:
        plt.close(fig)
        return
    ax.plot(gt_xy[:, 0], gt_xy[:, 1], "-", color="black", linewidth=2, label="ground truth")
    pad = 40.0
    (x0, y0), (x1, y1) = gt_xy.min(axis=0) - pad, gt_xy.max(axis=0) + pad
    for poly in footprints:
        bx0, by0, bx1, by1 = poly.bounds
        if bx1 >= x0 and bx0 <= x1 and by1 >= y0 and by0 <= y1:
            xs, ys = poly.exterior.xy
            ax.fill(xs, ys, color="#e0e0e0", edgecolor="#a0a0a0", linewidth=0.5, zorder=0)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("easting (m)")
    ax.set_ylabel("northing (m)")
    ax.set_title(title)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_ape_vs_sigma(path: Path, ablation: dict[str, dict[str, dict[str, Any]]]) -> None:
    """Mean APE (m) against the GPS noise σ, one line per GPS-dependent method."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    sigmas = sorted(ablation, key=float)
    methods = sorted({name for per in ablation.values() for name in per})
    for name in methods:
        pts = [(float(s), ablation[s][name]["ape_mean"]) for s in sigmas if name in ablation[s]]
        pts = [(s, a) for s, a in pts if a is not None]
        if pts:
            xs, ys = zip(*pts, strict=True)
            ax.plot(xs, ys, "o-", label=name)
    ax.set_xlabel("GPS noise σ (m) added to the recorded GPS")
    ax.set_ylabel("mean APE (m)")
    _finish(plt, fig, ax, path)


def _finish(plt, fig, ax, path: Path) -> None:
    """Grid, legend, layout, save and close: the common ending of the line plots."""
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:  # an ablation with no σ levels draws no lines
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_ape_cdf(path: Path, apes: dict[str, np.ndarray], frames: dict[str, int]) -> None:
    """Fraction of all frames with APE <= x, per method (frames with no estimate never count)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    for name, ape in apes.items():
        if len(ape) == 0 or frames[name] == 0:
            continue
        x = np.sort(ape)
        ax.step(x, np.arange(1, len(x) + 1) / frames[name], where="post", label=name)
    for th in (3, 5, 10):
        ax.axvline(th, color="grey", linewidth=0.6, linestyle=":")
    ax.set_xlim(0, 50)
    ax.set_ylim(0, 1)
    ax.set_xlabel("APE (m)")
    ax.set_ylabel("fraction of frames")
    _finish(plt, fig, ax, path)


def write_plots(state: BenchState, data: dict[str, Any]) -> list[Path]:
    """All PNGs under OUT/plots/: one trajectory plot per sequence, the APE-vs-σ and the APE-CDF plot."""
    folder = state.out / "plots"
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    maps: dict[str, list] = {}
    for run in (r for r in state.sequences if r.variant == NATIVE):
        city = state.suite["sequences"][run.set_name]["city"]
        if city not in maps:
            maps[city] = [b.footprint for b in MapData.load(state.cities[city]).buildings]
        runs = {}
        for name in state.methods:
            for csv, gt in state.runs.get((name, NATIVE), []):
                if gt == run.folder / "gt.csv":
                    runs[name] = csv
        path = folder / f"trajectory-{run.set_name}-{run.seq_id}.png"
        plot_sequence(path, runs, run.folder / "gt.csv", maps[city], f"{run.set_name}/{run.seq_id}")
        written.append(path)
    path = folder / "ape-vs-sigma.png"
    plot_ape_vs_sigma(path, data["gps_ablation"])
    written.append(path)
    native = {name: state.runs[(name, NATIVE)] for name in state.methods if (name, NATIVE) in state.runs}
    path = folder / "ape-cdf.png"
    plot_ape_cdf(
        path, {n: pooled_apes(r) for n, r in native.items()}, {n: data["methods"][n]["frames"] for n in native}
    )
    written.append(path)
    return written
