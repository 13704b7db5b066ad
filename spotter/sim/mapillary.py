"""A loopback emulation of the Mapillary API v4 served from the simulator, with the Street View server's faults.

Images come from the simulated capture runs (`StreetViewSim` panoramas): each capture point holds a rig of
perspective cameras at fixed offsets from its street's direction. Like the Street View simulator it is
honest: `computed_geometry` and `computed_compass_angle` are the *reported* pose (the pano's position and
heading error, `spotter.sim.poseerror`), the pixels come from the true camera, and compass angles are
true-north bearings (the grid heading plus the meridian convergence). `recapture` adds newer images of an
area, as a new capture run would. Paths follow the real API: `GET /images?bbox=...` (search, `limit` up to
2000, optional Graph-style `paging.next`), `GET /{image_id}?fields=...`, and thumbnails at the URLs the
records give (a CDN in reality; no token is needed or expected there). The request log holds no token.
"""

from __future__ import annotations

import hashlib
import json
import math
import threading
import time
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import UTC, datetime
from http.server import BaseHTTPRequestHandler
from urllib.parse import parse_qs, urlencode, urlparse

import cv2
import numpy as np
from scipy.spatial import cKDTree
from shapely.geometry import Point

from spotter.camera import Camera, Intrinsics, Pose
from spotter.errors import InputError
from spotter.httpserve import send_body, serve_in_thread
from spotter.sim.capture import Pano, StreetViewSim
from spotter.sim.server import Faults, RequestRecord

SEARCH_PATH = "/images"
THUMB_PREFIX = "/thumbs/"
THUMB_SIZES = (256, 1024, 2048)
MAX_LIMIT = 2000
MAX_BBOX_AREA_DEG2 = 0.01  # the real API refuses larger bbox searches
RIG_OFFSETS_DEG = (0.0, 90.0, 180.0, 270.0)  # cameras of one capture point, relative to the street's direction
ALL_FIELDS = (
    "id",
    "captured_at",
    "computed_geometry",
    "geometry",
    "computed_compass_angle",
    "compass_angle",
    "computed_altitude",
    "camera_type",
    "camera_parameters",
    "width",
    "height",
    "sequence",
    "is_pano",
    *(f"thumb_{s}_url" for s in THUMB_SIZES),
    "thumb_original_url",
)


@dataclass(frozen=True)
class MlyImage:
    """One emulated image: the capture point it was taken from, its reported grid heading, time and camera."""

    image_id: str
    pano_id: str
    grid_heading_deg: float  # as reported; the true camera looks along this minus the pano's heading error
    captured_at_ms: int
    sequence: str
    width: int
    height: int
    focal: float  # normalised by max(width, height), OpenSfM's convention
    k1: float = 0.0
    k2: float = 0.0
    camera_type: str = "perspective"


def _ms(date: str, salt: str) -> int:
    """Epoch milliseconds of a 'YYYY-MM' or 'YYYY-MM-DD' date at a daytime hour drawn from `salt`."""
    parts = [int(v) for v in date.split("-")]
    h = int(hashlib.sha256(salt.encode()).hexdigest()[:8], 16)
    day = parts[2] if len(parts) > 2 else 1 + h % 27
    when = datetime(parts[0], parts[1], day, 9 + (h >> 8) % 8, (h >> 12) % 60, tzinfo=UTC)
    return int(when.timestamp() * 1000)


def _image_id(*parts: object) -> str:
    """A numeric id like Mapillary's (15 digits), stable for its inputs."""
    return str(int(hashlib.sha256("|".join(map(str, parts)).encode()).hexdigest()[:12], 16) % 10**15).zfill(15)


