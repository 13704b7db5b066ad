"""The per-frame online localizer (paper III-B) in both modes: SpotterGPS (`gps`) and GPS-free Spotter (`free`).

Each frame: query features + global descriptor -> candidates (spatial / street-graph region, heading filter,
top-K cosine) -> matching in similarity order with homography MAGSAC and early stop -> pooled SQPnP ->
jump gate -> Kalman update. Beyond the paper: the first PnP position starts the filter only once a second one
agrees with it, and in GPS mode a filter that the GPS fixes persistently disown is dropped and re-acquired.
Every frame gets a record with a status; nothing here stops a run.

GPS-free, the run starts from an acquisition prior (a start a user has: a position with its σ, see
spotter.localize.start) or from nothing (kidnapped: global retrieval over the database). Until the filter holds
a confirmed position the search is a disc of 38·λ + 3·σ + v_max·Δt around the prior and the first PnP position
must lie within 3·σ + v_max·Δt + 22 m of it; a frame without a filtered position reports its prior (the start,
or in GPS mode the fix) as the estimate.
A GPS-free track is declared lost after `lost_rejections` frames in a row whose PnP positions agree with each
other but not with the filter, or after `lost_after_s` without a success; it is then re-acquired the same way,
from the filter's last position with its σ (a window that widens as the time since the loss grows).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np

from spotter.camera import Intrinsics
from spotter.config import LocalizerConfig
from spotter.errors import InputError
from spotter.localize import retrieval, verify
from spotter.localize.globalindex import GlobalIndex
from spotter.localize.kalman import KalmanFilter2D, OdometryAligner, fallback_process_sigma, measurement_sigma
from spotter.localize.memo import FrameMemo
from spotter.localize.pose import PnpResult, solve_pnp, unique_correspondences
from spotter.localize.priors import (
    AcquisitionPrior,
    GpsConsistency,
    GpsHeading,
    GpsMotion,
    SearchRadius,
    SearchWindow,
    gate_threshold_free,
    gate_threshold_gps,
)
from spotter.localize.streetgraph import StreetGraph
from spotter.localize.tilestore import TileStore, ViewIndex
from spotter.tiles.schema import TileData
from spotter.vision.features.base import Features, LocalFeatureExtractor, Matcher
from spotter.vision.globaldesc.base import GlobalDescriptor

MODES = ("gps", "free")
STATUSES = (
    "localized",
    "rejected_by_gate",
    "no_candidates",
    "too_few_inliers",
    "predicted_only",
    "unconfirmed",
    "no_prior",
    "time_backwards",
)
STAGES = ("features", "retrieval", "matching", "pose", "filter")


@dataclass(frozen=True)
class FrameInput:
    """One frame as the engine sees it: UTM GPS (easting, northing, sigma) and odometry are optional."""

    frame: str
    t: float
    image: np.ndarray | None
    gps: tuple[float, float, float] | None = None
    odo: tuple[float, float] | None = None


@dataclass
class FrameResult:
    """The per-frame output record: position is the filtered estimate (before the filter's first fix: the frame's
    prior, i.e. the GPS fix or the GPS-free start; None when there is none), pnp_* the raw PnP position of this
    frame, gps_* the frame's own GPS fix."""

    frame: str
    t: float
    easting: float | None
    northing: float | None
    heading_deg: float | None
    status: str
    inliers: int = 0
    sigma_r_m: float | None = None
    pnp_easting: float | None = None
    pnp_northing: float | None = None
    candidates: int = 0
    gps_easting: float | None = None
    gps_northing: float | None = None
    ms: dict[str, float] = field(default_factory=dict)

    @property
    def ms_total(self) -> float:
        """Milliseconds the engine spent on this frame (all stages)."""
        return float(sum(self.ms.values()))


@dataclass
class _Attempt:
    status: str
    pnp: PnpResult | None = None
    tried: int = 0


