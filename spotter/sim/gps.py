"""GPS receiver model: white noise, a slowly varying bias, and multipath in street canyons, with a reported σ.

Multipath zones come from the city itself: where tall buildings close in (a high mean obstruction
elevation around the receiver) the error grows and so does the σ the receiver reports.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from spotter.mapdata import MapData


@dataclass(frozen=True)
class GpsModel:
    """Error model per axis (metres); `rate_hz` fixes per second (frames in between carry no fix)."""

    sigma_m: float = 5.0
    bias_sigma_m: float = 2.0
    bias_tau_s: float = 60.0
    multipath: bool = True
    multipath_sigma_m: float = 8.0
    multipath_tau_s: float = 8.0
    rate_hz: float = 1.0
    report_spread: float = 0.2


class HeightGrid:
    """Building heights rasterised at 1 m, for canyon (sky obstruction) and inside-a-building queries."""

    def __init__(self, mapdata: MapData, margin_m: float = 60.0, res_m: float = 1.0) -> None:
        x0, y0, x1, y1 = mapdata.bounds()
        self.x0, self.y1, self.res = x0 - margin_m, y1 + margin_m, res_m
        w = int((x1 - x0 + 2 * margin_m) / res_m) + 1
        h = int((y1 - y0 + 2 * margin_m) / res_m) + 1
        self.grid = np.zeros((h, w), np.float32)
        for bld in sorted(mapdata.buildings, key=lambda b: b.height):
            xy = np.asarray(bld.footprint.exterior.coords)[:, :2]
            pts = np.stack([(xy[:, 0] - self.x0) / res_m, (self.y1 - xy[:, 1]) / res_m], 1)
            cv2.fillPoly(self.grid, [np.round(pts * 16).astype(np.int32)], float(bld.height), cv2.LINE_8, 4)

    def height_at(self, xy: np.ndarray) -> np.ndarray:
        """Building height under each point [N,2] (0 outside buildings and outside the grid)."""
        xy = np.atleast_2d(np.asarray(xy, float))
        c = np.floor((xy[:, 0] - self.x0) / self.res).astype(int)
        r = np.floor((self.y1 - xy[:, 1]) / self.res).astype(int)
        ok = (r >= 0) & (r < self.grid.shape[0]) & (c >= 0) & (c < self.grid.shape[1])
        out = np.zeros(len(xy), np.float32)
        out[ok] = self.grid[r[ok], c[ok]]
        return out

    def obstruction_deg(
        self, xy: np.ndarray, antenna_m: float = 1.5, reach_m: float = 60.0, directions: int = 16
    ) -> np.ndarray:
        """Mean elevation (degrees) of the skyline around each point, over `directions` azimuths."""
        xy = np.atleast_2d(np.asarray(xy, float))
        az = np.linspace(0, 2 * math.pi, directions, endpoint=False)
        steps = np.arange(1.0, reach_m, self.res)
        dirs = np.stack([np.sin(az), np.cos(az)], 1)
        pts = xy[:, None, None, :] + dirs[None, :, None, :] * steps[None, None, :, None]
        h = self.height_at(pts.reshape(-1, 2)).reshape(len(xy), directions, len(steps))
        elev = np.degrees(np.arctan2(np.clip(h - antenna_m, 0, None), steps[None, None, :]))
        return elev.max(axis=2).mean(axis=1)


def canyon_intensity(obstruction_deg: np.ndarray) -> np.ndarray:
    """Multipath zone strength in [0, 1]: none under an open sky, full in narrow streets of tall buildings."""
    return np.clip((np.asarray(obstruction_deg) - 30.0) / 20.0, 0.0, 1.0)


def _gauss_markov(rng: np.random.Generator, t: np.ndarray, sigma: float, tau: float) -> np.ndarray:
    """First-order Gauss-Markov process per axis at times t (stationary std `sigma`, correlation time `tau`)."""
    out = np.zeros((len(t), 2))
    if sigma <= 0 or len(t) == 0:
        return out
    out[0] = rng.normal(0, sigma, 2)
    for k in range(1, len(t)):
        a = math.exp(-(t[k] - t[k - 1]) / tau)
        out[k] = a * out[k - 1] + math.sqrt(1 - a * a) * rng.normal(0, sigma, 2)
    return out


def simulate_gps(
    model: GpsModel, t: np.ndarray, xy: np.ndarray, canyon: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fixes for a trajectory: (has_fix [N] bool, fix_xy [N,2] metres, reported σ [N] metres)."""
    t = np.asarray(t, float)
    if model.rate_hz <= 0:
        has = np.zeros(len(t), bool)
    else:
        slot = np.floor(t * model.rate_hz + 1e-9)
        has = np.r_[True, slot[1:] != slot[:-1]] if len(t) else np.zeros(0, bool)
    tf = t[has]
    white = rng.normal(0, model.sigma_m, (len(tf), 2)) if model.sigma_m > 0 else np.zeros((len(tf), 2))
    bias = _gauss_markov(rng, tf, model.bias_sigma_m, model.bias_tau_s)
    c = np.asarray(canyon, float)[has] if model.multipath else np.zeros(len(tf))
    mp = _gauss_markov(rng, tf, model.multipath_sigma_m, model.multipath_tau_s) * c[:, None]
    fix = np.full((len(t), 2), np.nan)
    fix[has] = np.asarray(xy, float)[has] + white + bias + mp
    spread = np.exp(rng.normal(0, model.report_spread, len(tf))) if model.report_spread > 0 else np.ones(len(tf))
    sig = np.sqrt(model.sigma_m**2 + model.bias_sigma_m**2 + (c * model.multipath_sigma_m) ** 2) * spread
    reported = np.full(len(t), np.nan)
    reported[has] = np.maximum(sig, 0.3)
    return has, fix, reported