class MapillaryWorld:
    """Mapillary-like images over a street-view simulator; deterministic from the simulator.

    `every` keeps every n-th capture point of a run (real coverage is denser than a build needs);
    `k1`, `k2` give the lens a radial distortion that the images carry and `camera_parameters` report.
    """

    def __init__(
        self,
        sim: StreetViewSim,
        width: int = 1024,
        height: int = 768,
        hfov_deg: float = 90.0,
        k1: float = 0.0,
        k2: float = 0.0,
        every: int = 1,
    ) -> None:
        self.sim = sim
        self.width, self.height = int(width), int(height)
        self.focal = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0) / max(width, height)
        self.k1, self.k2 = float(k1), float(k2)
        self.images: dict[str, MlyImage] = {}
        self._lock = threading.Lock()
        self._panos = [p for i, p in enumerate(sim.panos) if i % max(1, every) == 0]
        for p in self._panos:
            self._add(p, p.date, "run0")
        self._reindex()

    def _street_heading(self, pano: Pano) -> float:
        """The grid bearing of the pano's street at the pano (the direction the capture car drove)."""
        line = self.sim.edges[pano.edge][2]["geometry"]
        s = line.project(Point(pano.easting, pano.northing))
        a = np.asarray(line.interpolate(max(0.0, s - 0.5)).coords[0])
        b = np.asarray(line.interpolate(min(line.length, s + 0.5)).coords[0])
        return math.degrees(math.atan2(b[0] - a[0], b[1] - a[1])) % 360.0

    def _add(self, pano: Pano, date: str, run: str) -> list[MlyImage]:
        street = self._street_heading(pano)
        sequence = _image_id("seq", pano.edge, run)
        out = []
        for offset in RIG_OFFSETS_DEG:
            img = MlyImage(
                image_id=_image_id(pano.pano_id, offset, run),
                pano_id=pano.pano_id,
                grid_heading_deg=(street + offset) % 360.0,
                captured_at_ms=_ms(date, f"{pano.pano_id}|{run}"),
                sequence=sequence,
                width=self.width,
                height=self.height,
                focal=self.focal,
                k1=self.k1,
                k2=self.k2,
            )
            self.images[img.image_id] = img
            out.append(img)
        return out

    def _reindex(self) -> None:
        self._order = sorted(self.images)
        xy = [self._reported_xy(self.images[i]) for i in self._order]
        self._tree = cKDTree(np.array(xy)) if xy else None

    def _reported_xy(self, img: MlyImage) -> tuple[float, float]:
        p = self.sim.pano(img.pano_id)
        return p.reported_easting, p.reported_northing

    def recapture(self, bounds: tuple[float, float, float, float], date: str) -> list[MlyImage]:
        """New images, captured on `date` (YYYY-MM-DD), of every capture point inside UTM `bounds` (e0, n0, e1, n1)."""
        e0, n0, e1, n1 = bounds
        with self._lock:
            run = f"recapture-{date}-{len(self.images)}"
            new = []
            for p in self._panos:
                if e0 <= p.reported_easting < e1 and n0 <= p.reported_northing < n1:
                    new += self._add(p, date, run)
            self._reindex()
        return new

    def search(
        self, bbox: tuple[float, float, float, float], start_ms: int | None, end_ms: int | None
    ) -> list[MlyImage]:
        """Images whose reported position lies in the lon/lat bbox (W, S, E, N) and time range, in id order."""
        proj = self.sim.projector
        w, s, e, n = bbox
        corners = [proj.to_utm(lat, lon) for lat, lon in ((s, w), (s, e), (n, w), (n, e))]
        es, ns = [float(c[0]) for c in corners], [float(c[1]) for c in corners]
        with self._lock:
            if self._tree is None:
                return []
            cx, cy = (min(es) + max(es)) / 2, (min(ns) + max(ns)) / 2
            r = math.hypot(max(es) - min(es), max(ns) - min(ns)) / 2 + 1.0
            hits = sorted(self._order[i] for i in self._tree.query_ball_point([cx, cy], r))
            images = [self.images[i] for i in hits]
        out = []
        for img in images:
            lat, lon = proj.to_latlon(*self._reported_xy(img))
            if not (w <= float(lon) <= e and s <= float(lat) <= n):
                continue
            if start_ms is not None and img.captured_at_ms < start_ms:
                continue
            if end_ms is not None and img.captured_at_ms > end_ms:
                continue
            out.append(img)
        return out

    def record(self, img: MlyImage, fields: list[str], base_url: str) -> dict:
        """The API's JSON for an image, with the requested fields (id always)."""
        p = self.sim.pano(img.pano_id)
        lat, lon = self.sim.projector.to_latlon(p.reported_easting, p.reported_northing)
        compass = float(self.sim.projector.true_heading(img.grid_heading_deg, p.reported_easting, p.reported_northing))
        point = {"type": "Point", "coordinates": [float(lon), float(lat)]}
        full = {
            "id": img.image_id,
            "captured_at": img.captured_at_ms,
            "computed_geometry": point,
            "geometry": point,
            "computed_compass_angle": compass,
            "compass_angle": compass,
            "computed_altitude": p.height,  # the simulator's ground is at altitude 0
            "camera_type": img.camera_type,
            "camera_parameters": [img.focal, img.k1, img.k2],
            "width": img.width,
            "height": img.height,
            "sequence": img.sequence,
            "is_pano": False,
            **{f"thumb_{s}_url": f"{base_url}{THUMB_PREFIX}{img.image_id}/{s}.jpg" for s in THUMB_SIZES},
            "thumb_original_url": f"{base_url}{THUMB_PREFIX}{img.image_id}/original.jpg",
        }
        return {k: full[k] for k in ["id", *[f for f in fields if f != "id" and f in full]]}

    def true_camera(self, img: MlyImage, width: int, height: int) -> Camera:
        """The camera an image is really rendered from (true centre, heading minus the pano's heading error)."""
        p = self.sim.pano(img.pano_id)
        f = img.focal * max(width, height)
        return Camera(
            Intrinsics(width, height, f, f, width / 2.0, height / 2.0),
            Pose.from_heading([p.easting, p.northing, p.height], img.grid_heading_deg - p.heading_error_deg, 0.0),
        )

    def render(self, img: MlyImage, size: str) -> np.ndarray:
        """The RGB thumbnail of an image, `size` 256 | 1024 | 2048 (long side) or 'original', as the lens records it."""
        scale = 1.0 if size == "original" else min(1.0, int(size) / max(img.width, img.height))
        w, h = max(1, round(img.width * scale)), max(1, round(img.height * scale))
        cam = self.true_camera(img, w, h)
        p = self.sim.pano(img.pano_id)
        occ = self.sim.parked(p) if self.sim.parked_cars else []
        rgb = self.sim.renderer.render(cam, self.sim.appearance(p), occ).rgb
        if img.k1 or img.k2:
            rgb = _distort(rgb, cam.K.K, img.k1, img.k2)
        return rgb


