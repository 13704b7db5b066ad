"""`spotter catalog list|show|stale`: read the tile catalog."""

from __future__ import annotations

from pathlib import Path

import typer

from spotter.errors import NotBuiltError

app = typer.Typer(help="Inspect the tile catalog.", no_args_is_help=True)


@app.command("list")
def list_tiles(
    catalog: Path = typer.Option(..., help="Catalog folder."),
    json_out: bool = typer.Option(False, "--json", help="Print JSON."),
) -> None:
    """List the published tiles."""
    raise NotBuiltError("spotter catalog list is not built yet")


@app.command("stale")
def stale(
    catalog: Path = typer.Option(..., help="Catalog folder."),
    max_age: float = typer.Option(None, help="Tiles older than this many days are stale."),
    config: Path = typer.Option(None, help="YAML configuration the tiles should match."),
    json_out: bool = typer.Option(False, "--json", help="Print JSON."),
) -> None:
    """List the tiles a refresh would rebuild, with the reason."""
    raise NotBuiltError("spotter catalog stale is not built yet")


@app.command("show")
def show(
    tile: str = typer.Argument(..., help="Tile id."),
    catalog: Path = typer.Option(..., help="Catalog folder."),
    json_out: bool = typer.Option(False, "--json", help="Print JSON."),
) -> None:
    """Show one tile's catalog record."""
    raise NotBuiltError("spotter catalog show is not built yet")
