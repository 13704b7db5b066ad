"""The 2D position Kalman filter of the paper (state: easting, northing) and the odometry-to-UTM alignment.

Predict: random walk, GPS-directed, or odometry rotated into UTM by a Procrustes fit (at least 5 PnP–odometry
pairs spanning `procrustes_min_span_m` of odometry path: 5 m in the paper, 1.5 m by default; the paper fits it once,
this project refits it robustly over a sliding window, and until the pairs fit turns the odometry's recent direction
onto the accepted PnP camera headings). Update: a PnP position with σ_r = clip(3·RMSE/√N, 2, 50).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from spotter.config import LocalizerConfig


def measurement_sigma(cfg: LocalizerConfig, rmse_px: float, n_inliers: int) -> float:
    """σ_r in metres from PnP quality: clip(3·RMSE_px / √N_inliers, 2, 50), at least 2 m · N_ref / N_inliers with
    `sigma_r_ref_inliers` N_ref > 0."""
    raw = cfg.sigma_r_scale * rmse_px / math.sqrt(max(n_inliers, 1))
    if cfg.sigma_r_ref_inliers > 0:
        raw = max(raw, cfg.sigma_r_min_m * cfg.sigma_r_ref_inliers / max(n_inliers, 1))
    return float(np.clip(raw, cfg.sigma_r_min_m, cfg.sigma_r_max_m))


def robust_sigma(cfg: LocalizerConfig, kf: KalmanFilter2D, z: np.ndarray, sigma_r_m: float) -> float:
    """σ_r grown by d / (k·s) when the innovation d = ‖z − x⁻‖ exceeds k·s, s² = σ_KF² + σ_r² (Huber weight,
    k = `innovation_huber_k`; 0 or a smaller innovation: σ_r unchanged)."""
    k = cfg.innovation_huber_k
    if k <= 0:
        return sigma_r_m
    s = math.sqrt(kf.sigma_m**2 + sigma_r_m**2)
    d = float(np.linalg.norm(np.asarray(z, float) - kf.x))
    return sigma_r_m * d / (k * s) if d > k * s else sigma_r_m


def fallback_process_sigma(cfg: LocalizerConfig, dt_success: float, dt: float) -> float:
    """σ_q = v_max·sqrt(Δt_succ·Δt): process noise that grows with the gap since the last success."""
    return cfg.v_max_mps * math.sqrt(max(dt_success, 0.0) * max(dt, 0.0))


class KalmanFilter2D:
    """Position-only Kalman filter with isotropic process and measurement noise."""

    def __init__(self, position: np.ndarray, sigma_p0_m: float) -> None:
        self.x = np.asarray(position, dtype=np.float64).copy()
        self.P = np.eye(2) * sigma_p0_m**2

    def predict(self, sigma_q_m: float, displacement: np.ndarray | None = None) -> None:
        """ĝ⁻ = ĝ + d (d = 0 for a random walk), P⁻ = P + σ_q² I."""
        if displacement is not None:
            self.x = self.x + np.asarray(displacement, dtype=np.float64)
        self.P = self.P + np.eye(2) * sigma_q_m**2

    def updated(self, z: np.ndarray, sigma_r_m: float) -> tuple[np.ndarray, np.ndarray]:
        """The posterior (x⁺, P⁺) for measurement z, without committing it (the jump gate decides)."""
        K = self.P @ np.linalg.inv(self.P + np.eye(2) * sigma_r_m**2)
        x = self.x + K @ (np.asarray(z, dtype=np.float64) - self.x)
        P = (np.eye(2) - K) @ self.P
        return x, P

    def commit(self, x: np.ndarray, P: np.ndarray) -> None:
        """Accept a posterior from `updated`."""
        self.x, self.P = x, P

    @property
    def sigma_m(self) -> float:
        """1-sigma horizontal uncertainty (root of the mean variance)."""
        return float(math.sqrt(np.trace(self.P) / 2.0))


def procrustes_rotation(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """2x2 rotation R minimising Σ‖(dst_i − d̄) − R (src_i − s̄)‖² (Kabsch via SVD, reflections excluded)."""
    a = np.asarray(src, float) - np.mean(src, axis=0)
    b = np.asarray(dst, float) - np.mean(dst, axis=0)
    U, _, Vt = np.linalg.svd(a.T @ b)
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    return Vt.T @ np.diag([1.0, d]) @ U.T


class OdometryAligner:
    """Collects (integrated odometry, PnP position) pairs and fits the rotation R_odo from odometry to UTM.

    With `odometry_window_m` 0 it fits once from the first `procrustes_pairs` pairs spanning `procrustes_min_span_m`
    and freezes (the paper). Otherwise it refits on every new pair over the pairs of the last `odometry_window_m` of
    odometry path: a least-squares fit, then again without the pairs farther than `odometry_inlier_m` from it, kept
    only if enough inliers span enough path. The odometry's heading drifts (about 1.5°/min plus a random walk on the
    simulator), so a frozen R_odo turns every later displacement by the drift since the fit.
    """

    def __init__(self, cfg: LocalizerConfig) -> None:
        self.cfg = cfg
        self.odo_pos = np.zeros(2)
        self.odo_path_m = 0.0
        self.pairs: deque[tuple[np.ndarray, np.ndarray, float]] = deque()
        self.rotation: np.ndarray | None = None
        self.fitted = False  # whether `rotation` comes from the pairs' fit (else from headings, or None)
        self.recent: deque[np.ndarray] = deque()  # the last steps, `odometry_heading_path_m` of path
        self.bootstrap: list[complex] = []  # unit phasors of the heading estimates of R_odo's angle

    def step(self, dx: float, dy: float) -> None:
        """Integrate one odometry displacement (odometry frame)."""
        self.odo_pos = self.odo_pos + (dx, dy)
        self.odo_path_m += math.hypot(dx, dy)
        if self.cfg.odometry_heading_path_m > 0:
            self.recent.append(np.array([dx, dy], dtype=np.float64))
            while len(self.recent) > 1 and _path(list(self.recent)[1:]) >= self.cfg.odometry_heading_path_m:
                self.recent.popleft()

    def add_fix(self, position: np.ndarray, heading_deg: float | None = None) -> None:
        """Pair an accepted PnP position with the odometry position of the same frame; (re)fit when enough. Until
        the pairs are enough, with `odometry_heading_path_m` > 0, the PnP camera heading `heading_deg` stands for
        the walking direction (`heading_rotation`)."""
        window = self.cfg.odometry_window_m
        if self.fitted and window <= 0:
            return
        if not self.fitted and heading_deg is not None:
            self.heading_rotation(heading_deg)
        self.pairs.append((self.odo_pos.copy(), np.asarray(position, float).copy(), self.odo_path_m))
        while window > 0 and self.odo_path_m - self.pairs[0][2] > window:
            self.pairs.popleft()
        src = np.array([p[0] for p in self.pairs])
        dst = np.array([p[1] for p in self.pairs])
        path = np.array([p[2] for p in self.pairs])
        if not self._enough(path):
            return
        rotation = procrustes_rotation(src, dst)
        if window > 0:
            residual = np.linalg.norm((dst - dst.mean(axis=0)) - (src - src.mean(axis=0)) @ rotation.T, axis=1)
            keep = residual <= self.cfg.odometry_inlier_m
            if not self._enough(path[keep]):
                return
            rotation = procrustes_rotation(src[keep], dst[keep])
        self.rotation, self.fitted = rotation, True

    def heading_rotation(self, heading_deg: float) -> None:
        """R_odo before the pairs can be fitted: the angle that turns the direction of the last
        `odometry_heading_path_m` of odometry path onto the camera heading `heading_deg` (a walker looks mostly
        where they walk), averaged over the accepted frames so far (circular mean, so one glance aside is diluted);
        nothing while that much path has not been walked."""
        angle = self.heading_angle(heading_deg)
        if angle is None:
            return
        self.bootstrap.append(complex(math.cos(angle), math.sin(angle)))
        mean = sum(self.bootstrap) / len(self.bootstrap)
        self.rotation = rotation_2d(math.atan2(mean.imag, mean.real))

    def heading_angle(self, heading_deg: float) -> float | None:
        """R_odo's angle (radians) if the last `odometry_heading_path_m` of odometry path went where the camera
        heading `heading_deg` looks; None while that much path has not been walked (or the setting is 0)."""
        if not self.recent or _path(list(self.recent)) < self.cfg.odometry_heading_path_m:
            return None
        return heading_walk_angle(heading_deg, np.sum(self.recent, axis=0))

    def _enough(self, path: np.ndarray) -> bool:
        """At least `procrustes_pairs` pairs spanning `procrustes_min_span_m` of odometry path."""
        return len(path) >= self.cfg.procrustes_pairs and float(path[-1] - path[0]) >= self.cfg.procrustes_min_span_m

    def to_world(self, dx: float, dy: float) -> np.ndarray | None:
        """R_odo·[dx, dy], or None before the alignment exists."""
        if self.rotation is None:
            return None
        return self.rotation @ np.array([dx, dy], dtype=np.float64)


def rotation_2d(angle: float) -> np.ndarray:
    """The 2x2 rotation by `angle` radians (counter-clockwise)."""
    return np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])


def heading_walk_angle(heading_deg: float, walked: np.ndarray) -> float:
    """The angle (radians, counter-clockwise) that turns the odometry direction `walked` [dx, dy] onto the camera
    heading `heading_deg` (degrees clockwise from north): R_odo's angle if the walker looked where they walked."""
    h = math.radians(heading_deg)
    return math.atan2(math.cos(h), math.sin(h)) - math.atan2(float(walked[1]), float(walked[0]))


