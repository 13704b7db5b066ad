"""`spotter bench`: the paper's tables on the simulator (builds through the Prefect flow; imports `flows` lazily)."""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import typer

from spotter.config import SpotterConfig
from spotter.errors import InputError


def _build_with_flow(city_dir: Path, catalog_dir: Path, cfg: SpotterConfig, workers: int) -> dict[str, Any]:
    """`spotter build --region CITY --imagery sim`: the Prefect build flow on a local Dask cluster."""
    from spotter.flows.run import run_build
    from spotter.region import RegionSpec

    spec = RegionSpec.make(str(city_dir), None, None, "sim")
    return run_build(spec, catalog_dir, cfg, workers)


def _catalog_stats(catalog_dir: Path) -> dict[str, int]:
    from spotter.catalog.folder import Catalog

    records = Catalog.open(catalog_dir).records()
    return {
        "tiles": len(records),
        "viewpoints": sum(r.n_viewpoints for r in records),
        "bytes": sum(r.bytes for r in records),
    }


def _catalog_ops():
    from spotter.bench.runner import CatalogOps
    from spotter.catalog.folder import Catalog

    return CatalogOps(
        build=_build_with_flow,
        verify=lambda p: Catalog.open(p).verify(),
        version=lambda p: Catalog.open(p).version,
        stats=_catalog_stats,
    )


BOTH = "both"


def bench_profiles(choice: str) -> list[str]:
    """The profiles `spotter bench --profile` runs, the main tables' first; InputError naming the choices."""
    from spotter.profiles import PROFILES

    if choice == BOTH:
        return ["default", "paper"]
    if choice not in PROFILES:
        raise InputError(f"unknown profile '{choice}' (choose from {BOTH}, {', '.join(PROFILES)})")
    return [choice]


def bench(
    suite: str = typer.Option("quick", help="quick | paper | smoke"),
    out: Path = typer.Option(..., help="Output folder for results.json, results.md and plots."),
    world: str | None = typer.Option(
        None,
        help="Run in these worlds only: none | typical | poor (map and street-view pose errors), or several "
        "separated by commas, the first being the main one (e.g. typical,none); default: the suite's worlds "
        "(typical first; the paper suite adds none and poor beside it).",
    ),
    backend: str | None = typer.Option(
        None,
        help="Build and run these feature backends only, of the suite's (e.g. xfeat; several separated by commas, "
        "the first being Spotter's); default: the suite's (the paper suite: xfeat,sift).",
    ),
    profile: str = typer.Option(
        BOTH,
        help="both (default): the tables of profile default, and beside them (results.json `paper_profile`) those of "
        "profile paper, each with its own databases | default | paper: that profile's tables only.",
    ),
) -> None:
    """Build databases, run every method on simulated sequences and write the paper's tables."""
    from spotter.bench.plots import write_plots
    from spotter.bench.report import write_report
    from spotter.bench.runner import on_frames_of, profile_results, results, run_suite, side_results
    from spotter.bench.suites import get_suite, side_world

    definition = get_suite(suite, world, backend)
    profiles = bench_profiles(profile)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out must be a folder, got the file {out}")
    t0 = time.perf_counter()

    def log(msg: str) -> None:
        print(f"[bench {time.perf_counter() - t0:6.0f} s] {msg}", file=sys.stderr, flush=True)

    main, *others = definition["worlds"]
    first, *beside = profiles
    state = run_suite(suite, definition, out, _catalog_ops(), log, main, first)
    data = results(state)
    for other in others:
        side = run_suite(suite, side_world(definition), out, _catalog_ops(), log, other, first)
        data.setdefault("worlds", {})[other] = side_results(side)
    extra = {}
    for name in beside:
        extra[name] = run_suite(suite, definition, out, _catalog_ops(), log, main, name)
        data[f"{name}_profile"] = profile_results(extra[name])
        if "seconds_per_sequence" in data[f"{name}_profile"]:
            data[f"{name}_profile"][f"{first}_on_same_frames"] = on_frames_of(state, extra[name])
    plots = write_plots(state, data)
    js, md = write_report(state, data, plots, extra)
    print(f"suite '{suite}' done in {time.perf_counter() - t0:.0f} s: wrote {js}, {md} and {len(plots)} plots")
