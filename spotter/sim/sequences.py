"""Pedestrian query sequences: a sidewalk walk through the street graph rendered at 5 FPS with ground truth.

Writes DESIGN.md's sequence folder per sequence (OUT/seq_000/...): camera.json, frames/*.jpg, frames.csv
(frame,t,image,gps_lat,gps_lon,gps_sigma,odo_dx,odo_dy) as inputs, and gt.csv (frame,t,lat,lon,heading_deg)
plus gt.json (hidden model parameters) as ground truth. Appearance, occluders, GPS and odometry differ
from the mapping captures; everything is deterministic from the seed.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import shapely
from scipy.ndimage import minimum_filter1d, uniform_filter1d
from shapely.geometry import LineString

from spotter.camera import Camera, Intrinsics, Pose
from spotter.errors import InputError
from spotter.geo import Projector
from spotter.mapdata import MapData
from spotter.sim.appearance import Appearance
from spotter.sim.city import SimCity
from spotter.sim.gps import GpsModel, HeightGrid, canyon_intensity, simulate_gps
from spotter.sim.occluders import Occluder
from spotter.sim.odometry import OdometryModel, simulate_odometry
from spotter.sim.render import Renderer
from spotter.sim.textures import road_half_width


@dataclass(frozen=True)
class QueryCamera:
    """The wearable camera: resolution, horizontal field of view, height above ground, frame rate."""

    width: int = 1280
    height: int = 720
    fov_deg: float = 70.0
    height_m: float = 1.6
    fps: float = 5.0


@dataclass
class Walk:
    """A walk's per-frame ground truth: times, positions (UTM), headings, pitches, rolls, camera heights."""

    t: np.ndarray
    xy: np.ndarray
    heading: np.ndarray
    pitch: np.ndarray
    roll: np.ndarray
    z: np.ndarray
    centreline: LineString
    side: float


def _oriented(d: dict, u, g) -> np.ndarray:
    xy = np.asarray(d["geometry"].coords)[:, :2]
    start = np.array([g.nodes[u]["x"], g.nodes[u]["y"]])
    return xy if np.linalg.norm(xy[0] - start) <= np.linalg.norm(xy[-1] - start) else xy[::-1]


def street_route(mapdata: MapData, length_m: float, rng: np.random.Generator) -> LineString:
    """A random walk through the street graph (no U-turns unless at a dead end), at least `length_m` long."""
    g = mapdata.roads
    nodes = sorted(g.nodes, key=str)
    if not nodes or g.number_of_edges() == 0:
        raise InputError("the city has no streets to walk along")
    inner = [n for n in nodes if g.degree(n) >= 3] or nodes
    prev, cur = None, inner[int(rng.integers(len(inner)))]
    coords: list[np.ndarray] = []
    total, heading = 0.0, None
    for _ in range(10000):
        if total >= length_m:
            break
        nbrs = sorted(g.neighbors(cur), key=str)
        options = [n for n in nbrs if n != prev] or nbrs
        weights = []
        for n in options:
            seg = _oriented(g.edges[cur, n], cur, g)
            v = seg[min(1, len(seg) - 1)] - seg[0]
            ang = math.atan2(v[1], v[0])
            turn = 0.0 if heading is None else abs((ang - heading + math.pi) % (2 * math.pi) - math.pi)
            weights.append(1.0 + 2.0 * math.cos(turn / 2) ** 2)  # prefer going straight on
        w = np.asarray(weights) / sum(weights)
        nxt = options[int(rng.choice(len(options), p=w))]
        seg = _oriented(g.edges[cur, nxt], cur, g)
        coords.append(seg if not coords else seg[1:])
        v = seg[-1] - seg[-2]
        heading = math.atan2(v[1], v[0])
        total += float(g.edges[cur, nxt]["length"])
        prev, cur = cur, nxt
    return LineString(np.concatenate(coords))


