"""`spotter sim city|sequences`: write simulated cities and pedestrian query sequences to disk."""

from __future__ import annotations

from pathlib import Path

import typer

from spotter.errors import NotBuiltError

app = typer.Typer(help="The street-view simulator: cities and query sequences.", no_args_is_help=True)


@app.command("city")
def city(
    layout: str = typer.Option(..., help="helsinki | eixample | oldtown | osm:FILE (a .osm or .osm.pbf)"),
    seed: int = typer.Option(0, help="Random seed; the same seed gives the same city."),
    out: Path = typer.Option(..., help="Output folder for the city (map, styles, capture model)."),
) -> None:
    """Create a simulated city from real OSM geometry or a procedural layout."""
    raise NotBuiltError("spotter sim city is not built yet")


@app.command("sequences")
def sequences(
    city: Path = typer.Option(..., help="A folder written by `spotter sim city`."),
    count: int = typer.Option(1, help="Number of sequences."),
    seconds: float = typer.Option(60.0, help="Length of each sequence in seconds (5 FPS)."),
    gps_sigma: float = typer.Option(5.0, help="GPS white-noise sigma per axis in metres."),
    seed: int = typer.Option(0, help="Random seed."),
    out: Path = typer.Option(..., help="Output folder; one sequence folder per sequence."),
) -> None:
    """Render pedestrian query sequences with ground truth, GPS and odometry."""
    raise NotBuiltError("spotter sim sequences is not built yet")
