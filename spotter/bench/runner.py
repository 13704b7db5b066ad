"""Run a suite end to end, resumably: cities -> databases -> sequences (+ GPS-σ variants) -> method runs -> scores.

Layout under OUT: sequences/<set>/seq_NNN/, sequences/<set>/noise-<σ>/seq_NNN/ (the paper's ablation: noise added to
the recorded GPS) and sequences/<set>/sigma-<σ>/seq_NNN/ (GPS regenerated from the truth), shared by every world and
profile; per world (map and pose error level) worlds/<world>/: cities/<city>/, and for the `default` profile
db/<city>-<backend>/ (catalogs), runs/<method>/<set>/<seq>/<variant>.csv, queries/ (cached descriptors); another
profile (`spotter.profiles`: its own databases, since its build settings differ) keeps those three under
worlds/<world>/profiles/<profile>/.
Every output carries a stamp (spotter.bench.stamps); one that exists with a matching key is reused.
Building and inspecting catalogs is injected (`CatalogOps`), so this library module imports neither Prefect,
Dask nor the catalog package: the CLI passes the real Prefect flow on a local Dask cluster and the catalog.
"""

from __future__ import annotations

import json
import re
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from spotter.bench.baselines import QueryDescriptors, describe_queries
from spotter.bench.gps_noise import sequence_head, with_gps_sigma, with_recorded_gps_noise
from spotter.bench.machine import REFERENCE, machine_info, reference_ms
from spotter.bench.methods import MethodSpec, RunInputs, start_record, suite_methods
from spotter.bench.scoring import pooled_scores
from spotter.bench.stamps import read_stamp, settings_key, stamp_path, write_stamp
from spotter.config import SpotterConfig
from spotter.errors import InputError, NotBuiltError
from spotter.eval.landmarks import error_histogram, filtered_share, summarise_histograms, tile_landmark_errors
from spotter.localize.memo import FrameMemo
from spotter.localize.output import write_all
from spotter.localize.sequence import read_sequence
from spotter.localize.tilestore import TileStore, open_source
from spotter.profiles import PROFILE_DEFAULT

NATIVE = "native"  # the sequence as rendered (its own GPS model), as opposed to a σ variant
# localizer settings that change how frames are scheduled, never a frame's result: left out of a run's stamp key, so
# runs made before such a setting existed stay valid (spotter.localize.run.PrefetchingExtractor yields the same
# features either way)
SCHEDULING_ONLY = ("prefetch_features",)


@dataclass(frozen=True)
class CatalogOps:
    """How the runner builds and inspects a catalog folder."""

    build: Callable[[Path, Path, SpotterConfig, int], dict[str, Any]]  # (city, catalog, cfg, workers) -> summary
    verify: Callable[[Path], list[str]]  # problems found; [] when every tile checks out
    version: Callable[[Path], int]  # the catalog version (changes with every publish)
    stats: Callable[[Path], dict[str, int]]  # {"tiles", "viewpoints", "bytes"} over published records


@dataclass
class Database:
    """One built catalog of a city with one feature backend, and what its build cost."""

    city: str
    backend: str
    path: Path
    key: str
    build_seconds: float
    reused: bool
    catalog_version: int
    stats: dict[str, int]
    built_at: str  # when the build completed (runs against it are keyed on this); "" when not recorded


@dataclass
class SequenceRun:
    """One sequence variant to run: its set, id, variant (native or sigma-σ), folder and settings key.

    `native` / `native_key` name the rendered sequence it derives from (itself for the native variant): the
    variants share its frames, so frame-only results such as query descriptors are keyed on it.
    """

    set_name: str
    seq_id: str
    variant: str
    folder: Path
    key: str
    native: Path
    native_key: str


