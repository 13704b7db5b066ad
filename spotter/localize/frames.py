"""The localizer's per-frame records: what the engine is given for a frame and what it reports for it."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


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
