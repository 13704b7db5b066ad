"""Appearance of a capture: sun and shadows, exposure, colour cast, blur, sensor noise and JPEG.

The same city rendered under two appearances differs the way a mapping capture and a later query do.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class Appearance:
    """Lighting and camera-pipeline parameters applied to a render (all deterministic from `seed`)."""

    sun_azimuth_deg: float = 150.0
    sun_elevation_deg: float = 40.0
    ambient: float = 0.72
    diffuse: float = 0.38
    shadow_strength: float = 0.0
    exposure: float = 1.0
    gamma: float = 1.0
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    sky_top: tuple[int, int, int] = (92, 140, 205)
    sky_horizon: tuple[int, int, int] = (190, 210, 230)
    blur_sigma: float = 0.0
    motion_blur_px: float = 0.0
    motion_angle_deg: float = 0.0
    noise_sigma: float = 0.0
    jpeg_quality: int = 0
    seed: int = 0

    @property
    def sun(self) -> np.ndarray:
        """Unit vector towards the sun in world east-north-up."""
        az, el = math.radians(self.sun_azimuth_deg), math.radians(self.sun_elevation_deg)
        return np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])

    @classmethod
    def mapping(cls, rng: np.random.Generator) -> Appearance:
        """A street-view capture: daylight at a random hour, mild colour and exposure variation, JPEG."""
        return cls(
            sun_azimuth_deg=float(rng.uniform(90, 270)),
            sun_elevation_deg=float(rng.uniform(25, 60)),
            ambient=float(rng.uniform(0.6, 0.75)),
            diffuse=float(rng.uniform(0.3, 0.45)),
            shadow_strength=float(rng.uniform(0.0, 0.5)),
            exposure=float(rng.uniform(0.92, 1.08)),
            gamma=float(rng.uniform(0.95, 1.05)),
            tint=tuple(float(v) for v in rng.uniform(0.96, 1.04, 3)),
            noise_sigma=1.0,
            jpeg_quality=90,
            seed=int(rng.integers(2**31 - 1)),
        )

    @classmethod
    def query(cls, rng: np.random.Generator) -> Appearance:
        """A pedestrian's wearable camera: other hour and weather, stronger cast, shadows, blur, noise, JPEG."""
        overcast = rng.random() < 0.35
        return cls(
            sun_azimuth_deg=float(rng.uniform(60, 300)),
            sun_elevation_deg=float(rng.uniform(10, 65)),
            ambient=float(rng.uniform(0.75, 0.9) if overcast else rng.uniform(0.45, 0.65)),
            diffuse=float(rng.uniform(0.05, 0.15) if overcast else rng.uniform(0.4, 0.6)),
            shadow_strength=float(0.0 if overcast else rng.uniform(0.4, 0.9)),
            exposure=float(rng.uniform(0.75, 1.25)),
            gamma=float(rng.uniform(0.85, 1.2)),
            tint=tuple(float(v) for v in rng.uniform(0.88, 1.12, 3)),
            sky_top=(150, 155, 165) if overcast else (85, 135, 210),
            sky_horizon=(200, 202, 206) if overcast else (200, 215, 235),
            blur_sigma=float(rng.uniform(0.3, 1.0)),
            motion_blur_px=float(rng.uniform(0.0, 4.0)),
            motion_angle_deg=float(rng.uniform(0, 180)),
            noise_sigma=float(rng.uniform(2.0, 5.0)),
            jpeg_quality=int(rng.integers(70, 92)),
            seed=int(rng.integers(2**31 - 1)),
        )

    def finish(self, rgb: np.ndarray) -> np.ndarray:
        """Camera pipeline on a lit uint8 RGB image: exposure, tint, gamma (one LUT), blur, noise, JPEG."""
        x = np.arange(256, dtype=np.float64)[:, None] / 255.0
        curve = np.clip(x * self.exposure * np.asarray(self.tint, float)[None, :], 0, 1) ** (1.0 / self.gamma)
        img = cv2.LUT(np.ascontiguousarray(rgb), np.round(255 * curve).astype(np.uint8).reshape(1, 256, 3))
        if self.motion_blur_px >= 1.0:
            n = int(math.ceil(self.motion_blur_px)) * 2 + 1
            kernel = np.zeros((n, n), np.float32)
            a = math.radians(self.motion_angle_deg)
            c = n // 2
            d = self.motion_blur_px / 2
            cv2.line(
                kernel,
                (int(round(c - d * math.cos(a))), int(round(c - d * math.sin(a)))),
                (int(round(c + d * math.cos(a))), int(round(c + d * math.sin(a)))),
                1.0,
                1,
            )
            img = cv2.filter2D(img, -1, kernel / kernel.sum())
        if self.blur_sigma > 0:
            img = cv2.GaussianBlur(img, (0, 0), self.blur_sigma)
        if self.noise_sigma > 0:
            rng = np.random.default_rng(self.seed)
            # drawn at half resolution: demosaicing and JPEG leave sensor noise correlated over ~2 px anyway
            h, w = img.shape[:2]
            half = rng.standard_normal(((h + 1) // 2, (w + 1) // 2, 3), dtype=np.float32)
            noise = cv2.resize(half, (w, h), interpolation=cv2.INTER_NEAREST) * np.float32(self.noise_sigma)
            img = cv2.add(img, noise, dtype=cv2.CV_8U)  # saturating add
        if self.jpeg_quality:
            # channel swaps with cvtColor: the same bytes as copying the reversed views, several times faster
            bgr = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
            ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(self.jpeg_quality)])
            img = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        return img


NEUTRAL = Appearance()