@dataclass
class BenchState:
    """Everything a suite run produced, for the report: databases, sequences, run CSVs, notes and timings."""

    suite_name: str
    suite: dict[str, Any]
    out: Path
    machine: dict[str, Any]
    world: str = "typical"  # the map and street-view pose error level the databases were built in
    profile: str = PROFILE_DEFAULT  # the named configuration (spotter.profiles) of databases and localizer
    root: Path | None = None  # where this world's and profile's databases, queries and runs live
    databases: list[Database] = field(default_factory=list)
    sequences: list[SequenceRun] = field(default_factory=list)
    runs: dict[tuple[str, str], list[tuple[Path, Path]]] = field(default_factory=dict)  # (method, variant) -> runs
    methods: dict[str, MethodSpec] = field(default_factory=dict)
    cities: dict[str, Path] = field(default_factory=dict)  # city name -> its sim city folder (truth inside)
    notes: list[str] = field(default_factory=list)
    reused: dict[str, int] = field(default_factory=lambda: {"done": 0, "reused": 0})
    wall_seconds: float = 0.0


def slug(name: str) -> str:
    """A file-name-safe form of a method name ('SpotterGPS (sift)' -> 'spottergps-sift')."""
    return re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")


def sigma_variant(sigma: float) -> str:
    """The variant with GPS regenerated from the ground truth with white noise σ (the second ablation table)."""
    return f"sigma-{sigma:g}"


def noise_variant(sigma: float) -> str:
    """The variant with noise σ added to the sequence's own recorded GPS (the paper's protocol, the main table)."""
    return f"noise-{sigma:g}"


def profile_root(out: Path, world: str, profile: str) -> Path:
    """Where a world's databases, query descriptors and runs of a profile live (`default`: the world's folder)."""
    root = out / "worlds" / world
    return root if profile == PROFILE_DEFAULT else root / "profiles" / profile


def _count(state: BenchState, reused: bool) -> None:
    state.reused["reused" if reused else "done"] += 1


def truth_key(spec: dict[str, Any]) -> str:
    """The settings key of a city's true geometry (the same in every world: only the map handed over differs)."""
    return settings_key({"layout": spec["layout"], "seed": spec["seed"], "bbox": spec.get("bbox")})


def ensure_city(
    root: Path, name: str, spec: dict[str, Any], world: str, log: Callable[[str], None]
) -> tuple[Path, str]:
    """The city folder of a world (built with `spotter.sim` unless a matching one exists) and its settings key."""
    from spotter.sim.city import SimCity

    folder = root / "cities" / name
    key = settings_key([truth_key(spec), world])
    if read_stamp(folder, key) is None:
        log(f"city {name}: building ({spec['layout']}, seed {spec['seed']}, map error '{world}')")
        if folder.exists():
            shutil.rmtree(folder)
        bbox = tuple(spec["bbox"]) if spec.get("bbox") else None
        SimCity.build(spec["layout"], seed=int(spec["seed"]), bbox=bbox, map_error=world).save(folder)
        write_stamp(folder, key)
    else:
        log(f"city {name}: reused")
    return folder, key


def city_config(
    spec: dict[str, Any], backend: str, profile: str = PROFILE_DEFAULT, extra: dict[str, Any] | None = None
) -> SpotterConfig:
    """The database and localizer settings of a city: the profile, the city's build overrides, the suite's `extra`
    overrides for this profile, with this feature backend (matched with mnn where the profile asks for LightGlue and
    this project has no LightGlue weights for the backend, e.g. sift)."""
    from spotter.vision.matching import LIGHTGLUE_WEIGHTS

    cfg = SpotterConfig.for_profile(profile).override(spec.get("build") or {}).override(extra or {})
    features: dict[str, Any] = {"backend": backend}
    if cfg.features.matcher == "lightglue" and (backend not in LIGHTGLUE_WEIGHTS or backend == "superpoint"):
        features["matcher"] = "mnn"
    return cfg.override({"features": features})


