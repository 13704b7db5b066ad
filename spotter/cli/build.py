"""`spotter build|refresh|bundle`: the orchestrating commands (they import `flows` lazily)."""

from __future__ import annotations

import json
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

import typer

from spotter.config import SpotterConfig
from spotter.errors import InputError
from spotter.profiles import PROFILE_DEFAULT, PROFILE_HELP, check_imagery, profile_overrides

if TYPE_CHECKING:
    from spotter.region import RegionSpec


@contextmanager
def _live_progress():
    """A rich progress bar fed by the flow's BuildProgress reports; yields (on_start, on_progress)."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    console = Console(stderr=True)
    bar = Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[status]}"),
        TimeElapsedColumn(),
        console=console,
        transient=False,
    )
    tasks: dict[str, int] = {}

    def on_start(prefect_ui: str, dashboard: str) -> None:
        """Print where the Prefect UI and the Dask dashboard are."""
        console.print(f"Prefect UI: {prefect_ui}")
        console.print(f"Dask dashboard: {dashboard}")

    def on_progress(p) -> None:
        """Advance the bar for the region the report is about."""
        if p.region not in tasks:
            tasks[p.region] = bar.add_task(f"tiles {p.region}", total=p.tiles_total, status="")
        status = (
            f"failed {p.tiles_failed}  skipped {p.tiles_skipped}  {p.viewpoints} viewpoints "
            f"({p.viewpoints_per_s:.1f}/s, {p.viewpoint_failures} failed)"
        )
        bar.update(tasks[p.region], completed=p.tiles_done + p.tiles_failed, total=p.tiles_total, status=status)

    with bar:
        yield on_start, on_progress


def print_summary(summary: dict) -> None:
    """Print a flow's summary as JSON (what build, refresh and bundle end with)."""
    print(json.dumps(summary, indent=1))


def build_region(
    spec: RegionSpec, catalog: str | Path, cfg: SpotterConfig, workers: int, dask_address: str | None
) -> dict:
    """Check the region, run the build flow with a live progress bar and print its summary (`build` and the demo).

    `catalog` is a folder or an object-store URL (s3://bucket/prefix, gs://, file://)."""
    from spotter.flows.run import run_build
    from spotter.region import region_viewpoints
    from spotter.tiles.layout import work_dir

    # Bad or empty input (unparsable OSM, no roads, no viewpoints) fails here in one line, before any server starts.
    region_viewpoints(spec, cfg, work_dir(str(catalog)) / "cache" / "imagery")
    with _live_progress() as (on_start, on_progress):
        summary = run_build(spec, catalog, cfg, workers, dask_address, on_start, on_progress)
    print_summary(summary)
    return summary


def build(
    region: str = typer.Option(None, help="Built-in city (helsinki|eixample|oldtown) or a `sim city` folder."),
    osm: Path = typer.Option(
        None, help="A local .osm or .osm.pbf file (instead of --region; neither with --imagery folder:PATH: no map)."
    ),
    bbox: str = typer.Option(None, help="Restrict to W,S,E,N in degrees."),
    imagery: str = typer.Option("sim", help="sim | gsv | mapillary | folder:PATH"),
    catalog: str = typer.Option(..., help="Catalog folder or object-store URL (s3://bucket/prefix, gs://, file://)."),
    tile_size: float = typer.Option(None, help="Tile edge in metres (default 250)."),
    features: str = typer.Option(None, help="xfeat | sift | aliked | disk | superpoint"),
    workers: int = typer.Option(2, help="Local Dask worker processes."),
    dask_address: str = typer.Option(None, help="Address of an existing Dask scheduler."),
    config: Path = typer.Option(None, help="YAML configuration file."),
    profile: str = typer.Option(PROFILE_DEFAULT, help=PROFILE_HELP),
) -> None:
    """Build the facade-landmark database of a region, tile by tile, and publish it in a catalog."""
    from spotter.region import RegionSpec

    spec = RegionSpec.make(region, str(osm) if osm else None, bbox, imagery)
    overrides: dict = {}
    if tile_size is not None:
        if tile_size <= 0:
            raise InputError(f"--tile-size must be positive, got {tile_size}")
        overrides["tiles"] = {"size_m": tile_size}
    if features is not None:
        overrides["features"] = {"backend": features}
    cfg = SpotterConfig.load(config, overrides, profile)
    if not spec.has_map:  # a photo folder alone: no map masks or ray casting (one line if the config asks for them)
        from spotter.photomap import given_settings
        from spotter.region import resolve_config

        cfg = resolve_config(spec, cfg, given_settings(str(config) if config else None, overrides))
    check_imagery(cfg, imagery, profile)
    if build_region(spec, catalog, cfg, workers, dask_address)["failed"]:
        raise typer.Exit(1)


def refresh(
    catalog: str = typer.Option(..., help="Catalog folder or object-store URL."),
    max_age: float = typer.Option(None, help="Rebuild tiles older than this many days."),
    config: Path = typer.Option(None, help="YAML configuration file."),
    workers: int = typer.Option(2, help="Local Dask worker processes."),
    dask_address: str = typer.Option(None, help="Address of an existing Dask scheduler."),
    ask_imagery: bool = typer.Option(
        False, "--ask-imagery", help="Ask the imagery provider (gsv, mapillary) which tiles have newer imagery."
    ),
    profile: str = typer.Option(
        None,
        help="Rebuild with this named configuration (default | paper, then --config on top); without it and without "
        "--config each region keeps the configuration it was built with.",
    ),
) -> None:
    """Rebuild only the stale tiles of a catalog."""
    from spotter.catalog.folder import Catalog
    from spotter.catalog.stale import find_stale_tiles, provider_newer_imagery
    from spotter.flows.runtime import refresh_lock

    if profile is not None:
        profile_overrides(profile)  # an unknown profile is a usage error before any server starts
    cat = Catalog.open(catalog)  # so is a missing catalog
    if config is not None:
        SpotterConfig.from_yaml(config)  # and bad YAML
    if dask_address is None and workers < 1:
        raise InputError(f"--workers must be at least 1, got {workers}")
    config_path = str(config) if config else None
    with refresh_lock(cat.root):  # nothing stale: answered from the catalog, without importing Prefect
        newer = provider_newer_imagery(cat.location, config_path, profile) if ask_imagery else None
        nothing_stale = not find_stale_tiles(cat.location, max_age, config_path, newer, profile)
    if nothing_stale:
        print_summary({"stale": {}, "builds": []})
        return
    from spotter.flows.run import run_refresh

    with _live_progress() as (on_start, on_progress):
        summary = run_refresh(
            catalog,
            max_age,
            config,
            workers,
            dask_address,
            newer,
            on_start=on_start,
            on_progress=on_progress,
            profile=profile,
        )
    print_summary(summary)
    if any(b["failed"] for b in summary["builds"]):
        raise typer.Exit(1)


def bundle(
    catalog: Path = typer.Option(..., help="Catalog folder."),
    bbox: str = typer.Option(None, help="W,S,E,N in degrees."),
    around: str = typer.Option(None, help="LAT,LON centre (with --radius)."),
    radius: float = typer.Option(None, help="Radius in metres around --around."),
    since: int = typer.Option(None, help="Only tiles changed since this catalog version (delta bundle)."),
    out: Path = typer.Option(..., help="Bundle file to write."),
) -> None:
    """Export the tiles of an area with the catalog's TUF metadata into one bundle file for devices (the catalog
    must be a TUF repository: `spotter keys init`)."""
    from spotter.flows.bundle import pack_bundle

    print_summary(pack_bundle(str(catalog), str(out), bbox, around, radius, since))
