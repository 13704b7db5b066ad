"""The `gsv` provider: Google Street View Static API over requests.

Per viewpoint: a metadata call at the viewpoint's lat/lng (free of charge) snaps it to the nearest pano
and gives its id and capture date; then the crop is fetched by pano id with heading/pitch/fov/size.
Both answers go through a content-addressed on-disk cache, so a re-run never pays twice. Requests are
rate-limited by a token bucket and retried with exponential backoff and jitter on 429, 5xx, timeouts
and truncated images (honouring Retry-After); 403 fails at once. The API key is a `Secret`: it only
leaves the process as a request parameter, never in logs, exceptions, reprs, cache names or files.
"""

from __future__ import annotations

import dataclasses
import email.utils
import logging
import os
import random
import threading
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import requests

from spotter.camera import Camera, Intrinsics, Pose
from spotter.errors import InputError
from spotter.geo import Projector
from spotter.imagery.base import Crop, FetchError, Viewpoint
from spotter.imagery.cache import RequestCache
from spotter.imagery.ratelimit import Limiter
from spotter.secrets import Secret, install_redaction, redact

log = logging.getLogger(__name__)

KEY_ENV_VAR = "SPOTTER_GSV_KEY"
OLD_KEY_ENV_VARS = ("GSV_API_KEY", "GOOGLE_MAPS_API_KEY")  # refused with a hint, never read
SECRET_BLOCK = "spotter-gsv-key"
CAMERA_HEIGHT_M = 2.5  # Street View car camera height above the road
METADATA_PATH = "/maps/api/streetview/metadata"
IMAGE_PATH = "/maps/api/streetview"
_JPEG_START, _JPEG_END = b"\xff\xd8", b"\xff\xd9"
# metadata statuses that answer the question (cached) vs. ones that are worth retrying
_NO_PANO = {"ZERO_RESULTS", "NOT_FOUND"}


def resolve_key(key: str | Secret | None = None, secret_block: str | None = SECRET_BLOCK) -> Secret:
    """The API key: the argument, else $SPOTTER_GSV_KEY, else a Prefect Secret block.

    The old names GSV_API_KEY and GOOGLE_MAPS_API_KEY are not read: with no key found, one of them set is
    refused with a hint to rename it (rather than a build that silently has no key).
    """
    if isinstance(key, Secret):
        return key
    if key:
        return Secret(key)
    if os.environ.get(KEY_ENV_VAR):
        return Secret(os.environ[KEY_ENV_VAR])
    if secret_block:
        value = _prefect_secret(secret_block)
        if value:
            return Secret(value)
    old = [var for var in OLD_KEY_ENV_VARS if os.environ.get(var)]
    if old:
        raise InputError(f"no Street View API key: {old[0]} is no longer read; rename it to {KEY_ENV_VAR}")
    where = f" or create the Prefect Secret block '{secret_block}'" if secret_block else ""
    raise InputError(f"no Street View API key: set {KEY_ENV_VAR}{where}")


def _prefect_secret(name: str) -> str | None:
    """The value of a Prefect Secret block, or None when Prefect has no such block (or no server)."""
    try:
        from prefect.blocks.system import Secret as PrefectSecret

        value = PrefectSecret.load(name).get()
    # Prefect raises ValueError for a missing block and assorted client errors without a server.
    except Exception as exc:  # noqa: BLE001
        log.debug("no Prefect secret block %r: %s", name, type(exc).__name__)
        return None
    return str(value) if value else None