def ensure_database(
    out: Path,
    city: str,
    city_dir: Path,
    city_key: str,
    cfg: SpotterConfig,
    workers: int,
    ops: CatalogOps,
    notes: list[str],
    log: Callable[[str], None],
) -> Database:
    """The catalog of `city` for cfg's backend: reused when its stamp matches and every tile verifies, else built.

    A build with failed tiles keeps its published tiles, adds a note and writes no stamp (the next run resumes).
    """
    backend = cfg.features.backend
    path = out / "db" / f"{city}-{backend}"
    key = settings_key({"city": city_key, "config": cfg.hash()})
    stamp = read_stamp(path, key)
    if stamp is not None and (path / "catalog.json").is_file() and ops.verify(path) == []:
        version = ops.version(path)
        log(f"database {city}-{backend}: reused (catalog version {version})")
        return Database(
            city,
            backend,
            path,
            key,
            float(stamp["build_seconds"]),
            True,
            version,
            ops.stats(path),
            str(stamp.get("built_at", "")),
        )
    # build seconds of earlier, partial attempts with these settings (a resumed build adds to them)
    partial = path.with_name(path.name + ".partial.json")
    earlier = json.loads(partial.read_text()) if partial.is_file() else {}
    spent = float(earlier.get("build_seconds", 0.0)) if earlier.get("key") == key else 0.0
    if stamp_path(path).is_file() or (path.exists() and not spent):
        shutil.rmtree(path)  # built with other settings: start over (an interrupted build of these is resumed)
    log(f"database {city}-{backend}: building with the Prefect flow ({workers} Dask workers)")
    tic = time.perf_counter()
    summary = ops.build(city_dir, path, cfg, workers)
    seconds = spent + time.perf_counter() - tic
    built_at = datetime.now(UTC).isoformat()
    if summary.get("failed"):
        # the published tiles are used; no stamp, so the next run retries only the failed tiles
        notes.append(
            f"database {city}-{backend}: {len(summary['failed'])} tile(s) failed and were left out: {summary['failed']}"
        )
        log(notes[-1])
        partial.write_text(json.dumps({"key": key, "build_seconds": seconds}))
    else:
        write_stamp(path, key, build_seconds=seconds, built_at=built_at, summary=summary)
        partial.unlink(missing_ok=True)
    return Database(city, backend, path, key, seconds, False, ops.version(path), ops.stats(path), built_at)


def ensure_sequences(
    out: Path,
    set_name: str,
    spec: dict[str, Any],
    city_dir: Path,
    city_key: str,
    sigmas: list[float],
    log: Callable[[str], None],
    regenerated: list[float] | None = None,
    head_seconds: float | None = None,
) -> list[SequenceRun]:
    """The rendered sequences of a set (rendered unless reusable), their variants with noise σ added to the recorded
    GPS (`sigmas`, the paper's protocol) and with GPS regenerated from the truth (`regenerated`, default: none).
    With `head_seconds` each sequence's first seconds stand for it (`sequence_head`), with no σ variants."""
    from spotter.sim.city import SimCity
    from spotter.sim.sequences import QueryCamera, write_sequences

    folder = out / "sequences" / set_name
    key = settings_key({"city": city_key, **spec})  # city_key: the truth's key, so every world shares them
    if read_stamp(folder, key) is None:
        size = f"{spec['width']}x{spec['height']}"
        log(f"sequences {set_name}: rendering {spec['count']} x {spec['seconds']:g} s at {size}")
        if folder.exists():
            shutil.rmtree(folder)
        gps = spec["gps"]
        write_sequences(
            SimCity.load(city_dir),
            folder,
            count=int(spec["count"]),
            seconds=float(spec["seconds"]),
            gps_sigma=float(gps["sigma"]),
            seed=int(spec["seed"]),
            camera=QueryCamera(width=int(spec["width"]), height=int(spec["height"])),
            gps_bias_m=float(gps["bias"]),
            multipath=bool(gps["multipath"]),
            gps_hz=float(gps["hz"]),
        )
        write_stamp(folder, key)
    else:
        log(f"sequences {set_name}: reused")
    if head_seconds and (sigmas or regenerated):
        raise InputError(f"sequences {set_name}: a head of {head_seconds:g} s runs without GPS-σ variants")
    runs = []
    for i, seq_dir in enumerate(sorted(p for p in folder.glob("seq_*") if p.is_dir())):
        native_key = settings_key([key, seq_dir.name])
        if head_seconds:
            native_key = settings_key([key, seq_dir.name, "head", head_seconds])
            seq_dir, name = folder / f"head-{head_seconds:g}s" / seq_dir.name, seq_dir.name
            if read_stamp(seq_dir, native_key) is None:
                sequence_head(folder / name, seq_dir, head_seconds)
                write_stamp(seq_dir, native_key)
        runs.append(SequenceRun(set_name, seq_dir.name, NATIVE, seq_dir, native_key, seq_dir, native_key))
        for sigma in sigmas:
            dst = folder / noise_variant(sigma) / seq_dir.name
            vkey = settings_key([key, seq_dir.name, "recorded", sigma])
            if read_stamp(dst, vkey) is None:
                with_recorded_gps_noise(seq_dir, dst, sigma, int(vkey[:8], 16))
                write_stamp(dst, vkey)
            runs.append(SequenceRun(set_name, seq_dir.name, noise_variant(sigma), dst, vkey, seq_dir, native_key))
        for sigma in regenerated or []:
            dst = folder / sigma_variant(sigma) / seq_dir.name
            vkey = settings_key([key, seq_dir.name, sigma])
            if read_stamp(dst, vkey) is None:
                seed = int(spec["seed"]) * 10_000 + i * 100 + int(round(sigma))
                with_gps_sigma(seq_dir, dst, sigma, seed, float(spec["gps"]["hz"]))
                write_stamp(dst, vkey)
            runs.append(SequenceRun(set_name, seq_dir.name, sigma_variant(sigma), dst, vkey, seq_dir, native_key))
    return runs


