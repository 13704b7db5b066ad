"""The search window and sanity checks of the paper's Section III-B: adaptive radius, GPS heading, jump gate, and
the acquisition prior of a GPS-free run (a start position with its uncertainty)."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from spotter.config import LocalizerConfig


class SearchRadius:
    """r = 15·λ + σ_GPS (GPS mode) or 38·λ (GPS-free); λ shrinks ×0.85 per success, grows ×1.30 per failure."""

    def __init__(self, cfg: LocalizerConfig) -> None:
        self.cfg = cfg
        self.scale = cfg.lambda_init

    def radius(self, gps_sigma_m: float | None) -> float:
        """Radius in metres for this frame; None sigma means GPS-free mode."""
        if gps_sigma_m is None:
            return self.cfg.radius_free_m * self.scale
        return self.cfg.radius_gps_m * self.scale + gps_sigma_m

    def record(self, success: bool) -> None:
        """Adapt λ after a frame: shrink on success, widen on failure, within [λ_min, λ_max]."""
        if success:
            self.scale = max(self.cfg.lambda_min, self.scale * self.cfg.lambda_success)
        else:
            self.scale = min(self.cfg.lambda_max, self.scale * self.cfg.lambda_failure)

    def radius_acquire(self, sigma_m: float, growth_m: float) -> float:
        """GPS-free without a track: r = 38·λ + k·σ + growth of the acquisition prior (k = `start_sigma_k`)."""
        return self.cfg.radius_free_m * self.scale + self.cfg.start_sigma_k * sigma_m + growth_m

    def reset(self) -> None:
        """Back to λ_init (a re-acquisition starts the search as wide as the first frame's)."""
        self.scale = self.cfg.lambda_init


@dataclass(frozen=True)
class AcquisitionPrior:
    """Where a GPS-free run searches while it holds no track: a position (UTM metres) with its 1-σ error at time t.

    Not in the paper (whose GPS-free run starts from a known position): the σ of a start a user has (the first GPS
    fix, a typed-in position) widens the search window, r = 38·λ + k·σ + v_max·|t − t0| (the user may have walked
    since the start held), and the first PnP position must lie within k·σ + v_max·|t − t0| + m_PnP of the start.
    t0 None means the first frame's time (set by `anchored`).
    """

    easting: float
    northing: float
    sigma_m: float
    t: float | None = None

    def anchored(self, t: float) -> AcquisitionPrior:
        """The prior with t0 set to `t` when it had none."""
        return self if self.t is not None else AcquisitionPrior(self.easting, self.northing, self.sigma_m, t)

    def moved(self, displacement: np.ndarray) -> AcquisitionPrior:
        """The prior carried along by a displacement in UTM (aligned odometry while the track is being re-acquired)."""
        d = np.asarray(displacement, float)
        return AcquisitionPrior(self.easting + float(d[0]), self.northing + float(d[1]), self.sigma_m, self.t)

    def growth_m(self, t: float, v_max_mps: float) -> float:
        """How far a walker gets from the start between the time it held and t."""
        return v_max_mps * abs(t - (self.t if self.t is not None else t))

    @property
    def centre(self) -> np.ndarray:
        return np.array([self.easting, self.northing])


@dataclass(frozen=True)
class SearchWindow:
    """One frame's candidate region: centre (UTM), radius (m), and whether the street graph constrains it."""

    centre: np.ndarray
    radius_m: float
    along_streets: bool = False
    gate_m: float | None = None  # acquisition: how far from the centre a first PnP position may lie


@dataclass(frozen=True)
class GpsMotion:
    """Heading (deg clockwise from north) and speed (m/s) from recent GPS fixes; heading None if untrusted."""

    heading_deg: float | None
    speed_mps: float | None


class GpsHeading:
    """Walking direction from the GPS displacement over a sliding window (~6 s).

    Velocity is the least-squares slope of position over time in the window. The heading is trusted once the
    net displacement reaches `heading_min_disp_m` (2 m) and also exceeds `heading_trust_se` (3) standard errors
    under the fixes' sigma, so that noise alone (σ = 30 m GPS jitter) does not pass for motion.
    """

    def __init__(self, cfg: LocalizerConfig) -> None:
        self.cfg = cfg
        self.fixes: deque[tuple[float, float, float, float]] = deque()

    def add(self, t: float, easting: float, northing: float, sigma_m: float) -> None:
        self.fixes.append((t, easting, northing, sigma_m))
        while self.fixes and t - self.fixes[0][0] > self.cfg.heading_window_s:
            self.fixes.popleft()

    def clear(self) -> None:
        self.fixes.clear()

    def estimate(self) -> GpsMotion:
        if len(self.fixes) < 2:
            return GpsMotion(None, None)
        a = np.asarray(self.fixes, dtype=np.float64)
        t, xy, sigma = a[:, 0], a[:, 1:3], a[:, 3]
        tc = t - t.mean()
        sxx = float(tc @ tc)
        if sxx <= 0:
            return GpsMotion(None, None)
        vel = tc @ (xy - xy.mean(axis=0)) / sxx
        span = float(t[-1] - t[0])
        disp = float(np.hypot(*vel)) * span
        if not self.cfg.gps_motion_checks:  # the paper's rule alone: trusted after 2 m of displacement
            heading = math.degrees(math.atan2(vel[0], vel[1])) % 360.0
            return GpsMotion(heading if disp >= self.cfg.heading_min_disp_m else None, float(np.hypot(*vel)))
        if float(np.hypot(*vel)) > 2.0 * self.cfg.v_max_mps:
            # twice the fastest motion the engine allows: outlying fixes, not motion (neither is trusted)
            return GpsMotion(None, None)
        # standard error of the slope per axis is sigma/sqrt(Sxx); the displacement over the span scales with it
        disp_se = float(np.sqrt(np.mean(sigma**2) / sxx)) * span
        # the speed is usable when GPS noise moves the window's displacement by less than the trust distance
        speed = float(np.hypot(*vel)) if disp_se < self.cfg.heading_min_disp_m else None
        if disp < max(self.cfg.heading_min_disp_m, self.cfg.heading_trust_se * disp_se):
            return GpsMotion(None, speed)
        return GpsMotion(math.degrees(math.atan2(vel[0], vel[1])) % 360.0, speed)


class GpsConsistency:
    """Whether the filter has drifted away from what the GPS fixes say, judged over a sliding window.

    Not in the paper: a PnP lock on a look-alike facade tens of metres away is self-sustaining (the search is
    centred on the filter and the jump gate rejects the true place). Each GPS fix's offset from the filter is
    kept; when n >= `gps_check_min_fixes` offsets average farther than 3·σ/√n + margin (σ the RMS fix sigma),
    no zero-mean GPS error of that sigma explains it and the filter is declared diverged.
    """

    def __init__(self, cfg: LocalizerConfig) -> None:
        self.cfg = cfg
        self.offsets: deque[tuple[float, float, float, float]] = deque()  # t, d_easting, d_northing, sigma

    def add(self, t: float, fix: np.ndarray, estimate: np.ndarray, sigma_m: float) -> None:
        d = np.asarray(fix, float) - np.asarray(estimate, float)
        self.offsets.append((t, float(d[0]), float(d[1]), float(sigma_m)))
        while self.offsets and t - self.offsets[0][0] > self.cfg.gps_check_window_s:
            self.offsets.popleft()

    def threshold(self) -> float:
        """3·σ_rms/√n + margin over the offsets in the window."""
        sigma = np.asarray([o[3] for o in self.offsets], float)
        return 3.0 * float(np.sqrt(np.mean(sigma**2) / len(sigma))) + self.cfg.gps_check_margin_m

    def diverged(self) -> bool:
        """Whether the filter is disowned (never with `gps_check_min_fixes` 0)."""
        if self.cfg.gps_check_min_fixes <= 0 or len(self.offsets) < self.cfg.gps_check_min_fixes:
            return False
        mean = np.mean([o[1:3] for o in self.offsets], axis=0)
        return float(np.hypot(*mean)) > self.threshold()

    def clear(self) -> None:
        self.offsets.clear()


def angle_diff_deg(a, b):
    """Smallest absolute difference between headings, in [0, 180]."""
    d = (np.asarray(a, float) - np.asarray(b, float) + 180.0) % 360.0 - 180.0
    return np.abs(d)


def gate_threshold_gps(cfg: LocalizerConfig, sigma_gps_m: float, speed_mps: float | None, dt: float) -> float:
    """τ = σ_GPS + min(1.5·v_GPS, v_max)·Δt + m_PnP; an unknown speed counts as v_max."""
    v = cfg.v_max_mps if speed_mps is None else min(cfg.gate_speed_factor * speed_mps, cfg.v_max_mps)
    return sigma_gps_m + v * dt + cfg.gate_margin_m


def gate_threshold_free(cfg: LocalizerConfig, dt_success: float) -> float:
    """τ = v_max·Δt_succ + m_PnP (GPS-free: the time since the last successful localization)."""
    return cfg.v_max_mps * dt_success + cfg.gate_margin_m