def _path(steps: list[np.ndarray]) -> float:
    """Length of a run of odometry steps."""
    return float(sum(math.hypot(float(d[0]), float(d[1])) for d in steps))


class GpsTrack:
    """The GPS fixes alone, smoothed: a position filter updated with every fix (σ = `gps_update_sigma_scale` × its
    reported σ, Huber-weighted like the engine's measurements) and predicted by a random walk of the walked
    distance (the odometry step's length; v_max·Δt without odometry).

    Not in the paper, whose SpotterGPS prior is the current GPS reading: until the visual filter holds a position the
    prior (search window, jump gate, reported estimate) is this average. With σ = 30 m fixes the current reading was a
    mean 41 m off on the frames before the filter started (tests/test_localize_seeds.py's sequences); the odometry's
    step length bounds how far the user moved between fixes, so n fixes shrink the prior's σ towards 30/√n.
    """

    def __init__(self, cfg: LocalizerConfig) -> None:
        self.cfg = cfg
        self.kf: KalmanFilter2D | None = None

    def step(self, dt: float, odo: tuple[float, float] | None) -> None:
        """Advance one frame: Δt without odometry (v_max·Δt of walk), else the odometry step's length."""
        if self.kf is not None:
            self.kf.predict(math.hypot(*odo) if odo is not None else self.cfg.v_max_mps * dt)

    def add(self, easting: float, northing: float, sigma_m: float) -> None:
        """Fuse one GPS fix (the first starts the filter at its reported σ)."""
        z = np.array([easting, northing])
        if self.kf is None:
            self.kf = KalmanFilter2D(z, sigma_m)
            return
        sigma = robust_sigma(self.cfg, self.kf, z, self.cfg.gps_update_sigma_scale * sigma_m)
        self.kf.commit(*self.kf.updated(z, sigma))

    def estimate(self) -> tuple[float, float, float] | None:
        """(easting, northing, σ) of the smoothed fixes; None before the first fix."""
        if self.kf is None:
            return None
        return float(self.kf.x[0]), float(self.kf.x[1]), self.kf.sigma_m
