"""What differs between the localizer's two modes, one policy object per mode: SpotterGPS (`gps`) and GPS-free
Spotter (`free`).

The engine's pipeline (spotter.localize.engine.Localizer.process) is the same in both modes; for each frame it
asks its policy, in this order:

1. `observe`: the frame's prior, i.e. the GPS fix that stands for its position and the walking motion (GPS), or
   the acquisition prior anchored and carried along the odometry (GPS-free);
2. `predict`: the Kalman prediction's motion (GPS direction or the PnP track; aligned odometry or a random walk);
3. `track_lost`: whether the track is dropped before this frame is searched (GPS fixes that disown the filter;
   too long without a success);
4. `window`: the search window (around the fix, the filter, or the acquisition prior);
5. `gate`: the jump gate's reference position and threshold τ;
6. `rejected`: what a gate rejection means for the track (GPS-free: a run of agreeing rejections loses it).

A policy keeps no state of its own: everything it changes is the track state (spotter.localize.track).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from spotter.config import LocalizerConfig
from spotter.localize.frames import FrameInput
from spotter.localize.kalman import fallback_process_sigma, heading_walk_angle, robust_sigma, rotation_2d
from spotter.localize.priors import (
    AcquisitionPrior,
    GpsMotion,
    SearchWindow,
    gate_threshold_free,
    gate_threshold_gps,
)
from spotter.localize.track import Fix, TrackState

NO_MOTION = GpsMotion(None, None)


@dataclass(frozen=True)
class FramePrior:
    """What a mode knows of a frame before its image is looked at: `fix`, the GPS fix standing for the frame's
    position (GPS mode: the frame's own, or an earlier one's while it has none; GPS-free: None), and `motion`,
    the walking motion from the recent GPS fixes (heading None: untrusted, or GPS-free), which also filters the
    candidates by capture heading."""

    fix: Fix | None
    motion: GpsMotion


@dataclass(frozen=True)
class Gate:
    """The jump gate: a PnP position farther than `threshold_m` from `reference` is rejected (no reference: none
    is)."""

    reference: np.ndarray | None
    threshold_m: float

    def rejects(self, position: np.ndarray) -> bool:
        """Whether `position` lies beyond the gate."""
        return self.reference is not None and float(np.linalg.norm(position - self.reference)) > self.threshold_m


class ModePolicy(ABC):
    """The decisions of one mode over a TrackState; the rule both modes share (acquisition by two agreeing PnP
    positions) lives here."""

    name = ""
    # without a search window (no prior at all): search the whole database (True) or report `no_prior` (False)
    searches_without_prior = False

    def __init__(self, cfg: LocalizerConfig) -> None:
        self.cfg = cfg

    def new_track(self, start: AcquisitionPrior | None) -> TrackState:
        """The track state a run starts with; `start` is the GPS-free acquisition prior."""
        return TrackState.initial(self.cfg)

    @abstractmethod
    def observe(self, state: TrackState, fin: FrameInput) -> FramePrior:
        """This frame's prior (after the track state recorded the frame's GPS fix and odometry)."""

    @abstractmethod
    def predict(self, state: TrackState, fin: FrameInput, prior: FramePrior, dt: float, dt_succ: float) -> None:
        """Kalman prediction of the filter (which exists) from the previous frame to this one."""

    @abstractmethod
    def track_lost(self, state: TrackState, fin: FrameInput, dt_succ: float) -> bool:
        """After the prediction: whether the track is lost, in which case the filter is dropped here."""

    @abstractmethod
    def measure(self, state: TrackState, fin: FrameInput) -> None:
        """After the prediction and the lost-track check, with a filter: fuse the frame's non-visual measurements."""

    @abstractmethod
    def window(self, state: TrackState, prior: FramePrior, t: float) -> SearchWindow | None:
        """This frame's search window; None when there is nothing to centre it on."""

    @abstractmethod
    def gate(
        self,
        state: TrackState,
        prior: FramePrior,
        prev: np.ndarray | None,
        dt: float,
        dt_succ: float,
        window: SearchWindow | None,
    ) -> Gate:
        """The jump gate for this frame's PnP position; `prev` is the filter's position before this frame's
        prediction (None when there was no filter or it was dropped this frame)."""

    def rejected(self, state: TrackState, t: float, z: np.ndarray) -> bool:
        """The gate rejected PnP position `z`: whether that loses the track (then dropped here)."""
        return False

    def confirmed(
        self, state: TrackState, t: float, z: np.ndarray, sigma_r_m: float = 0.0, heading_deg: float | None = None
    ) -> bool:
        """Acquisition: whether z (σ_r `sigma_r_m`) agrees with the pending PnP position (within v_max·Δt +
        `confirm_radius_m` + `confirm_sigma_k`·√(σ_r1² + σ_r2²), at most `confirm_window_s` later; or, later still,
        with where the odometry carried it, see `carried`); if not, z becomes the pending one (with
        `confirm_keep_stronger` only when its σ_r is no larger than the pending one's or that one is older than
        `confirm_window_s`), with its camera heading `heading_deg` for carrying it. On agreement the pending position
        is kept as `agreed` for the filter's start (with `confirm_fused_start`). Always confirmed with
        `confirm_window_s` 0: the paper starts the filter on the first accepted localization."""
        cfg = self.cfg
        if cfg.confirm_window_s <= 0:
            return True
        if state.pending is not None:
            t0, z0, sigma0 = state.pending
            spread = cfg.confirm_radius_m + cfg.confirm_sigma_k * math.hypot(sigma0, sigma_r_m)
            if t - t0 <= cfg.confirm_window_s and float(np.linalg.norm(z - z0)) <= cfg.v_max_mps * (t - t0) + spread:
                state.agreed = state.pending if cfg.confirm_fused_start else None
                state.pending = None
                return True
            carried = self.carried(state, t)
            if carried is not None and float(np.linalg.norm(z - carried[0])) <= spread + carried[1]:
                state.agreed = (t, carried[0], sigma0 + carried[1]) if cfg.confirm_fused_start else None
                state.pending = None
                return True
        if (
            state.pending is None
            or not cfg.confirm_keep_stronger
            or t - state.pending[0] > cfg.confirm_window_s
            or sigma_r_m <= state.pending[2]
        ):
            state.pending = (t, z.copy(), float(sigma_r_m))
            al = state.aligner
            state.pending_carry = (t, al.odo_pos.copy(), heading_deg, al.rotation)
        return False

    def carried(self, state: TrackState, t: float) -> tuple[np.ndarray, float] | None:
        """Where the odometry has carried the pending PnP position by `t`, with the extra reach its heading error
        allows; None (the default: SpotterGPS) when it is not carried."""
        return None


