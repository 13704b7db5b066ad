"""Baselines that run here, each producing the localizer's per-frame records (so one writer and one scorer serve all).

- GPS only: the raw fixes, held between fixes.
- Retrieval (the paper's AnyLoc analogues): top-1 global-descriptor match among the database viewpoints, inside
  the GPS prior (AnyLocGPS) or over the whole database (AnyLoc); the estimate is that viewpoint's position.
- Odometry only: odo_dx/odo_dy integrated from the start, then Sim(2)-aligned to ground truth (Umeyama), as the
  paper aligns VO trajectories before computing APE.
Retrieval reuses the localizer's tile store, extractor, global describer and candidate filters.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spotter.config import SpotterConfig
from spotter.errors import InputError
from spotter.geo import Projector
from spotter.localize import retrieval
from spotter.localize.engine import FrameResult
from spotter.localize.kalman import procrustes_rotation
from spotter.localize.run import build_localizer, frame_inputs
from spotter.localize.sequence import GroundTruthPose, Sequence
from spotter.localize.tilestore import TileStore


def _gps_utm(seq: Sequence, epsg: int) -> list[tuple[float, float, float] | None]:
    """Per frame: the GPS fix in UTM (easting, northing, sigma), or None when the frame carries none."""
    proj = Projector(epsg)
    out: list[tuple[float, float, float] | None] = []
    for f in seq.frames:
        if f.gps is None:
            out.append(None)
            continue
        e, n = proj.to_utm(f.gps.lat, f.gps.lon)
        out.append((float(e), float(n), float(f.gps.sigma_m)))
    return out


def held_gps(seq: Sequence, epsg: int) -> list[tuple[float, float, float] | None]:
    """Per frame: the latest GPS fix at or before it (None before the first fix)."""
    held, last = [], None
    for fix in _gps_utm(seq, epsg):
        last = fix if fix is not None else last
        held.append(last)
    return held


def gps_only(seq: Sequence, epsg: int) -> list[FrameResult]:
    """The GPS baseline: each frame's estimate is the latest fix (status `gps_fix` on a fresh one, else `gps_held`)."""
    fresh = _gps_utm(seq, epsg)
    out = []
    for f, fix, held in zip(seq.frames, fresh, held_gps(seq, epsg), strict=True):
        e, n = (held[0], held[1]) if held else (None, None)
        status = "gps_fix" if fix is not None else ("gps_held" if held else "no_prior")
        out.append(FrameResult(f.frame, f.t, e, n, None, status, gps_easting=e, gps_northing=n))
    return out


@dataclass(frozen=True)
class QueryDescriptors:
    """Global descriptors of a sequence's frames with the time spent per frame on features + descriptor."""

    frames: list[str]
    desc: np.ndarray  # [N, D] float32, L2-normalised (zero rows: nothing extracted)
    ms: np.ndarray  # [N] milliseconds

    def save(self, path: Path) -> None:
        np.savez(path, frames=np.array(self.frames), desc=self.desc, ms=self.ms)

    @classmethod
    def load(cls, path: Path) -> QueryDescriptors:
        with np.load(path, allow_pickle=False) as z:
            return cls([str(f) for f in z["frames"]], z["desc"].astype(np.float32), z["ms"].astype(np.float64))


def describe_queries(store: TileStore, seq: Sequence, cfg: SpotterConfig) -> QueryDescriptors:
    """Query features and global descriptor per frame, with the extractor and codebook the database was built with."""
    loc = build_localizer(store, seq, "gps", cfg)
    frames, descs, ms = [], [], []
    for fin in frame_inputs(seq, store.epsg, loc.K):
        tic = time.perf_counter()
        if fin.image is None:
            d = np.zeros(0, np.float32)
        else:
            feats = loc.extractor.extract(fin.image, cfg.features.query_max_keypoints)
            d = loc.describer.describe(fin.image, feats) if len(feats) else np.zeros(0, np.float32)
        ms.append((time.perf_counter() - tic) * 1000.0)
        frames.append(fin.frame)
        descs.append(np.asarray(d, np.float32))
    dim = max((len(d) for d in descs), default=0)
    stacked = np.stack([d if len(d) else np.zeros(dim, np.float32) for d in descs]) if descs else np.zeros((0, 0))
    return QueryDescriptors(frames, stacked.astype(np.float32), np.asarray(ms))


