"""A PNG of the estimated trajectory, the GPS track and the ground truth, over building footprints when known."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from spotter.eval.metrics import FrameErrors
from spotter.eval.trajectory import PredictedPose
from spotter.geo import Projector


def plot_trajectories(
    path: Path, pred: list[PredictedPose], errors: FrameErrors, footprints: list | None = None
) -> None:
    """Draw estimate, GPS and ground truth (UTM metres); footprints are shapely polygons in the same zone."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 8), dpi=110)
    gt = errors.gt_xy
    pad = 40.0
    x0, y0 = gt.min(axis=0) - pad
    x1, y1 = gt.max(axis=0) + pad
    for poly in footprints or []:
        bx0, by0, bx1, by1 = poly.bounds
        if bx1 < x0 or bx0 > x1 or by1 < y0 or by0 > y1:
            continue
        xs, ys = poly.exterior.xy
        ax.fill(xs, ys, color="#d9d9d9", edgecolor="#9e9e9e", linewidth=0.5, zorder=1)
    gps = [(p.gps_lat, p.gps_lon) for p in pred if p.gps_lat is not None]
    if gps:
        lat, lon = np.array(gps).T
        e, n = Projector(pred[0].epsg).to_utm(lat, lon)
        ax.plot(e, n, ".", color="#ff9800", markersize=3, label="GPS", zorder=2)
    ax.plot(gt[:, 0], gt[:, 1], "-", color="#2e7d32", linewidth=2, label="ground truth", zorder=3)
    est = errors.est_xy
    ax.plot(est[:, 0], est[:, 1], "-", color="#1565c0", linewidth=1.2, label="estimate", zorder=4)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("easting (m)")
    ax.set_ylabel("northing (m)")
    ax.legend(loc="best")
    ape = errors.ape[~np.isnan(errors.ape)]
    if len(ape):
        ax.set_title(f"mean APE {ape.mean():.2f} m over {len(ape)} frames")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
