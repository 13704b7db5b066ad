"""The methods a suite compares, keyed by their table name: Spotter in both modes, the baselines, the backend ablation.

Each method maps one sequence (and the database of its city built with the method's feature backend) to the
localizer's per-frame records, so all of them are written and scored the same way.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from spotter.bench import baselines
from spotter.config import SpotterConfig
from spotter.geo import Projector, utm_epsg_for
from spotter.localize.engine import FrameResult
from spotter.localize.memo import FrameMemo
from spotter.localize.run import localize_sequence
from spotter.localize.sequence import GroundTruthPose, Sequence, read_ground_truth, read_sequence
from spotter.localize.start import DEFAULT, KIDNAPPED, Start, resolve_start
from spotter.localize.tilestore import TileStore, open_source


@dataclass
class RunInputs:
    """What a method sees for one run: the sequence folder, its ground truth, the database and settings."""

    seq_dir: Path
    gt_csv: Path
    db: Path
    cfg: SpotterConfig
    queries: Callable[[], baselines.QueryDescriptors]  # the sequence's query descriptors (computed once, cached)
    memo: FrameMemo | None = None  # earlier runs' work on the same frames (a GPS-σ variant's), None: all fresh

    @cached_property
    def seq(self) -> Sequence:
        return read_sequence(self.seq_dir)

    @cached_property
    def truth(self) -> list[GroundTruthPose]:
        return read_ground_truth(self.gt_csv)

    @cached_property
    def whole_store(self) -> TileStore:
        """The database with a cache large enough to hold every tile (retrieval over the whole database)."""
        source = open_source(self.db)
        return TileStore(source, max(len(source.tile_ids()), 1))


@dataclass(frozen=True)
class MethodSpec:
    """A method: its runner, the feature backend of the database it needs, and whether it depends on GPS.

    `start` is a GPS-free method's start (spotter.localize.start: DEFAULT is the first GPS fix with its σ, KIDNAPPED
    none); such a method with `coarse_start` also runs on the suite's largest GPS-σ variant, whose first fix is a
    coarse start (σ 30 m in the quick and paper suites).
    """

    name: str
    run: Callable[[RunInputs], list[FrameResult]]
    backend: str
    uses_gps: bool
    note: str
    start: str | None = None
    coarse_start: bool = False


def _spotter_gps(inp: RunInputs) -> list[FrameResult]:
    return localize_sequence(inp.db, inp.seq_dir, "gps", inp.cfg, memo=inp.memo)[0]


def _spotter_free(inp: RunInputs) -> list[FrameResult]:
    return localize_sequence(inp.db, inp.seq_dir, "free", inp.cfg, DEFAULT, memo=inp.memo)[0]


def _spotter_kidnapped(inp: RunInputs) -> list[FrameResult]:
    return localize_sequence(inp.db, inp.seq_dir, "free", inp.cfg, Start(KIDNAPPED), memo=inp.memo)[0]


def start_record(kind: str, gt_csvs: list[Path]) -> dict[str, Any]:
    """results.json `start` of a GPS-free method over its sequences (each folder holds frames.csv and gt.csv): the
    kind, the mean σ it was given, and its mean distance from the first ground-truth position (scoring only)."""
    starts = [resolve_start(kind if kind != KIDNAPPED else Start(KIDNAPPED), read_sequence(g.parent)) for g in gt_csvs]
    kinds = sorted({s.kind for s in starts})
    placed = [(s, read_ground_truth(g)[0]) for s, g in zip(starts, gt_csvs, strict=True) if s.kind != KIDNAPPED]
    offsets = []
    for s, gt in placed:
        proj = Projector(utm_epsg_for(gt.lat, gt.lon))
        offsets.append(float(np.hypot(*np.subtract(proj.to_utm(s.lat, s.lon), proj.to_utm(gt.lat, gt.lon)))))
    return {
        "kind": kinds[0] if len(kinds) == 1 else kinds,
        "sigma_m": float(np.mean([s.sigma_m for s, _ in placed])) if placed else None,
        "offset_m": float(np.mean(offsets)) if offsets else None,
        "sequences": len(starts),
    }


def _gps_only(inp: RunInputs) -> list[FrameResult]:
    return baselines.gps_only(inp.seq, inp.whole_store.epsg)


def _anyloc_gps(inp: RunInputs) -> list[FrameResult]:
    return baselines.retrieval_track(inp.whole_store, inp.seq, inp.queries(), inp.cfg, use_gps=True)


def _anyloc(inp: RunInputs) -> list[FrameResult]:
    return baselines.retrieval_track(inp.whole_store, inp.seq, inp.queries(), inp.cfg, use_gps=False)


def _odometry(inp: RunInputs) -> list[FrameResult]:
    return baselines.odometry_only(inp.seq, inp.truth, inp.whole_store.epsg)


# name -> (runner, uses GPS, uses the database's features, note)
_BASE: dict[str, tuple[Callable[[RunInputs], list[FrameResult]], bool, bool, str]] = {
    "SpotterGPS": (_spotter_gps, True, True, "`spotter localize --mode gps`"),
    "Spotter": (
        _spotter_free,
        False,
        True,
        "`spotter localize --mode free`: GPS-free, started from the sequence's first GPS fix with its σ (no other "
        "GPS); at the largest σ of Table IV from that variant's first fix, a coarse start",
    ),
    "Spotter (kidnapped)": (
        _spotter_kidnapped,
        False,
        True,
        "`spotter localize --mode free --start none`: GPS-free with no start at all (global retrieval until locked)",
    ),
    "GPS only": (_gps_only, True, False, "raw GPS fixes, held between fixes"),
    "AnyLocGPS": (
        _anyloc_gps,
        True,
        True,
        "top-1 global-descriptor viewpoint within r = 15 m + σ_GPS of the latest fix, output at its position",
    ),
    "AnyLoc": (_anyloc, False, True, "top-1 global-descriptor viewpoint over the whole database (no prior)"),
    "Odometry": (
        _odometry,
        False,
        False,
        "odo_dx/odo_dy integrated from the start, then Sim(2)-aligned to the ground truth (Umeyama) as the paper "
        "aligns VO; the alignment sees the ground truth, so this is an optimistic bound",
    ),
}


def suite_methods(backends: list[str]) -> dict[str, MethodSpec]:
    """The methods of a suite: the base ones on `backends[0]`, then SpotterGPS on every other backend."""
    main = backends[0]
    starts = {"Spotter": DEFAULT, "Spotter (kidnapped)": KIDNAPPED}
    methods = {
        name: MethodSpec(
            name,
            fn,
            main,
            uses_gps,
            f"{note} ({main} database)" if features else note,
            starts.get(name),
            name == "Spotter",
        )
        for name, (fn, uses_gps, features, note) in _BASE.items()
    }
    for b in backends[1:]:
        name = f"SpotterGPS ({b})"
        methods[name] = MethodSpec(name, _spotter_gps, b, True, f"SpotterGPS on a {b} database (feature ablation)")
    return methods
