"""Localize a whole sequence folder against a database: the glue between files, the tile store and the engine."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from spotter.camera import Intrinsics
from spotter.config import LocalizerConfig, SpotterConfig
from spotter.errors import InputError
from spotter.geo import Projector
from spotter.localize.codebooks import PerTileVlad
from spotter.localize.engine import FrameInput, FrameResult, Localizer
from spotter.localize.memo import FrameMemo
from spotter.localize.sequence import Sequence, read_sequence
from spotter.localize.start import DEFAULT, Start, resolve_start
from spotter.localize.tilestore import TileStore
from spotter.tiles.bundle import BundleTrust
from spotter.vision.features.base import Features, LocalFeatureExtractor
from spotter.vision.globaldesc.base import GlobalDescriptor
from spotter.weights import localizer_weights


def load_describer(store: TileStore, cfg: SpotterConfig) -> GlobalDescriptor | PerTileVlad:
    """The global descriptor the database was built with: VLAD with each tile's own codebook (one per region, loaded
    from the database as tiles need them), or the configured NetVLAD weights."""
    from spotter.vision.globaldesc import get_global

    backend = str(store.header().get("global_backend") or cfg.global_desc.backend)
    if backend == "vlad":
        return PerTileVlad(store)
    weights = cfg.global_desc.weights_path
    return get_global(backend, **({"weights_path": weights} if weights else {}))


def build_localizer(
    store: TileStore,
    seq: Sequence,
    mode: str,
    cfg: SpotterConfig,
    start: str | Start = DEFAULT,
    memo: FrameMemo | None = None,
) -> Localizer:
    """A Localizer with the feature backend recorded in the database's tiles, ranking each tile with its own codebook;
    GPS-free it starts from `start` (by default the sequence's first GPS fix, see spotter.localize.start); `memo`
    reuses earlier runs' work on the same frames (spotter.localize.memo)."""
    import dataclasses

    from spotter.vision.features import extractor_from_config
    from spotter.vision.matching import matcher_from_config

    head = store.header()
    backend = str(head.get("feature_backend") or cfg.features.backend)
    fcfg = dataclasses.replace(cfg.features, backend=backend)
    extractor = extractor_from_config(fcfg, runtime=cfg.localizer.feature_runtime)
    matcher = matcher_from_config(fcfg, cfg.localizer.match_precision)
    describer = load_describer(store, cfg)
    gcfg = dataclasses.replace(cfg.global_desc, backend=str(head.get("global_backend") or cfg.global_desc.backend))
    store.require(localizer_weights(fcfg, gcfg), gcfg.backend)
    prior = resolve_start(start, seq).prior(store.epsg) if mode == "free" else None
    return Localizer(
        store,
        extractor,
        matcher,
        describer,
        query_camera(seq.intrinsics, head, cfg),
        cfg.localizer,
        mode,
        cfg.features.query_max_keypoints,
        prior,
        memo,
    )


QUERY_SCALES = ("database", "fixed")


def database_focal_px(head: dict) -> float | None:
    """The database's pixel scale: the header tile's `focal_px` (median fx of its crops); None for tiles built
    before it was recorded, or a value that is not a positive number."""
    value = head.get("focal_px")
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or value <= 0:
        return None
    return float(value)


def query_working_width(intr: Intrinsics, db_focal_px: float | None, lc: LocalizerConfig) -> int:
    """The width the engine sees the query at. 'database' scale: the width at which the query's fx equals the
    database's, W * f_db / fx, clipped to [query_width_min, query_width_max] and to the frame's own width (never
    upscaled); 'fixed' scale, or a database without focal_px: the frame's width, at most query_width."""
    if lc.query_scale not in QUERY_SCALES:
        raise InputError(f"localizer.query_scale must be one of {', '.join(QUERY_SCALES)}, got '{lc.query_scale}'")
    if lc.query_scale == "fixed" or db_focal_px is None:
        return min(intr.width, lc.query_width)
    if not 0 < lc.query_width_min <= lc.query_width_max:
        raise InputError(
            f"localizer.query_width_min and query_width_max must satisfy 0 < min <= max, got "
            f"{lc.query_width_min} and {lc.query_width_max}"
        )
    matched = round(intr.width * db_focal_px / intr.fx)
    return min(intr.width, max(lc.query_width_min, min(lc.query_width_max, matched)))


def query_camera(intr: Intrinsics, head: dict, cfg: SpotterConfig) -> Intrinsics:
    """The camera the engine sees the sequence's frames with: at the width `query_working_width` picks for the
    database whose header tile is `head`."""
    return working_intrinsics(intr, query_working_width(intr, database_focal_px(head), cfg.localizer))


def working_intrinsics(intr: Intrinsics, max_width: int) -> Intrinsics:
    """The camera the engine sees: downscaled to `max_width` pixels wide when the sequence is wider."""
    if intr.width <= max_width:
        return intr
    return intr.scaled(max_width, max(1, round(intr.height * max_width / intr.width)))


def frame_inputs(seq: Sequence, epsg: int, intr: Intrinsics) -> Iterator[FrameInput]:
    """Frames at the working resolution, GPS projected into the database's UTM zone; unreadable images are None."""
    proj = Projector(epsg)
    for f in seq.frames:
        img = cv2.imread(str(f.image), cv2.IMREAD_COLOR)
        if img is not None:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
            if img.shape[:2] != (intr.height, intr.width):
                img = cv2.resize(img, (intr.width, intr.height), interpolation=cv2.INTER_AREA)
        gps = None
        if f.gps is not None:
            e, n = proj.to_utm(f.gps.lat, f.gps.lon)
            gps = (float(e), float(n), f.gps.sigma_m)
        yield FrameInput(f.frame, f.t, img, gps, f.odo)


def localize_sequence(
    db: str | Path,
    sequence: str | Path,
    mode: str,
    cfg: SpotterConfig | None = None,
    start: str | Start = DEFAULT,
    on_frame: Callable[[FrameResult], None] | None = None,
    trust: BundleTrust | None = None,
    memo: FrameMemo | None = None,
) -> tuple[list[FrameResult], int]:
    """Run the localizer over every frame; returns the per-frame records and the database's EPSG (a bundle is
    verified against `trust`; GPS-free starts from `start`, by default the first GPS fix; `memo`: see
    build_localizer)."""
    cfg = cfg or SpotterConfig()
    seq = read_sequence(sequence)
    if mode == "gps" and not seq.has_gps:
        raise InputError(f"{Path(sequence) / 'frames.csv'}: mode gps needs gps_lat/gps_lon/gps_sigma, none given")
    store = TileStore.open(db, cfg.localizer.tile_cache_size, trust)
    loc = build_localizer(store, seq, mode, cfg, start, memo)
    prefetch = PrefetchingExtractor(loc.extractor) if cfg.localizer.prefetch_features else None
    if prefetch is not None:
        loc.extractor = prefetch
    results = []
    frames = frame_inputs(seq, store.epsg, loc.K)
    try:
        fin = next(frames, None)
        while fin is not None:
            nxt = next(frames, None)
            if prefetch is not None and nxt is not None:
                prefetch.queue(nxt.image, loc.max_keypoints)
            res = loc.process(fin)
            results.append(res)
            if on_frame is not None:
                on_frame(res)
            fin = nxt
    finally:
        if prefetch is not None:
            loc.extractor = prefetch.inner
            prefetch.close()
    return results, store.epsg


class PrefetchingExtractor:
    """An extractor that extracts the next frame's features in a background thread while the engine works on the
    current frame (`localizer.prefetch_features`).

    `queue(image, k)` names the image the engine will ask for next; the thread starts on it as soon as the engine's
    current `extract` call returns (so one extraction runs at a time, beside the matching and pose of the frame that
    was just extracted). `extract` returns the thread's result when asked for that very image object with the same
    `k` and no mask, else extracts here; the features are the inner extractor's either way. A frame whose features
    the engine takes from a memo never calls `extract`, so nothing is queued on its behalf and a fully memoised run
    extracts nothing.
    """

    def __init__(self, inner: LocalFeatureExtractor) -> None:
        self.inner = inner
        self.name, self.dim = inner.name, inner.dim
        self._queued: tuple[np.ndarray, int] | None = None
        self._pending: tuple[np.ndarray, int, Future[Features]] | None = None
        self._pool: ThreadPoolExecutor | None = None
        self.prefetched = 0  # extract calls answered by the thread

    def queue(self, image: np.ndarray | None, max_keypoints: int) -> None:
        """The image the next `extract` call is expected for (None, empty and flat images are not extracted by the
        engine and are not queued)."""
        blank = image is None or image.size == 0 or int(image.max()) == int(image.min())
        self._queued = None if blank else (image, int(max_keypoints))

    def extract(self, image: np.ndarray, max_keypoints: int, mask: np.ndarray | None = None) -> Features:
        """The features of `image`: the background thread's when it was queued, else extracted now; then the thread
        starts on the queued image."""
        pending, self._pending = self._pending, None
        if pending is not None and pending[0] is image and pending[1] == max_keypoints and mask is None:
            feats = pending[2].result()
            self.prefetched += 1
        else:
            if pending is not None:  # not the frame it was queued for: its work is not used
                _drop(pending[2])
            feats = self.inner.extract(image, max_keypoints, mask)
        queued, self._queued = self._queued, None
        if queued is not None and queued[0] is not image:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(1, thread_name_prefix="spotter-prefetch")
            self._pending = (*queued, self._pool.submit(self.inner.extract, *queued))
        return feats

    def close(self) -> None:
        """Wait for (and drop) any extraction in flight and end the thread."""
        pending, self._pending, self._queued = self._pending, None, None
        if pending is not None:
            _drop(pending[2])
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None


def _drop(future: Future[Features]) -> None:
    """Cancel a background extraction, or wait for it to end (its result or error unused)."""
    if not future.cancel():
        future.exception()
