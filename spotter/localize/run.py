"""Localize a whole sequence folder against a database: the glue between files, the tile store and the engine."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import cv2

from spotter.camera import Intrinsics
from spotter.config import SpotterConfig
from spotter.errors import InputError
from spotter.geo import Projector
from spotter.localize.engine import FrameInput, FrameResult, Localizer
from spotter.localize.sequence import Sequence, read_sequence
from spotter.localize.start import DEFAULT, Start, resolve_start
from spotter.localize.tilestore import TileStore
from spotter.tiles.bundle import BundleTrust
from spotter.vision.globaldesc.base import GlobalDescriptor
from spotter.weights import localizer_weights


def load_describer(store: TileStore, cfg: SpotterConfig) -> GlobalDescriptor:
    """The global descriptor the database was built with: its VLAD codebook, or the configured NetVLAD weights."""
    import tempfile

    from spotter.vision.globaldesc import get_global

    backend = str(store.header().get("global_backend") or cfg.global_desc.backend)
    if backend != "vlad":
        weights = cfg.global_desc.weights_path
        return get_global(backend, **({"weights_path": weights} if weights else {}))
    # the codebook comes as bytes from a catalog or a bundle; VladCodebook loads from a path
    with tempfile.TemporaryDirectory(prefix="spotter-codebook-") as tmp:
        path = Path(tmp) / "codebook.npz"
        path.write_bytes(store.codebook_bytes())
        return get_global("vlad", codebook_path=path)


def build_localizer(
    store: TileStore, seq: Sequence, mode: str, cfg: SpotterConfig, start: str | Start = DEFAULT
) -> Localizer:
    """A Localizer with the feature backend and codebook recorded in the database's tiles; GPS-free it starts from
    `start` (by default the sequence's first GPS fix, see spotter.localize.start)."""
    import dataclasses

    from spotter.vision.features import extractor_from_config
    from spotter.vision.matching import matcher_from_config

    head = store.header()
    backend = str(head.get("feature_backend") or cfg.features.backend)
    fcfg = dataclasses.replace(cfg.features, backend=backend)
    extractor = extractor_from_config(fcfg, runtime=cfg.localizer.feature_runtime)
    matcher = matcher_from_config(fcfg)
    describer = load_describer(store, cfg)
    gcfg = dataclasses.replace(cfg.global_desc, backend=str(head.get("global_backend") or cfg.global_desc.backend))
    store.require(localizer_weights(fcfg, gcfg), describer.id if gcfg.backend == "vlad" else "")
    prior = resolve_start(start, seq).prior(store.epsg) if mode == "free" else None
    return Localizer(
        store,
        extractor,
        matcher,
        describer,
        working_intrinsics(seq.intrinsics, cfg.localizer.query_width),
        cfg.localizer,
        mode,
        cfg.features.query_max_keypoints,
        prior,
    )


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
) -> tuple[list[FrameResult], int]:
    """Run the localizer over every frame; returns the per-frame records and the database's EPSG (a bundle is
    verified against `trust`; GPS-free starts from `start`, by default the first GPS fix)."""
    cfg = cfg or SpotterConfig()
    seq = read_sequence(sequence)
    if mode == "gps" and not seq.has_gps:
        raise InputError(f"{Path(sequence) / 'frames.csv'}: mode gps needs gps_lat/gps_lon/gps_sigma, none given")
    store = TileStore.open(db, cfg.localizer.tile_cache_size, trust)
    loc = build_localizer(store, seq, mode, cfg, start)
    results = []
    for fin in frame_inputs(seq, store.epsg, loc.K):
        res = loc.process(fin)
        results.append(res)
        if on_frame is not None:
            on_frame(res)
    return results, store.epsg