def sidewalk_walk(
    mapdata: MapData, grid: HeightGrid, cam: QueryCamera, seconds: float, offset_m: float, rng: np.random.Generator
) -> Walk:
    """Walk a route on one sidewalk at ~1.4 m/s, keeping clear of buildings, looking mostly ahead."""
    n = max(2, int(round(seconds * cam.fps)))
    t = np.arange(n) / cam.fps
    speed = 1.4 * (1.0 + 0.08 * np.sin(2 * math.pi * t / rng.uniform(15, 30) + rng.uniform(0, 6.3)))
    speed += rng.normal(0, 0.03, n)
    s = np.r_[0.0, np.cumsum(speed[1:] / cam.fps)]
    centre = street_route(mapdata, s[-1] + 60.0, rng)
    side = 1.0 if rng.random() < 0.5 else -1.0  # +1: left of the direction of travel
    walk_line = _sidewalk_line(centre, grid, side, offset_m)
    s0 = 10.0
    xy = np.array([walk_line.interpolate(s0 + si).coords[0] for si in s])
    ahead = np.array([walk_line.interpolate(s0 + si + 2.0).coords[0] for si in s]) - np.array(
        [walk_line.interpolate(max(0.0, s0 + si - 2.0)).coords[0] for si in s]
    )
    walk_heading = np.degrees(np.arctan2(ahead[:, 0], ahead[:, 1]))
    look = 14.0 * np.sin(2 * math.pi * t / rng.uniform(7, 12) + rng.uniform(0, 6.3)) + 6.0 * np.sin(
        2 * math.pi * t / rng.uniform(3, 5) + rng.uniform(0, 6.3)
    )
    glance = np.zeros(n)
    k = int(rng.integers(int(3 * cam.fps), int(8 * cam.fps)))
    while k < n:  # now and then a look at the shop fronts beside the walker
        dur = int(rng.uniform(2.0, 4.0) * cam.fps)
        amp = -side * rng.uniform(35, 60)
        ramp = np.sin(np.linspace(0, math.pi, dur)) * amp
        glance[k : k + dur] = ramp[: max(0, min(dur, n - k))]
        k += dur + int(rng.uniform(8, 18) * cam.fps)
    heading = (walk_heading + look + glance) % 360.0
    pitch = 2.0 + 2.5 * np.sin(2 * math.pi * t / rng.uniform(5, 9)) + rng.normal(0, 0.5, n)
    roll = 1.5 * np.sin(2 * math.pi * t * 0.9) + rng.normal(0, 0.3, n)
    z = cam.height_m + 0.025 * np.sin(2 * math.pi * 1.8 * t)
    return Walk(t, xy, heading, pitch, roll, z, centre, side)


def _sidewalk_line(centre: LineString, grid: HeightGrid, side: float, offset_m: float) -> LineString:
    """The walker's line: `offset_m` beside the centreline, closer in where the street is narrower.

    Normals come from a tangent over +-6 m (wider than the offset), so corners turn in a smooth arc without
    loops. The offset keeps 1 m from the facades; a 30 m minimum filter then a 20 m box filter ease in and
    out of narrow stretches while every point stays at or below its own clearance.
    """
    ss = np.arange(0.0, centre.length, 0.5)
    pts = np.array([centre.interpolate(v).coords[0] for v in ss])
    ahead = np.array([centre.interpolate(min(centre.length, v + 6.0)).coords[0] for v in ss])
    behind = np.array([centre.interpolate(max(0.0, v - 6.0)).coords[0] for v in ss])
    tan = ahead - behind
    tan /= np.maximum(np.linalg.norm(tan, axis=1), 1e-9)[:, None]
    normal = side * np.stack([-tan[:, 1], tan[:, 0]], 1)
    radii = np.arange(0.25, offset_m + 1.5, 0.25)
    probes = pts[:, None, :] + normal[:, None, :] * radii[None, :, None]
    blocked = grid.height_at(probes.reshape(-1, 2)).reshape(len(ss), len(radii)) > 0
    clearance = np.where(blocked.any(1), radii[np.argmax(blocked, axis=1)], np.inf)
    offset = np.clip(np.minimum(offset_m, clearance - 1.0), 0.0, offset_m)
    offset = uniform_filter1d(minimum_filter1d(offset, 61, mode="nearest"), 41, mode="nearest")
    return LineString(pts + normal * offset[:, None])


