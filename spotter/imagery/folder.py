"""The `folder` provider: a folder of posed photos (`images/` + `poses.csv`, DESIGN.md's columns).

Each row gives the pinhole intrinsics, the camera centre (easting, northing, up) in one EPSG and the
world-to-camera rotation R (OpenCV camera axes, world east-north-up): x_cam = R (X - C). Every row is
checked when the folder is opened, so a bad file fails before a build starts, naming file and line.
A folder without poses.csv may instead hold a COLMAP text model (cameras.txt, images.txt in the folder,
sparse/ or sparse/0/) plus `georef.txt` ("# EPSG:N" then "IMAGE EASTING NORTHING UP" lines for 3+
images), from which a similarity transform (Umeyama, OpenCV) brings the model into the EPSG frame.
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
from spotter.fileio import sha256_bytes, sha256_file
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
    distortion: tuple[float, ...] = ()  # OpenCV order (k1, k2, p1, p2); the crop is undistorted on fetch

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
        model = _colmap_dir(self.path)
        if self.csv_path.is_file():
            self._photos = read_poses(self.csv_path)
            self.pose_files = [self.csv_path]
        elif model is not None:
            self.csv_path = model / "images.txt"
            self._photos = read_colmap(model, self.path)
            self.pose_files = [model / "cameras.txt", model / "images.txt", self.path / GEOREF]
        else:
            raise InputError(
                f"{self.path}: no poses.csv (a posed-photo folder holds images/ and poses.csv, or a COLMAP text model)"
            )
        self.epsg = next(iter(self._photos.values())).epsg

    def __repr__(self) -> str:
        return f"FolderProvider({str(self.path)!r}, photos={len(self._photos)})"

    def poses_sha256(self) -> str:
        """The sha256 of the pose file(s) (poses.csv, or the COLMAP model and its georef.txt): the folder's
        "map source" when it is built with no OSM file, so changed poses make its tiles stale."""
        parts = [f"{p.name}:{sha256_file(p)}" for p in self.pose_files]
        return sha256_bytes("\n".join(parts).encode())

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
        if any(photo.distortion):
            rgb = cv2.undistort(rgb, photo.intrinsics.K, np.asarray(photo.distortion, np.float64))
        return Crop(viewpoint=viewpoint, image=rgb, camera=Camera(photo.intrinsics, photo.pose))

    def _viewpoint(self, p: PosedPhoto) -> Viewpoint:
        e, n = float(p.pose.C[0]), float(p.pose.C[1])
        return Viewpoint(
            sample_id=p.sample_id,
            easting=e,
            northing=n,
            heading_deg=heading_from_rotation(p.pose.R),
            pitch_deg=p.pitch_deg,
            fov_deg=p.intrinsics.hfov_deg,
            width=p.intrinsics.width,
            height=p.intrinsics.height,
            is_intersection=False,
            tile_id=tile_id(p.epsg, e, n, self.tile_size_m),
        )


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


def _sample_id(image_name: str) -> str:
    """The image path without its suffix, folders joined by '_' (ids end up in file names and arrays)."""
    return str(Path(image_name).with_suffix("")).replace("\\", "_").replace("/", "_")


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
    sample_id = _sample_id(name)
    return PosedPhoto(sample_id, image, line, Intrinsics(width, height, fx, fy, cx, cy), Pose(R, C), epsg)


# ---- COLMAP text model + geo-registration -----------------------------------------------------------

# COLMAP camera model -> (fx, fy, cx, cy, OpenCV distortion) from its parameter list
_COLMAP_MODELS = {
    "SIMPLE_PINHOLE": lambda p: (p[0], p[0], p[1], p[2], ()),
    "PINHOLE": lambda p: (p[0], p[1], p[2], p[3], ()),
    "SIMPLE_RADIAL": lambda p: (p[0], p[0], p[1], p[2], (p[3], 0.0, 0.0, 0.0)),
    "RADIAL": lambda p: (p[0], p[0], p[1], p[2], (p[3], p[4], 0.0, 0.0)),
    "OPENCV": lambda p: (p[0], p[1], p[2], p[3], (p[4], p[5], p[6], p[7])),
}
_COLMAP_NPARAMS = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8}
GEOREF = "georef.txt"
GEOREF_MAX_RESIDUAL_M = 2.0  # a model that misses its reference positions by more is the wrong model


def _colmap_dir(folder: Path) -> Path | None:
    for d in (folder, folder / "sparse", folder / "sparse" / "0"):
        if (d / "cameras.txt").is_file() and (d / "images.txt").is_file():
            return d
    return None


def read_colmap(model: Path, folder: Path) -> dict[str, PosedPhoto]:
    """Photos of a COLMAP text model, brought into UTM by the similarity fitted to `georef.txt`."""
    cameras = _colmap_cameras(model / "cameras.txt")
    images = _colmap_images(model / "images.txt", cameras)
    epsg, refs = _read_georef(folder / GEOREF)
    missing = [name for name in refs if name not in images]
    if missing:
        raise InputError(f"{folder / GEOREF}: images not in the COLMAP model: {', '.join(missing)}")
    src = np.array([images[name][1].C for name in refs])
    dst = np.array(list(refs.values()))
    transform, scale = cv2.estimateAffine3D(src, dst, force_rotation=True)
    rot, shift = transform[:, :3], transform[:, 3]
    residual = np.linalg.norm(scale * src @ rot.T + shift - dst, axis=1)
    if scale <= 0 or not np.all(np.isfinite(transform)) or abs(np.linalg.det(rot) - 1.0) > 1e-6:
        raise InputError(f"{folder / GEOREF}: cannot fit a similarity (are the reference images collinear?)")
    if residual.max() > GEOREF_MAX_RESIDUAL_M:
        raise InputError(
            f"{folder / GEOREF}: the model does not fit the reference positions (max residual {residual.max():.2f} m)"
        )
    photos = {}
    for name, (line, pose_model, K, dist) in images.items():
        image = folder / "images" / name
        if not image.is_file():
            raise InputError(f"{model / 'images.txt'}: line {line}: image file not found: images/{name}")
        pose = Pose(pose_model.R @ rot.T, scale * rot @ pose_model.C + shift)
        sample_id = _sample_id(name)
        photos[sample_id] = PosedPhoto(sample_id, image, line, K, pose, epsg, dist)
    return photos


def _colmap_cameras(path: Path) -> dict[int, tuple[Intrinsics, tuple[float, ...]]]:
    cams = {}
    for line_no, text in enumerate(path.read_text().splitlines(), start=1):
        if not text.strip() or text.startswith("#"):
            continue
        parts = text.split()
        where = f"{path}: line {line_no}"
        if len(parts) < 4 or parts[1] not in _COLMAP_MODELS:
            model = parts[1] if len(parts) > 1 else "?"
            raise InputError(f"{where}: unsupported camera model {model} (use {', '.join(_COLMAP_MODELS)})")
        try:
            cam_id, width, height = int(parts[0]), int(parts[2]), int(parts[3])
            params = [float(v) for v in parts[4:]]
        except ValueError:
            raise InputError(f"{where}: bad camera line") from None
        if len(params) != _COLMAP_NPARAMS[parts[1]]:
            raise InputError(f"{where}: {parts[1]} takes {_COLMAP_NPARAMS[parts[1]]} parameters, got {len(params)}")
        fx, fy, cx, cy, dist = _COLMAP_MODELS[parts[1]](params)
        cams[cam_id] = (Intrinsics(width, height, fx, fy, cx, cy), tuple(dist))
    return cams


def _colmap_images(path: Path, cameras) -> dict[str, tuple[int, Pose, Intrinsics, tuple[float, ...]]]:
    """images.txt: per image a pose line then a (possibly empty) 2D-points line; comments start with #."""
    from scipy.spatial.transform import Rotation

    lines = [(n, t) for n, t in enumerate(path.read_text().splitlines(), start=1) if not t.startswith("#")]
    out = {}
    for n, text in lines[0::2]:
        if not text.strip():
            continue
        parts = text.split()
        where = f"{path}: line {n}"
        try:
            qw, qx, qy, qz, tx, ty, tz = (float(v) for v in parts[1:8])
            cam_id, name = int(parts[8]), " ".join(parts[9:])
        except (ValueError, IndexError):
            raise InputError(f"{where}: bad image line (IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME)") from None
        if cam_id not in cameras or not name:
            raise InputError(f"{where}: unknown camera {cam_id}" if name else f"{where}: empty image name")
        R = Rotation.from_quat([qw, qx, qy, qz], scalar_first=True).as_matrix()
        K, dist = cameras[cam_id]
        out[name] = (n, Pose(R, -R.T @ np.array([tx, ty, tz])), K, dist)
    if not out:
        raise InputError(f"{path}: no images in the COLMAP model")
    return out