class TokenBucket:
    """A thread-safe token bucket: on average `rate_per_s` acquisitions per second, bursts up to `burst`."""

    def __init__(
        self,
        rate_per_s: float,
        burst: float | None = None,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if rate_per_s <= 0:
            raise InputError(f"imagery.rate_per_s must be positive, got {rate_per_s}")
        self.rate = float(rate_per_s)
        self.burst = float(burst if burst is not None else max(1.0, rate_per_s))
        self._clock, self._sleep = clock, sleep
        self._tokens = self.burst
        self._last = clock()
        self._lock = threading.Lock()

    def acquire(self) -> float:
        """Take one token, sleeping until one is available; returns the seconds waited."""
        with self._lock:
            now = self._clock()
            self._tokens = min(self.burst, self._tokens + (now - self._last) * self.rate)
            self._last = now
            self._tokens -= 1.0
            wait = max(0.0, -self._tokens / self.rate)
        if wait > 0:
            self._sleep(wait)
        return wait


@dataclasses.dataclass
class FetchStats:
    """Counters a build reports: paid requests, cache hits, retries by reason (safe to bump from threads)."""

    requests: int = 0
    cache_hits: int = 0
    retries: dict[str, int] = dataclasses.field(default_factory=dict)
    _lock: threading.Lock = dataclasses.field(default_factory=threading.Lock, repr=False, compare=False)

    def count(self, what: str, reason: str = "") -> None:
        """Add one to `requests`, `cache_hits` or (with a reason) `retries[reason]`."""
        with self._lock:
            if what == "retries":
                self.retries[reason] = self.retries.get(reason, 0) + 1
            else:
                setattr(self, what, getattr(self, what) + 1)


class GsvProvider:
    """Street View Static API client returning crops with cameras at the snapped pano positions."""

    name = "gsv"

    def __init__(
        self,
        epsg: int,
        base_url: str = "https://maps.googleapis.com",
        key: str | Secret | None = None,
        cache_dir: str | Path | None = None,
        rate_per_s: float = 20.0,
        retries: int = 5,
        timeout_s: float = 10.0,
        *,
        radius_m: int = 50,
        source: str = "outdoor",
        backoff_s: float = 0.5,
        max_backoff_s: float = 30.0,
        secret_block: str | None = SECRET_BLOCK,
        session: requests.Session | None = None,
        sleep: Callable[[float], None] = time.sleep,
        seed: int | None = None,
        limiter: Limiter | None = None,
    ) -> None:
        install_redaction()
        self.epsg = int(epsg)
        self.base_url = base_url.rstrip("/")
        self._key = resolve_key(key, secret_block)
        self.cache = RequestCache(cache_dir) if cache_dir is not None else None
        self.retries = int(retries)
        self.timeout_s = float(timeout_s)
        self.radius_m = int(radius_m)
        self.source = source
        self.backoff_s = float(backoff_s)
        self.max_backoff_s = float(max_backoff_s)
        self._sleep = sleep
        self._bucket: Limiter = limiter or TokenBucket(rate_per_s, sleep=sleep)  # a SharedTokenBucket spans processes
        self._shared_session = session
        self._local = threading.local()  # one requests.Session per thread: Sessions are not thread-safe
        self._rng = random.Random(seed)
        self._proj = Projector(self.epsg)
        self.stats = FetchStats()

    def __repr__(self) -> str:
        return f"GsvProvider(epsg={self.epsg}, base_url={self.base_url!r}, key={self._key!r}, cache={self.cache!r})"

    def fetch(self, viewpoint: Viewpoint) -> Crop:
        """Snap to the nearest pano, then fetch the crop by pano id; raises FetchError with a short reason.

        The returned viewpoint carries the pano's position (its sample and tile ids stay those planned),
        and the camera uses the heading/pitch/fov exactly as sent (rounded to 0.01 degrees). Headings are sent
        as the API's true-north bearings and turned back into the UTM grid for the camera."""
        meta = self.metadata(viewpoint)
        lat, lng = meta["lat"], meta["lng"]
        e, n = self._proj.to_utm(lat, lng)
        e, n = float(e), float(n)
        params = {
            "pano": meta["pano_id"],
            "size": f"{viewpoint.width}x{viewpoint.height}",
            "heading": f"{float(self._proj.true_heading(viewpoint.heading_deg, e, n)):.2f}",  # the API's true north
            "pitch": f"{viewpoint.pitch_deg:.2f}",
            "fov": f"{viewpoint.fov_deg:.2f}",
            "return_error_code": "true",
        }
        body = self._cached_bytes(IMAGE_PATH, params)
        if body is None:
            body = self._request(IMAGE_PATH, params, _image_problem).content
            if self.cache is not None:
                self.cache.put_bytes(IMAGE_PATH, params, body, "jpg")
        rgb = _decode(body)  # checked: both the cached and the fresh body passed _image_problem_bytes
        h, w = rgb.shape[:2]
        snapped = dataclasses.replace(viewpoint, easting=e, northing=n)
        true_heading, pitch, fov = (float(params[k]) for k in ("heading", "pitch", "fov"))
        heading = float(self._proj.grid_heading(true_heading, e, n))
        camera = Camera(Intrinsics.from_fov(w, h, fov), Pose.from_heading((e, n, CAMERA_HEIGHT_M), heading, pitch))
        return Crop(snapped, rgb, camera, pano_id=meta["pano_id"], capture_date=meta.get("date", ""))

    def metadata(self, viewpoint: Viewpoint, fresh: bool = False) -> dict[str, Any]:
        """Nearest pano to the viewpoint: {'pano_id', 'lat', 'lng', 'date'}; FetchError('zero_results') if none.

        `fresh` asks the service even when the cache holds an answer (and caches the new one)."""
        lat, lng = self._proj.to_latlon(viewpoint.easting, viewpoint.northing)
        params = {"location": f"{float(lat):.7f},{float(lng):.7f}", "radius": str(self.radius_m), "source": self.source}
        record = self.cache.get_json(METADATA_PATH, params) if self.cache is not None and not fresh else None
        if record is not None:
            self.stats.count("cache_hits")
        else:
            body = self._request(METADATA_PATH, params, _metadata_problem).json()
            record = _metadata_record(body)
            if self.cache is not None:
                self.cache.put_json(METADATA_PATH, params, record)
        if record["status"] in _NO_PANO:
            raise FetchError("zero_results", f"no pano within {self.radius_m} m of {params['location']}")
        return record

    def newer_capture(self, tile_id: str, viewpoints: list[Viewpoint], after: str) -> str:
        """The newest pano date after `after` at the tile's sample locations, or '': one uncached metadata call
        (free of charge, rate-limited) per sample location. A location the service cannot answer is logged and
        not judged."""
        places: dict[str, Viewpoint] = {}
        for vp in viewpoints:
            places.setdefault(vp.sample_id, vp)
        dates = []
        for vp in places.values():
            try:
                dates.append(str(self.metadata(vp, fresh=True).get("date", "")))
            except FetchError as exc:
                if exc.reason != "zero_results":
                    log.warning("tile %s: no imagery date for %s (%s)", tile_id, vp.sample_id, exc)
        return max((d for d in dates if d > after), default="")

    def _cached_bytes(self, path: str, params: dict[str, str]) -> bytes | None:
        if self.cache is None:
            return None
        body = self.cache.get_bytes(path, params, "jpg")
        if body is not None and _image_problem_bytes(body) is None:
            self.stats.count("cache_hits")
            return body
        return None

    def _request(
        self, path: str, params: dict[str, str], problem: Callable[[requests.Response], str | None]
    ) -> requests.Response:
        """GET with retries: 429/5xx/timeouts/`problem(resp)` retry with backoff; 403 and 4xx fail at once."""
        url = self.base_url + path
        reason, detail, retry_after = "server_error", "", None
        for attempt in range(self.retries + 1):
            if attempt:
                self.stats.count("retries", reason)
                self._sleep(self.backoff_delay(attempt, retry_after))
            retry_after = None
            self._bucket.acquire()
            self.stats.count("requests")
            try:
                resp = self._session().get(url, params={**params, "key": self._key.reveal()}, timeout=self.timeout_s)
            except requests.Timeout:
                reason, detail = "timeout", f"no answer from {self.base_url}{path} within {self.timeout_s:g} s"
                continue
            except requests.ConnectionError as exc:
                reason, detail = "unreachable", redact(f"{type(exc).__name__} for {self.base_url}{path}")
                continue
            code = resp.status_code
            if code == 403:
                raise FetchError("denied", f"HTTP 403 from {self.base_url}{path} (key not valid for this API?)")
            if code == 429:
                reason, detail = "rate_limited", f"HTTP 429 from {self.base_url}{path}"
                retry_after = retry_after_s(resp.headers.get("Retry-After"))
                continue
            if code >= 500:
                reason, detail = "server_error", f"HTTP {code} from {self.base_url}{path}"
                continue
            if code == 404:
                raise FetchError("zero_results", f"HTTP 404 from {self.base_url}{path}: no imagery")
            if code != 200:
                raise FetchError(f"http_{code}", f"HTTP {code} from {self.base_url}{path}")
            bad = problem(resp)
            if bad is None:
                return resp
            reason, detail = bad.split(":", 1)[0], redact(bad)
            if reason == "denied":
                raise FetchError("denied", detail)
        log.warning("giving up on %s after %d attempts: %s", path, self.retries + 1, reason)
        raise FetchError(reason, f"{detail} (after {self.retries + 1} attempts)")

    def _session(self) -> requests.Session:
        if self._shared_session is not None:
            return self._shared_session
        if not hasattr(self._local, "session"):
            self._local.session = requests.Session()
        return self._local.session

    def backoff_delay(self, attempt: int, retry_after: float | None = None) -> float:
        """Exponential backoff with jitter in [0.5, 1] x base x 2^(attempt-1); Retry-After wins when longer."""
        base = min(self.max_backoff_s, self.backoff_s * 2 ** (attempt - 1))
        delay = base * (0.5 + 0.5 * self._rng.random())
        if retry_after is not None:
            delay = max(delay, min(retry_after, self.max_backoff_s))
        return delay


def retry_after_s(value: str | None) -> float | None:
    """Retry-After as seconds (delta-seconds or an HTTP date)."""
    if not value:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    if when.tzinfo is None:
        when = when.replace(tzinfo=UTC)
    return max(0.0, (when - datetime.now(UTC)).total_seconds())


def _metadata_problem(resp: requests.Response) -> str | None:
    try:
        body = resp.json()
    except ValueError:
        return "server_error: metadata answer is not JSON"
    status = body.get("status") if isinstance(body, dict) else None
    if status == "OK":
        if not body.get("pano_id") or "location" not in body:
            return "server_error: metadata answer without pano_id/location"
        return None
    if status in _NO_PANO:
        return None
    if status == "REQUEST_DENIED":
        return "denied: metadata status REQUEST_DENIED"
    if status == "OVER_QUERY_LIMIT":
        return "rate_limited: metadata status OVER_QUERY_LIMIT"
    return f"server_error: metadata status {status!r}"


def _metadata_record(body: dict[str, Any]) -> dict[str, Any]:
    """Only the fields Spotter keeps (nothing else from the answer reaches the cache)."""
    if body["status"] in _NO_PANO:
        return {"status": body["status"]}
    loc = body["location"]
    return {
        "status": "OK",
        "pano_id": str(body["pano_id"]),
        "lat": float(loc["lat"]),
        "lng": float(loc["lng"]),
        "date": str(body.get("date", "")),
    }


def _image_problem(resp: requests.Response) -> str | None:
    return _image_problem_bytes(resp.content)


def _image_problem_bytes(body: bytes) -> str | None:
    """Why an image body is unusable (truncated JPEG, not an image), or None."""
    if body.startswith(_JPEG_START) and not body.rstrip(b"\x00\r\n").endswith(_JPEG_END):
        return f"bad_image: truncated JPEG ({len(body)} bytes, no end marker)"
    if _decode(body) is None:
        return f"bad_image: body of {len(body)} bytes does not decode as an image"
    return None


def _decode(body: bytes) -> np.ndarray | None:
    bgr = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_COLOR) if body else None
    return None if bgr is None else cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
