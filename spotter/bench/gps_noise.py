"""Sequence variants for the benchmark: the GPS-noise ablation's inputs, in two protocols, and a sequence's head.

- `with_recorded_gps_noise` (the paper's protocol, Section IV-E, the main table): zero-mean Gaussian noise of σ per
  axis added to each of the sequence's OWN recorded fixes (same fixes, same times; σ = 0 is the recorded GPS), and
  the reported σ of each fix becomes sqrt(σ_recorded² + σ²), the σ of the sum of two independent errors, so the
  localizer's search radius grows with the noise as the paper describes.
- `with_gps_sigma` (a second table, not the paper's protocol): the GPS regenerated from the ground truth with white
  noise σ (bias and multipath off, reported σ = the noise σ), which drops the recorded bias and multipath.

- `sequence_head`: the first seconds of a sequence, for a profile too slow to run whole sequences (the localizer is
  causal, so its output on the head is its output on those frames of the whole sequence).

Frames are not re-rendered: the new folder links the original frames/ and copies camera.json and the ground
truth; only frames.csv is rewritten (deterministic for a seed), and gt.csv for a head.
"""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import numpy as np

from spotter.errors import InputError
from spotter.fileio import atomic_path
from spotter.geo import Projector, utm_epsg_for
from spotter.localize.sequence import read_ground_truth
from spotter.sim.gps import GpsModel, simulate_gps

GPS_COLUMNS = ("gps_lat", "gps_lon", "gps_sigma")
MIN_REPORTED_SIGMA_M = 0.3  # what the simulator's receiver reports at best (a fix is never claimed exact)


def recorded_noise(n_fixes: int, sigma_m: float, seed: int) -> np.ndarray:
    """[n_fixes, 2] east/north offsets (m) added to the recorded fixes in row order: N(0, σ²) per axis from
    numpy's default_rng(seed)."""
    return np.random.default_rng(seed).normal(0.0, sigma_m, size=(n_fixes, 2))


def with_recorded_gps_noise(src: Path, dst: Path, sigma_m: float, seed: int) -> Path:
    """Write DST: SRC's frames (linked) with each recorded GPS fix moved by N(0, σ²) per axis (in the UTM zone of the
    first fix) and its reported σ set to sqrt(σ_recorded² + σ²); frames without a fix keep none; σ = 0 copies SRC's
    frames.csv unchanged."""
    if sigma_m < 0:
        raise InputError(f"GPS sigma must be >= 0, got {sigma_m}")
    header, rows = _read_frames(src)
    if not all(c in header for c in GPS_COLUMNS):
        raise InputError(f"{src / 'frames.csv'}: the recorded-GPS ablation needs {', '.join(GPS_COLUMNS)} columns")
    fixed = [k for k, r in enumerate(rows) if all((r[c] or "").strip() for c in GPS_COLUMNS)]
    if fixed and sigma_m > 0:
        lat0, lon0 = (float(rows[fixed[0]][c]) for c in GPS_COLUMNS[:2])
        proj = Projector(utm_epsg_for(lat0, lon0))
        lat = np.array([float(rows[k]["gps_lat"]) for k in fixed])
        lon = np.array([float(rows[k]["gps_lon"]) for k in fixed])
        recorded = np.array([float(rows[k]["gps_sigma"]) for k in fixed])
        e, n = proj.to_utm(lat, lon)
        noise = recorded_noise(len(fixed), sigma_m, seed)
        lat2, lon2 = proj.to_latlon(np.asarray(e) + noise[:, 0], np.asarray(n) + noise[:, 1])
        reported = np.sqrt(recorded**2 + sigma_m**2)
        for j, k in enumerate(fixed):
            cells = (f"{lat2[j]:.9f}", f"{lon2[j]:.9f}", f"{reported[j]:.2f}")
            rows[k].update(zip(GPS_COLUMNS, cells, strict=True))
    return _write_variant(src, dst, header, rows)


def _read_frames(src: Path) -> tuple[list[str], list[dict[str, str]]]:
    """SRC's frames.csv: its header and rows."""
    with open(src / "frames.csv", newline="") as fh:
        reader = csv.DictReader(fh)
        return list(reader.fieldnames or []), list(reader)


def _write_variant(src: Path, dst: Path, header: list[str], rows: list[dict[str, str]]) -> Path:
    """DST with SRC's frames linked, its camera and ground truth copied and `rows` as frames.csv."""
    dst.mkdir(parents=True, exist_ok=True)
    link = dst / "frames"
    if not link.exists():
        link.symlink_to((src / "frames").resolve(), target_is_directory=True)
    for name in ("camera.json", "gt.csv", "gt.json"):
        if (src / name).is_file():
            shutil.copy(src / name, dst / name)
    with atomic_path(dst / "frames.csv") as tmp, open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=header + [c for c in GPS_COLUMNS if c not in header])
        w.writeheader()
        w.writerows(rows)
    return dst


def with_gps_sigma(src: Path, dst: Path, sigma_m: float, seed: int, rate_hz: float = 1.0) -> Path:
    """Write DST: SRC's frames (linked) with GPS fixes regenerated = ground truth + N(0, σ²) per axis at `rate_hz`."""
    if sigma_m < 0:
        raise InputError(f"GPS sigma must be >= 0, got {sigma_m}")
    header, rows = _read_frames(src)
    truth = {g.frame: g for g in read_ground_truth(src / "gt.csv")}
    missing = [r["frame"] for r in rows if r["frame"].strip() not in truth]
    if missing:
        raise InputError(f"{src / 'gt.csv'}: no ground truth for frame {missing[0]}")
    gt = [truth[r["frame"].strip()] for r in rows]
    proj = Projector(utm_epsg_for(gt[0].lat, gt[0].lon))
    e, n = proj.to_utm(np.array([g.lat for g in gt]), np.array([g.lon for g in gt]))
    model = GpsModel(sigma_m=sigma_m, bias_sigma_m=0.0, multipath=False, rate_hz=rate_hz, report_spread=0.0)
    t = np.array([float(r["t"]) for r in rows])
    has, fix, _ = simulate_gps(model, t, np.stack([e, n], axis=1), np.zeros(len(rows)), np.random.default_rng(seed))
    lat, lon = proj.to_latlon(np.nan_to_num(fix[:, 0]), np.nan_to_num(fix[:, 1]))
    reported = max(sigma_m, MIN_REPORTED_SIGMA_M)
    for k, row in enumerate(rows):
        cells = (f"{lat[k]:.8f}", f"{lon[k]:.8f}", f"{reported:.2f}") if has[k] else ("", "", "")
        row.update(zip(GPS_COLUMNS, cells, strict=True))
    return _write_variant(src, dst, header, rows)


def sequence_head(src: Path, dst: Path, seconds: float) -> Path:
    """Write DST: SRC's frames with t < `seconds` (linked), its ground truth cut to the same frames."""
    if seconds <= 0:
        raise InputError(f"a sequence head must be > 0 s long, got {seconds:g}")
    header, rows = _read_frames(src)
    head = [r for r in rows if float(r["t"]) < seconds]
    if not head:
        raise InputError(f"{src / 'frames.csv'}: no frame in the first {seconds:g} s")
    _write_variant(src, dst, header, head)
    keep = {r["frame"].strip() for r in head}
    with open(src / "gt.csv", newline="") as fh:
        reader = csv.DictReader(fh)
        gt_header, gt_rows = list(reader.fieldnames or []), [r for r in reader if r["frame"].strip() in keep]
    with atomic_path(dst / "gt.csv") as tmp, open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=gt_header)
        w.writeheader()
        w.writerows(gt_rows)
    return dst
