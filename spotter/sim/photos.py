"""A posed-photo scene from the simulator: photos of a street's facades at chosen poses, some held back.

`write_photo_scene` renders hand-held photos (1.6 m high, looking at the nearer facade of a street, each turned
and pitched a little) along a stretch of one street of a simulated city, and writes
- `photos/`: the posed-photo folder the `folder` imagery provider reads (images/*.png + poses.csv, DESIGN.md's
  columns), the input of `spotter build --imagery folder:photos` with no OSM file;
- `held/`: the held-back photos (between and beside the others, turned more) as a sequence folder for
  `spotter localize` (camera.json, frames/, frames.csv with a noisy GPS fix per photo, gt.csv), frames 2 s
  apart (a walk past the facade), and `held/poses.json` with their true camera centres.

The simulator only makes the photos; what reads them (the folder provider, the build, the localizer) is the path
real photos take.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from spotter.camera import Camera, Intrinsics, Pose
from spotter.geo import Projector
from spotter.imagery.folder import COLUMNS
from spotter.sim.city import SimCity
from spotter.sim.render import Renderer

HEIGHT_M = 1.6
HELD_DT_S = 2.0  # held-back photos as frames this far apart (a walk at 2 m/s past the photos)


@dataclass(frozen=True)
class PhotoScene:
    """Where the scene's files are, and the true cameras of its photos and of the held-back ones."""

    photos: Path
    held: Path
    cameras: list[Camera]
    held_cameras: list[Camera]


def street_stretch(city: SimCity, min_length_m: float = 80.0) -> tuple[np.ndarray, float, float, float]:
    """A point mid-way along a long street, the street's direction, the heading of its nearer facade and the
    distance to it (the street of the city's true map with the nearest facade)."""
    from spotter.vision.lift.raycast import WallIndex

    walls = WallIndex.from_map(city.map)
    best = None
    for _, _, d in sorted(city.map.roads.edges(data=True), key=lambda e: (str(e[0]), str(e[1]))):
        g = d.get("geometry")
        if g is None or g.length < min_length_m:
            continue
        p, q = g.interpolate(0.45, normalized=True), g.interpolate(0.55, normalized=True)
        along = math.degrees(math.atan2(q.x - p.x, q.y - p.y)) % 360
        for side in (along + 90, along - 90):
            h = math.radians(side)
            hit = walls.cast(np.array([p.x, p.y, HEIGHT_M]), np.array([[math.sin(h), math.cos(h), 0.0]]), 80.0)
            if hit.hit[0] and (best is None or hit.range_m[0] < best[3]):
                best = (np.array([p.x, p.y]), along, side % 360, float(hit.range_m[0]))
    if best is None:
        raise ValueError(f"no street of {min_length_m:g} m with a facade beside it in this city")
    return best


