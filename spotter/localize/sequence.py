"""Query sequences on disk: camera.json + frames.csv (+ frames/) in, and the separate gt.csv.

Parsing is strict about structure (columns, numbers, files, intrinsics) and raises InputError naming the
file and row; per-frame absences (no GPS, no odometry) are allowed and recorded as None.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path

from spotter.camera import Intrinsics
from spotter.errors import InputError

FRAME_COLUMNS = ("frame", "t", "image")
GPS_COLUMNS = ("gps_lat", "gps_lon", "gps_sigma")
ODO_COLUMNS = ("odo_dx", "odo_dy")
GT_COLUMNS = ("frame", "t", "lat", "lon")


@dataclass(frozen=True)
class GpsFix:
    """One GPS reading in degrees with its 1-sigma horizontal uncertainty in metres."""

    lat: float
    lon: float
    sigma_m: float


@dataclass(frozen=True)
class Frame:
    """One query frame: id, time (s), image path, and the optional GPS fix and odometry step (m)."""

    frame: str
    t: float
    image: Path
    gps: GpsFix | None
    odo: tuple[float, float] | None


@dataclass
class Sequence:
    """A parsed sequence folder."""

    folder: Path
    intrinsics: Intrinsics
    frames: list[Frame]

    @property
    def has_gps(self) -> bool:
        """Whether any frame carries a GPS fix."""
        return any(f.gps is not None for f in self.frames)


@dataclass(frozen=True)
class GroundTruthPose:
    frame: str
    t: float
    lat: float
    lon: float
    heading_deg: float | None


def read_camera(path: Path) -> Intrinsics:
    """camera.json -> Intrinsics, with every field present, numeric and positive where it must be."""
    if not path.is_file():
        raise InputError(f"{path}: camera file not found")
    try:
        data = json.loads(path.read_bytes())
    except UnicodeDecodeError:
        raise InputError(f"{path}: not UTF-8 JSON") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected an object with width, height, fx, fy, cx, cy")
    missing = [k for k in ("width", "height", "fx", "fy", "cx", "cy") if k not in data]
    if missing:
        raise InputError(f"{path}: missing {', '.join(missing)}")
    vals = {}
    for k in ("width", "height", "fx", "fy", "cx", "cy"):
        v = data[k]
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise InputError(f"{path}: {k} must be a number, got {v!r}")
        vals[k] = float(v)
    for k in ("width", "height", "fx", "fy"):
        if vals[k] <= 0:
            raise InputError(f"{path}: {k} must be positive, got {data[k]!r}")
    if vals["width"] != int(vals["width"]) or vals["height"] != int(vals["height"]):
        raise InputError(f"{path}: width and height must be whole pixels")
    return Intrinsics(int(vals["width"]), int(vals["height"]), vals["fx"], vals["fy"], vals["cx"], vals["cy"])


def read_sequence(folder: str | Path) -> Sequence:
    """Parse and validate a sequence folder (DESIGN.md format)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"sequence folder not found: {folder}")
    intr = read_camera(folder / "camera.json")
    path = folder / "frames.csv"
    rows = _read_csv(path, FRAME_COLUMNS)
    frames = []
    for lineno, row in rows:
        where = f"{path} row {lineno}"
        t = _number(row["t"], "t", where)
        image = folder / row["image"].strip()
        if not row["image"].strip():
            raise InputError(f"{where}: image is empty")
        if not image.is_file():
            raise InputError(f"{where}: image not found: {row['image'].strip()}")
        if frames and t <= frames[-1].t:
            raise InputError(f"{where}: t {t:g} is not after the previous t {frames[-1].t:g} (time must increase)")
        frames.append(Frame(row["frame"].strip(), t, image, _gps(row, where), _odo(row, where)))
    if not frames:
        raise InputError(f"{path}: no frames")
    return Sequence(folder, intr, frames)


def read_ground_truth(path: str | Path) -> list[GroundTruthPose]:
    """gt.csv -> poses (frame, t, lat, lon, optional heading)."""
    path = Path(path)
    out = []
    for lineno, row in _read_csv(path, GT_COLUMNS):
        where = f"{path} row {lineno}"
        lat, lon = _number(row["lat"], "lat", where), _number(row["lon"], "lon", where)
        if not (-90 <= lat <= 90 and -180 <= lon <= 180):
            raise InputError(f"{where}: lat/lon out of range ({lat}, {lon})")
        h = row.get("heading_deg")
        heading = _number(h, "heading_deg", where) if h not in (None, "") else None
        out.append(GroundTruthPose(row["frame"].strip(), _number(row["t"], "t", where), lat, lon, heading))
    return out


def _read_csv(path: Path, required: tuple[str, ...]) -> list[tuple[int, dict[str, str]]]:
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: not UTF-8 text (bad byte at offset {exc.start})") from None
    reader = csv.DictReader(io.StringIO(text, newline=""))
    try:
        header = [h.strip() for h in (reader.fieldnames or [])]
        missing = [c for c in required if c not in header]
        if missing:
            raise InputError(f"{path}: missing column(s) {', '.join(missing)}")
        reader.fieldnames = header
        rows = []
        for i, row in enumerate(reader, start=2):
            if None in row or any(row.get(c) is None for c in required):
                raise InputError(f"{path} row {i}: wrong number of cells")
            rows.append((i, row))
    except csv.Error as exc:
        raise InputError(f"{path}: not a CSV file ({exc})") from None
    seen: set[str] = set()
    for i, row in rows:
        key = row["frame"].strip()
        if not key:
            raise InputError(f"{path} row {i}: frame is empty")
        if key in seen:
            raise InputError(f"{path} row {i}: duplicate frame '{key}'")
        seen.add(key)
    return rows


def _number(text: str | None, name: str, where: str) -> float:
    try:
        v = float(text)
    except (TypeError, ValueError):
        raise InputError(f"{where}: {name} must be a number, got {text!r}") from None
    if not math.isfinite(v):
        raise InputError(f"{where}: {name} must be finite, got {text!r}")
    return v


def _optional(row: dict[str, str], names: tuple[str, ...], where: str) -> list[float] | None:
    cells = [(row.get(n) or "").strip() for n in names]
    if not any(cells):
        return None
    if not all(cells):
        empty = [n for n, c in zip(names, cells, strict=True) if not c]
        raise InputError(f"{where}: {', '.join(empty)} empty while {names[0]} group is partly given")
    return [_number(c, n, where) for c, n in zip(cells, names, strict=True)]


def _gps(row: dict[str, str], where: str) -> GpsFix | None:
    vals = _optional(row, GPS_COLUMNS, where)
    if vals is None:
        return None
    lat, lon, sigma = vals
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise InputError(f"{where}: gps_lat/gps_lon out of range ({lat}, {lon})")
    if sigma < 0:
        raise InputError(f"{where}: gps_sigma must be >= 0, got {sigma}")
    return GpsFix(lat, lon, sigma)


def _odo(row: dict[str, str], where: str) -> tuple[float, float] | None:
    vals = _optional(row, ODO_COLUMNS, where)
    return None if vals is None else (vals[0], vals[1])
