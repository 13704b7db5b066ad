"""The `folder` provider: a folder of posed photos (`images/` + `poses.csv`, DESIGN.md's columns).

Each row gives the pinhole intrinsics, the camera centre (easting, northing, up) in one EPSG and the
world-to-camera rotation R (OpenCV camera axes, world east-north-up): x_cam = R (X - C). Every row is
checked when the folder is opened, so a bad file fails before a build starts, naming file and line.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from pyproj import CRS
from pyproj.exceptions import CRSError

from spotter.camera import Camera, Intrinsics, Pose, heading_from_rotation
from spotter.errors import InputError
from spotter.geo import tile_id
from spotter.imagery.base import Crop, FetchError, Viewpoint

ROTATION = [f"r{i}{j}" for i in range(3) for j in range(3)]
COLUMNS = ["image", "width", "height", "fx", "fy", "cx", "cy", "epsg", "easting", "northing", "up", *ROTATION]
ORTHONORMAL_TOL = 1e-4


@dataclass(frozen=True)
class PosedPhoto:
    """One row of poses.csv, parsed and checked."""

    sample_id: str
    image: Path
    line: int
    intrinsics: Intrinsics
    pose: Pose
    epsg: int

    @property
    def pitch_deg(self) -> float:
        return math.degrees(math.asin(float(np.clip(self.pose.R[2, 2], -1.0, 1.0))))


class FolderProvider:
    """Posed photos from a folder; `viewpoints()` lists one per photo, `fetch()` returns it with its camera."""

    name = "folder"

    def __init__(self, path: str | Path, tile_size_m: float = 250.0) -> None:
        self.path = Path(path)
        self.tile_size_m = float(tile_size_m)
        self.csv_path = self.path / "poses.csv"
        if not self.path.is_dir():
            raise InputError(f"imagery folder not found: {self.path}")
        if not self.csv_path.is_file():
            raise InputError(f"{self.path}: no poses.csv (a posed-photo folder holds images/ and poses.csv)")
        self._photos = read_poses(self.csv_path)
        self.epsg = next(iter(self._photos.values())).epsg

    def __repr__(self) -> str:
        return f"FolderProvider({str(self.path)!r}, photos={len(self._photos)})"

    def photos(self) -> list[PosedPhoto]:
        """All photos in file order."""
        return list(self._photos.values())

    def viewpoints(self) -> list[Viewpoint]:
        """One viewpoint per photo: sample id from the image name, heading and pitch from R, the tile id."""
        return [self._viewpoint(p) for p in self._photos.values()]

    def fetch(self, viewpoint: Viewpoint) -> Crop:
        """The photo of `viewpoint.sample_id` as RGB, with its intrinsics and pose."""
        photo = self._photos.get(viewpoint.sample_id)
        if photo is None:
            raise FetchError("unknown_viewpoint", f"no photo named {viewpoint.sample_id} in {self.csv_path}")
        bgr = cv2.imread(str(photo.image), cv2.IMREAD_COLOR)
        where = f"{self.csv_path}: line {photo.line}"
        if bgr is None:
            raise InputError(f"{where}: cannot read image {photo.image}")
        h, w = bgr.shape[:2]
        if (w, h) != (photo.intrinsics.width, photo.intrinsics.height):
            raise InputError(
                f"{where}: image {photo.image.name} is {w}x{h} but poses.csv says "
                f"{photo.intrinsics.width}x{photo.intrinsics.height}"
            )
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        return Crop(viewpoint=viewpoint, image=rgb, camera=Camera(photo.intrinsics, photo.pose))

    def _viewpoint(self, p: PosedPhoto) -> Viewpoint:
        e, n = float(p.pose.C[0]), float(p.pose.C[1])
        return Viewpoint(
            sample_id=p.sample_id, easting=e, northing=n, heading_deg=heading_from_rotation(p.pose.R),
            pitch_deg=p.pitch_deg, fov_deg=p.intrinsics.hfov_deg, width=p.intrinsics.width,
            height=p.intrinsics.height, is_intersection=False, tile_id=tile_id(p.epsg, e, n, self.tile_size_m),
        )  # fmt: skip


def read_poses(csv_path: Path) -> dict[str, PosedPhoto]:
    """Parse and check every row of poses.csv; keyed by sample id (the image path without its suffix)."""
    folder = csv_path.parent
    with open(csv_path, newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        header = [c.strip() for c in (reader.fieldnames or [])]
        missing = [c for c in COLUMNS if c not in header]
        if missing:
            raise InputError(f"{csv_path}: missing columns: {', '.join(missing)}")
        reader.fieldnames = header
        photos: dict[str, PosedPhoto] = {}
        for row in reader:
            photo = _parse_row(row, reader.line_num, csv_path, folder)
            if photo.sample_id in photos:
                raise InputError(f"{csv_path}: line {reader.line_num}: image {row['image']} is listed twice")
            photos[photo.sample_id] = photo
    if not photos:
        raise InputError(f"{csv_path}: no photos listed")
    epsgs = sorted({p.epsg for p in photos.values()})
    if len(epsgs) > 1:
        raise InputError(f"{csv_path}: photos use several EPSG codes ({', '.join(map(str, epsgs))}); use one")
    return photos


def _parse_row(row: dict[str, str], line: int, csv_path: Path, folder: Path) -> PosedPhoto:
    where = f"{csv_path}: line {line}"
    name = (row.get("image") or "").strip()
    if not name:
        raise InputError(f"{where}: empty image name")
    image = folder / "images" / name
    if not image.is_file() and (folder / name).is_file():
        image = folder / name
    if not image.is_file():
        raise InputError(f"{where}: image file not found: images/{name}")

    def number(col: str) -> float:
        text = (row.get(col) or "").strip()
        try:
            value = float(text)
        except ValueError:
            raise InputError(f"{where}: column '{col}' is not a number: {text!r}") from None
        if not math.isfinite(value):
            raise InputError(f"{where}: column '{col}' is not finite: {text!r}")
        return value

    def whole(col: str, low: int) -> int:
        value = number(col)
        if value != int(value) or value < low:
            raise InputError(f"{where}: column '{col}' must be a whole number >= {low}, got {row[col].strip()!r}")
        return int(value)

    width, height = whole("width", 1), whole("height", 1)
    fx, fy, cx, cy = (number(c) for c in ("fx", "fy", "cx", "cy"))
    if fx <= 0 or fy <= 0:
        raise InputError(f"{where}: focal lengths fx, fy must be positive")
    epsg = whole("epsg", 1)
    try:
        CRS.from_epsg(epsg)
    except CRSError:
        raise InputError(f"{where}: unknown EPSG code {epsg}") from None
    C = np.array([number("easting"), number("northing"), number("up")])
    R = np.array([number(c) for c in ROTATION]).reshape(3, 3)
    deviation = float(np.abs(R @ R.T - np.eye(3)).max())
    if deviation > ORTHONORMAL_TOL:
        raise InputError(f"{where}: rotation r00..r22 is not orthonormal (max |R R^T - I| = {deviation:.3g})")
    if np.linalg.det(R) < 0:
        raise InputError(f"{where}: rotation r00..r22 is a reflection (det < 0)")
    sample_id = str(Path(name).with_suffix("")).replace("\\", "_").replace("/", "_")
    return PosedPhoto(sample_id, image, line, Intrinsics(width, height, fx, fy, cx, cy), Pose(R, C), epsg)