def _distort(rgb: np.ndarray, K: np.ndarray, k1: float, k2: float) -> np.ndarray:
    """The pinhole image as a lens with radial distortion (k1, k2) would record it (OpenCV/OpenSfM model)."""
    h, w = rgb.shape[:2]
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    # for every distorted pixel, where the undistorted (pinhole) ray lands
    und = cv2.undistortPoints(pts, K, np.array([k1, k2, 0.0, 0.0]), P=K).reshape(h, w, 2).astype(np.float32)
    return cv2.remap(rgb, und[..., 0], und[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


@dataclass
class MapillaryServer:
    """A running emulator: base `url` (http://127.0.0.1:PORT), the `world` it serves, the in-memory `log`."""

    url: str
    port: int
    world: MapillaryWorld
    log: list[RequestRecord] = field(default_factory=list)


def _error(status: int, message: str, code: int, kind: str = "OAuthException") -> tuple[int, str, bytes]:
    return status, "application/json", json.dumps({"error": {"message": message, "type": kind, "code": code}}).encode()


def _make_handler(server: MapillaryServer, faults: Faults, paginate: bool) -> type[BaseHTTPRequestHandler]:
    lock = threading.Lock()
    render_lock = threading.Lock()
    recent: deque[float] = deque()
    counter = [0]
    world = server.world

    class Handler(BaseHTTPRequestHandler):
        """Answers search, image and thumbnail requests from the world, applying the configured faults."""

        protocol_version = "HTTP/1.1"

        def log_message(self, format: str, *args) -> None:  # noqa: A002 - the base class's signature
            """Silence http.server's stderr log: requests may carry tokens."""

        def do_GET(self) -> None:
            """One GET: count it, apply faults, answer, log it without the token."""
            arrived = time.time()
            url = urlparse(self.path)
            params = {k: v[-1] for k, v in parse_qs(url.query).items()}
            token = params.pop("access_token", "")
            auth = self.headers.get("Authorization", "")
            if auth.startswith("OAuth "):
                token = auth[len("OAuth ") :]
            with lock:
                counter[0] += 1
                k = counter[0]
                now = time.monotonic()
                while recent and now - recent[0] > 1.0:
                    recent.popleft()
                recent.append(now)
                in_window = len(recent)
            valid = bool(token) and (faults.valid_keys is None or token in faults.valid_keys)
            thumb = url.path.startswith(THUMB_PREFIX)
            status, ctype, body = self._answer(url.path, params, valid or thumb, k, in_window)
            if faults.slow_every and k % faults.slow_every == 0 and faults.slow_s > 0:
                time.sleep(faults.slow_s)
            with lock:
                server.log.append(RequestRecord(url.path, params, status, valid, arrived))
            if ctype == "image/jpeg" and faults.truncate_every and k % faults.truncate_every == 0:
                body = body[: len(body) // 2]
            send_body(self, status, ctype, body)

        def _answer(self, path: str, params: dict, authorised: bool, k: int, in_window: int) -> tuple[int, str, bytes]:
            if not authorised:
                return _error(401, "Invalid OAuth access token - Cannot parse access token", 190)
            if k <= faults.storm_first or (faults.rate_limit_per_s is not None and in_window > faults.rate_limit_per_s):
                return _error(429, "Application request limit reached", 4, "ApiException")
            if faults.error_every and k % faults.error_every == 0:
                return 503, "text/plain", b"Service Unavailable"
            try:
                if path == SEARCH_PATH:
                    return 200, "application/json", json.dumps(self._search(params)).encode()
                if path.startswith(THUMB_PREFIX):
                    return self._thumb(path)
                image_id = path.strip("/")
                img = world.images.get(image_id)
                if img is None:
                    return _error(404, f"Unsupported get request. Object with ID '{image_id}' does not exist", 100)
                fields = [f for f in params.get("fields", "id").split(",") if f]
                return 200, "application/json", json.dumps(world.record(img, fields, server.url)).encode()
            except InputError as exc:
                return _error(400, str(exc), 100, "GraphMethodException")

        def _search(self, params: dict) -> dict:
            try:
                bbox = tuple(float(v) for v in params.get("bbox", "").split(","))
                limit = int(params.get("limit", MAX_LIMIT))
                offset = int(params.get("after", 0))
            except ValueError:
                raise InputError("bbox must be minLon,minLat,maxLon,maxLat and limit a whole number") from None
            if len(bbox) != 4 or bbox[0] >= bbox[2] or bbox[1] >= bbox[3]:
                raise InputError("bbox must be minLon,minLat,maxLon,maxLat")
            if (bbox[2] - bbox[0]) * (bbox[3] - bbox[1]) > MAX_BBOX_AREA_DEG2:
                raise InputError(f"bbox area must be below {MAX_BBOX_AREA_DEG2} square degrees")
            if not 1 <= limit <= MAX_LIMIT:
                raise InputError(f"limit must be in 1..{MAX_LIMIT}")
            start, end = (_iso_ms(params.get(key)) for key in ("start_captured_at", "end_captured_at"))
            found = world.search(bbox, start, end)  # type: ignore[arg-type]
            fields = [f for f in params.get("fields", "id").split(",") if f]
            page = found[offset : offset + limit] if paginate else found[:limit]
            out: dict = {"data": [world.record(img, fields, server.url) for img in page]}
            if paginate and offset + limit < len(found):
                after = str(offset + limit)
                query = urlencode({**params, "after": after})
                out["paging"] = {"cursors": {"after": after}, "next": f"{server.url}{SEARCH_PATH}?{query}"}
            return out

        def _thumb(self, path: str) -> tuple[int, str, bytes]:
            image_id, _, name = path[len(THUMB_PREFIX) :].partition("/")
            img = world.images.get(image_id)
            size = name.removesuffix(".jpg")
            if img is None or size not in ("original", *map(str, THUMB_SIZES)):
                return 404, "text/plain", b"Not Found"
            with render_lock:
                rgb = world.render(img, size)
            ok, buf = cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
            return 200, "image/jpeg", buf.tobytes()

    return Handler


def _iso_ms(value: str | None) -> int | None:
    """Epoch milliseconds of an ISO 8601 time (a date alone is its midnight UTC); None for None."""
    if not value:
        return None
    try:
        when = datetime.fromisoformat(value.replace("Z", "+00:00"))
    except ValueError:
        raise InputError(f"not an ISO 8601 time: {value}") from None
    if when.tzinfo is None:
        when = when.replace(tzinfo=UTC)
    return int(when.timestamp() * 1000)


@contextmanager
def serve_mapillary(
    world: MapillaryWorld,
    host: str = "127.0.0.1",
    port: int = 0,
    faults: Faults | None = None,
    paginate: bool = True,
) -> Iterator[MapillaryServer]:
    """Run the emulated Mapillary API on loopback for the duration of a `with` block.

    `paginate` False answers a search with at most `limit` images and no `paging` (a truncated answer)."""
    if host not in ("127.0.0.1", "localhost", "::1"):
        raise InputError(f"the simulator serves on loopback only, not {host}")
    info = MapillaryServer("", 0, world)
    with serve_in_thread(_make_handler(info, faults or Faults(), paginate), host, port, "sim-mapillary") as bound:
        info.port, info.url = bound, f"http://{host}:{bound}"
        yield info