def street_occluders(mapdata: MapData, walk: Walk, rng: np.random.Generator) -> tuple[list[Occluder], list]:
    """Static occluders (parked cars, street trees) along the route, and movers (cars, people) as tracks."""
    static: list[Occluder] = []
    g = mapdata.roads
    near = [(u, v, d) for u, v, d in g.edges(data=True) if d["geometry"].distance(walk.centreline) < 1.0]
    for _, _, d in near:
        line = d["geometry"]
        half = road_half_width(d.get("highway"))
        for side in (-1.0, 1.0):
            s = rng.uniform(6.0, 12.0)
            while s < line.length - 6.0:
                p = np.asarray(line.interpolate(s).coords[0])
                q = np.asarray(line.interpolate(min(line.length, s + 1.0)).coords[0])
                tan = (q - p) / max(np.linalg.norm(q - p), 1e-9)
                nrm = np.array([tan[1], -tan[0]]) * side
                hd = math.degrees(math.atan2(tan[0], tan[1])) + (0.0 if side > 0 else 180.0)
                r = rng.random()
                if r < 0.45:
                    xy = p + nrm * (half - 1.1)
                    static.append(
                        Occluder(
                            "car",
                            *xy,
                            hd,
                            rng.uniform(3.8, 4.8),
                            1.8,
                            rng.uniform(1.4, 1.6),
                            int(rng.integers(2**31 - 1)),
                        )
                    )
                elif r < 0.6:
                    xy = p + nrm * (half + 1.2)
                    static.append(
                        Occluder(
                            "tree",
                            *xy,
                            rng.uniform(0, 180),
                            0.0,
                            rng.uniform(3.5, 5.5),
                            rng.uniform(6.0, 10.0),
                            int(rng.integers(2**31 - 1)),
                        )
                    )
                s += rng.uniform(5.5, 9.0)
    path = LineString(walk.xy)
    static = [o for o in static if path.distance(shapely.Point(o.x, o.y)) > o.width / 2 + 0.8]  # not in the way
    movers = []
    L = walk.centreline.length
    for _ in range(4):  # cars driving along the walker's streets
        movers.append(("car", rng.uniform(0, L), rng.choice([-1.0, 1.0]) * rng.uniform(6, 11), rng.uniform(-2, 2)))
    for _ in range(6):  # other pedestrians on the sidewalks
        movers.append(
            (
                "person",
                rng.uniform(0, L),
                rng.choice([-1.0, 1.0]) * rng.uniform(1.0, 1.6),
                walk.side * rng.uniform(3.5, 6.5) * rng.choice([-1.0, 1.0]),
            )
        )
    return static, movers


def _movers_at(movers: list, centre: LineString, t: float, seed: int) -> list[Occluder]:
    out = []
    L = centre.length
    for k, (kind, s0, v, lateral) in enumerate(movers):
        s = (s0 + v * t) % L
        p = np.asarray(centre.interpolate(s).coords[0])
        q = np.asarray(centre.interpolate(min(L, s + 0.5)).coords[0])
        tan = (q - p) / max(np.linalg.norm(q - p), 1e-9)
        xy = p + np.array([-tan[1], tan[0]]) * lateral
        hd = math.degrees(math.atan2(tan[0], tan[1])) + (0.0 if v > 0 else 180.0)
        if kind == "car":
            out.append(Occluder("car", float(xy[0]), float(xy[1]), hd, 4.4, 1.8, 1.5, seed + k))
        else:
            out.append(Occluder("person", float(xy[0]), float(xy[1]), hd, 0.0, 0.6, 1.75, seed + k))
    return out