def _queries(out: Path, db: Database, run: SequenceRun, cfg: SpotterConfig) -> Callable[[], QueryDescriptors]:
    """A loader of the native sequence's query descriptors against `db` (computed once, kept as .npz)."""
    path = out / "queries" / f"{db.city}-{db.backend}" / run.set_name / f"{run.seq_id}.npz"
    key = settings_key([db.key, db.built_at, run.native_key, cfg.features.query_max_keypoints])
    cache: list[QueryDescriptors] = []

    def load() -> QueryDescriptors:
        if cache:
            return cache[0]
        if read_stamp(path, key) is None:
            path.parent.mkdir(parents=True, exist_ok=True)
            store = TileStore.open(db.path, cfg.localizer.tile_cache_size)
            describe_queries(store, read_sequence(run.native), cfg).save(path)
            write_stamp(path, key)
        cache.append(QueryDescriptors.load(path))
        return cache[0]

    return load


def variant_memo(memos: dict[tuple[str, str], FrameMemo], run: SequenceRun, db_key: str) -> FrameMemo | None:
    """The memo a run shares with the other GPS-σ variants of its sequence on one database (the variants link the
    native frames, so features, matches and poses repeat); None for the native sequence, whose runs are the timed,
    fresh ones. `memos` keeps one sequence at a time (runs come sequence by sequence), to bound memory."""
    if run.variant == NATIVE:
        return None
    key = (run.native_key, db_key)
    if key not in memos:
        for old in [k for k in memos if k[0] != run.native_key]:
            del memos[old]
        memos[key] = FrameMemo()
    return memos[key]


def _runs_on(method: MethodSpec, variant: str, coarse: str | None) -> bool:
    """Every method runs on the native sequence, GPS methods on every σ variant, a GPS-free method with a coarse
    start also on the main ablation's largest σ variant (`coarse`)."""
    return variant == NATIVE or method.uses_gps or (method.coarse_start and variant == coarse)


def run_method(
    state: BenchState,
    method: MethodSpec,
    db: Database,
    run: SequenceRun,
    cfg: SpotterConfig,
    queries: Callable[[], QueryDescriptors],
    log: Callable[[str], None],
    memo: FrameMemo | None = None,
) -> Path:
    """One method on one sequence variant: its trajectory CSV, reused when the stamp matches; with a `memo` (the
    work of earlier runs on the same frames) the run is not timed."""
    root = state.root or profile_root(state.out, state.world, state.profile)
    csv = root / "runs" / slug(method.name) / run.set_name / run.seq_id / f"{run.variant}.csv"
    db_state = [db.key, db.built_at]  # a rebuilt or resumed database invalidates the runs against the old one
    key = settings_key(
        {"method": method.name, "start": method.start, "db": db_state, "seq": run.key, "localizer": run_settings(cfg)}
    )
    if read_stamp(csv, key) is not None:
        _count(state, True)
        return csv
    log(f"run {method.name} on {run.set_name}/{run.seq_id} ({run.variant})")
    csv.parent.mkdir(parents=True, exist_ok=True)
    inputs = RunInputs(run.folder, run.folder / "gt.csv", db.path, cfg, queries, memo)
    results = method.run(inputs)
    if memo is not None:
        for r in results:  # its frames cost what the run that filled the memo paid: not timed
            r.ms = {}
    write_all(csv, results, inputs.whole_store.epsg)
    write_stamp(csv, key, reference_ms=state.machine.get("reference_ms"))
    _count(state, False)
    return csv


