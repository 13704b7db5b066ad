"""The imagery contract: a viewpoint to fetch, the crop that comes back, and the provider interface.

Every provider (`gsv`, `folder`, `sim`) returns crops with a full camera (intrinsics and pose in the
region's UTM frame, camera centre z = height above ground), so later stages never ask where a crop
came from.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from spotter.camera import Camera


@dataclass(frozen=True)
class Viewpoint:
    """One requested crop: a sample position on the road graph and a viewing direction."""

    sample_id: str
    easting: float
    northing: float
    heading_deg: float
    pitch_deg: float
    fov_deg: float
    width: int
    height: int
    is_intersection: bool
    tile_id: str = ""

    @property
    def id(self) -> str:
        """Stable viewpoint id: the sample id plus the heading, e.g. 's3f2a..._h090'."""
        return f"{self.sample_id}_h{int(round(self.heading_deg)) % 360:03d}"


@dataclass
class Crop:
    """A fetched street-level crop and where it was taken (after snapping to the real pano)."""

    viewpoint: Viewpoint
    image: np.ndarray  # HxWx3 uint8 RGB
    camera: Camera
    pano_id: str = ""
    capture_date: str = ""
    depth: np.ndarray | None = None  # HxW float32 z-depth in metres, only where a source knows it
    instance: np.ndarray | None = None  # HxW int32 (sim ground truth: building index >= 0)


class FetchError(RuntimeError):
    """A viewpoint that could not be fetched; `reason` is short and machine-readable."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


class ImageryProvider(Protocol):
    """Fetches crops. Implementations: gsv (HTTP API), folder (posed photos), sim (simulator)."""

    name: str

    def fetch(self, viewpoint: Viewpoint) -> Crop:
        """Return the crop for a viewpoint or raise FetchError."""
        ...
