"""Map-to-imagery registration: the local offset between the OSM map a build received and its street-view poses.

OSM roads and buildings are traced from the same aerial imagery, so near each other they share one offset from
the truth (a regional offset plus a smooth shift field; `spotter.sim.maperror` models it that way). Street-view
panos are captured on the roads with pose errors that are zero-mean and independent between capture runs. The
signed distance of each pano from its mapped road centreline, across the road, is then one observation of that
offset along the road's normal; a robust least-squares fit over capture runs in several directions gives the
2-D shift that moves the map onto the imagery, or no shift where the evidence is too thin.
Uses only what a user has: the mapped roads and the poses the imagery reports.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import shapely
from scipy.optimize import least_squares
from shapely.geometry import LineString

from spotter.config import LiftConfig
from spotter.imagery.base import Crop
from spotter.mapdata import MapData

# Half the step (metres) along a road used to read its direction at a pano's foot point.
_TANGENT_STEP_M = 0.5
# The fit's robust loss and its scale in units of the noise σ: a run 5 m off its road (mis-snapped) pulls the fit
# a third as far as least squares would, and on simulated cities it scores as well as least squares and soft-L1.
_LOSS, _LOSS_SCALE = "cauchy", 2.0
# A run's normals must agree this well (length of their mean unit vector) to count as one straight observation.
_MIN_NORMAL_COHERENCE = 0.9


@dataclass(frozen=True)
class RegistrationParams:
    """How the offset is estimated, and the minimum evidence below which no correction is applied."""

    min_runs: int  # capture runs (road x capture date) needed at all
    min_axis_runs: float  # runs' worth of evidence needed along the weakest direction
    prior_sigma_m: float  # per-axis σ of the map's local offset (OSM: 1-4 m published): shrinks thin fits
    noise_sigma_m: float  # σ of one run's offset about n·c: street-view pose σ (and lane jitter)
    max_snap_m: float = 8.0  # a pano farther than this from every mapped road is not on a mapped road
    end_margin_m: float = 8.0  # panos this close to their road's ends (intersections) are ambiguous: skipped
    max_shift_m: float = 6.0  # a larger estimate is implausible for OSM (1-4 m published): no correction


@dataclass
class MapOffset:
    """The shift (east, north, metres) to add to the mapped geometry, and the evidence behind it.

    `applied` is False (and `shift` zero) when the evidence fell below the minimum; `reason` says which rule."""

    shift: np.ndarray
    applied: bool
    runs: int
    panos: int
    weakest_axis_runs: float
    reason: str = ""

    def to_dict(self) -> dict:
        """JSON-ready summary."""
        return {
            "shift_m": [float(v) for v in self.shift],
            "applied": self.applied,
            "runs": self.runs,
            "panos": self.panos,
            "weakest_axis_runs": float(self.weakest_axis_runs),
            "reason": self.reason,
        }


def _none(runs: int, panos: int, weakest: float, reason: str) -> MapOffset:
    return MapOffset(np.zeros(2), False, runs, panos, weakest, reason)


class RoadIndex:
    """The mapped road centrelines with a spatial index: each pano's foot point, road normal and signed offset."""

    def __init__(self, lines: Sequence[LineString]) -> None:
        self.lines = list(lines)
        self.tree = shapely.STRtree(self.lines)

    @classmethod
    def from_map(cls, map_data: MapData) -> RoadIndex:
        """Every road edge of a map as a centreline (its geometry, else the straight segment between its nodes)."""
        g = map_data.roads
        lines = []
        for u, v, d in g.edges(data=True):
            geom = d.get("geometry")
            if geom is None:
                geom = LineString([(g.nodes[u]["x"], g.nodes[u]["y"]), (g.nodes[v]["x"], g.nodes[v]["y"])])
            if geom.length > 0:
                lines.append(geom)
        return cls(lines)

    def residuals(self, xy: np.ndarray, params: RegistrationParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per point [N,2]: the index of its road (-1: not usable), the road's unit normal there and the signed
        distance of the point along it (point minus foot point)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        road = np.full(len(xy), -1)
        normal = np.zeros((len(xy), 2))
        offset = np.zeros(len(xy))
        if not self.lines or not len(xy):
            return road, normal, offset
        idx, dist = self.tree.query_nearest(shapely.points(xy), return_distance=True, all_matches=False)
        for k, (i, j) in enumerate(zip(*idx, strict=True)):
            line = self.lines[int(j)]
            s = line.project(shapely.Point(xy[i]))
            if dist[k] > params.max_snap_m or s < params.end_margin_m or s > line.length - params.end_margin_m:
                continue
            a = np.asarray(line.interpolate(max(0.0, s - _TANGENT_STEP_M)).coords[0])
            b = np.asarray(line.interpolate(min(line.length, s + _TANGENT_STEP_M)).coords[0])
            t = (b - a) / max(float(np.linalg.norm(b - a)), 1e-12)
            n = np.array([t[1], -t[0]])
            road[i], normal[i] = int(j), n
            offset[i] = float(n @ (xy[i] - np.asarray(line.interpolate(s).coords[0])))
        return road, normal, offset


def estimate_offset(xy: np.ndarray, dates: Sequence[str], roads: RoadIndex, params: RegistrationParams) -> MapOffset:
    """The shift c that moves the mapped map onto the reported pano positions xy [N,2] (one row per pano).

    Model: a pano's offset across its mapped road is n·c plus zero-mean noise shared along its capture run (a road
    edge and capture date). Each run gives one observation (its panos' median offset along its mean normal) and
    the runs are fitted with a robust loss; a run is one unit of evidence, since its panos' errors are correlated.
    """
    road, normal, offset = roads.residuals(xy, params)
    keys: dict[tuple[int, str], list[int]] = {}
    for i in np.flatnonzero(road >= 0):
        keys.setdefault((int(road[i]), str(dates[i])), []).append(int(i))
    normals, obs = [], []
    for members in keys.values():
        mean = normal[members].mean(axis=0)
        if np.linalg.norm(mean) < _MIN_NORMAL_COHERENCE:
            continue
        normals.append(mean / np.linalg.norm(mean))
        obs.append(float(np.median(offset[members])))
    panos = int(sum(len(m) for m in keys.values()))
    n = np.asarray(normals).reshape(-1, 2)
    r = np.asarray(obs)
    weakest = float(np.linalg.eigvalsh(n.T @ n)[0]) if len(n) else 0.0
    if len(n) < params.min_runs:
        return _none(len(n), panos, weakest, f"{len(n)} capture runs on mapped roads, fewer than {params.min_runs}")
    if weakest < params.min_axis_runs:
        return _none(len(n), panos, weakest, f"roads in one direction only ({weakest:.1f} runs across them)")
    # maximum a posteriori under a Gaussian prior on c; the robust loss (in units of the noise σ) bounds a mis-snapped
    # run's pull and leaves the prior's two terms nearly quadratic while |c| < 2 prior σ
    ratio = params.noise_sigma_m / params.prior_sigma_m
    a = np.vstack([n, ratio * np.eye(2)])
    b = np.concatenate([r, np.zeros(2)])
    x0 = np.linalg.lstsq(a, b, rcond=None)[0]
    fit = least_squares(lambda c: (a @ c - b) / params.noise_sigma_m, x0, loss=_LOSS, f_scale=_LOSS_SCALE)
    shift = np.asarray(fit.x, dtype=np.float64)
    if float(np.linalg.norm(shift)) > params.max_shift_m:
        return _none(len(n), panos, weakest, f"estimate {np.linalg.norm(shift):.1f} m exceeds {params.max_shift_m} m")
    return MapOffset(shift, True, len(n), panos, weakest)


def registration_params(lc: LiftConfig) -> RegistrationParams:
    """The estimator's settings from the lifting configuration (the snapping and plausibility bounds are fixed)."""
    return RegistrationParams(
        min_runs=lc.register_min_runs,
        min_axis_runs=lc.register_min_axis_runs,
        prior_sigma_m=lc.register_prior_sigma_m,
        noise_sigma_m=lc.register_noise_sigma_m,
    )


def register_crops(crops: Sequence[Crop], map_data: MapData, params: RegistrationParams) -> MapOffset:
    """The offset of a map from the reported positions of the panos behind `crops` (each pano counted once: by its
    id, or by its reported position where the imagery has no pano ids)."""
    seen: dict[str, tuple[np.ndarray, str]] = {}
    for crop in crops:
        c = crop.camera.pose.C
        key = crop.pano_id or f"{c[0]:.2f},{c[1]:.2f}"
        seen.setdefault(key, (np.asarray(c[:2], dtype=np.float64), crop.capture_date))
    xy = np.array([p for p, _ in seen.values()]).reshape(-1, 2)
    return estimate_offset(xy, [d for _, d in seen.values()], RoadIndex.from_map(map_data), params)
