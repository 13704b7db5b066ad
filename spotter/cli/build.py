"""`spotter build|refresh|bundle`: the orchestrating commands (they import `flows` lazily)."""

from __future__ import annotations

from pathlib import Path

import typer

from spotter.errors import NotBuiltError


def build(
    region: str = typer.Option(None, help="Built-in city (helsinki|eixample|oldtown) or a `sim city` folder."),
    osm: Path = typer.Option(None, help="A local .osm or .osm.pbf file (instead of --region)."),
    bbox: str = typer.Option(None, help="Restrict to W,S,E,N in degrees."),
    imagery: str = typer.Option("sim", help="sim | gsv | folder:PATH"),
    catalog: Path = typer.Option(..., help="Catalog folder (tiles + catalog.parquet)."),
    tile_size: float = typer.Option(None, help="Tile edge in metres (default 250)."),
    features: str = typer.Option(None, help="xfeat | sift | aliked | disk | superpoint"),
    workers: int = typer.Option(2, help="Local Dask worker processes."),
    dask_address: str = typer.Option(None, help="Address of an existing Dask scheduler."),
    config: Path = typer.Option(None, help="YAML configuration file."),
) -> None:
    """Build the facade-landmark database of a region, tile by tile, and publish it in a catalog."""
    raise NotBuiltError("spotter build is not built yet")


def refresh(
    catalog: Path = typer.Option(..., help="Catalog folder."),
    max_age: float = typer.Option(None, help="Rebuild tiles older than this many days."),
    config: Path = typer.Option(None, help="YAML configuration file."),
) -> None:
    """Rebuild only the stale tiles of a catalog."""
    raise NotBuiltError("spotter refresh is not built yet")


def bundle(
    catalog: Path = typer.Option(..., help="Catalog folder."),
    bbox: str = typer.Option(None, help="W,S,E,N in degrees."),
    around: str = typer.Option(None, help="LAT,LON centre (with --radius)."),
    radius: float = typer.Option(None, help="Radius in metres around --around."),
    since: int = typer.Option(None, help="Only tiles changed since this catalog version (delta bundle)."),
    sign: Path = typer.Option(None, help="ed25519 private key (PEM) to sign the bundle."),
    out: Path = typer.Option(..., help="Bundle file to write."),
) -> None:
    """Pack the tiles of an area into one signed bundle file for devices."""
    raise NotBuiltError("spotter bundle is not built yet")