class GpsPolicy(ModePolicy):
    """SpotterGPS: each frame's GPS fix is its prior.

    Window: 15·λ + σ around the fix fused with the filter (`fuse_gps_prior`), else the fix, else (a frame without a
    fix once the filter holds) the filter. Until the filter exists a frame without a fix uses the latest fix, its σ
    grown by v_max·age. Prediction: the aligned odometry (`gps_odometry_prediction`), else along the trusted GPS
    heading, else the recent PnP track (`track_prediction`), else a random walk of v_max·Δt. Measurements: the PnP
    position, and each frame's own fix (`gps_update`). Gate: τ = min(σ_GPS, σ_KF) + min(1.5·v, v_max)·Δt + 22 m from
    the filter's position (from the fix before the filter exists). Lost track: the fixes persistently disown the
    filter (GpsConsistency); the filter is dropped and the search restarts at λ_init.
    """

    name = "gps"
    searches_without_prior = False

    def observe(self, state: TrackState, fin: FrameInput) -> FramePrior:
        """The frame's fix (held or aged when it has none, see `aged_fix`) and the GPS motion."""
        fix = fin.gps
        if state.kf is None and self.cfg.gps_prior_smoothing and state.gps_track.estimate() is not None:
            fix = state.gps_track.estimate()
        elif fix is None and (state.kf is None or self.cfg.hold_gps_fix):
            fix = self.aged_fix(state, fin.t)
        return FramePrior(fix, state.gps_motion.estimate())

    def aged_fix(self, state: TrackState, t: float) -> Fix | None:
        """The latest GPS fix standing in for a missing one, its σ grown by v_max·age (`hold_gps_fix`: with the σ
        it reported); None before any fix."""
        if state.last_fix is None:
            return None
        t_fix, e, n, sigma = state.last_fix
        return e, n, sigma + (0.0 if self.cfg.hold_gps_fix else self.cfg.v_max_mps * (t - t_fix))

    def prediction_motion(self, state: TrackState, t: float, gps_motion: GpsMotion) -> GpsMotion:
        """GPS motion when its heading is trusted; else, if enabled, the motion of the recent accepted PnP track.

        Not in the paper: with noisy GPS (σ = 30 m) the GPS heading is never trusted and the random walk makes the
        filter trail a walking user by about a metre and drift further in every gap; the filter's own track
        (trusted by the same 2 m / standard-error rule, and only while fresh) gives the direction instead.
        """
        if gps_motion.heading_deg is not None or not self.cfg.track_prediction:
            return gps_motion
        fixes = state.pnp_motion.fixes
        if not fixes or t - fixes[-1][0] > self.cfg.heading_window_s:
            return gps_motion
        return state.pnp_motion.estimate()

    def predict(self, state: TrackState, fin: FrameInput, prior: FramePrior, dt: float, dt_succ: float) -> None:
        """The aligned odometry step (σ_q `sigma_q_odo_m`; R_odo fitted from pairs) with `gps_odometry_prediction`;
        else σ_q = v_max·Δt, displaced by speed (at most v_max) × Δt along the prediction motion's heading."""
        # a fitted R_odo only: on tests/test_localize_seeds.py's sequences the one from PnP headings (GPS-free's, until
        # the pairs fit) took Eixample seq_003 from R@10 m 0.90 to 0.73 at σ 0, where the GPS-directed one held
        aligned = fin.odo is not None and self.cfg.gps_odometry_prediction and state.aligner.fitted
        step = state.aligner.to_world(*fin.odo) if aligned else None
        if step is not None:
            state.kf.predict(self.cfg.sigma_q_odo_m, step)
            return
        motion = self.prediction_motion(state, fin.t, prior.motion)
        sigma_q = self.cfg.v_max_mps * dt
        disp = None
        if motion.heading_deg is not None and motion.speed_mps is not None:
            v = min(motion.speed_mps, self.cfg.v_max_mps)
            h = np.radians(motion.heading_deg)
            disp = np.array([v * dt * np.sin(h), v * dt * np.cos(h)])
        state.kf.predict(sigma_q, disp)

    def track_lost(self, state: TrackState, fin: FrameInput, dt_succ: float) -> bool:
        """Only a frame with its own fix can disown the filter (see `diverged`)."""
        return fin.gps is not None and self.diverged(state, fin.t, fin.gps)

    def diverged(self, state: TrackState, t: float, fix: Fix) -> bool:
        """Add the fix's offset from the filter; when the fixes disown the filter, re-acquire: drop the filter,
        the consistency window and the PnP track, and reset the search radius."""
        state.gps_check.add(t, np.array(fix[:2]), state.kf.x, fix[2])
        if not state.gps_check.diverged():
            return False
        state.kf = None
        state.gps_check.clear()
        state.pnp_motion.clear()
        state.radius.reset()
        return True

    def measure(self, state: TrackState, fin: FrameInput) -> None:
        """With `gps_update`: the frame's own fix is a measurement of the filter, σ = `gps_update_sigma_scale` × the
        fix's σ, down-weighted like a PnP position when it lies far off (`robust_sigma`: a multipath jump); a held or
        aged fix is not (it was fused when it arrived)."""
        if fin.gps is None or not self.cfg.gps_update:
            return
        z = np.array(fin.gps[:2])
        sigma = robust_sigma(self.cfg, state.kf, z, self.cfg.gps_update_sigma_scale * fin.gps[2])
        state.kf.commit(*state.kf.updated(z, sigma))

    def window(self, state: TrackState, prior: FramePrior, t: float) -> SearchWindow | None:
        """A disc of 15·λ + σ around the fix (fused with the filter), the fix, or the filter."""
        fix, kf = prior.fix, state.kf
        if fix is not None and kf is not None and self.cfg.fuse_gps_prior:
            centre, sigma = fuse_gaussians(np.array(fix[:2]), fix[2], kf.x, kf.sigma_m)
        elif fix is not None:
            centre, sigma = np.array(fix[:2]), fix[2]
        elif kf is not None:
            centre, sigma = kf.x.copy(), kf.sigma_m
        else:
            return None
        return SearchWindow(centre, state.radius.radius(sigma))

    def gate(
        self,
        state: TrackState,
        prior: FramePrior,
        prev: np.ndarray | None,
        dt: float,
        dt_succ: float,
        window: SearchWindow | None,
    ) -> Gate:
        """τ = σ + min(1.5·v_GPS, v_max)·Δt + 22 m, σ the fix's, or the filter's when tighter
        (`gate_filter_sigma`); from the filter's position, or the fix's before the filter exists."""
        # not in the paper: once the filter is tighter than the fix, its own sigma bounds the jump (with σ = 30 m
        # GPS the paper's τ passes look-alike facades 30-50 m from a well-tracked position)
        fix = prior.fix
        own = state.kf.sigma_m if state.kf is not None and self.cfg.gate_filter_sigma else None
        sigmas = [s for s in (fix[2] if fix is not None else None, own) if s is not None]
        tau = gate_threshold_gps(self.cfg, min(sigmas, default=0.0), prior.motion.speed_mps, dt)
        if prev is not None:
            return Gate(prev, tau)
        return Gate(np.array(fix[:2]) if fix is not None else None, tau)