def run_settings(cfg: SpotterConfig) -> dict[str, Any]:
    """The settings a run's stamp is keyed on: the whole configuration but the scheduling-only localizer fields."""
    d = cfg.to_dict()
    d["localizer"] = {k: v for k, v in d["localizer"].items() if k not in SCHEDULING_ONLY}
    return d


def available_backends(backends: list[str], notes: list[str]) -> list[str]:
    """The backends whose extractor can be built here; a missing optional one (ALIKED weights) gets a note."""
    from spotter.vision.features import get_extractor

    ok = []
    for b in backends:
        try:
            get_extractor(b)
        except (NotBuiltError, InputError) as exc:
            notes.append(f"feature backend '{b}' skipped: {exc}")
            continue
        ok.append(b)
    if not ok:
        raise InputError(f"none of the suite's feature backends can run here: {', '.join(backends)}")
    return ok


def run_suite(
    suite_name: str,
    suite: dict[str, Any],
    out: Path,
    ops: CatalogOps,
    log: Callable[[str], None] = print,
    world: str = "typical",
    profile: str = PROFILE_DEFAULT,
) -> BenchState:
    """Build or reuse everything the suite needs in one world with one profile, run every method on every sequence
    variant.

    Cities live under OUT/worlds/<world>/, databases, query descriptors and runs under the profile's folder there
    (`profile_root`); the rendered sequences (the query side, made from the true city) and their GPS variants under
    OUT/sequences/ are shared by every world and profile. A profile other than `default` applies the suite's
    `profiles.<profile>` entry: `build` overrides for its databases, and `sigmas` / `regenerated_sigmas` instead of
    the suite's.
    """
    tic = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    world_root = out / "worlds" / world
    root = profile_root(out, world, profile)
    machine = machine_info()
    machine["reference"], machine["reference_ms"] = REFERENCE, reference_ms()
    state = BenchState(suite_name, suite, out, machine, world, profile, root)
    own = profile_settings(suite, profile)
    backends = available_backends(list(own.get("backends") or suite["backends"]), state.notes)
    state.methods = chosen_methods(suite_methods(backends), own.get("methods"))
    sigmas, regenerated = suite_sigmas(suite, profile)
    extra = own.get("build") or {}
    head = own.get("seconds")
    cities: dict[str, tuple[Path, str]] = {}
    dbs: dict[tuple[str, str], Database] = {}
    for name, spec in suite["cities"].items():
        cities[name] = ensure_city(world_root, name, spec, world, log)
        state.cities[name] = cities[name][0]
        for b in backends:
            cfg = city_config(spec, b, profile, extra)
            wanted = SpotterConfig.for_profile(profile).features.matcher
            note = f"profile '{profile}': {b} features match with {cfg.features.matcher} (no {wanted} weights for {b})"
            if cfg.features.matcher != wanted and note not in state.notes:
                state.notes.append(note)
            db = ensure_database(root, name, *cities[name], cfg, int(suite.get("workers", 2)), ops, state.notes, log)
            dbs[(name, b)] = db
            state.databases.append(db)
    for set_name, spec in suite["sequences"].items():
        city = spec["city"]
        truth = truth_key(suite["cities"][city])
        runs = ensure_sequences(out, set_name, spec, cities[city][0], truth, sigmas, log, regenerated, head)
        state.sequences += runs
        coarse = noise_variant(max(sigmas)) if sigmas else None
        memos: dict[tuple[str, str], FrameMemo] = {}
        for run in runs:
            for method in state.methods.values():
                if not _runs_on(method, run.variant, coarse):
                    continue
                db = dbs[(city, method.backend)]
                cfg = city_config(suite["cities"][city], method.backend, profile, extra)
                memo = variant_memo(memos, run, db.key)
                csv = run_method(state, method, db, run, cfg, _queries(root, db, run, cfg), log, memo)
                state.runs.setdefault((method.name, run.variant), []).append((csv, run.folder / "gt.csv"))
    state.wall_seconds = time.perf_counter() - tic
    return state


