"""Trajectory files written by `spotter localize`: the DESIGN.md CSV (contract columns first), GeoJSON, TUM.

Extra CSV columns after the contract ones carry what evaluation and debugging need: candidates tried, the GPS
fix, and milliseconds per stage (FPS is computed from `ms_total`; empty for a frame that was not timed).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

from spotter.geo import Projector
from spotter.localize.engine import STAGES, FrameResult

CONTRACT_COLUMNS = (
    "frame",
    "t",
    "lat",
    "lon",
    "easting",
    "northing",
    "epsg",
    "heading_deg",
    "status",
    "inliers",
    "sigma_r_m",
    "pnp_easting",
    "pnp_northing",
)
EXTRA_COLUMNS = ("candidates", "gps_lat", "gps_lon", *(f"ms_{s}" for s in STAGES), "ms_total")


def _fmt(v: float | None, digits: int) -> str:
    return "" if v is None else f"{v:.{digits}f}"


def write_csv(path: Path, results: list[FrameResult], epsg: int) -> None:
    """One row per frame; empty cells where a value does not exist (no estimate, no PnP)."""
    proj = Projector(epsg)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow([*CONTRACT_COLUMNS, *EXTRA_COLUMNS])
        for r in results:
            lat = lon = glat = glon = None
            if r.easting is not None:
                lat, lon = (float(v) for v in proj.to_latlon(r.easting, r.northing))
            if r.gps_easting is not None:
                glat, glon = (float(v) for v in proj.to_latlon(r.gps_easting, r.gps_northing))
            w.writerow(
                [
                    r.frame,
                    f"{r.t:.6f}",
                    _fmt(lat, 8),
                    _fmt(lon, 8),
                    _fmt(r.easting, 3),
                    _fmt(r.northing, 3),
                    epsg,
                    _fmt(r.heading_deg, 2),
                    r.status,
                    r.inliers,
                    _fmt(r.sigma_r_m, 3),
                    _fmt(r.pnp_easting, 3),
                    _fmt(r.pnp_northing, 3),
                    r.candidates,
                    _fmt(glat, 8),
                    _fmt(glon, 8),
                    *(f"{r.ms.get(s, 0.0):.2f}" if r.ms else "" for s in STAGES),
                    f"{r.ms_total:.2f}" if r.ms else "",
                ]
            )


def write_geojson(path: Path, results: list[FrameResult], epsg: int) -> None:
    """The estimated track as a LineString plus one Point per frame with its status (WGS84)."""
    proj = Projector(epsg)
    pts = []
    for r in results:
        if r.easting is None:
            continue
        lat, lon = (float(v) for v in proj.to_latlon(r.easting, r.northing))
        props = {"frame": r.frame, "t": r.t, "status": r.status, "inliers": r.inliers, "heading_deg": r.heading_deg}
        pts.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": [lon, lat]}, "properties": props})
    feats = []
    if len(pts) >= 2:
        line = [p["geometry"]["coordinates"] for p in pts]
        feats.append({"type": "Feature", "geometry": {"type": "LineString", "coordinates": line}, "properties": {}})
    doc = {"type": "FeatureCollection", "features": feats + pts}
    path.write_text(json.dumps(doc))


def heading_quaternion(heading_deg: float) -> tuple[float, float, float, float]:
    """(qx, qy, qz, qw) of a yaw about the up axis: ENU yaw = 90° − compass heading."""
    yaw = math.radians(90.0 - heading_deg)
    return 0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)


def write_tum(path: Path, results: list[FrameResult]) -> None:
    """`timestamp tx ty tz qx qy qz qw` per frame with an estimate (UTM metres), readable by evo."""
    lines = []
    for r in results:
        if r.easting is None:
            continue
        q = heading_quaternion(r.heading_deg if r.heading_deg is not None else 0.0)
        lines.append(f"{r.t:.6f} {r.easting:.4f} {r.northing:.4f} 0.0000 " + " ".join(f"{v:.8f}" for v in q))
    path.write_text("\n".join(lines) + ("\n" if lines else ""))


def write_all(csv_path: Path, results: list[FrameResult], epsg: int) -> dict[str, Path]:
    """CSV at csv_path, GeoJSON and TUM beside it (same stem)."""
    csv_path.parent.mkdir(parents=True, exist_ok=True)
    paths = {"csv": csv_path, "geojson": csv_path.with_suffix(".geojson"), "tum": csv_path.with_suffix(".tum")}
    write_csv(paths["csv"], results, epsg)
    write_geojson(paths["geojson"], results, epsg)
    write_tum(paths["tum"], results)
    return paths
