"""The one configuration object: its defaults are this project's measured choices (profile `default`), a named
profile (`spotter.profiles`: `paper` holds the paper's rules) overrides them, then YAML files and CLI flags.

Its `hash()` is stable across processes and Python versions (sorted-key JSON, sha256), so every tile
records exactly which settings built it and a refresh can tell a tile built with other settings.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from spotter.errors import InputError
from spotter.fileio import sha256_bytes
from spotter.tiles.geometry import GEOMETRIES
from spotter.vision.matching import MNN_PRECISIONS


@dataclass(frozen=True)
class SamplingConfig:
    """Viewpoint sampling along the road graph (paper III-A1)."""

    spacing_m: float = 30.0
    views_segment: int = 4
    views_intersection: int = 8
    dedup_radius_m: float = 10.0
    network: str = "drive"
    # street canyons: an edge whose centreline lies a median < canyon_facade_m from the nearest mapped footprint is
    # sampled every canyon_spacing_m (0: off, the paper's uniform spacing_m), its samples merged within
    # min(dedup_radius_m, canyon_spacing_m / 2)
    canyon_spacing_m: float = 15.0
    canyon_facade_m: float = 8.0


@dataclass(frozen=True)
class ImageryConfig:
    """Street-level crop geometry and fetch behaviour."""

    width: int = 640
    height: int = 640
    fov_deg: float = 90.0
    pitch_deg: float = 10.0
    retries: int = 5
    rate_per_s: float = 20.0


@dataclass(frozen=True)
class FeatureConfig:
    """Local features and matching."""

    backend: str = "xfeat"
    matcher: str = "mnn"
    db_max_keypoints: int = 2048
    # the best-scored keypoints a viewpoint stores after lifting and filtering (0: every one that passes)
    db_stored_keypoints: int = 0
    query_max_keypoints: int = 1024
    mnn_min_cosine: float = 0.82
    descriptor_dtype: str = "int8"
    # how tiles store keypoint pixels, 3D points and confidences: float32, or compact fixed point (1/32 px, 1 cm
    # relative to the viewpoint, 1/255; `spotter.tiles.geometry`)
    keypoint_geometry: str = "float32"
    weights_path: str = ""  # user-supplied weights (superpoint; overrides the wheel's for aliked/disk)
    matcher_weights_path: str = ""  # LightGlue weights (superpoint needs them; overrides the wheels' for the others)


@dataclass(frozen=True)
class GlobalConfig:
    """Global descriptor for retrieval."""

    backend: str = "vlad"
    clusters: int = 32
    pca_dim: int = 256
    codebook_samples: int = 40000
    codebook_images: int = 48  # sample crops per region the codebook is trained on
    weights_path: str = ""  # user-supplied NetVLAD weights


@dataclass(frozen=True)
class LiftConfig:
    """Masking, 3D lifting and the OSM facade-distance filter (paper III-A3)."""

    mask: str = "map"
    depth: str = "raycast"
    tau_dist_m: float = 1.0
    max_depth_m: float = 80.0
    multiview_max_deviation_m: float = 1.0
    multiview_min_support: int = 0  # neighbours that must confirm a point they see (0: drop only contradicted ones)
    max_reproj_px: float = 2.0
    min_parallax_deg: float = 1.0
    neighbour_radius_m: float = 40.0
    min_baseline_m: float = 0.5
    max_neighbours: int = 4
    # not in the paper: register the map onto the street-view poses before masking and raycasting (the tile's panos
    # against the mapped road centrelines, `spotter.vision.lift.registration`); fewer capture runs than
    # register_min_runs, or under register_min_axis_runs of them across the weakest direction: no correction.
    # On: typical-world landmark error 1.01 / 2.21 m -> 0.71 / 1.51 m pooled (docs/bench/lifting-register.json)
    register_map: bool = True
    register_min_runs: int = 3
    register_min_axis_runs: float = 0.5
    register_prior_sigma_m: float = 1.5  # per-axis σ of OSM's local offset (published: 1-4 m)
    register_noise_sigma_m: float = 1.5  # σ of a capture run's offset across its road (street-view pose error)
    # the map's offset varies across a tile (OSM traced piecewise): a smooth field of this per-axis σ about the tile's
    # offset, with this correlation length, regressed from the same panos; each building is shifted by the field at
    # its centroid (0: one shift per tile)
    register_local_sigma_m: float = 1.0
    register_local_corr_m: float = 60.0
    # mask 'langsam': GroundingDINO finds the prompt's boxes, SAM segments them (transformers model folders,
    # written by save_pretrained; the `models` extra)
    langsam_detector: str = ""
    langsam_segmenter: str = ""
    langsam_prompt: str = "building"
    # lifting 'depthmap': a metric depth model folder (transformers, e.g. Depth Anything) or a folder of depth maps
    depth_model: str = ""
    depth_folder: str = ""


@dataclass(frozen=True)
class TileConfig:
    """Tiling grid and storage."""

    size_m: float = 250.0
    halo_m: float = 60.0


@dataclass(frozen=True)
class LocalizerConfig:
    """Online engine (paper III-B): the paper's numbers, and the settings this project added (each says so; the
    `paper` profile turns them off)."""

    radius_gps_m: float = 15.0
    radius_free_m: float = 38.0
    lambda_init: float = 1.0
    lambda_min: float = 0.5
    lambda_max: float = 2.0
    lambda_success: float = 0.85
    lambda_failure: float = 1.30
    heading_window_s: float = 6.0
    heading_min_disp_m: float = 2.0
    # ... and the displacement must exceed this many standard errors under the fixes' sigma (not in the paper:
    # for 2D Gaussian noise P(|d| > kσ) = exp(-k²/2), so 2 passes σ = 30 m jitter as motion on 13.5 % of
    # windows, 3 on 1.1 %)
    heading_trust_se: float = 3.0
    # not in the paper: the noise test above, fixes implying more than 2·v_max ignored, and the GPS speed used only
    # while the noise moves the window's displacement by less than 2 m (False: the paper's 2 m rule alone)
    gps_motion_checks: bool = True
    heading_max_dev_deg: float = 120.0
    top_k: int = 10
    batch_size: int = 3
    early_stop_candidates: int = 2
    min_homography_inliers: int = 15
    max_neighbours: int = 8
    neighbour_radius_m: float = 40.0
    pnp_reproj_px: float = 4.0
    pnp_iterations: int = 1000
    # not a paper number: on the simulator PnP from fewer than 20 inliers was off by a median 11-24 m (>= 25: 0.3 m)
    min_pnp_inliers: int = 20
    sigma_p0_m: float = 20.0
    v_max_mps: float = 2.5
    # not the paper's 0.5 m: the odometry's step error is centimetres (the paper suite's odometry baseline: 0.31 m
    # mean APE), and at 0.5 m per frame the filter forgets the odometry within a second and follows every noisy fix
    # (docs/bench/localize-honest.json measures the change together with the four settings below)
    sigma_q_odo_m: float = 0.2
    procrustes_pairs: int = 5
    # not the paper's 5 m (the `paper` profile keeps it): the pairs must span this much odometry path. A walker at
    # 1.3 m/s covers 5 m in about 19 frames, and old-town runs of PnP positions are shorter, so before the fit the
    # filter stood still while its user walked (30 % of old-town frames on tests/test_localize_seeds.py's sequences);
    # consecutive PnP positions against the same viewpoints share most of their error, so a short span fits R_odo
    # well enough, and the window refit corrects it (docs/bench/oldtown-diagnosis.json)
    procrustes_min_span_m: float = 1.5
    # not in the paper (which fits R_odo once from the first pairs, then freezes it; 0 here): refit R_odo on every
    # new pair over the pairs of the last `odometry_window_m` of odometry path, dropping pairs that lie farther than
    # `odometry_inlier_m` from the fit (a PnP lock on a look-alike facade), so the odometry's heading drift is followed
    odometry_window_m: float = 50.0
    odometry_inlier_m: float = 3.0
    # not in the paper (0: R_odo waits for the pairs above): until the pairs can be fitted, R_odo turns the direction
    # of the last this-many metres of odometry path onto the accepted PnP camera headings (their circular mean), so
    # the filter follows its walker from the first accepted frame instead of standing still in a gap of PnP positions
    odometry_heading_path_m: float = 1.0
    sigma_r_scale: float = 3.0
    sigma_r_min_m: float = 2.0
    sigma_r_max_m: float = 50.0
    # not in the paper: σ_r is at least σ_r_min · N_ref / N_inliers. The paper's 3·RMSE/√N sat at its 2 m floor
    # (median) in every inlier bin, while in the typical world PnP from 20-25 inliers was off by a median 8.4 m in
    # Helsinki and 10.4 m in the old town, from 100+ by 1.7 and 3.6 m (docs/bench/localize-honest.json); 0: the
    # paper's σ_r alone
    sigma_r_ref_inliers: int = 60
    gate_margin_m: float = 22.0
    gate_speed_factor: float = 1.5
    tile_cache_size: int = 9
    # not in the paper: where the query's feature network runs ('auto': onnxruntime where installed, else torch)
    feature_runtime: str = "auto"
    # not in the paper: extract frame t+1's features in a background thread while frame t is matched and posed
    # (spotter.localize.run.PrefetchingExtractor; the features are the same either way). On: faster end to end in 3
    # of 4 interleaved pairs on 2 shared cores, load 7-16 (docs/bench/localize-runtime.json)
    prefetch_features: bool = True
    # not in the paper: threads that verify a frame's candidates side by side (0: one per core this process may use,
    # spotter.vision.features.runtime.torch_threads; 1: one after the other). The verified list is the serial one
    # (results are taken in similarity order and the early stop is applied per batch as before); a run with a
    # FrameMemo verifies serially. 1 by default: on 2 cores shared with other builds (load 5-9) 0 was faster end to
    # end in 1 of 4 interleaved pairs (docs/bench/localize-match-threads.json); it can only gain on an idle core
    match_threads: int = 1
    # not in the paper: the mnn matcher's products while localizing, int8 (an int8 GEMM picks the query rows that can
    # match, float32 decides among them: spotter.vision.matching.mutual_nearest_int8, the same pairs as float32) or
    # float32 (every row; for a CPU without a fast int8 GEMM); the build matches in float32. On the demo sequence
    # both modes' trajectories are float32's, bit for bit (docs/bench/localize-int8-quiet.json)
    match_precision: str = "int8"
    # not numbered in the paper: verification threshold, what counts as "strongly matched" for the early
    # stop, the neighbour-agreement boost per agreeing candidate, RANSAC confidences, a cold-start pool size
    homography_reproj_px: float = 8.0
    homography_confidence: float = 0.999
    homography_iterations: int = 2000  # at most; fewer where a candidate has few matches (verify.homography_iterations)
    early_stop_inliers: int = 40
    neighbour_boost: float = 0.25
    pnp_confidence: float = 0.999
    max_camera_height_m: float = 10.0  # PnP camera farther than this from the ground is refused (0: no check)
    cold_start_top_k: int = 20
    # query frames wider than this are downscaled (intrinsics scaled with them): XFeat cost grows with pixels
    query_width: int = 640
    # not in the paper: how the query's working width is chosen. 'database': so that its focal length in pixels
    # matches the database tiles' (`focal_px`; XFeat is not scale invariant beyond about an octave), within
    # [query_width_min, query_width_max] and never wider than the frame; 'fixed' (and tiles that record no
    # focal_px): downscaled to query_width. The floor keeps a finer query than a coarse database: matched down to
    # 336 px on the simulator's street-view database, SpotterGPS localized 26 of 200 frames instead of 85
    # (docs/localize.md, docs/bench/query-scale.json)
    query_scale: str = "database"
    query_width_min: int = 640
    query_width_max: int = 1920
    # GPS mode: centre the search on the GPS fix fused with the Kalman prediction (product of the two
    # Gaussians) instead of the raw fix, so a noisy fix does not push the window off a well-tracked position
    fuse_gps_prior: bool = True
    # GPS mode: a frame between two fixes searches around the latest fix with its reported σ (the paper's "current GPS
    # reading") instead of the filter's state, so no frame's prior depends on another frame's result
    hold_gps_fix: bool = False
    track_prediction: bool = True
    # GPS mode: drop the filter and re-acquire when the mean of the GPS fixes' offsets from it over the window
    # exceeds 3·σ_GPS/√n + margin (a lock on a look-alike facade far from where the GPS keeps saying it is)
    # (gps_check_min_fixes 0: never)
    gps_check_window_s: float = 10.0
    gps_check_min_fixes: int = 3
    gps_check_margin_m: float = 15.0
    # acquisition (no filter yet): a first PnP position starts the filter only once a second one, within
    # `confirm_window_s`, lies within v_max·Δt + `confirm_radius_m` of it (one look-alike facade is not enough;
    # confirm_window_s 0: the first accepted PnP position starts the filter, as in the paper)
    confirm_window_s: float = 3.0
    confirm_radius_m: float = 5.0
    # ... plus this many times the two positions' combined σ_r, √(σ_r1² + σ_r2²) (not in the paper; 0: the fixed
    # radius alone). PnP from 20-40 inliers scatters by several metres (σ_r 3-6 m), so right positions 8-10 m apart
    # never confirmed each other: on tests/test_localize_seeds.py's Eixample seq_001 at σ 30 five right ones
    # (3.5-8.6 m off) came in 2 s and the filter started 9 s in, every frame before it reporting the 30 m fix
    confirm_sigma_k: float = 2.0
    # the confirmed filter starts from the two agreeing PnP positions (the pending one with its σ_r, carried by a
    # random walk of v_max·Δt, updated with the confirming one) instead of the second alone at σ_p0 (False, the
    # paper's σ_p0 = 20 m; the paper has no confirmation): at σ_p0 the next PnP position 39 m off passed the
    # σ-bounded gate and pulled the filter onto a look-alike facade (the same test's Eixample seq_003 at σ 30)
    confirm_fused_start: bool = True
    # a PnP position that agrees with no pending one replaces it only when its σ_r is no larger (or the pending one
    # is older than confirm_window_s); False: always (the last one waits). A 102-inlier position 0.4 m off was
    # replaced by a 39-inlier one on a look-alike 70 m away, which the next frame confirmed (GPS-free, old town)
    confirm_keep_stronger: bool = True
    # GPS-free (not in the paper; 0: never): a pending PnP position older than confirm_window_s is carried along the
    # odometry (R_odo, or its own camera heading before R_odo exists) for up to this long, and a PnP position within
    # confirm_radius_m + confirm_sigma_k·σ + half the path walked since of where it was carried confirms it
    confirm_odometry_s: float = 10.0
    # GPS-free without a track (a start a user has, or a lost track): the search radius is 38·λ + k·σ of the
    # acquisition prior, and a first PnP position farther than k·σ + v_max·Δt + m_PnP from the prior is rejected.
    # 1.5, not 3: a σ-30 start at k 3 searched 170 m around it, where look-alikes outranked the true place in retrieval
    # and confirmed each other; GPS-free mean APE from the σ-30 first fix over 3 sets of 4 sequences per layout
    # (docs/bench/localize-sigma30.json, docs/bench/localize-sigma30-seed13.json) dropped in all six
    start_sigma_k: float = 1.5
    # ... and the acquisition radius grows by v_max·|t − t0| while no track is held (False: 38·λ + k·σ only; the
    # acquisition gate keeps v_max·Δt_succ + m_PnP, the paper's GPS-free gate)
    acquire_window_growth: bool = True
    # coverage floor (not in the paper): the search always reaches the nearest `coverage_places` viewpoint positions,
    # and tiles are loaded at least `coverage_reach_m` around the centre so those are found (2x the 30 m spacing)
    coverage_places: int = 2
    coverage_reach_m: float = 60.0
    # GPS-free lost track (not in the paper): this many gate rejections in a row at one place (0: never), or this
    # long without a success (0: never), drop the filter and re-acquire from its last position
    lost_rejections: int = 4
    lost_after_s: float = 8.0
    # jump gate (paper III-B4): the paper rejects when the filtered position moves too far, ‖ĝ_t⁺ − ĝ_{t−1}⁺‖ > τ;
    # this project gates the raw PnP position, ‖z_t − ĝ_{t−1}⁺‖ > τ (False), which a Kalman gain < 1 cannot dilute
    gate_on_filtered: bool = False
    # GPS mode: τ takes the tighter of σ_GPS and the filter's own σ (not in the paper; False: σ_GPS, the paper's)
    gate_filter_sigma: bool = True
    # GPS mode (not in the paper, whose SpotterGPS filter sees PnP positions only and predicts from the GPS heading):
    # predict along the aligned odometry when the frame has it, and fuse each frame's own GPS fix into the filter as
    # a measurement of σ = `gps_update_sigma_scale` × its reported σ, so a run of frames without a PnP position
    # does not drift away from a good fix (docs/bench/localize-honest.json). The scale is 2 because GPS errors are
    # correlated over seconds (bias, multipath) and the filter treats each 1 Hz fix as independent: at 1 a σ-30 fix
    # pulled a filter just started at σ_p0 = 20 m by 31 % of its error (tests/test_localize_seeds.py's Eixample
    # seq_003 at σ 30: 8.64 m mean APE without the update, 35.23 m at scale 1, 9.62 m at 2)
    gps_odometry_prediction: bool = True
    gps_update: bool = True
    gps_update_sigma_scale: float = 2.0
    # GPS mode (not in the paper, whose prior is the current GPS reading; False): until the filter holds a position
    # the prior (search window, jump gate, the reported estimate) is the GPS fixes smoothed along the walk
    # (spotter.localize.kalman.GpsTrack). At σ 30 the current reading was a mean 41 m off on the frames before the
    # filter started (docs/bench/localize-sigma30.json)
    gps_prior_smoothing: bool = True
    # both modes (not in the paper): a PnP position (or, SpotterGPS, a GPS fix) whose innovation d from the predicted
    # filter exceeds k·s (s² = σ_KF² + σ², per axis) is fused with its σ grown by d / (k·s) (a Huber weight), so a
    # look-alike facade or a multipath fix tens of metres off does not drag the filter (0: every σ as it is)
    innovation_huber_k: float = 3.0


@dataclass(frozen=True)
class SpotterConfig:
    """Everything that decides what a database build produces and how the localizer runs."""

    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    imagery: ImageryConfig = field(default_factory=ImageryConfig)
    features: FeatureConfig = field(default_factory=FeatureConfig)
    global_desc: GlobalConfig = field(default_factory=GlobalConfig)
    lift: LiftConfig = field(default_factory=LiftConfig)
    tiles: TileConfig = field(default_factory=TileConfig)
    localizer: LocalizerConfig = field(default_factory=LocalizerConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def build_dict(self) -> dict[str, Any]:
        """The sections that shape a tile's content (the localizer's settings do not), and the sha256 of every
        weights file or model folder the build uses (other weights, another database)."""
        from spotter.weights import weights_identity

        d = self.to_dict()
        d.pop("localizer")
        d["weights_sha256"] = weights_identity(self)
        return d

    def hash(self) -> str:
        """Stable 16-hex-digit hash of the build-relevant settings."""
        blob = json.dumps(self.build_dict(), sort_keys=True, separators=(",", ":"))
        return sha256_bytes(blob.encode())[:16]

    def override(self, overrides: dict[str, Any]) -> SpotterConfig:
        """A copy with nested overrides applied, e.g. {"features": {"backend": "sift"}}."""
        return _merge(self, overrides, "")

    @classmethod
    def from_yaml(cls, path: str | Path) -> SpotterConfig:
        return cls().override(_read_yaml(path))

    @classmethod
    def load(
        cls, path: str | Path | None = None, overrides: dict[str, Any] | None = None, profile: str = "default"
    ) -> SpotterConfig:
        """Defaults, then the named profile (`spotter.profiles`), then the YAML file (if any), then CLI overrides."""
        from spotter.profiles import profile_overrides

        cfg = cls().override(profile_overrides(profile))
        if path:
            cfg = cfg.override(_read_yaml(path))
        return cfg.override(overrides or {})

    @classmethod
    def for_profile(cls, profile: str) -> SpotterConfig:
        """The defaults with the named profile applied."""
        return cls.load(None, None, profile)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SpotterConfig:
        return cls().override(data)


def _read_yaml(path: str | Path) -> dict[str, Any]:
    """The mapping of sections in a YAML config file; InputError (one line) when missing or malformed."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"config file not found: {p}")
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except yaml.YAMLError as exc:
        raise InputError(f"config file {p} is not valid YAML: {str(exc).splitlines()[0]}") from exc
    if not isinstance(data, dict):
        raise InputError(f"config file {p} must hold a mapping of sections")
    return data


