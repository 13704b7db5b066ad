"""A loopback HTTP server that answers the Street View Static API from the simulator, with injectable faults.

Paths and parameters follow the real API (`/maps/api/streetview/metadata` and `/maps/api/streetview`,
`key`, `location=lat,lng` or `pano`, `size=WxH`, `heading`, `pitch`, `fov`, `radius`), so the `gsv`
client is tested end to end over real HTTP. The request log lives in memory only (keys are not kept).
"""

from __future__ import annotations

import json
import threading
import time
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler
from urllib.parse import parse_qs, urlparse

import cv2
import numpy as np

from spotter.errors import InputError
from spotter.geo import Projector
from spotter.httpserve import send_body, serve_in_thread
from spotter.sim.capture import StreetViewSim

METADATA_PATH = "/maps/api/streetview/metadata"
IMAGE_PATH = "/maps/api/streetview"
MAX_SIZE = 640


@dataclass(frozen=True)
class Faults:
    """Failures to inject. Counters are over all requests in arrival order (1-based)."""

    valid_keys: frozenset[str] | None = None  # None: any non-empty key is accepted
    rate_limit_per_s: float | None = None  # 429 for requests beyond this many in the trailing second
    storm_first: int = 0  # the first k requests get 429 ("429 storm")
    error_every: int = 0  # every n-th request gets 503
    slow_every: int = 0  # every n-th request waits `slow_s` before answering
    slow_s: float = 0.0
    truncate_every: int = 0  # every n-th image body is cut to half its bytes
    non_image_every: int = 0  # every n-th image request answers 200 with an HTML page
    zero_results: tuple[tuple[float, float, float], ...] = ()  # (lat, lon, radius_m) zones with no imagery


@dataclass
class RequestRecord:
    """One request as the server saw it (without the key): path, parameters, status, whether the key was valid."""

    path: str
    params: dict[str, str]
    status: int
    key_valid: bool
    t: float


@dataclass
class StreetViewServer:
    """A running server: base `url` (e.g. http://127.0.0.1:PORT) and the in-memory request `log`."""

    url: str
    port: int
    log: list[RequestRecord] = field(default_factory=list)


class _State:
    def __init__(self, sim: StreetViewSim, faults: Faults, server: StreetViewServer) -> None:
        self.sim, self.faults, self.server = sim, faults, server
        self.lock = threading.Lock()
        self.render_lock = threading.Lock()
        self.count = 0
        self.recent: deque[float] = deque()
        self.projector = Projector(sim.city.map.epsg)


def _every(n: int, k: int) -> bool:
    return n > 0 and k % n == 0