class Localizer:
    """Stateful localizer over one sequence; call `process` per frame in time order.

    `start` is the GPS-free run's acquisition prior (ignored in GPS mode, whose prior is each frame's fix); None
    starts GPS-free kidnapped.
    """

    def __init__(
        self,
        store: TileStore,
        extractor: LocalFeatureExtractor,
        matcher: Matcher,
        describer: GlobalDescriptor,
        intrinsics: Intrinsics,
        cfg: LocalizerConfig,
        mode: str,
        max_keypoints: int = 1024,
        start: AcquisitionPrior | None = None,
        memo: FrameMemo | None = None,
    ) -> None:
        if mode not in MODES:
            raise InputError(f"mode must be one of {', '.join(MODES)}, got '{mode}'")
        self.store, self.extractor, self.matcher, self.describer = store, extractor, matcher, describer
        self.K, self.cfg, self.mode, self.max_keypoints = intrinsics, cfg, mode, max_keypoints
        self.radius = SearchRadius(cfg)
        self.motion_est = GpsHeading(cfg)
        self.track_est = GpsHeading(cfg)  # the same estimator over accepted PnP positions
        self.aligner = OdometryAligner(cfg)
        self._global: GlobalIndex | None = None  # the cold start's database-wide index, built on first use
        self.gps_check = GpsConsistency(cfg)
        self.kf: KalmanFilter2D | None = None
        self.t_prev: float | None = None
        self.t_success: float | None = None
        self.heading: float | None = None
        self.last_fix: tuple[float, float, float, float] | None = None  # t, easting, northing, sigma
        self.pending: tuple[float, np.ndarray] | None = None  # acquisition: a PnP position awaiting confirmation
        self._graph: tuple[tuple[str, ...], StreetGraph, np.ndarray] | None = None
        self.acquire = start if mode == "free" else None
        self.rejected: list[tuple[float, np.ndarray]] = []  # GPS-free: PnP positions the gate rejected in a row
        self.memo = memo  # earlier runs' work on the same frames (spotter.localize.memo), None computes everything
        self.frame = ""  # the frame being processed: the memo's key

    # ---- per frame -------------------------------------------------------------------------------------
    def process(self, fin: FrameInput) -> FrameResult:
        ms = {s: 0.0 for s in STAGES}
        self.frame = fin.frame
        if self.t_prev is not None and fin.t < self.t_prev:
            return self._record(fin, "time_backwards", None, 0, None, ms, None)
        if fin.gps is not None:
            self.last_fix = (fin.t, *fin.gps)
        if self.acquire is not None:
            self.acquire = self.acquire.anchored(fin.t)
        gps = fin.gps if self.mode == "gps" else None
        if gps is None and self.mode == "gps" and (self.kf is None or self.cfg.hold_gps_fix):
            gps = self._aged_fix(fin.t)
        dt = 0.0 if self.t_prev is None else fin.t - self.t_prev
        if self.t_success is None:
            self.t_success = fin.t
        dt_succ = fin.t - self.t_success
        self.t_prev = fin.t

        tic = time.perf_counter()
        if fin.gps is not None:
            self.motion_est.add(fin.t, *fin.gps)
        motion = self.motion_est.estimate() if self.mode == "gps" else GpsMotion(None, None)
        if fin.odo is not None:
            self.aligner.step(*fin.odo)
            if self.acquire is not None and self.kf is None and self.aligner.rotation is not None:
                self.acquire = self.acquire.moved(self.aligner.to_world(*fin.odo))
        prev = None if self.kf is None else self.kf.x.copy()
        if self.kf is not None:
            self._predict(fin, self._prediction_motion(fin.t, motion), dt, dt_succ)
            if self.mode == "gps" and fin.gps is not None and self._diverged_from_gps(fin.t, fin.gps):
                prev = None
            elif self.mode == "free" and dt_succ > self.cfg.lost_after_s > 0:
                self._lose_track(fin.t)
                prev = None
        window = self._window(gps, fin.t)
        ms["filter"] += _ms(tic)

        tic = time.perf_counter()
        feats = self._features(fin.image)
        gdesc = self.describer.describe(fin.image, feats) if len(feats) else None
        ms["features"] = _ms(tic)
        if gdesc is None or len(feats) < self.cfg.min_pnp_inliers:
            self.radius.record(False)
            return self._record(fin, "predicted_only", None, 0, None, ms, window)

        if window is None and self.mode == "gps":
            self.radius.record(False)
            return self._record(fin, "no_prior", None, 0, None, ms, window)
        attempt = self._attempt(feats, gdesc, window, motion, ms)
        if attempt.pnp is None:
            self.radius.record(False)
            return self._record(fin, attempt.status, None, attempt.tried, None, ms, window)

        tic = time.perf_counter()
        pnp = attempt.pnp
        z = np.array([pnp.easting, pnp.northing])
        sigma_r = measurement_sigma(self.cfg, pnp.rmse_px, pnp.inliers)
        ref, tau = self._gate_reference(prev, gps, motion, dt, dt_succ, window)
        post = self.kf.updated(z, sigma_r) if self.kf is not None else None
        # the paper gates the filtered position ĝ_t⁺ (`gate_on_filtered`); this project the raw PnP position
        moved = post[0] if post is not None and prev is not None and self.cfg.gate_on_filtered else z
        if ref is not None and float(np.linalg.norm(moved - ref)) > tau:
            self.radius.record(False)
            if self.mode == "free" and self.kf is not None and self._disowned(fin.t, z):
                self._lose_track(fin.t, z)
            ms["filter"] += _ms(tic)
            return self._record(fin, "rejected_by_gate", pnp, attempt.tried, sigma_r, ms, window)
        if self.kf is None and not self._confirmed(fin.t, z):
            ms["filter"] += _ms(tic)
            return self._record(fin, "unconfirmed", pnp, attempt.tried, sigma_r, ms, window)
        if self.kf is None:
            self.kf = KalmanFilter2D(z, self.cfg.sigma_p0_m)
        else:
            self.kf.commit(*post)
        if fin.odo is not None:
            self.aligner.add_fix(z)
        self.track_est.add(fin.t, float(z[0]), float(z[1]), sigma_r)
        self.rejected.clear()
        self.t_success = fin.t
        self.heading = pnp.heading_deg
        self.radius.record(True)
        ms["filter"] += _ms(tic)
        return self._record(fin, "localized", pnp, attempt.tried, sigma_r, ms, window)

    # ---- stages ----------------------------------------------------------------------------------------
    def _features(self, image: np.ndarray | None) -> Features:
        if self.memo is not None:
            return self.memo.get(("features", self.frame), lambda: self._extract(image))
        return self._extract(image)

    def _extract(self, image: np.ndarray | None) -> Features:
        if image is None or image.size == 0 or int(image.max()) == int(image.min()):
            z = np.zeros((0, 2), np.float32)
            return Features(z, np.zeros((0, self.extractor.dim), np.float32), np.zeros(0, np.float32))
        return self.extractor.extract(image, self.max_keypoints)

    def _predict(self, fin: FrameInput, motion: GpsMotion, dt: float, dt_succ: float) -> None:
        cfg = self.cfg
        if self.mode == "gps":
            sigma_q = cfg.v_max_mps * dt
            disp = None
            if motion.heading_deg is not None and motion.speed_mps is not None:
                v = min(motion.speed_mps, cfg.v_max_mps)
                h = np.radians(motion.heading_deg)
                disp = np.array([v * dt * np.sin(h), v * dt * np.cos(h)])
            self.kf.predict(sigma_q, disp)
            return
        disp = None if fin.odo is None else self.aligner.to_world(*fin.odo)
        if disp is not None:
            self.kf.predict(cfg.sigma_q_odo_m, disp)
        else:
            self.kf.predict(fallback_process_sigma(cfg, dt_succ, dt))

    def _confirmed(self, t: float, z: np.ndarray) -> bool:
        """Acquisition: whether z agrees with the pending PnP position; if not, z becomes the pending one (always
        confirmed with `confirm_window_s` 0: the paper starts the filter on the first accepted localization)."""
        if self.cfg.confirm_window_s <= 0:
            return True
        if self.pending is not None:
            t0, z0 = self.pending
            reach = self.cfg.v_max_mps * (t - t0) + self.cfg.confirm_radius_m
            if t - t0 <= self.cfg.confirm_window_s and float(np.linalg.norm(z - z0)) <= reach:
                self.pending = None
                return True
        self.pending = (t, z.copy())
        return False

    def _disowned(self, t: float, z: np.ndarray) -> bool:
        """GPS-free: whether the last `lost_rejections` PnP positions, all rejected by the gate in a row, agree with
        each other (each within v_max·Δt + `confirm_radius_m` of this one): a place seen again and again that the
        filter denies, i.e. the filter is the outlier."""
        n = self.cfg.lost_rejections
        self.rejected = [*self.rejected[-(n - 1) :], (t, z.copy())] if n > 1 else [(t, z.copy())]
        if n <= 0 or len(self.rejected) < n:
            return False
        reach = [self.cfg.v_max_mps * (t - t0) + self.cfg.confirm_radius_m for t0, _ in self.rejected]
        return all(float(np.linalg.norm(z - z0)) <= r for (_, z0), r in zip(self.rejected, reach, strict=True))

    def _lose_track(self, t: float, seen: np.ndarray | None = None) -> None:
        """GPS-free: drop the filter and re-acquire from its last position, σ = the filter's σ + v_max·Δt_succ, widened
        to reach `seen` (the place the rejected PnP positions agreed on) when given."""
        sigma = self.kf.sigma_m + self.cfg.v_max_mps * (t - self.t_success)
        if seen is not None:
            sigma += float(np.linalg.norm(seen - self.kf.x)) / max(self.cfg.start_sigma_k, 1e-9)
        self.acquire = AcquisitionPrior(float(self.kf.x[0]), float(self.kf.x[1]), sigma, t)
        self.kf = None
        self.pending = None
        self.rejected.clear()
        self.track_est.clear()

    def _diverged_from_gps(self, t: float, gps: tuple[float, float, float]) -> bool:
        """Re-acquire (drop the filter, reset the radius and the track) when the GPS fixes disown the filter."""
        self.gps_check.add(t, np.array(gps[:2]), self.kf.x, gps[2])
        if not self.gps_check.diverged():
            return False
        self.kf = None
        self.gps_check.clear()
        self.track_est.clear()
        self.radius.reset()
        return True

    def _prediction_motion(self, t: float, gps_motion: GpsMotion) -> GpsMotion:
        """GPS motion when its heading is trusted; else, if enabled, the motion of the recent accepted PnP track.

        Not in the paper: with noisy GPS (σ = 30 m) the GPS heading is never trusted and the random walk makes the
        filter trail a walking user by about a metre and drift further in every gap; the filter's own track
        (trusted by the same 2 m / standard-error rule, and only while fresh) gives the direction instead.
        """
        if self.mode != "gps" or gps_motion.heading_deg is not None or not self.cfg.track_prediction:
            return gps_motion
        fixes = self.track_est.fixes
        if not fixes or t - fixes[-1][0] > self.cfg.heading_window_s:
            return gps_motion
        return self.track_est.estimate()

    def _aged_fix(self, t: float) -> tuple[float, float, float] | None:
        """Before the filter exists, the latest GPS fix stands in for a missing one, its sigma grown by v_max·age
        (`hold_gps_fix`: on every frame without a fix, with the sigma it reported)."""
        if self.last_fix is None:
            return None
        t_fix, e, n, sigma = self.last_fix
        return e, n, sigma + (0.0 if self.cfg.hold_gps_fix else self.cfg.v_max_mps * (t - t_fix))

    def _window(self, gps: tuple[float, float, float] | None, t: float) -> SearchWindow | None:
        """This frame's search window: around the GPS fix (GPS mode), the filter state, or the acquisition prior."""
        if self.mode == "gps":
            if gps is not None and self.kf is not None and self.cfg.fuse_gps_prior:
                centre, sigma = fuse_gaussians(np.array(gps[:2]), gps[2], self.kf.x, self.kf.sigma_m)
            elif gps is not None:
                centre, sigma = np.array(gps[:2]), gps[2]
            elif self.kf is not None:
                centre, sigma = self.kf.x.copy(), self.kf.sigma_m
            else:
                return None
            return SearchWindow(centre, self.radius.radius(sigma))
        if self.kf is not None:
            return SearchWindow(self.kf.x.copy(), self.radius.radius(None), along_streets=True)
        if self.acquire is not None:
            sigma, growth = self.acquire.sigma_m, self.acquire.growth_m(t, self.cfg.v_max_mps)
            gate = self.cfg.start_sigma_k * sigma + growth + self.cfg.gate_margin_m
            reach = growth if self.cfg.acquire_window_growth else 0.0
            return SearchWindow(self.acquire.centre, self.radius.radius_acquire(sigma, reach), gate_m=gate)
        return None

    def _gate_reference(
        self, prev: np.ndarray | None, gps, motion: GpsMotion, dt: float, dt_succ: float, window: SearchWindow | None
    ) -> tuple[np.ndarray | None, float]:
        """Where a new PnP position is compared against, and the jump-gate threshold τ (GPS-free without a track:
        the acquisition window itself)."""
        if self.mode == "gps":
            # not in the paper: once the filter is tighter than the fix, its own sigma bounds the jump (with σ = 30 m
            # GPS the paper's τ passes look-alike facades 30-50 m from a well-tracked position)
            own = self.kf.sigma_m if self.kf and self.cfg.gate_filter_sigma else None
            sigmas = [s for s in (gps[2] if gps else None, own) if s is not None]
            sigma = min(sigmas, default=0.0)
            tau = gate_threshold_gps(self.cfg, sigma, motion.speed_mps, dt)
            if prev is not None:
                return prev, tau
            return (np.array(gps[:2]) if gps is not None else None), tau
        if prev is None and window is not None and window.gate_m is not None:
            return window.centre, window.gate_m
        return prev, gate_threshold_free(self.cfg, dt_succ)

    def _attempt(self, feats, gdesc, window: SearchWindow | None, motion: GpsMotion, ms: dict[str, float]) -> _Attempt:
        tic = time.perf_counter()
        cfg = self.cfg
        if window is None:
            index, rows, sims = self._cold_start_candidates(gdesc)
        else:
            centre = window.centre
            index = self.store.index_around(centre[0], centre[1], max(window.radius_m, cfg.coverage_reach_m))
            # a viewpoint with fewer landmarks than a verification needs cannot be the answer
            usable = index.n_keypoints >= cfg.min_homography_inliers
            r = retrieval.covering_radius(index, usable, centre, window.radius_m, cfg.coverage_places)
            mask = retrieval.spatial_mask(index, centre, r) & usable
            if self.mode == "gps":
                mask &= retrieval.heading_mask(index, motion.heading_deg, cfg.heading_max_dev_deg)
            elif window.along_streets:
                mask &= self._street_mask(index, centre, r)
            # until the filter holds a first position (acquisition), look at a wider pool of candidates
            k = cfg.top_k if self.kf is not None else cfg.cold_start_top_k
            rows, sims = retrieval.top_k(index, mask, gdesc, k)
        ms["retrieval"] = _ms(tic)
        if len(rows) == 0:
            return _Attempt("no_candidates")

        tic = time.perf_counter()
        verified = self._match(index, feats, rows, sims)
        ms["matching"] = _ms(tic)
        tic = time.perf_counter()
        xy = index.xy
        verify.score(self.cfg, verified, xy)
        pooled = verify.pool(self.cfg, verified, xy)
        pnp = self._solve(index, feats, pooled) if pooled else None
        ms["pose"] = _ms(tic)
        return _Attempt("localized" if pnp else "too_few_inliers", pnp, len(verified))

    def _match(self, index: ViewIndex, feats: Features, rows: np.ndarray, sims: np.ndarray) -> list:
        cfg = self.cfg
        qsize = (self.K.width, self.K.height)
        out = []
        strong = 0
        for start in range(0, len(rows), cfg.batch_size):
            batch = slice(start, start + cfg.batch_size)
            for row, sim in zip(rows[batch], sims[batch], strict=True):
                tile, v = index.tiles[index.tile[row]], int(index.local[row])
                res = self._verify(tile, v, feats, qsize, int(row), float(sim))
                out.append(res)
                strong += res.inliers >= cfg.early_stop_inliers
            if strong >= cfg.early_stop_candidates:
                break
        return out

    def _verify(
        self, tile: TileData, v: int, feats: Features, qsize: tuple[int, int], row: int, sim: float
    ) -> verify.Verified:
        """Match one candidate viewpoint; a memo keeps the result per (frame, viewpoint), since only its row in this
        frame's index and its similarity depend on the prior."""

        def compute() -> verify.Verified:
            size = (int(tile.viewpoints["width"][v]), int(tile.viewpoints["height"][v]))
            return verify.verify(self.cfg, self.matcher, feats, qsize, self.store.features(tile, v), size, row, sim)

        if self.memo is None:
            return compute()
        res = self.memo.get(("verify", self.frame, tile.tile_id, v), compute)
        return dataclasses.replace(res, row=row, similarity=sim, score=0.0)

    def _solve(self, index: ViewIndex, feats: Features, pooled: list) -> PnpResult | None:
        if self.memo is None:
            return self._pose(index, feats, pooled)
        key = tuple((index.tiles[index.tile[c.row]].tile_id, int(index.local[c.row])) for c in pooled)
        return self.memo.get(("pose", self.frame, key), lambda: self._pose(index, feats, pooled))

    def _pose(self, index: ViewIndex, feats: Features, pooled: list) -> PnpResult | None:
        q, xyz, conf = [], [], []
        for cand in pooled:
            tile = index.tiles[index.tile[cand.row]]
            pts = tile.world_xyz(int(index.local[cand.row]))
            q.append(cand.query_idx)
            xyz.append(pts[cand.db_idx])
            conf.append(cand.confidence)
        qi, X = unique_correspondences(np.concatenate(q), np.concatenate(xyz), np.concatenate(conf))
        return solve_pnp(self.cfg, self.K, feats.keypoints[qi].astype(np.float64), X)

    def _street_mask(self, index: ViewIndex, centre: np.ndarray, radius: float) -> np.ndarray:
        key = tuple(t.tile_id for t in index.tiles)
        if self._graph is None or self._graph[0] != key:
            graph = StreetGraph.from_tiles(index.tiles)
            self._graph = (key, graph, graph.nearest_edges(index.xy))
        _, graph, vp_edge = self._graph
        if len(graph) == 0:
            return np.ones(len(index), dtype=bool)
        reached = np.fromiter(graph.reachable_edges(centre, radius), dtype=np.int64)
        return np.isin(vp_edge, reached)

    def _cold_start_candidates(self, gdesc: np.ndarray) -> tuple[ViewIndex, np.ndarray, np.ndarray]:
        """Coarse global retrieval over every viewpoint of the database (its global index, built once)."""
        if self._global is None:
            self._global = GlobalIndex.from_tiles(self.store.scan())
        best = self._global.top_k(gdesc, self.cfg.cold_start_top_k)
        tiles = sorted({b[1] for b in best})[: self.store.cache_size]
        index = self.store.index(tiles)
        pos = {(index.tiles[index.tile[r]].tile_id, int(index.local[r])): r for r in range(len(index))}
        rows = np.array([pos[(tid, v)] for _, tid, v in best if (tid, v) in pos], dtype=np.int64)
        sims = np.array([s for s, tid, v in best if (tid, v) in pos], dtype=np.float32)
        return index, rows, sims

    def _record(
        self, fin: FrameInput, status: str, pnp: PnpResult | None, tried: int, sigma_r, ms, window: SearchWindow | None
    ) -> FrameResult:
        if self.kf is not None:
            e, n = float(self.kf.x[0]), float(self.kf.x[1])
        elif window is not None:  # no filtered position yet: the prior is the best estimate the device has
            e, n = float(window.centre[0]), float(window.centre[1])
        else:
            e = n = None
        return FrameResult(
            frame=fin.frame,
            t=fin.t,
            easting=e,
            northing=n,
            heading_deg=self.heading,
            status=status,
            inliers=pnp.inliers if pnp else 0,
            sigma_r_m=sigma_r,
            pnp_easting=pnp.easting if pnp else None,
            pnp_northing=pnp.northing if pnp else None,
            candidates=tried,
            gps_easting=fin.gps[0] if fin.gps else None,
            gps_northing=fin.gps[1] if fin.gps else None,
            ms=ms,
        )


def fuse_gaussians(a: np.ndarray, sigma_a: float, b: np.ndarray, sigma_b: float) -> tuple[np.ndarray, float]:
    """Product of two isotropic Gaussians: inverse-variance weighted mean and the combined sigma."""
    va, vb = max(sigma_a, 1e-6) ** 2, max(sigma_b, 1e-6) ** 2
    w = vb / (va + vb)
    return w * np.asarray(a, float) + (1.0 - w) * np.asarray(b, float), float(np.sqrt(va * vb / (va + vb)))


def _ms(tic: float) -> float:
    return (time.perf_counter() - tic) * 1000.0