def scene_cameras(
    city: SimCity,
    width: int,
    height: int,
    fov_deg: float,
    n_photos: int = 11,
    spacing_m: float = 2.0,
    seed: int = 0,
    held_step: int = 2,
) -> tuple[list[Camera], list[Camera]]:
    """The photos' cameras (a line along the street, every `spacing_m`, turned ±8° and pitched 4-10°) and the
    held-back cameras (half-way between every `held_step`-th pair of photos, 1 m nearer or farther from the facade,
    turned ±12°)."""
    centre, along, side, _ = street_stretch(city)
    rng = np.random.default_rng([seed, 7])
    K = Intrinsics.from_fov(width, height, fov_deg)
    a, s = math.radians(along), math.radians(side)
    unit_a, unit_s = np.array([math.sin(a), math.cos(a)]), np.array([math.sin(s), math.cos(s)])

    def camera(off_along: float, off_side: float, turn: float, pitch: float) -> Camera:
        xy = centre + off_along * unit_a + off_side * unit_s
        return Camera(K, Pose.from_heading([xy[0], xy[1], HEIGHT_M], side + turn, pitch))

    offsets = (np.arange(n_photos) - (n_photos - 1) / 2) * spacing_m
    photos = [camera(o, 0.0, rng.uniform(-8, 8), rng.uniform(4, 10)) for o in offsets]
    mids = (offsets[:-1] + offsets[1:]) / 2
    held = [
        camera(o, (1.0 if k % 2 else -1.0), (12.0 if k % 2 else -12.0) + rng.uniform(-3, 3), rng.uniform(3, 9))
        for k, o in enumerate(mids[held_step // 2 :: held_step])
    ]
    return photos, held


def write_photo_folder(folder: Path, cameras: list[Camera], images: list[np.ndarray], epsg: int) -> Path:
    """A posed-photo folder (images/NNN.png + poses.csv) of RGB images with their cameras."""
    (folder / "images").mkdir(parents=True, exist_ok=True)
    rows = []
    for k, (cam, rgb) in enumerate(zip(cameras, images, strict=True)):
        name = f"photo_{k:03d}.png"
        cv2.imwrite(str(folder / "images" / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        K, C, R = cam.K, cam.pose.C, cam.pose.R
        rows.append([name, K.width, K.height, K.fx, K.fy, K.cx, K.cy, epsg, *C.tolist(), *R.ravel().tolist()])
    with open(folder / "poses.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(COLUMNS)
        w.writerows([[repr(v) if isinstance(v, float) else v for v in row] for row in rows])
    return folder


def write_held_sequence(
    folder: Path, cameras: list[Camera], images: list[np.ndarray], epsg: int, gps_sigma_m: float, seed: int = 0
) -> Path:
    """The held-back photos as a sequence folder (one camera for all), a GPS fix off the truth by N(0, σ²) per
    axis, gt.csv, and poses.json (true camera centres in the EPSG, for scoring only)."""
    (folder / "frames").mkdir(parents=True, exist_ok=True)
    proj = Projector(epsg)
    rng = np.random.default_rng([seed, 11])
    K = cameras[0].K
    frames, gt = [], []
    for k, (cam, rgb) in enumerate(zip(cameras, images, strict=True)):
        if cam.K != K:
            raise ValueError("held-back photos share one camera (a sequence has one camera.json)")
        name = f"frames/{k:06d}.png"
        cv2.imwrite(str(folder / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        e, n = cam.pose.C[:2]
        ge, gn = e + rng.normal(0, gps_sigma_m), n + rng.normal(0, gps_sigma_m)
        glat, glon = proj.to_latlon(ge, gn)
        lat, lon = proj.to_latlon(e, n)
        t = f"{k * HELD_DT_S:.3f}"
        frames.append([k, t, name, f"{float(glat):.9f}", f"{float(glon):.9f}", f"{gps_sigma_m:.2f}"])
        gt.append([k, t, f"{float(lat):.9f}", f"{float(lon):.9f}", f"{cam.pose.heading_deg:.2f}"])
    for file, header, rows in (
        ("frames.csv", ["frame", "t", "image", "gps_lat", "gps_lon", "gps_sigma"], frames),
        ("gt.csv", ["frame", "t", "lat", "lon", "heading_deg"], gt),
    ):
        with open(folder / file, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(header)
            w.writerows(rows)
    camera = {"width": K.width, "height": K.height, "fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy}
    (folder / "camera.json").write_text(json.dumps(camera))
    truth = {
        "note": "true camera centres (easting, northing, up) of the held-back photos; not an input of the localizer",
        "epsg": epsg,
        "frames": {str(k): [float(v) for v in cam.pose.C] for k, cam in enumerate(cameras)},
    }
    (folder / "poses.json").write_text(json.dumps(truth))
    return folder


def write_photo_scene(
    city: SimCity,
    out: str | Path,
    width: int = 640,
    height: int = 480,
    fov_deg: float = 70.0,
    n_photos: int = 11,
    spacing_m: float = 2.0,
    gps_sigma_m: float = 3.0,
    seed: int = 0,
    held_width: int | None = None,
    held_height: int | None = None,
    held_step: int = 2,
    ppm: float = 32.0,
) -> PhotoScene:
    """Render the scene into OUT/photos and OUT/held (see the module docstring); the held-back photos may be
    taken with another resolution (`held_width` x `held_height`, the same field of view). `ppm` is the facade
    textures' pixels per metre (the renderer's default 32 is sharp up to about 640 px wide at 10 m)."""
    out = Path(out)
    photos, held = scene_cameras(city, width, height, fov_deg, n_photos, spacing_m, seed, held_step)
    if held_width is not None:
        Kq = Intrinsics.from_fov(held_width, held_height or round(held_width * height / width), fov_deg)
        held = [Camera(Kq, c.pose) for c in held]
    renderer = Renderer(city, ppm=ppm)
    epsg = city.map.epsg
    write_photo_folder(out / "photos", photos, [renderer.render(c).rgb for c in photos], epsg)
    write_held_sequence(out / "held", held, [renderer.render(c).rgb for c in held], epsg, gps_sigma_m, seed)
    return PhotoScene(out / "photos", out / "held", photos, held)