def _make_handler(state: _State) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        """Answers the two Static API paths from the simulator, applying the configured faults."""

        protocol_version = "HTTP/1.1"

        def log_message(self, format: str, *args) -> None:  # noqa: A002 - the base class's signature
            """Silence http.server's stderr log: requests carry API keys."""

        def do_GET(self) -> None:
            """One GET: count it, apply faults, answer, log it without the key."""
            url = urlparse(self.path)
            params = {k: v[-1] for k, v in parse_qs(url.query).items()}
            key = params.pop("key", "")
            f = state.faults
            with state.lock:
                state.count += 1
                k = state.count
                now = time.monotonic()
                while state.recent and now - state.recent[0] > 1.0:
                    state.recent.popleft()
                state.recent.append(now)
                in_window = len(state.recent)
            key_valid = bool(key) and (f.valid_keys is None or key in f.valid_keys)
            status, ctype, body = self._answer(url.path, params, key_valid, k, in_window)
            if _every(f.slow_every, k) and f.slow_s > 0:
                time.sleep(f.slow_s)
            with state.lock:
                state.server.log.append(RequestRecord(url.path, params, status, key_valid, time.time()))
            if ctype == "image/jpeg" and _every(f.truncate_every, k):
                body = body[: len(body) // 2]  # a corrupt JPEG delivered in full: only decoding notices
            send_body(self, status, ctype, body)

        def _answer(self, path: str, params: dict, key_valid: bool, k: int, in_window: int) -> tuple[int, str, bytes]:
            f = state.faults
            if path not in (METADATA_PATH, IMAGE_PATH):
                return 404, "text/plain", b"Not Found"
            if not key_valid:
                msg = "The provided API key is invalid."
                return 403, "application/json", _json({"error_message": msg, "status": "REQUEST_DENIED"})
            if k <= f.storm_first or (f.rate_limit_per_s is not None and in_window > f.rate_limit_per_s):
                return (
                    429,
                    "application/json",
                    _json({"error_message": "Rate limit exceeded.", "status": "OVER_QUERY_LIMIT"}),
                )
            if _every(f.error_every, k):
                return 503, "text/plain", b"Service Unavailable"
            try:
                meta = self._lookup(params)
            except InputError as exc:
                return 400, "application/json", _json({"error_message": str(exc), "status": "INVALID_REQUEST"})
            if path == METADATA_PATH:
                return 200, "application/json", _json(meta)
            if _every(f.non_image_every, k):
                return 200, "text/html", b"<html><body>Temporarily unavailable</body></html>"
            try:
                w, h, heading, pitch, fov = _crop_params(params)
            except InputError as exc:
                return 400, "text/plain", str(exc).encode()
            if meta["status"] != "OK":
                grey = np.full((h, w, 3), 228, np.uint8)
                return 404, "image/jpeg", cv2.imencode(".jpg", grey)[1].tobytes()
            # the API's headings are true-north bearings; the simulator renders in the UTM grid
            pano = state.sim.pano(meta["pano_id"])
            grid = float(state.sim.projector.grid_heading(heading, pano.easting, pano.northing))
            with state.render_lock:
                render, _ = state.sim.render_crop(meta["pano_id"], grid, pitch, fov, w, h)
            ok, buf = cv2.imencode(".jpg", render.rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
            return 200, "image/jpeg", buf.tobytes()

        def _lookup(self, params: dict) -> dict:
            if "pano" in params:
                return state.sim.metadata_by_pano(params["pano"])
            if "location" not in params:
                raise InputError("location or pano is required")
            try:
                lat, lon = (float(v) for v in params["location"].split(","))
            except ValueError:
                raise InputError(f"location must be lat,lng: {params['location']}") from None
            radius = float(params.get("radius", 50))
            for zlat, zlon, zr in state.faults.zero_results:
                e0, n0 = state.projector.to_utm(zlat, zlon)
                e1, n1 = state.projector.to_utm(lat, lon)
                if float(np.hypot(e1 - e0, n1 - n0)) <= zr:
                    return {"status": "ZERO_RESULTS"}
            return state.sim.metadata(lat, lon, radius)

    return Handler


def _json(obj: dict) -> bytes:
    return json.dumps(obj).encode()


def _crop_params(params: dict) -> tuple[int, int, float, float, float]:
    try:
        w, h = (int(v) for v in params.get("size", "").lower().split("x"))
        heading = float(params.get("heading", 0.0))
        pitch = float(params.get("pitch", 0.0))
        fov = float(params.get("fov", 90.0))
    except ValueError:
        raise InputError("size must be WIDTHxHEIGHT and heading/pitch/fov numbers") from None
    if not (0 < w <= MAX_SIZE and 0 < h <= MAX_SIZE):
        raise InputError(f"size {w}x{h} is outside 1..{MAX_SIZE}")
    if not (10.0 <= fov <= 120.0) or not (-90.0 <= pitch <= 90.0):
        raise InputError("fov must be in [10, 120] and pitch in [-90, 90]")
    return w, h, heading, pitch, fov


@contextmanager
def serve_streetview(
    sim: StreetViewSim, host: str = "127.0.0.1", port: int = 0, faults: Faults | None = None
) -> Iterator[StreetViewServer]:
    """Run the fake Street View Static API on loopback for the duration of a `with` block."""
    if host not in ("127.0.0.1", "localhost", "::1"):
        raise InputError(f"the simulator serves on loopback only, not {host}")
    server_info = StreetViewServer("", 0)
    state = _State(sim, faults or Faults(), server_info)
    with serve_in_thread(_make_handler(state), host, port, "sim-streetview") as bound:
        server_info.port, server_info.url = bound, f"http://{host}:{bound}"
        yield server_info