def retrieval_track(
    store: TileStore, seq: Sequence, queries: QueryDescriptors, cfg: SpotterConfig, use_gps: bool
) -> list[FrameResult]:
    """Top-1 viewpoint by global cosine per frame: inside the GPS disc (r = 15·λ0 + σ_GPS) or over all tiles."""
    if queries.frames != [f.frame for f in seq.frames]:
        raise InputError(f"{seq.folder}: stored query descriptors do not match the sequence's frames")
    lc = cfg.localizer
    everything = store.index(sorted(store.keys)) if not use_gps else None
    gps = held_gps(seq, store.epsg)
    out = []
    for k, f in enumerate(seq.frames):
        tic = time.perf_counter()
        desc, fix = queries.desc[k], gps[k]
        e = n = None
        status = "no_candidates"
        if not np.any(desc):
            status = "too_few_inliers"
        elif use_gps and fix is None:
            status = "no_prior"
        else:
            if use_gps:
                radius = lc.radius_gps_m * lc.lambda_init + fix[2]
                index = store.index_around(fix[0], fix[1], radius)
                mask = retrieval.spatial_mask(index, np.array(fix[:2]), radius)
            else:
                index = everything
                mask = np.ones(len(index), bool)
            rows, _ = retrieval.top_k(index, mask, desc, 1)
            if len(rows):
                e, n, status = float(index.easting[rows[0]]), float(index.northing[rows[0]]), "localized"
        ms = {"features": float(queries.ms[k]), "retrieval": (time.perf_counter() - tic) * 1000.0}
        ge, gn = (fix[0], fix[1]) if (use_gps and fix) else (None, None)
        out.append(FrameResult(f.frame, f.t, e, n, None, status, gps_easting=ge, gps_northing=gn, ms=ms))
    return out


def umeyama_sim2(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Scale s, rotation R and translation t minimising Σ‖dst − (s R src + t)‖² (Umeyama 1991, 2D).

    Hand-written on the project's Kabsch rotation: OpenCV's estimateAffinePartial2D is robust-only (RANSAC/LMedS),
    while the paper's alignment is the plain least-squares similarity over all frames.
    """
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    R = procrustes_rotation(src, dst)
    a, b = src - src.mean(axis=0), dst - dst.mean(axis=0)
    var = float(np.sum(a * a))
    s = float(np.sum(b * (a @ R.T)) / var) if var > 0 else 1.0
    t = dst.mean(axis=0) - s * (R @ src.mean(axis=0))
    return s, R, t


def odometry_only(seq: Sequence, truth: list[GroundTruthPose], epsg: int) -> list[FrameResult]:
    """Odometry integrated from the first frame (missing steps count as zero), Sim(2)-aligned to ground truth."""
    by_frame = {g.frame: g for g in truth}
    steps = np.array([f.odo if f.odo is not None else (0.0, 0.0) for f in seq.frames], float)
    track = np.cumsum(steps, axis=0)
    proj = Projector(epsg)
    pairs = [(k, by_frame[f.frame]) for k, f in enumerate(seq.frames) if f.frame in by_frame]
    if len(pairs) < 2:
        raise InputError(f"{seq.folder}: odometry alignment needs at least 2 frames with ground truth")
    e, n = proj.to_utm(np.array([g.lat for _, g in pairs]), np.array([g.lon for _, g in pairs]))
    s, R, t = umeyama_sim2(track[[k for k, _ in pairs]], np.stack([e, n], axis=1))
    aligned = s * track @ R.T + t
    return [
        FrameResult(f.frame, f.t, float(aligned[k, 0]), float(aligned[k, 1]), None, "odometry")
        for k, f in enumerate(seq.frames)
    ]
