"""The `mapillary` provider: Mapillary API v4 (open CC-BY-SA imagery) over requests.

Mapillary images cannot be re-aimed like Street View crops, so a viewpoint is served by the image that
looks its way: per tile, one search of the tile's bbox lists the images with their computed geometry,
compass angle, capture time and camera; a viewpoint takes the newest perspective image within `radius_m`
whose heading is within `max_heading_diff_deg`, nearest first among equals. Its thumbnail is fetched (the
smallest one at least the configured width, cached on disk by image id), undistorted with its
`camera_parameters` [focal, k1, k2] (focal relative to the long side), and returned with the camera at the
computed position and the compass angle turned from true north into the UTM grid. Fisheye and spherical
images are skipped (no crop of them is cut here). Searches follow `paging.next` and split a truncated
answer into quadrants. The token is a `Secret`, sent only as the Authorization header of API calls
(never to thumbnail URLs, which point at a CDN), never logged or stored. Requests are rate-limited (a
limiter shared by every worker when given one) and retried on 429, 5xx and timeouts with backoff.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import random
import threading
import time
from collections.abc import Callable
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import requests

from spotter.camera import Camera, Intrinsics, Pose
from spotter.errors import InputError
from spotter.geo import Projector, TileKey, tile_id
from spotter.imagery.base import Crop, FetchError, Viewpoint
from spotter.imagery.cache import RequestCache
from spotter.imagery.gsv import FetchStats, TokenBucket, _decode, _image_problem_bytes, _prefect_secret, retry_after_s
from spotter.imagery.ratelimit import Limiter
from spotter.secrets import Secret, install_redaction, redact

log = logging.getLogger(__name__)

TOKEN_ENV_VAR = "SPOTTER_MAPILLARY_TOKEN"
SECRET_BLOCK = "spotter-mapillary-token"
SEARCH_PATH = "/images"
THUMB_SIZES = (256, 1024, 2048)
SEARCH_FIELDS = (
    "id",
    "captured_at",
    "computed_geometry",
    "computed_compass_angle",
    "camera_type",
    "camera_parameters",
    "width",
    "height",
    *(f"thumb_{s}_url" for s in THUMB_SIZES),
    "thumb_original_url",
)
MAX_LIMIT = 2000
MAX_SPLIT_DEPTH = 6  # a truncated search is split into quadrants at most this deep (4^6 sub-searches)
CAMERA_HEIGHT_M = 2.5  # computed_altitude is above sea level: without terrain heights a car-mounted height is assumed


def resolve_token(token: str | Secret | None = None, secret_block: str | None = SECRET_BLOCK) -> Secret:
    """The access token: the argument, else $SPOTTER_MAPILLARY_TOKEN, else a Prefect Secret block."""
    if isinstance(token, Secret):
        return token
    if token:
        return Secret(token)
    if os.environ.get(TOKEN_ENV_VAR):
        return Secret(os.environ[TOKEN_ENV_VAR])
    value = _prefect_secret(secret_block) if secret_block else None
    if value:
        return Secret(value)
    where = f" or create the Prefect Secret block '{secret_block}'" if secret_block else ""
    raise InputError(f"no Mapillary access token: set {TOKEN_ENV_VAR}{where}")


@dataclasses.dataclass(frozen=True)
class MlyImage:
    """One image of a search, in the region's UTM grid: position, grid heading, capture day, camera."""

    image_id: str
    easting: float
    northing: float
    grid_heading_deg: float
    captured_at: str  # ISO date (UTC), what tiles record as capture_date
    camera_type: str
    width: int
    height: int
    focal: float
    k1: float
    k2: float
    thumbs: dict[int, str]  # long side -> URL; 0 is the original


def capture_day(captured_at_ms: int) -> str:
    """The UTC date of an epoch-milliseconds capture time, as YYYY-MM-DD."""
    return datetime.fromtimestamp(captured_at_ms / 1000.0, UTC).date().isoformat()


def _next_instant(date: str) -> str:
    """The start of the day (YYYY-MM-DD) or month (YYYY-MM) after `date`, as an ISO 8601 UTC time."""
    try:
        if len(date) >= 10:
            return f"{(datetime.fromisoformat(date[:10]).date() + timedelta(days=1)).isoformat()}T00:00:00Z"
        year, month = (int(v) for v in date[:7].split("-"))
    except ValueError:
        raise InputError(f"not a capture date (YYYY-MM-DD or YYYY-MM): {date!r}") from None
    year, month = (year + 1, 1) if month == 12 else (year, month + 1)
    return f"{year:04d}-{month:02d}-01T00:00:00Z"


