"""Per-tile database build, pure library code: fetch -> register the map -> mask -> extract -> lift -> filter ->
describe -> TileData.

Prefect tasks wrap `build_tile` (one tile = one unit of work) and `train_codebook` (once per region).
A viewpoint that cannot be fetched is recorded with its reason and the tile goes on without it.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from typing import Any

import numpy as np

from spotter.config import SpotterConfig
from spotter.errors import InputError
from spotter.geo import TileKey
from spotter.imagery.base import Crop, FetchError, ImageryProvider, Viewpoint
from spotter.mapdata import MapData
from spotter.tiles.schema import VIEWPOINT_FIELDS, TileData, TileGraph
from spotter.vision.facade_filter import facade_distance_keep, multiview_consistency
from spotter.vision.features.base import Features, LocalFeatureExtractor, Matcher
from spotter.vision.features.selection import extract_sets, inside_mask
from spotter.vision.globaldesc import VladCodebook, get_global
from spotter.vision.globaldesc.base import GlobalDescriptor
from spotter.vision.lift import Lifted, LiftView, WallIndex, get_lifter
from spotter.vision.lift.neighbours import select_neighbours
from spotter.vision.lift.registration import MapOffset, register_crops, registration_params
from spotter.vision.masks import FacadeMasker, get_masker
from spotter.vision.matching import PairMatchCache
from spotter.weights import weights_identity


@dataclass
class ViewpointFailure:
    """A viewpoint left out of a tile, with a short machine-readable reason."""

    viewpoint_id: str
    reason: str
    detail: str = ""


@dataclass
class TileBuildResult:
    """The built tile, the viewpoints that failed, point counts per stage and seconds per stage."""

    tile: TileData
    failures: list[ViewpointFailure]
    counts: dict[str, int]
    timings: dict[str, float] = field(default_factory=dict)
    cpu: dict[str, float] = field(default_factory=dict)
    # built with the codebook deferred: each viewpoint's VLAD input descriptors, which `describe_tile` turns into
    # the tile's global descriptors once the region's codebook is trained; None when the tile is complete
    pending_global: list[np.ndarray] | None = None


def effective_config(cfg: SpotterConfig, has_map: bool) -> SpotterConfig:
    """With no map, the map mask becomes `none` and raycast lifting becomes `multiview` (DESIGN: folder builds)."""
    if has_map:
        return cfg
    lift = cfg.lift
    mask = "none" if lift.mask == "map" else lift.mask
    depth = "multiview" if lift.depth == "raycast" else lift.depth
    return replace(cfg, lift=replace(lift, mask=mask, depth=depth))


def default_extractor(cfg: SpotterConfig) -> LocalFeatureExtractor:
    """The local-feature extractor the configuration names, on the build's runtime (onnx on one thread)."""
    from spotter.vision.features import extractor_from_config
    from spotter.vision.features.onnxnet import build_runtime

    return extractor_from_config(cfg.features, runtime=build_runtime())


def default_matcher(cfg: SpotterConfig) -> Matcher:
    """The matcher the configuration names, for its feature backend."""
    from spotter.vision.matching import matcher_from_config

    return matcher_from_config(cfg.features)


def global_describer(cfg: SpotterConfig, codebook: VladCodebook | None) -> GlobalDescriptor:
    """The configured global descriptor: vlad with the region's codebook, netvlad with user weights."""
    if cfg.global_desc.backend == "vlad":
        if codebook is None:
            raise InputError("global descriptor 'vlad' needs the region's codebook")
        return get_global("vlad", codebook=codebook)
    kwargs = {"weights_path": cfg.global_desc.weights_path} if cfg.global_desc.weights_path else {}
    return get_global(cfg.global_desc.backend, **kwargs)


def config_mask_options(cfg: SpotterConfig) -> dict[str, Any]:
    """The configuration's inputs of the mask backend: langsam's model folders and prompt (others take none)."""
    lc = cfg.lift
    if lc.mask != "langsam":
        return {}
    return {"detector": lc.langsam_detector, "segmenter": lc.langsam_segmenter, "prompt": lc.langsam_prompt}


