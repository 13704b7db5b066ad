"""What a Localizer remembers between the frames of one sequence: the track state.

One typed object holds every field the engine changes from frame to frame (the Kalman filter, the clock, the
acquisition in progress, the estimators that learn from past frames), so that the per-mode policies
(spotter.localize.policies) and the pipeline (spotter.localize.engine) read and change one state, and a test can
build or inspect it directly. Nothing here decides anything mode-specific: the transitions that depend on the mode
(predicting, losing the track, re-acquiring) are the policies'.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from spotter.config import LocalizerConfig
from spotter.localize.kalman import GpsTrack, KalmanFilter2D, OdometryAligner
from spotter.localize.priors import AcquisitionPrior, GpsConsistency, GpsHeading, SearchRadius

Fix = tuple[float, float, float]  # a GPS fix in UTM: easting, northing, 1-σ metres
TimedFix = tuple[float, float, float, float]  # t, easting, northing, sigma
TimedPosition = tuple[float, np.ndarray]  # t, a PnP position (easting, northing)
PendingPosition = tuple[float, np.ndarray, float]  # t, a PnP position, its σ_r (m)


@dataclass
class TrackState:
    """The localizer's state over one sequence.

    - `kf`: the position filter; None while acquiring (no confirmed position yet, or the track was dropped).
    - `t_prev`: the time of the last frame processed; `t_success`: of the last localized frame (the first frame's
      time until one localizes).
    - `heading_deg`: the camera heading of the last localized frame (reported on every frame).
    - `last_fix`: the latest GPS fix seen (t, easting, northing, σ), whatever the mode.
    - `pending`: acquisition, a PnP position (with its time and σ_r) awaiting a second one that agrees with it;
      `agreed`: the pending position a confirming one agreed with, until the filter starts from both;
      `pending_carry`: (its time, the odometry position then, its camera heading, the rotation that carries odometry
      to UTM or None while unknown) for carrying it along the odometry (GPS-free, policies.FreePolicy.carried).
    - `acquire`: GPS-free, the acquisition prior searched around while `kf` is None (None: kidnapped, or GPS mode).
    - `rejected`: GPS-free, the PnP positions the gate rejected in a row while the filter held.
    - `radius`: the adaptive search radius (λ); `aligner`: the odometry-to-UTM rotation; `gps_motion`: motion from
      the GPS fixes; `pnp_motion`: the same estimator over accepted PnP positions; `gps_check`: whether the GPS
      fixes disown the filter; `gps_track`: the GPS fixes smoothed along the walk (GPS mode's prior until the filter
      starts, with `gps_prior_smoothing`).
    """

    radius: SearchRadius
    aligner: OdometryAligner
    gps_motion: GpsHeading
    pnp_motion: GpsHeading
    gps_check: GpsConsistency
    gps_track: GpsTrack
    kf: KalmanFilter2D | None = None
    t_prev: float | None = None
    t_success: float | None = None
    heading_deg: float | None = None
    last_fix: TimedFix | None = None
    pending: PendingPosition | None = None
    agreed: PendingPosition | None = None
    pending_carry: tuple[float, np.ndarray, float | None, np.ndarray | None] | None = None
    acquire: AcquisitionPrior | None = None
    rejected: list[TimedPosition] = field(default_factory=list)

    @classmethod
    def initial(cls, cfg: LocalizerConfig, acquire: AcquisitionPrior | None = None) -> TrackState:
        """The state before the first frame: no filter, λ at its initial value, acquiring around `acquire`."""
        return cls(
            radius=SearchRadius(cfg),
            aligner=OdometryAligner(cfg),
            gps_motion=GpsHeading(cfg),
            pnp_motion=GpsHeading(cfg),
            gps_check=GpsConsistency(cfg),
            gps_track=GpsTrack(cfg),
            acquire=acquire,
        )

    @property
    def tracking(self) -> bool:
        """Whether the filter holds a confirmed position."""
        return self.kf is not None

    def is_backwards(self, t: float) -> bool:
        """Whether a frame at `t` comes before the last one processed."""
        return self.t_prev is not None and t < self.t_prev

    def advance(self, t: float) -> tuple[float, float]:
        """Move the clock to a new frame at `t`: (Δt since the previous frame, 0 on the first; Δt_succ since the
        last success, counted from the first frame until one localizes)."""
        dt = 0.0 if self.t_prev is None else t - self.t_prev
        if self.t_success is None:
            self.t_success = t
        self.t_prev = t
        return dt, t - self.t_success

    def observe(self, t: float, dt: float, gps: Fix | None, odo: tuple[float, float] | None) -> None:
        """Record a frame's own sensor readings, `dt` after the previous frame: its GPS fix (the latest fix, the GPS
        motion and the smoothed GPS track) and its odometry step (integrated by the aligner, walked by the GPS
        track)."""
        self.gps_track.step(dt, odo)
        if gps is not None:
            self.last_fix = (t, *gps)
            self.gps_motion.add(t, *gps)
            self.gps_track.add(*gps)
        if odo is not None:
            self.aligner.step(*odo)

    def accept(
        self,
        t: float,
        z: np.ndarray,
        sigma_r_m: float,
        heading_deg: float,
        posterior: tuple[np.ndarray, np.ndarray] | None,
        sigma_p0_m: float,
        with_odometry: bool,
        v_max_mps: float = 0.0,
    ) -> None:
        """A frame localized at PnP position `z`: start the filter there (σ_p0; with `agreed`, from the two
        agreeing positions, see `start_filter`) or commit the gated `posterior`, pair `z` with the odometry (when the
        frame has odometry), extend the PnP track, end any rejected run, and shrink the search radius."""
        if self.kf is None:
            self.kf = self.start_filter(t, z, sigma_r_m, sigma_p0_m, v_max_mps)
        else:
            self.kf.commit(*posterior)
        if with_odometry:
            self.aligner.add_fix(z, heading_deg)
        self.pnp_motion.add(t, float(z[0]), float(z[1]), sigma_r_m)
        self.rejected.clear()
        self.t_success = t
        self.heading_deg = heading_deg
        self.radius.record(True)

    def start_filter(
        self, t: float, z: np.ndarray, sigma_r_m: float, sigma_p0_m: float, v_max_mps: float
    ) -> KalmanFilter2D:
        """The filter a first accepted position `z` starts: at `z` with σ_p0, or with `agreed` (the pending position
        it confirmed) at that position with its σ_r (at most σ_p0), predicted by a random walk of v_max·Δt to `t`
        and updated with `z` at σ_r: what the two agreeing measurements say together."""
        agreed, self.agreed = self.agreed, None
        if agreed is None:
            return KalmanFilter2D(z, sigma_p0_m)
        t0, z0, sigma0 = agreed
        kf = KalmanFilter2D(z0, min(sigma0, sigma_p0_m))
        kf.predict(v_max_mps * max(t - t0, 0.0))
        kf.commit(*kf.updated(z, sigma_r_m))
        return kf
