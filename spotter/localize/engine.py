"""The per-frame online localizer (paper III-B) in both modes: SpotterGPS (`gps`) and GPS-free Spotter (`free`).

Each frame: query features + global descriptor -> candidates (spatial / street-graph region, heading filter,
top-K cosine) -> matching in similarity order with homography MAGSAC and early stop -> pooled SQPnP ->
jump gate -> Kalman update. Beyond the paper: the first PnP position starts the filter only once a second one
agrees with it, and in GPS mode a filter that the GPS fixes persistently disown is dropped and re-acquired.
Every frame gets a record with a status; nothing here stops a run.

GPS-free, the run starts from an acquisition prior (a start a user has: a position with its σ, see
spotter.localize.start) or from nothing (kidnapped: global retrieval over the database). Until the filter holds
a confirmed position the search is a disc of 38·λ + k·σ + v_max·Δt around the prior and the first PnP position
must lie within k·σ + v_max·Δt + 22 m of it (k = `start_sigma_k`); a frame without a filtered position reports its
prior (the start, or in GPS mode the fix) as the estimate.
A GPS-free track is declared lost after `lost_rejections` frames in a row whose PnP positions agree with each
other but not with the filter, or after `lost_after_s` without a success; it is then re-acquired the same way,
from the filter's last position with its σ (a window that widens as the time since the loss grows).

Structure: `Localizer.process` is the pipeline both modes share; what differs by mode (the frame's prior and
search window, the prediction motion, the jump gate's reference and threshold, lost-track handling) is the mode's
policy (spotter.localize.policies), and everything that changes from frame to frame is one TrackState
(spotter.localize.track).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from spotter.camera import Intrinsics
from spotter.config import LocalizerConfig
from spotter.errors import InputError
from spotter.localize import retrieval, verify
from spotter.localize.frames import FrameInput, FrameResult
from spotter.localize.globalindex import GlobalIndex
from spotter.localize.kalman import KalmanFilter2D, OdometryAligner, measurement_sigma, robust_sigma
from spotter.localize.memo import FrameMemo
from spotter.localize.policies import POLICIES, FramePrior, fuse_gaussians, policy_for
from spotter.localize.pose import PnpResult, solve_pnp, unique_correspondences
from spotter.localize.priors import AcquisitionPrior, SearchRadius, SearchWindow
from spotter.localize.streetgraph import StreetGraph
from spotter.localize.tilestore import TileStore, ViewIndex
from spotter.localize.track import TrackState
from spotter.tiles.schema import TileData
from spotter.vision.features.base import Features, LocalFeatureExtractor, Matcher
from spotter.vision.features.runtime import torch_threads
from spotter.vision.globaldesc.base import GlobalDescriptor

__all__ = ["MODES", "STAGES", "STATUSES", "FrameInput", "FrameResult", "Localizer", "fuse_gaussians"]

MODES = tuple(POLICIES)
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


@functools.cache
def match_pool(threads: int) -> ThreadPoolExecutor:
    """The process's threads that verify a frame's candidates side by side, one pool per thread count shared by
    every Localizer, so localizers made one after another leave no threads behind (numpy's products and OpenCV's
    RANSAC release the GIL; the similarity buffer is per thread, spotter.vision.matching)."""
    return ThreadPoolExecutor(threads, thread_name_prefix="spotter-match")


@dataclass
class _Attempt:
    status: str
    pnp: PnpResult | None = None
    tried: int = 0


class Localizer:
    """Stateful localizer over one sequence; call `process` per frame in time order.

    `start` is the GPS-free run's acquisition prior (ignored in GPS mode, whose prior is each frame's fix); None
    starts GPS-free kidnapped. `policy` is the mode's policy, `track` the state over the sequence; `kf`, `radius`
    and `aligner` are the track's filter, search radius and odometry alignment.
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
        if cfg.match_threads < 0:
            raise InputError(f"localizer.match_threads must be 0 (one per core) or more, got {cfg.match_threads}")
        self.store, self.extractor, self.matcher, self.describer = store, extractor, matcher, describer
        self.K, self.cfg, self.mode, self.max_keypoints = intrinsics, cfg, mode, max_keypoints
        self.policy = policy_for(mode, cfg)
        self.track: TrackState = self.policy.new_track(start)
        self._global: GlobalIndex | None = None  # the cold start's database-wide index, built on first use
        self._graph: tuple[tuple[str, ...], StreetGraph, np.ndarray] | None = None
        self.memo = memo  # earlier runs' work on the same frames (spotter.localize.memo), None computes everything
        self.frame = ""  # the frame being processed: the memo's key

    @property
    def kf(self) -> KalmanFilter2D | None:
        """The track's position filter (None while acquiring)."""
        return self.track.kf

    @property
    def radius(self) -> SearchRadius:
        """The track's adaptive search radius."""
        return self.track.radius

    @property
    def aligner(self) -> OdometryAligner:
        """The track's odometry-to-UTM alignment."""
        return self.track.aligner

    # ---- per frame -------------------------------------------------------------------------------------
    def process(self, fin: FrameInput) -> FrameResult:
        """Localize one frame (frames in time order): prior and window from the mode's policy, candidates,
        verification, PnP, jump gate, confirmation and Kalman update; the record says how far it got."""
        ms = {s: 0.0 for s in STAGES}
        self.frame = fin.frame
        st, policy = self.track, self.policy
        if st.is_backwards(fin.t):
            return self._record(fin, "time_backwards", None, 0, None, ms, None)
        dt, dt_succ = st.advance(fin.t)

        tic = time.perf_counter()
        st.observe(fin.t, dt, fin.gps, fin.odo)
        prior = policy.observe(st, fin)
        prev = None if st.kf is None else st.kf.x.copy()  # the filter's position before this frame's prediction
        if st.kf is not None:
            policy.predict(st, fin, prior, dt, dt_succ)
            if policy.track_lost(st, fin, dt_succ):
                prev = None
            else:
                policy.measure(st, fin)
        window = policy.window(st, prior, fin.t)
        ms["filter"] += _ms(tic)

        tic = time.perf_counter()
        feats = self._features(fin.image)
        gdesc = self.describer.describe(fin.image, feats) if len(feats) else None
        ms["features"] = _ms(tic)
        if gdesc is None or len(feats) < self.cfg.min_pnp_inliers:
            st.radius.record(False)
            return self._record(fin, "predicted_only", None, 0, None, ms, window)

        if window is None and not policy.searches_without_prior:
            st.radius.record(False)
            return self._record(fin, "no_prior", None, 0, None, ms, window)
        attempt = self._attempt(feats, gdesc, window, prior, ms)
        if attempt.pnp is None:
            st.radius.record(False)
            return self._record(fin, attempt.status, None, attempt.tried, None, ms, window)

        tic = time.perf_counter()
        pnp = attempt.pnp
        z = np.array([pnp.easting, pnp.northing])
        sigma_r = measurement_sigma(self.cfg, pnp.rmse_px, pnp.inliers)
        if st.kf is not None:
            sigma_r = robust_sigma(self.cfg, st.kf, z, sigma_r)
        gate = policy.gate(st, prior, prev, dt, dt_succ, window)
        post = st.kf.updated(z, sigma_r) if st.kf is not None else None
        # the paper gates the filtered position ĝ_t⁺ (`gate_on_filtered`); this project the raw PnP position
        moved = post[0] if post is not None and prev is not None and self.cfg.gate_on_filtered else z
        if gate.rejects(moved):
            st.radius.record(False)
            policy.rejected(st, fin.t, z)
            ms["filter"] += _ms(tic)
            return self._record(fin, "rejected_by_gate", pnp, attempt.tried, sigma_r, ms, window)
        if st.kf is None and not policy.confirmed(st, fin.t, z, sigma_r, pnp.heading_deg):
            ms["filter"] += _ms(tic)
            return self._record(fin, "unconfirmed", pnp, attempt.tried, sigma_r, ms, window)
        cfg = self.cfg
        st.accept(fin.t, z, sigma_r, pnp.heading_deg, post, cfg.sigma_p0_m, fin.odo is not None, cfg.v_max_mps)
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

    def _attempt(
        self, feats: Features, gdesc, window: SearchWindow | None, prior: FramePrior, ms: dict[str, float]
    ) -> _Attempt:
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
            if prior.motion.heading_deg is not None:  # a trusted GPS walking heading
                mask &= retrieval.heading_mask(index, prior.motion.heading_deg, cfg.heading_max_dev_deg)
            if window.along_streets:
                mask &= self._street_mask(index, centre, r)
            # until the filter holds a first position (acquisition), look at a wider pool of candidates
            k = cfg.top_k if self.track.kf is not None else cfg.cold_start_top_k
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

    def _match(self, index: ViewIndex, feats: Features, rows: np.ndarray, sims: np.ndarray) -> list[verify.Verified]:
        """Verify the candidates in similarity order, in batches of `batch_size`, until a batch ends with
        `early_stop_candidates` strong ones; with `match_threads` > 1 the candidates run on a thread pool, up to one
        per thread at a time, and the results are taken in order, so the list equals the serial one."""
        cfg = self.cfg
        qsize = (self.K.width, self.K.height)

        def run(i: int) -> verify.Verified:
            row = int(rows[i])
            tile, v = index.tiles[index.tile[row]], int(index.local[row])
            return self._verify(tile, v, feats, qsize, row, float(sims[i]))

        threads = self.cfg.match_threads or torch_threads()
        pool = match_pool(threads) if threads > 1 and self.memo is None and len(rows) > 1 else None
        pending: deque[Future[verify.Verified]] = deque()
        out: list[verify.Verified] = []
        strong, submitted = 0, 0
        while len(out) < len(rows):
            if pool is None:
                res = run(len(out))
            else:
                batch_end = (len(out) // cfg.batch_size + 1) * cfg.batch_size
                # keep every thread busy, past the batch's end only while the early stop there is still undecided
                while (
                    submitted < len(rows)
                    and len(pending) < threads
                    and (submitted < batch_end or strong < cfg.early_stop_candidates)
                ):
                    pending.append(pool.submit(run, submitted))
                    submitted += 1
                res = pending.popleft().result()
            out.append(res)
            strong += res.inliers >= cfg.early_stop_inliers
            if len(out) % cfg.batch_size == 0 and strong >= cfg.early_stop_candidates:
                break
        for job in pending:  # begun beyond the stop: not used (one still running finishes on its own)
            job.cancel()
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
        kf = self.track.kf
        if kf is not None:
            e, n = float(kf.x[0]), float(kf.x[1])
        elif window is not None:  # no filtered position yet: the prior is the best estimate the device has
            e, n = float(window.centre[0]), float(window.centre[1])
        else:
            e = n = None
        return FrameResult(
            frame=fin.frame,
            t=fin.t,
            easting=e,
            northing=n,
            heading_deg=self.track.heading_deg,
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


def _ms(tic: float) -> float:
    return (time.perf_counter() - tic) * 1000.0