def extract_view(
    extractor: LocalFeatureExtractor, image: np.ndarray, mask: np.ndarray | None, cfg: SpotterConfig
) -> tuple[Features, Features]:
    """One extraction, two sets: the landmarks' features (inside the facade mask, at most the database cap) and
    the global descriptor's input (the query's budget of strongest keypoints over the whole image).

    The localizer describes a query frame from its strongest `query_max_keypoints` keypoints with no mask, so the
    database describes each crop the same way: retrieval compares like with like.
    """

    def choose(keypoints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        keep = np.arange(len(keypoints)) if mask is None else np.flatnonzero(inside_mask(keypoints, mask))
        return keep[: cfg.features.db_max_keypoints], np.arange(min(len(keypoints), cfg.features.query_max_keypoints))

    feats, describe = extract_sets(extractor, image, choose)  # every detection ranked, only these two described
    return feats, describe


class _Clock:
    """Accumulates wall-clock and CPU seconds (this process, all threads) per stage."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self.cpu: dict[str, float] = {}
        self._cpu_since = time.process_time()

    def add(self, stage: str, since: float) -> float:
        """Add the time since `since` (and the CPU time since the last call) to `stage`; returns now."""
        now, cpu = time.perf_counter(), time.process_time()
        self.seconds[stage] = self.seconds.get(stage, 0.0) + now - since
        self.cpu[stage] = self.cpu.get(stage, 0.0) + cpu - self._cpu_since
        self._cpu_since = cpu
        return now


def build_tile(
    tile_id: str,
    viewpoints: list[Viewpoint],
    provider: ImageryProvider,
    map: MapData | None,
    cfg: SpotterConfig,
    codebook: VladCodebook | None,
    graph: TileGraph,
    source: dict[str, Any],
    *,
    extractor: LocalFeatureExtractor | None = None,
    matcher: Matcher | None = None,
    mask_options: dict[str, Any] | None = None,
    lift_options: dict[str, Any] | None = None,
    defer_global: bool = False,
) -> TileBuildResult:
    """Build one tile from its viewpoints; `source` is {osm_sha256, osm_date, imagery} for the catalog.

    `extractor`/`matcher` default to the configured backends; `mask_options`/`lift_options` reach backends
    that take user inputs (langsam checkpoint/model, depthmap folder/model) and default to the configuration's
    (langsam model folders, depthmap lift.depth_model / lift.depth_folder). `defer_global` (vlad only, `codebook`
    None) builds everything but the global descriptors, which need the region's codebook: the result keeps their
    input in `pending_global` for `describe_tile`, so a build extracts tiles while its codebook trains.
    """
    key = TileKey.parse(tile_id)
    run = effective_config(cfg, map is not None)
    lc = run.lift
    walls = WallIndex.from_map(map) if map is not None else None
    extractor = extractor or default_extractor(run)
    matcher = matcher or default_matcher(run)
    options = config_mask_options(run) if mask_options is None else mask_options
    if defer_global and (run.global_desc.backend != "vlad" or codebook is not None):
        raise InputError("defer_global is for a vlad tile whose codebook is not trained yet (codebook None)")
    describer = None if defer_global else global_describer(run, codebook)
    clock = _Clock()
    counts = dict.fromkeys(("requested", "fetched", "failed", "extracted", "lifted", "facade", "consistent"), 0)
    counts["requested"] = len(viewpoints)

    failures: list[ViewpointFailure] = []
    crops: list[Crop] = []
    t = time.perf_counter()
    for vp in viewpoints:
        try:
            crops.append(provider.fetch(vp))
        except FetchError as exc:
            failures.append(ViewpointFailure(vp.id, exc.reason, exc.detail))
        t = clock.add("fetch", t)
    registration = None
    if map is not None and walls is not None and lc.register_map:  # mask, lifter and filters see one map
        registration = register_crops(crops, map, registration_params(lc))
        walls = walls.shifted(building_shifts(registration, map)[walls.walls.building])
        t = clock.add("lift", t)
    masker: FacadeMasker = get_masker(lc.mask, walls, lc.max_depth_m, **options)
    lifter = get_lifter(lc.depth, run, walls, matcher, **(lift_options or {}))
    views: list[LiftView] = []
    to_describe: list[Features] = []
    t = time.perf_counter()  # building the backends is no stage's time
    for crop in crops:
        mask = masker.mask(crop)
        t = clock.add("mask", t)
        feats, describe = extract_view(extractor, crop.image, mask, run)
        t = clock.add("extract", t)
        views.append(LiftView(crop, feats))
        to_describe.append(describe)
    counts["fetched"] = len(views)
    counts["failed"] = len(failures)
    counts["extracted"] = sum(len(v.features) for v in views)

    cameras = [v.crop.camera for v in views]
    nbrs = [
        select_neighbours(cameras, i, lc.neighbour_radius_m, lc.min_baseline_m, lc.max_neighbours)
        for i in range(len(views))
    ]
    t = time.perf_counter()
    lifted = [lifter.lift(v, [views[j] for j in nbrs[i]]) for i, v in enumerate(views)]
    t = clock.add("lift", t)
    counts["lifted"] = sum(int(lf.valid.sum()) for lf in lifted)

    keeps = []
    for lf in lifted:
        keep = lf.valid.copy()
        if walls is not None:
            keep &= facade_distance_keep(lf.xyz, walls, lc.tau_dist_m)
        keeps.append(keep)
    counts["facade"] = sum(int(k.sum()) for k in keeps)
    if lc.depth != "multiview":  # triangulated points are multi-view consistent by construction
        checked = [Lifted(lf.xyz, lf.conf, k) for lf, k in zip(lifted, keeps, strict=True)]
        pairs = PairMatchCache(matcher)  # neighbours i -> j and j -> i: one match for a symmetric matcher
        for i, v in enumerate(views):
            if nbrs[i]:
                res = multiview_consistency(
                    v,
                    checked[i],
                    [(views[j], checked[j]) for j in nbrs[i]],
                    pairs,
                    lc.multiview_max_deviation_m,
                    lc.multiview_min_support,
                    walls,
                    lc.max_depth_m,
                )
                keeps[i] = keeps[i] & res.keep
    counts["consistent"] = sum(int(k.sum()) for k in keeps)
    t = clock.add("filter", t)

    if describer is None:
        glob: list[np.ndarray] = []
        pending = [f.descriptors for f in to_describe]
    else:
        glob, pending = [describer.describe(v.crop.image, f) for v, f in zip(views, to_describe, strict=True)], None
    clock.add("global", t)
    tile = _assemble(key, views, lifted, keeps, glob, graph, run)
    tile.attrs = {
        "config_hash": cfg.hash(),
        "feature_backend": run.features.backend,
        "matcher": run.features.matcher,
        "global_backend": run.global_desc.backend,
        "mask_backend": lc.mask,
        "depth_backend": lc.depth,
        "codebook_id": codebook.id if codebook is not None and run.global_desc.backend == "vlad" else "",
        "weights_sha256": weights_identity(run),
        "descriptor_dtype": run.features.descriptor_dtype,
        "keypoint_geometry": run.features.keypoint_geometry,
        **focal_attrs(views),
        "source": dict(source),
        "built_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "counts": dict(counts),
        "failures": [{"viewpoint": f.viewpoint_id, "reason": f.reason, "detail": f.detail} for f in failures],
        **({"map_registration": registration.to_dict()} if registration is not None else {}),
    }
    return TileBuildResult(tile, failures, counts, clock.seconds, clock.cpu, pending)


def describe_tile(result: TileBuildResult, codebook: VladCodebook) -> TileBuildResult:
    """Complete a tile built with `defer_global`: its VLAD global descriptors from the region's `codebook`, the
    same vectors `build_tile` computes with the codebook at hand; the time goes to the `global` stage."""
    if result.pending_global is None:
        raise InputError(f"tile {result.tile.tile_id} has its global descriptors already")
    t, cpu = time.perf_counter(), time.process_time()
    glob = [codebook.describe(d) for d in result.pending_global]
    tile = replace(
        result.tile,
        global_desc=np.array(glob, dtype=np.float16).reshape(len(glob), codebook.dim),
        attrs={**result.tile.attrs, "codebook_id": codebook.id},
    )
    timings = {**result.timings, "global": result.timings.get("global", 0.0) + time.perf_counter() - t}
    cpu_s = {**result.cpu, "global": result.cpu.get("global", 0.0) + time.process_time() - cpu}
    return replace(result, tile=tile, timings=timings, cpu=cpu_s, pending_global=None)


def building_shifts(registration: MapOffset, map_data: MapData) -> np.ndarray:
    """Each mapped building's registration shift [B,2] (east, north), read at its footprint's centroid: a building
    moves rigidly, by the tile's offset or by the local field there."""
    if not map_data.buildings:
        return np.zeros((0, 2))
    centroids = np.array([b.footprint.centroid.coords[0][:2] for b in map_data.buildings])
    return registration.shift_at(centroids)


def focal_attrs(views: Sequence[LiftView]) -> dict[str, float]:
    """The tile's pixel scale, `focal_px`: the median focal length in pixels (fx) of its crops, which the localizer
    matches a query's to (XFeat is not scale invariant beyond about an octave); none for a tile with no crops."""
    if not views:
        return {}
    return {"focal_px": round(float(np.median([v.crop.camera.K.fx for v in views])), 3)}


def best_kept(keep: np.ndarray, limit: int) -> np.ndarray:
    """The keypoint mask `keep` (over a viewpoint's keypoints, best scored first) with only its first `limit` True
    left (`features.db_stored_keypoints`; limit 0 keeps every one)."""
    if limit <= 0:
        return keep
    out = np.asarray(keep, bool).copy()
    out[np.flatnonzero(out)[limit:]] = False
    return out


def _assemble(
    key: TileKey,
    views: Sequence[LiftView],
    lifted: Sequence[Lifted],
    keeps: Sequence[np.ndarray],
    glob: Sequence[np.ndarray],
    graph: TileGraph,
    cfg: SpotterConfig,
) -> TileData:
    e0, n0 = key.origin
    dim = int(views[0].features.descriptors.shape[1]) if views else 0
    gdim = int(len(glob[0])) if glob else 0
    vp = {name: [] for name in VIEWPOINT_FIELDS}
    xy, desc, xyz, conf, offsets = [], [], [], [], [0]
    for v, lf, keep in zip(views, lifted, keeps, strict=True):
        keep = best_kept(keep, cfg.features.db_stored_keypoints)
        crop = v.crop
        c = crop.camera.pose.C
        row = {
            "id": crop.viewpoint.id,
            "sample_id": crop.viewpoint.sample_id,
            "easting": c[0],
            "northing": c[1],
            "up": c[2],
            "heading": crop.camera.pose.heading_deg,
            "pitch": crop.viewpoint.pitch_deg,
            "fov": crop.camera.K.hfov_deg,
            "width": crop.image.shape[1],
            "height": crop.image.shape[0],
            "pano_id": crop.pano_id,
            "capture_date": crop.capture_date,
            "is_intersection": crop.viewpoint.is_intersection,
        }
        for name, value in row.items():
            vp[name].append(value)
        xy.append(v.features.keypoints[keep])
        desc.append(v.features.descriptors[keep])
        xyz.append(lf.xyz[keep] - np.array([e0, n0, 0.0]))
        conf.append(lf.conf[keep])
        offsets.append(offsets[-1] + int(keep.sum()))
    viewpoints = {
        name: np.array(vp[name], dtype=str if kind == "U" else kind) if vp[name] else np.zeros(0, dtype=kind)
        for name, kind in VIEWPOINT_FIELDS.items()
    }
    return TileData(
        tile_id=key.id,
        epsg=key.epsg,
        origin=(e0, n0),
        size_m=key.size_m,
        viewpoints=viewpoints,
        global_desc=np.array(glob, dtype=np.float16).reshape(len(views), gdim),
        kp_offsets=np.asarray(offsets, dtype=np.int64),
        kp_xy=np.concatenate(xy).astype(np.float32) if xy else np.zeros((0, 2), np.float32),
        kp_desc=np.concatenate(desc).astype(np.float16) if desc else np.zeros((0, dim), np.float16),
        kp_xyz=np.concatenate(xyz).astype(np.float32) if xyz else np.zeros((0, 3), np.float32),
        kp_conf=np.concatenate(conf).astype(np.float32) if conf else np.zeros(0, np.float32),
        graph=graph,
    )


def train_codebook(
    images: Iterable[Crop | np.ndarray],
    cfg: SpotterConfig,
    extractor: LocalFeatureExtractor | None = None,
    seed: int = 0,
) -> VladCodebook:
    """Train the region's VLAD codebook on local descriptors of sample crops (or plain RGB images).

    It sees what it will describe: each image's strongest `query_max_keypoints` keypoints, unmasked
    (`extract_view`). Descriptors are subsampled evenly per image to `codebook_samples` in total; PCA
    (pca_dim > 0) is learned on the per-image VLAD vectors, so its size is capped by the number of images.
    """
    extractor = extractor or default_extractor(cfg)
    gc = cfg.global_desc
    feats: list[Features] = []
    for item in images:
        image = item.image if isinstance(item, Crop) else np.asarray(item)
        feats.append(extract_view(extractor, image, None, cfg)[1])
    feats = [f for f in feats if len(f)]
    if not feats:
        raise InputError("cannot train a VLAD codebook: the sample images gave no local features")
    rng = np.random.default_rng(seed)
    per_image = max(1, gc.codebook_samples // len(feats))
    parts = []
    for f in feats:
        idx = rng.choice(len(f), size=min(per_image, len(f)), replace=False)
        parts.append(np.asarray(f.descriptors[np.sort(idx)], dtype=np.float32))
    offsets = np.concatenate([[0], np.cumsum([len(p) for p in parts])])
    use_pca = gc.pca_dim > 0 and len(parts) > 1
    return VladCodebook.train(
        np.concatenate(parts), gc.clusters, pca_dim=gc.pca_dim if use_pca else None, seed=seed, offsets=offsets
    )