def chosen_methods(methods: dict[str, MethodSpec], names: list[str] | None) -> dict[str, MethodSpec]:
    """The methods a profile runs: all of them, or those its suite entry names (`methods`), in the suite's order."""
    if names is None:
        return methods
    unknown = [n for n in names if n not in methods]
    if unknown:
        choices = ", ".join(methods)
        raise InputError(f"unknown method '{unknown[0]}' in the suite's profile entry (choose from {choices})")
    return {n: m for n, m in methods.items() if n in names}


def profile_settings(suite: dict[str, Any], profile: str) -> dict[str, Any]:
    """The suite's `profiles.<profile>` entry ({} for `default`, whose settings are the suite's own)."""
    if profile == PROFILE_DEFAULT:
        return {}
    return dict((suite.get("profiles") or {}).get(profile) or {})


def suite_sigmas(suite: dict[str, Any], profile: str = PROFILE_DEFAULT) -> tuple[list[float], list[float]]:
    """The σ levels of the main ablation (noise added to the recorded GPS) and of the regenerated-GPS table, for a
    profile (its `profiles.<profile>` entry may set fewer; regenerated defaults to the main levels)."""
    own = profile_settings(suite, profile)
    sigmas = own.get("sigmas", suite["sigmas"])
    regenerated = own.get("regenerated_sigmas", suite.get("regenerated_sigmas", sigmas))
    return [float(s) for s in sigmas], [float(s) for s in regenerated]


def landmark_quality(db: Database, city_dir: Path) -> tuple[list[int], list[dict[str, int]]]:
    """A database's landmark-error histogram against its city's true walls, and each tile's build counts."""
    from spotter.sim.city import SimCity

    walls = SimCity.load(city_dir).map.walls()
    source = open_source(db.path)
    hist: list[int] | None = None
    counts = []
    for tile_id in source.tile_ids():
        tile = source.read_tile(tile_id)
        h = error_histogram(tile_landmark_errors(tile, walls))
        hist = h if hist is None else [a + b for a, b in zip(hist, h, strict=True)]
        counts.append(source.tile_header(tile_id).get("counts", {}))
    return hist or [], counts


def database_summary(dbs: list[Database], city_dirs: dict[str, Path] | None = None) -> dict[str, Any]:
    """The results.json `database` record over the given catalogs: sizes from the catalog, cost from the build,
    and (with the cities' folders) landmark error against the simulator's truth and the share each filter removed.
    """
    viewpoints = tiles = size = 0
    seconds = 0.0
    histograms, counts = [], []
    for db in dbs:
        tiles += db.stats["tiles"]
        viewpoints += db.stats["viewpoints"]
        size += db.stats["bytes"]
        seconds += db.build_seconds
        if city_dirs is not None:
            hist, tile_counts = landmark_quality(db, city_dirs[db.city])
            histograms.append(hist)
            counts += tile_counts
    quality = {}
    if city_dirs is not None:
        quality = {
            "landmark_error_m": summarise_histograms(h for h in histograms if h).to_dict(),
            "filtered_share": filtered_share(counts),
        }
    return {
        "viewpoints": viewpoints,
        "tiles": tiles,
        "bytes": size,
        "bytes_per_viewpoint": size / viewpoints if viewpoints else None,
        "build_seconds": seconds,
        "viewpoints_per_second": viewpoints / seconds if seconds > 0 else None,
        **quality,
    }


def method_scores(state: BenchState, variant: str) -> dict[str, Any]:
    """Pooled scores of every method run on `variant`; a GPS-free method's record says which start it used."""
    out = {}
    for name, m in state.methods.items():
        runs = state.runs.get((name, variant))
        if runs is None:
            continue
        out[name] = pooled_scores(runs)
        if m.start is not None:
            out[name]["start"] = start_record(m.start, [gt for _, gt in runs])
    return out


def run_place(csv: Path) -> tuple[str, str]:
    """The sequence set (one layout) and sequence id of a run's trajectory CSV, from its path
    (runs/<method>/<set>/<seq>/<variant>.csv)."""
    return csv.parent.parent.name, csv.parent.name