def write_sequences(
    city: SimCity,
    out: str | Path,
    count: int = 1,
    seconds: float = 60.0,
    gps_sigma: float = 5.0,
    seed: int = 0,
    camera: QueryCamera | None = None,
    gps_bias_m: float = 2.0,
    multipath: bool = True,
    gps_hz: float = 1.0,
    occluders: bool = True,
    sidewalk_offset_m: float = 5.0,
    renderer: Renderer | None = None,
) -> list[Path]:
    """Render `count` sequences into OUT/seq_000, OUT/seq_001, ...; returns the sequence folders."""
    if count < 1:
        raise InputError(f"--count must be at least 1, got {count}")
    if seconds <= 0:
        raise InputError(f"--seconds must be positive, got {seconds}")
    if gps_sigma < 0 or gps_bias_m < 0:
        raise InputError("GPS sigma and bias must be >= 0")
    cam = camera or QueryCamera()
    if cam.width < 16 or cam.height < 16:
        raise InputError(f"query camera must be at least 16x16, got {cam.width}x{cam.height}")
    renderer = renderer or Renderer(city)
    grid = HeightGrid(city.map)
    proj = Projector(city.map.epsg)
    gps_model = GpsModel(sigma_m=gps_sigma, bias_sigma_m=gps_bias_m, multipath=multipath, rate_hz=gps_hz)
    intr = Intrinsics.from_fov(cam.width, cam.height, cam.fov_deg)
    folders = []
    for i in range(count):
        rng = np.random.default_rng([seed, i, 2024])
        folder = Path(out) / f"seq_{i:03d}"
        (folder / "frames").mkdir(parents=True, exist_ok=True)
        walk = sidewalk_walk(city.map, grid, cam, seconds, sidewalk_offset_m, rng)
        canyon = canyon_intensity(grid.obstruction_deg(walk.xy))
        has_fix, fix, sigma = simulate_gps(gps_model, walk.t, walk.xy, canyon, rng)
        odo, odo_truth = simulate_odometry(OdometryModel(), walk.t, walk.xy, rng)
        app = Appearance.query(rng)
        static, movers = street_occluders(city.map, walk, rng) if occluders else ([], [])
        occ_seed = int(rng.integers(2**30))
        rows, gt_rows = [], []
        lat, lon = proj.to_latlon(walk.xy[:, 0], walk.xy[:, 1])
        flat, flon = proj.to_latlon(np.nan_to_num(fix[:, 0]), np.nan_to_num(fix[:, 1]))
        for k in range(len(walk.t)):
            pose = Pose.from_heading(
                [walk.xy[k, 0], walk.xy[k, 1], walk.z[k]], walk.heading[k], walk.pitch[k], walk.roll[k]
            )
            here = static + (_movers_at(movers, walk.centreline, float(walk.t[k]), occ_seed) if movers else [])
            here = [o for o in here if 1.5 < math.hypot(o.x - walk.xy[k, 0], o.y - walk.xy[k, 1]) < 90.0]
            frame_app = dataclasses.replace(
                app, seed=app.seed + k, jpeg_quality=0, motion_angle_deg=app.motion_angle_deg + float(rng.normal(0, 10))
            )
            rgb = renderer.render(Camera(intr, pose), frame_app, here).rgb
            name = f"frames/{k:06d}.jpg"
            cv2.imwrite(str(folder / name), rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, app.jpeg_quality])
            rows.append(
                [
                    k,
                    f"{walk.t[k]:.3f}",
                    name,
                    f"{flat[k]:.8f}" if has_fix[k] else "",
                    f"{flon[k]:.8f}" if has_fix[k] else "",
                    f"{sigma[k]:.2f}" if has_fix[k] else "",
                    "" if k == 0 else f"{odo[k, 0]:.4f}",
                    "" if k == 0 else f"{odo[k, 1]:.4f}",
                ]
            )
            gt_rows.append([k, f"{walk.t[k]:.3f}", f"{lat[k]:.8f}", f"{lon[k]:.8f}", f"{walk.heading[k]:.2f}"])
        _write_csv(
            folder / "frames.csv", ["frame", "t", "image", "gps_lat", "gps_lon", "gps_sigma", "odo_dx", "odo_dy"], rows
        )
        _write_csv(folder / "gt.csv", ["frame", "t", "lat", "lon", "heading_deg"], gt_rows)
        (folder / "camera.json").write_text(
            json.dumps(
                {"width": intr.width, "height": intr.height, "fx": intr.fx, "fy": intr.fy, "cx": intr.cx, "cy": intr.cy}
            )
        )
        gt = {
            "note": "ground truth and generator settings; not an input of the localizer",
            "city": {"layout": city.layout, "seed": city.seed, "epsg": city.map.epsg, "bbox": city.bbox},
            "seed": seed,
            "index": i,
            "camera": dataclasses.asdict(cam),
            "gps_model": dataclasses.asdict(gps_model),
            "odometry": dataclasses.asdict(odo_truth),
            "camera_height_m": [round(float(v), 3) for v in walk.z],
            "pitch_deg": [round(float(v), 2) for v in walk.pitch],
            "roll_deg": [round(float(v), 2) for v in walk.roll],
            "multipath_intensity": [round(float(v), 3) for v in canyon],
            "sidewalk_side": walk.side,
        }
        (folder / "gt.json").write_text(json.dumps(gt))
        folders.append(folder)
    return folders


def _write_csv(path: Path, header: list[str], rows: list[list]) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)