# keys that take one of a few names, checked when set from a file or a flag
_CHOICES: dict[str, tuple[str, ...]] = {
    "features.keypoint_geometry": GEOMETRIES,
    "localizer.match_precision": MNN_PRECISIONS,
}


def _merge(obj: Any, overrides: dict[str, Any], where: str) -> Any:
    names = {f.name: f for f in dataclasses.fields(obj)}
    changes: dict[str, Any] = {}
    for key, value in overrides.items():
        if key not in names:
            raise InputError(f"unknown config key '{where}{key}'")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise InputError(f"config key '{where}{key}' must be a mapping")
            changes[key] = _merge(current, value, f"{where}{key}.")
        else:
            changes[key] = _coerce(value, type(current), f"{where}{key}")
            choices = _CHOICES.get(f"{where}{key}")
            if choices is not None and changes[key] not in choices:
                raise InputError(f"config key '{where}{key}' must be one of {', '.join(choices)}, got {value!r}")
    return dataclasses.replace(obj, **changes)


def _coerce(value: Any, kind: type, name: str) -> Any:
    if kind is float and isinstance(value, int | float) and not isinstance(value, bool):
        return float(value)
    if isinstance(value, kind) and not (kind is int and isinstance(value, bool)):
        return value
    raise InputError(f"config key '{name}' must be {kind.__name__}, got {value!r}")