def scores_by(state: BenchState, variant: str, level: str) -> dict[str, dict[str, Any]]:
    """Scores of every method run on `variant`, pooled per sequence set (`level` 'set': one layout each) or per
    sequence ('sequence': '<set>/<seq>'), so a target stated per layout or per sequence can be read off."""
    if level not in ("set", "sequence"):
        raise ValueError(f"level must be 'set' or 'sequence', got '{level}'")
    groups: dict[str, dict[str, list[tuple[Path, Path]]]] = {}
    for name in state.methods:
        for csv, gt in state.runs.get((name, variant), []):
            set_name, seq_id = run_place(csv)
            group = set_name if level == "set" else f"{set_name}/{seq_id}"
            groups.setdefault(group, {}).setdefault(name, []).append((csv, gt))
    return {g: {name: pooled_scores(runs) for name, runs in per.items()} for g, per in groups.items()}


def ablations(state: BenchState) -> dict[str, Any]:
    """The two GPS-σ tables: `gps_ablation`, noise added to each sequence's own recorded GPS (the paper's protocol;
    its largest σ also holds GPS-free Spotter started from that variant's first fix), and
    `gps_ablation_regenerated`, GPS regenerated from the ground truth with white noise."""
    sigmas, regenerated = suite_sigmas(state.suite, state.profile)
    return {
        "gps_ablation": {f"{s:g}": method_scores(state, noise_variant(s)) for s in sigmas},
        "gps_ablation_regenerated": {f"{s:g}": method_scores(state, sigma_variant(s)) for s in regenerated},
    }


def results(state: BenchState) -> dict[str, Any]:
    """results.json: the suite, the world, the profile of these tables, the machine, pooled scores per method, the
    two GPS-σ tables and the database cost."""
    return {
        "suite": state.suite_name,
        "world": state.world,
        "profile": state.profile,
        "machine": state.machine,
        **profile_results(state),
    }


def profile_results(state: BenchState) -> dict[str, Any]:
    """One profile's tables: pooled scores per method (and per sequence set and per sequence), the two GPS-σ tables
    (the paper's also per set) and its main database's record (results.json's own, and `paper_profile` beside
    them)."""
    main_backend = next(iter(state.methods.values())).backend
    sigmas, _ = suite_sigmas(state.suite, state.profile)
    head = profile_settings(state.suite, state.profile).get("seconds")
    return {
        **({"seconds_per_sequence": head} if head else {}),
        "methods": method_scores(state, NATIVE),
        "per_set": scores_by(state, NATIVE, "set"),
        "per_sequence": scores_by(state, NATIVE, "sequence"),
        **ablations(state),
        "gps_ablation_per_set": {f"{s:g}": scores_by(state, noise_variant(s), "set") for s in sigmas},
        "database": database_summary([d for d in state.databases if d.backend == main_backend], state.cities),
    }


def side_results(state: BenchState) -> dict[str, Any]:
    """results.json `worlds.<world>` of a side world: pooled scores per method (also per set and per sequence) and its
    database record."""
    return {
        "methods": method_scores(state, NATIVE),
        "per_set": scores_by(state, NATIVE, "set"),
        "per_sequence": scores_by(state, NATIVE, "sequence"),
        "database": database_summary(state.databases, state.cities),
    }


def on_frames_of(state: BenchState, frames: BenchState) -> dict[str, Any]:
    """`state`'s native runs of the methods `frames` also ran, scored on the ground-truth frames of `frames`' native
    runs: a like-for-like comparison with a profile that runs only the heads of the sequences (results.json
    `<profile>_profile.default_on_same_frames`)."""
    gts = {run_place(csv): gt for (_, variant), runs in frames.runs.items() if variant == NATIVE for csv, gt in runs}
    runs = {
        (name, NATIVE): [(csv, gts[run_place(csv)]) for csv, _ in pairs if run_place(csv) in gts]
        for (name, variant), pairs in state.runs.items()
        if variant == NATIVE and name in frames.methods
    }
    same = replace(state, runs=runs, methods={n: m for n, m in state.methods.items() if n in frames.methods})
    return {"methods": method_scores(same, NATIVE), "per_set": scores_by(same, NATIVE, "set")}
