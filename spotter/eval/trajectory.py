"""Reading a trajectory CSV written by `spotter localize` (contract columns, plus the optional timing columns)."""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

from spotter.errors import InputError

REQUIRED = ("frame", "t", "easting", "northing", "epsg", "status")


@dataclass(frozen=True)
class PredictedPose:
    frame: str
    t: float
    easting: float | None
    northing: float | None
    epsg: int
    status: str
    ms_total: float | None
    gps_lat: float | None
    gps_lon: float | None
    ms_stages: dict[str, float] = field(default_factory=dict)  # ms per engine stage, from the ms_<stage> columns


def _opt(text: str | None, what: str, where: str) -> float | None:
    if text is None or text.strip() == "":
        return None
    try:
        return float(text)
    except ValueError:
        raise InputError(f"{where}: {what} must be a number, got {text!r}") from None


def read_trajectory(path: str | Path) -> list[PredictedPose]:
    """Rows of a localize CSV; a missing file, missing column or bad number is an InputError naming the row."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    out = []
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        missing = [c for c in REQUIRED if c not in (reader.fieldnames or [])]
        if missing:
            raise InputError(f"{path}: missing column(s) {', '.join(missing)}")
        stage_columns = [c for c in reader.fieldnames or [] if c.startswith("ms_") and c != "ms_total"]
        for i, row in enumerate(reader, start=2):
            where = f"{path} row {i}"
            t = _opt(row["t"], "t", where)
            epsg = _opt(row["epsg"], "epsg", where)
            if t is None or epsg is None:
                raise InputError(f"{where}: t and epsg are required")
            e, n = _opt(row["easting"], "easting", where), _opt(row["northing"], "northing", where)
            if (e is None) != (n is None):
                raise InputError(f"{where}: easting and northing must both be given or both be empty")
            out.append(
                PredictedPose(
                    row["frame"].strip(),
                    t,
                    e,
                    n,
                    int(epsg),
                    row["status"].strip(),
                    _opt(row.get("ms_total"), "ms_total", where),
                    _opt(row.get("gps_lat"), "gps_lat", where),
                    _opt(row.get("gps_lon"), "gps_lon", where),
                    {c[3:]: v for c in stage_columns if (v := _opt(row[c], c, where)) is not None},
                )
            )
    if not out:
        raise InputError(f"{path}: no rows")
    epsgs = {p.epsg for p in out}
    if len(epsgs) != 1:
        raise InputError(f"{path}: rows in several EPSG zones {sorted(epsgs)}")
    return out