class FreePolicy(ModePolicy):
    """GPS-free Spotter: the prior is the filter, or while acquiring the acquisition prior (a start, or the place
    the track was lost), or nothing (kidnapped: global retrieval over the database).

    Window: 38·λ around the filter along the street graph; acquiring, a disc of 38·λ + k·σ + v_max·Δt around the
    prior (k = `start_sigma_k`), whose first PnP position must lie within k·σ + v_max·Δt + 22 m of it. Prediction:
    the aligned odometry (σ_q `sigma_q_odo_m`), else a random walk of v_max·√(Δt_succ·Δt). Gate: τ = v_max·Δt_succ
    + 22 m from the filter. Lost track: `lost_after_s` without a success, or `lost_rejections` rejected PnP positions
    in a row that agree with each other; re-acquired from the filter's last position (`lose_track`).
    """

    name = "free"
    searches_without_prior = True

    def new_track(self, start: AcquisitionPrior | None) -> TrackState:
        """Acquiring around `start` (None: kidnapped)."""
        return TrackState.initial(self.cfg, start)

    def observe(self, state: TrackState, fin: FrameInput) -> FramePrior:
        """Anchor the acquisition prior at the first frame's time and, while acquiring, carry it along the aligned
        odometry; no fix, no GPS motion."""
        if state.kf is None:
            self.carry_rotation(state)
        if state.acquire is not None:
            state.acquire = state.acquire.anchored(fin.t)
            if fin.odo is not None and state.kf is None and state.aligner.rotation is not None:
                state.acquire = state.acquire.moved(state.aligner.to_world(*fin.odo))
        return FramePrior(None, NO_MOTION)

    def predict(self, state: TrackState, fin: FrameInput, prior: FramePrior, dt: float, dt_succ: float) -> None:
        """The aligned odometry step, else a random walk growing with the time since the last success."""
        disp = None if fin.odo is None else state.aligner.to_world(*fin.odo)
        if disp is not None:
            state.kf.predict(self.cfg.sigma_q_odo_m, disp)
        else:
            state.kf.predict(fallback_process_sigma(self.cfg, dt_succ, dt))

    def measure(self, state: TrackState, fin: FrameInput) -> None:
        """No measurement besides the PnP position (the odometry is the prediction)."""

    def track_lost(self, state: TrackState, fin: FrameInput, dt_succ: float) -> bool:
        """Lost after more than `lost_after_s` without a success (never with 0)."""
        if dt_succ > self.cfg.lost_after_s > 0:
            self.lose_track(state, fin.t)
            return True
        return False

    def window(self, state: TrackState, prior: FramePrior, t: float) -> SearchWindow | None:
        """38·λ around the filter along the streets; acquiring, 38·λ + k·σ + growth around the prior with a gate of
        k·σ + v_max·Δt + 22 m (growth: v_max·Δt with `acquire_window_growth`, else 0); kidnapped, None."""
        cfg = self.cfg
        if state.kf is not None:
            return SearchWindow(state.kf.x.copy(), state.radius.radius(None), along_streets=True)
        if state.acquire is not None:
            sigma, growth = state.acquire.sigma_m, state.acquire.growth_m(t, cfg.v_max_mps)
            gate = cfg.start_sigma_k * sigma + growth + cfg.gate_margin_m
            reach = growth if cfg.acquire_window_growth else 0.0
            return SearchWindow(state.acquire.centre, state.radius.radius_acquire(sigma, reach), gate_m=gate)
        return None

    def gate(
        self,
        state: TrackState,
        prior: FramePrior,
        prev: np.ndarray | None,
        dt: float,
        dt_succ: float,
        window: SearchWindow | None,
    ) -> Gate:
        """Acquiring: the acquisition window's own gate around its centre; tracking: τ = v_max·Δt_succ + 22 m from
        the filter (kidnapped: no reference, nothing is gated)."""
        if prev is None and window is not None and window.gate_m is not None:
            return Gate(window.centre, window.gate_m)
        return Gate(prev, gate_threshold_free(self.cfg, dt_succ))

    def carried(self, state: TrackState, t: float) -> tuple[np.ndarray, float] | None:
        """Past `confirm_window_s` and up to `confirm_odometry_s` after it was found, the pending PnP position moved
        by the odometry walked since, rotated by R_odo or, before R_odo exists, by the pending frame's camera heading
        against the direction of the first `odometry_heading_path_m` walked since (a walker looks mostly where they
        walk); the extra reach is half the path walked since (a heading about 30° off). A single right position then
        waits for a second one through a gap of PnP positions instead of expiring: `tests/test_localize_seeds.py`'s
        Eixample seq_003 found one 0.7 m off on frame 1 and the next right one 8 s later."""
        carry, pending, cfg = state.pending_carry, state.pending, self.cfg
        if carry is None or pending is None or carry[0] != pending[0] or t - pending[0] > cfg.confirm_odometry_s:
            return None
        moved = state.aligner.odo_pos - carry[1]
        rotation = carry[3]
        if rotation is None:
            return None
        return pending[1] + rotation @ moved, 0.5 * float(np.linalg.norm(moved))

    def carry_rotation(self, state: TrackState) -> None:
        """Acquiring, once `odometry_heading_path_m` of odometry was walked since the pending PnP position: the rotation
        that turns that walk's direction onto the pending frame's camera heading (for `carried`)."""
        carry = state.pending_carry
        if carry is None or carry[3] is not None or carry[2] is None or self.cfg.odometry_heading_path_m <= 0:
            return
        moved = state.aligner.odo_pos - carry[1]
        if float(np.linalg.norm(moved)) < self.cfg.odometry_heading_path_m:
            return
        state.pending_carry = (*carry[:3], rotation_2d(heading_walk_angle(carry[2], moved)))

    def rejected(self, state: TrackState, t: float, z: np.ndarray) -> bool:
        """While tracking, a run of agreeing rejections (`disowned`) loses the track, re-acquired around both."""
        if state.kf is not None and self.disowned(state, t, z):
            self.lose_track(state, t, z)
            return True
        return False

    def disowned(self, state: TrackState, t: float, z: np.ndarray) -> bool:
        """Add z to the run of rejected PnP positions; whether the last `lost_rejections` of them agree with each
        other (each within v_max·Δt + `confirm_radius_m` of this one): a place seen again and again that the filter
        denies, i.e. the filter is the outlier."""
        n = self.cfg.lost_rejections
        state.rejected = [*state.rejected[-(n - 1) :], (t, z.copy())] if n > 1 else [(t, z.copy())]
        if n <= 0 or len(state.rejected) < n:
            return False
        reach = [self.cfg.v_max_mps * (t - t0) + self.cfg.confirm_radius_m for t0, _ in state.rejected]
        return all(float(np.linalg.norm(z - z0)) <= r for (_, z0), r in zip(state.rejected, reach, strict=True))

    def lose_track(self, state: TrackState, t: float, seen: np.ndarray | None = None) -> None:
        """Drop the filter and re-acquire from its last position, σ = the filter's σ + v_max·Δt_succ, widened to
        reach `seen` (the place the rejected PnP positions agreed on) when given."""
        kf = state.kf
        sigma = kf.sigma_m + self.cfg.v_max_mps * (t - state.t_success)
        if seen is not None:
            sigma += float(np.linalg.norm(seen - kf.x)) / max(self.cfg.start_sigma_k, 1e-9)
        state.acquire = AcquisitionPrior(float(kf.x[0]), float(kf.x[1]), sigma, t)
        state.kf = None
        state.pending = None
        state.rejected.clear()
        state.pnp_motion.clear()


POLICIES: dict[str, type[ModePolicy]] = {"gps": GpsPolicy, "free": FreePolicy}


def policy_for(mode: str, cfg: LocalizerConfig) -> ModePolicy:
    """The policy of `mode` (one of POLICIES)."""
    return POLICIES[mode](cfg)


def fuse_gaussians(a: np.ndarray, sigma_a: float, b: np.ndarray, sigma_b: float) -> tuple[np.ndarray, float]:
    """Product of two isotropic Gaussians: inverse-variance weighted mean and the combined sigma."""
    va, vb = max(sigma_a, 1e-6) ** 2, max(sigma_b, 1e-6) ** 2
    w = vb / (va + vb)
    return w * np.asarray(a, float) + (1.0 - w) * np.asarray(b, float), float(np.sqrt(va * vb / (va + vb)))
