"""Map-to-imagery registration: the local offset between the OSM map a build received and its street-view poses.

OSM roads and buildings are traced from the same aerial imagery, so near each other they share one offset from
the truth (a regional offset plus a smooth shift field; `spotter.sim.maperror` models it that way). Street-view
panos are captured on the roads with pose errors that are zero-mean and independent between capture runs. The
signed distance of each pano from its mapped road centreline, across the road, is then one observation of that
offset along the road's normal; a robust least-squares fit over capture runs in several directions gives the
2-D shift that moves the map onto the imagery, or no shift where the evidence is too thin. With a local field
(`local_sigma_m` > 0) the shift varies across the tile: a Gaussian-process regression of the panos' offsets (the
tile's offset plus a smooth field, under the run-correlated pose error and each pano's scatter across its lane)
gives each building the shift at its centroid.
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
    local_sigma_m: float = 0.0  # per-axis σ of the smooth field about the tile's offset (0: one shift per tile)
    local_corr_m: float = 60.0  # that field's correlation length
    run_corr_m: float = 100.0  # correlation length of a run's pose error along the run (GNSS/INS drift)
    lane_sigma_m: float = 0.9  # σ of one pano's place across its carriageway (independent between panos)


@dataclass(frozen=True)
class LocalField:
    """The map's shift as a smooth function of position: the Gaussian-process posterior mean from the panos' offsets.

    The shift c(x) has per axis the covariance prior_σ² + local_σ² exp(-d² / (2 L²)) (the tile's offset plus the
    smooth field); a pano's offset across its road is n·c(x) plus its run's pose error (σ noise_sigma_m,
    correlation exp(-d / run_corr_m) within a run, none between runs) plus its lane scatter. The posterior mean is
    c(x) = Σ_p k(x, x_p) n_p α_p with α the solve of the panos' covariance against their offsets."""

    points: np.ndarray  # [P,2] pano positions (evidence)
    normals: np.ndarray  # [P,2] unit road normals there
    alpha: np.ndarray  # [P] posterior weights
    prior_sigma_m: float
    local_sigma_m: float
    corr_m: float
    max_shift_m: float

    def at(self, xy: np.ndarray) -> np.ndarray:
        """The shift (east, north) at each point [N,2] (norm capped at max_shift_m)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        d2 = ((xy[:, None, :] - self.points[None, :, :]) ** 2).sum(-1)
        k = self.prior_sigma_m**2 + self.local_sigma_m**2 * np.exp(-d2 / (2.0 * self.corr_m**2))
        shift = (k * self.alpha[None, :]) @ self.normals
        norm = np.linalg.norm(shift, axis=1, keepdims=True)
        return shift * np.minimum(1.0, self.max_shift_m / np.maximum(norm, 1e-12))


@dataclass
class MapOffset:
    """The shift (east, north, metres) to add to the mapped geometry, and the evidence behind it.

    `applied` is False (and `shift` zero) when the evidence fell below the minimum; `reason` says which rule.
    `shift` is the tile's one offset; `local`, where estimated, the shift that varies across the tile."""

    shift: np.ndarray
    applied: bool
    runs: int
    panos: int
    weakest_axis_runs: float
    reason: str = ""
    local: LocalField | None = None

    def shift_at(self, xy: np.ndarray) -> np.ndarray:
        """The shift to add at each ground point [N,2]: the local field's, else the tile's offset everywhere."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if self.local is None:
            return np.broadcast_to(self.shift, xy.shape).copy()
        return self.local.at(xy)

    def to_dict(self) -> dict:
        """JSON-ready summary."""
        out = {
            "shift_m": [float(v) for v in self.shift],
            "applied": self.applied,
            "runs": self.runs,
            "panos": self.panos,
            "weakest_axis_runs": float(self.weakest_axis_runs),
            "reason": self.reason,
        }
        if self.local is not None:
            out["local"] = {
                "sigma_m": self.local.local_sigma_m,
                "corr_m": self.local.corr_m,
                "panos": len(self.local.points),
            }
        return out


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
    local = None
    if params.local_sigma_m > 0:
        used = np.flatnonzero(road >= 0)
        runs = [f"{int(road[i])}|{dates[i]}" for i in used]  # capture run: road x date, as the tile fit's
        local = estimate_field(xy[used], normal[used], offset[used], runs, shift, params)
    return MapOffset(shift, True, len(n), panos, weakest, local=local)


def estimate_field(
    xy: np.ndarray,
    normal: np.ndarray,
    offset: np.ndarray,
    run: Sequence[str],
    shift: np.ndarray,
    params: RegistrationParams,
) -> LocalField:
    """The local field (`LocalField`) from each pano's position xy [P,2], road normal [P,2], signed offset [P] and
    capture run id; a pano far off the tile's robust `shift` (a mis-snapped one) counts less: its lane variance grows
    as the Cauchy loss of the tile fit downweights it (weight 1 / (1 + (r / 2σ)²), σ the run and lane noise)."""
    # written out rather than through a GP library: the observations are projections n·c(x) of a 2-D field, with
    # a noise correlated within runs, which sklearn's GaussianProcessRegressor (scalar targets, i.i.d. noise) lacks
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    n = np.asarray(normal, dtype=np.float64).reshape(-1, 2)
    ids = np.asarray(run)
    d = np.sqrt(((xy[:, None, :] - xy[None, :, :]) ** 2).sum(-1))
    same_run = ids[:, None] == ids[None, :]
    field = params.prior_sigma_m**2 + params.local_sigma_m**2 * np.exp(-(d**2) / (2.0 * params.local_corr_m**2))
    pose = params.noise_sigma_m**2 * np.exp(-d / params.run_corr_m) * same_run
    cov = (n @ n.T) * (field + pose)
    noise2 = params.noise_sigma_m**2 + params.lane_sigma_m**2
    weight = 1.0 / (1.0 + ((offset - n @ shift) / (_LOSS_SCALE * np.sqrt(noise2))) ** 2)
    lane = params.lane_sigma_m**2 + noise2 * (1.0 / weight - 1.0)
    alpha = np.linalg.solve(cov + np.diag(lane), offset)
    return LocalField(xy, n, alpha, params.prior_sigma_m, params.local_sigma_m, params.local_corr_m, params.max_shift_m)


def registration_params(lc: LiftConfig) -> RegistrationParams:
    """The estimator's settings from the lifting configuration (the snapping and plausibility bounds are fixed)."""
    return RegistrationParams(
        min_runs=lc.register_min_runs,
        min_axis_runs=lc.register_min_axis_runs,
        prior_sigma_m=lc.register_prior_sigma_m,
        noise_sigma_m=lc.register_noise_sigma_m,
        local_sigma_m=lc.register_local_sigma_m,
        local_corr_m=lc.register_local_corr_m,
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