def _read_georef(path: Path) -> tuple[int, dict[str, tuple[float, float, float]]]:
    """'# EPSG:N' and 'IMAGE EASTING NORTHING UP' lines (COLMAP model_aligner's reference format)."""
    if not path.is_file():
        raise InputError(f"{path.parent}: a COLMAP model needs a geo-registration file {GEOREF}")
    epsg, refs = None, {}
    for n, text in enumerate(path.read_text().splitlines(), start=1):
        t = text.strip()
        if t.upper().startswith("# EPSG:"):
            try:
                epsg = int(t.split(":", 1)[1])
            except ValueError:
                raise InputError(f"{path}: line {n}: bad EPSG line {t!r}") from None
            continue
        if not t or t.startswith("#"):
            continue
        parts = t.rsplit(maxsplit=3)
        try:
            refs[parts[0]] = (float(parts[1]), float(parts[2]), float(parts[3]))
        except (ValueError, IndexError):
            raise InputError(f"{path}: line {n}: expected IMAGE EASTING NORTHING UP") from None
    if epsg is None:
        raise InputError(f"{path}: missing '# EPSG:N' line")
    try:
        CRS.from_epsg(epsg)
    except CRSError:
        raise InputError(f"{path}: unknown EPSG code {epsg}") from None
    if len(refs) < 3:
        raise InputError(f"{path}: needs at least 3 reference images, got {len(refs)}")
    return epsg, refs