class MapillaryProvider:
    """Mapillary API v4 client returning undistorted perspective images with their reported cameras."""

    name = "mapillary"

    def __init__(
        self,
        epsg: int,
        base_url: str = "https://graph.mapillary.com",
        token: str | Secret | None = None,
        cache_dir: str | Path | None = None,
        rate_per_s: float = 10.0,
        retries: int = 5,
        timeout_s: float = 10.0,
        *,
        tile_size_m: float = 250.0,
        width: int = 640,
        radius_m: float = 10.0,
        max_heading_diff_deg: float = 30.0,
        limit: int = MAX_LIMIT,
        backoff_s: float = 0.5,
        max_backoff_s: float = 30.0,
        limiter: Limiter | None = None,
        secret_block: str | None = SECRET_BLOCK,
        session: requests.Session | None = None,
        sleep: Callable[[float], None] = time.sleep,
        seed: int | None = None,
    ) -> None:
        install_redaction()
        if not 1 <= limit <= MAX_LIMIT:
            raise InputError(f"a Mapillary search limit must be in 1..{MAX_LIMIT}, got {limit}")
        self.epsg = int(epsg)
        self.base_url = base_url.rstrip("/")
        self._token = resolve_token(token, secret_block)
        self.cache = RequestCache(cache_dir) if cache_dir is not None else None
        self.retries, self.timeout_s = int(retries), float(timeout_s)
        self.tile_size_m, self.width = float(tile_size_m), int(width)
        self.radius_m, self.max_heading_diff_deg = float(radius_m), float(max_heading_diff_deg)
        self.limit = int(limit)
        self.backoff_s, self.max_backoff_s = float(backoff_s), float(max_backoff_s)
        self._sleep = sleep
        self._limiter: Limiter = limiter or TokenBucket(rate_per_s, sleep=sleep)
        self._shared_session = session
        self._local = threading.local()
        self._rng = random.Random(seed)
        self._proj = Projector(self.epsg)
        self._tiles: dict[str, list[MlyImage]] = {}
        self._tiles_lock = threading.Lock()
        self.stats = FetchStats()
        self.skipped_camera_types: dict[str, int] = {}

    def __repr__(self) -> str:
        return f"MapillaryProvider(epsg={self.epsg}, base_url={self.base_url!r}, token={self._token!r})"

    # --- viewpoints -> images ---------------------------------------------------------------------------

    def fetch(self, viewpoint: Viewpoint) -> Crop:
        """The image that serves `viewpoint`, undistorted, with its camera; FetchError('zero_results') if none.

        The returned viewpoint keeps its id (sample and heading as planned) and carries the image's position,
        pitch 0 (images are taken level) and field of view."""
        tid = viewpoint.tile_id or tile_id(self.epsg, viewpoint.easting, viewpoint.northing, self.tile_size_m)
        img = self.choose(viewpoint, self.images_in_tile(tid))
        if img is None:
            raise FetchError(
                "zero_results",
                f"no Mapillary image within {self.radius_m:g} m looking within "
                f"{self.max_heading_diff_deg:g} deg of {viewpoint.id}",
            )
        rgb = self._thumbnail(img)
        h, w = rgb.shape[:2]
        f = img.focal * max(w, h)
        K = Intrinsics(w, h, f, f, w / 2.0, h / 2.0)
        if img.k1 or img.k2:
            rgb = cv2.undistort(rgb, K.K, np.array([img.k1, img.k2, 0.0, 0.0]))
        camera = Camera(K, Pose.from_heading((img.easting, img.northing, CAMERA_HEIGHT_M), img.grid_heading_deg, 0.0))
        snapped = dataclasses.replace(
            viewpoint, easting=img.easting, northing=img.northing, pitch_deg=0.0, fov_deg=K.hfov_deg, width=w, height=h
        )
        return Crop(snapped, rgb, camera, pano_id=img.image_id, capture_date=img.captured_at)

    def choose(self, viewpoint: Viewpoint, images: list[MlyImage]) -> MlyImage | None:
        """The newest perspective image near the viewpoint looking its way (then nearest, then best aligned)."""
        best, best_key = None, None
        for img in images:
            if img.camera_type != "perspective":
                continue
            dist = math.hypot(img.easting - viewpoint.easting, img.northing - viewpoint.northing)
            turn = abs((img.grid_heading_deg - viewpoint.heading_deg + 180.0) % 360.0 - 180.0)
            if dist > self.radius_m or turn > self.max_heading_diff_deg:
                continue
            key = (img.captured_at, -dist, -turn)
            if best_key is None or key > best_key:
                best, best_key = img, key
        return best

    def images_in_tile(self, tid: str) -> list[MlyImage]:
        """The images within `radius_m` of a tile (those its viewpoints may take): one search per tile and provider,
        kept in memory."""
        with self._tiles_lock:
            cached = self._tiles.get(tid)
        if cached is not None:
            return cached
        e0, n0, e1, n1 = TileKey.parse(tid).bounds
        r = self.radius_m
        found = [
            img
            for img in self.search(self.tile_bbox(tid, r))
            if e0 - r <= img.easting <= e1 + r and n0 - r <= img.northing <= n1 + r
        ]
        with self._tiles_lock:
            self._tiles[tid] = found
        return found

    def tile_bbox(self, tid: str, margin_m: float = 0.0) -> tuple[float, float, float, float]:
        """The lon/lat bbox (W, S, E, N) around a tile of this provider's EPSG, grown by `margin_m`."""
        key = TileKey.parse(tid)
        if key.epsg != self.epsg:
            raise InputError(f"tile {tid} is not in EPSG:{self.epsg}")
        e0, n0, e1, n1 = key.bounds
        es, ns = [e0 - margin_m, e1 + margin_m], [n0 - margin_m, n1 + margin_m]
        lat, lon = self._proj.to_latlon(np.repeat(es, 2), np.tile(ns, 2))
        return float(np.min(lon)), float(np.min(lat)), float(np.max(lon)), float(np.max(lat))

    # --- staleness --------------------------------------------------------------------------------------

    def newer_capture(self, tid: str, viewpoints: list[Viewpoint], after: str) -> str:
        """The newest capture date after `after` (YYYY-MM-DD) among images that would serve the tile's viewpoints,
        or '' if there is none: one search of the tile, filtered server-side to later capture times."""
        start = _next_instant(after) if after else None
        newer = self.search(self.tile_bbox(tid, self.radius_m), start=start)
        chosen = {img.captured_at for vp in viewpoints if (img := self.choose(vp, newer)) is not None}
        return max((d for d in chosen if d > after), default="")

    # --- HTTP -------------------------------------------------------------------------------------------

    def search(
        self,
        bbox: tuple[float, float, float, float],
        start: str | None = None,
        fields: tuple[str, ...] = SEARCH_FIELDS,
        depth: int = 0,
    ) -> list[MlyImage]:
        """Images in a lon/lat bbox (W, S, E, N): pages followed via `paging.next`; an answer of `limit` images
        with no next page may be truncated, so the bbox is searched again as four quadrants."""
        params = {
            "bbox": ",".join(f"{v:.7f}" for v in bbox),
            "fields": ",".join(fields),
            "limit": str(self.limit),
        }
        if start:
            params["start_captured_at"] = start
        body = self._get_json(self.base_url + SEARCH_PATH, params)
        rows, pages = list(body.get("data") or []), 1
        while (body.get("paging") or {}).get("next"):
            body = self._get_json(body["paging"]["next"], None)
            rows += body.get("data") or []
            pages += 1
        if pages == 1 and len(rows) >= self.limit and depth < MAX_SPLIT_DEPTH:
            w, s, e, n = bbox
            cx, cy = (w + e) / 2, (s + n) / 2
            quads = [(w, s, cx, cy), (cx, s, e, cy), (w, cy, cx, n), (cx, cy, e, n)]
            merged = {img.image_id: img for q in quads for img in self.search(q, start, fields, depth + 1)}
            return [merged[k] for k in sorted(merged)]
        out = {}
        for row in rows:
            img = self._image(row)
            if img is not None:
                out[img.image_id] = img
        return [out[k] for k in sorted(out)]

    def _image(self, row: dict[str, Any]) -> MlyImage | None:
        """An API record as an MlyImage in the UTM grid; None (counted) for a record without pose or camera."""
        try:
            lon, lat = (float(v) for v in row["computed_geometry"]["coordinates"][:2])
            compass = float(row["computed_compass_angle"])
            kind = str(row.get("camera_type") or "perspective")
            params = [float(v) for v in (row.get("camera_parameters") or [])]
            width, height = int(row["width"]), int(row["height"])
            captured = capture_day(int(row["captured_at"]))
        except (KeyError, TypeError, ValueError, IndexError):
            self.skipped_camera_types["unposed"] = self.skipped_camera_types.get("unposed", 0) + 1
            return None
        if not params:
            kind = "uncalibrated"  # no camera_parameters: no intrinsics to build a camera from
        if kind != "perspective":
            self.skipped_camera_types[kind] = self.skipped_camera_types.get(kind, 0) + 1
        e, n = (float(v) for v in self._proj.to_utm(lat, lon))
        thumbs = {s: row[f"thumb_{s}_url"] for s in THUMB_SIZES if row.get(f"thumb_{s}_url")}
        if row.get("thumb_original_url"):
            thumbs[0] = row["thumb_original_url"]
        focal, k1, k2 = (params + [0.0, 0.0, 0.0])[:3]
        return MlyImage(
            image_id=str(row["id"]),
            easting=e,
            northing=n,
            grid_heading_deg=float(self._proj.grid_heading(compass, e, n)),
            captured_at=captured,
            camera_type=kind,
            width=width,
            height=height,
            focal=focal,
            k1=k1,
            k2=k2,
            thumbs=thumbs,
        )

    def _thumbnail(self, img: MlyImage) -> np.ndarray:
        """The smallest thumbnail whose long side reaches `width` (else the largest), resized to at most `width`."""
        sizes = sorted(s for s in img.thumbs if s)
        pick = next((s for s in sizes if s >= self.width), 0 if 0 in img.thumbs else (sizes[-1] if sizes else None))
        if pick is None:
            raise FetchError("bad_image", f"image {img.image_id} has no thumbnail URL")
        ckey = {"image": img.image_id, "thumb": str(pick)}
        body = self.cache.get_bytes("mapillary/thumb", ckey, "jpg") if self.cache is not None else None
        if body is not None and _image_problem_bytes(body) is None:
            self.stats.count("cache_hits")
        else:
            body = self._request(img.thumbs[pick], None, image=True).content
            if self.cache is not None:
                self.cache.put_bytes("mapillary/thumb", ckey, body, "jpg")
        rgb = _decode(body)
        h, w = rgb.shape[:2]
        if max(w, h) > self.width:
            s = self.width / max(w, h)
            rgb = cv2.resize(rgb, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
        return rgb

    def _get_json(self, url: str, params: dict[str, str] | None) -> dict[str, Any]:
        resp = self._request(url, params)
        try:
            body = resp.json()
        except ValueError:
            raise FetchError("server_error", f"answer from {self._where(url)} is not JSON") from None
        if not isinstance(body, dict):
            raise FetchError("server_error", f"answer from {self._where(url)} is not a JSON object")
        return body

    def _where(self, url: str) -> str:
        return redact(url.split("?", 1)[0])

    def _request(self, url: str, params: dict[str, str] | None, image: bool = False) -> requests.Response:
        """GET with retries: 429/5xx/timeouts (and bad image bodies) retry with backoff; 401/403 and 4xx fail at once.

        The token goes as a header to API calls only: thumbnails (`image`) come from CDN URLs that need none."""
        headers = {} if image else {"Authorization": f"OAuth {self._token.reveal()}"}
        where = self._where(url)
        reason, detail, retry_after = "server_error", "", None
        for attempt in range(self.retries + 1):
            if attempt:
                self.stats.count("retries", reason)
                self._sleep(self._backoff(attempt, retry_after))
            retry_after = None
            self._limiter.acquire()
            self.stats.count("requests")
            try:
                resp = self._session().get(url, params=params, headers=headers, timeout=self.timeout_s)
            except requests.Timeout:
                reason, detail = "timeout", f"no answer from {where} within {self.timeout_s:g} s"
                continue
            except requests.ConnectionError as exc:
                reason, detail = "unreachable", f"{type(exc).__name__} for {where}"
                continue
            code = resp.status_code
            if code in (401, 403):
                raise FetchError("denied", f"HTTP {code} from {where} (access token not valid?)")
            if code == 429:
                reason, detail = "rate_limited", f"HTTP 429 from {where}"
                retry_after = retry_after_s(resp.headers.get("Retry-After"))
                continue
            if code >= 500:
                reason, detail = "server_error", f"HTTP {code} from {where}"
                continue
            if code == 404:
                raise FetchError("zero_results", f"HTTP 404 from {where}")
            if code != 200:
                raise FetchError(f"http_{code}", f"HTTP {code} from {where}")
            problem = _image_problem_bytes(resp.content) if image else None
            if problem is not None:
                reason, _, detail = problem.partition(": ")
                continue
            return resp
        raise FetchError(reason, f"{detail} (after {self.retries + 1} attempts)")

    def _session(self) -> requests.Session:
        if self._shared_session is not None:
            return self._shared_session
        if not hasattr(self._local, "session"):
            self._local.session = requests.Session()
        return self._local.session

    def _backoff(self, attempt: int, retry_after: float | None) -> float:
        """Exponential backoff with jitter in [0.5, 1] x base x 2^(attempt-1); Retry-After wins when longer."""
        base = min(self.max_backoff_s, self.backoff_s * 2 ** (attempt - 1))
        delay = base * (0.5 + 0.5 * self._rng.random())
        if retry_after is not None:
            delay = max(delay, min(retry_after, self.max_backoff_s))
        return delay
