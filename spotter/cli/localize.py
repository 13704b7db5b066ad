"""`spotter localize|evaluate`: the device-side commands (no Prefect, Dask or osmnx imported)."""

from __future__ import annotations

from pathlib import Path

import typer

from spotter.errors import NotBuiltError


def localize(
    db: Path = typer.Option(..., help="Catalog folder or bundle file."),
    sequence: Path = typer.Option(..., help="Sequence folder (camera.json, frames.csv, frames/)."),
    mode: str = typer.Option("gps", help="gps (SpotterGPS) | free (Spotter, GPS-free)."),
    out: Path = typer.Option(..., help="Trajectory CSV to write (GeoJSON and TUM files beside it)."),
    start: str = typer.Option(None, help="LAT,LON of the first frame (GPS-free cold start)."),
    config: Path = typer.Option(None, help="YAML configuration file."),
) -> None:
    """Localize every frame of a sequence against a database."""
    raise NotBuiltError("spotter localize is not built yet")


def evaluate(
    pred: Path = typer.Option(..., help="Trajectory CSV from `spotter localize`."),
    gt: Path = typer.Option(..., help="Ground truth gt.csv."),
    plot: Path = typer.Option(None, help="PNG of the trajectories to write."),
    json_out: bool = typer.Option(False, "--json", help="Print JSON."),
) -> None:
    """Score a trajectory: APE per frame, mean/median APE, recall at 3/5/10 m, FPS."""
    raise NotBuiltError("spotter evaluate is not built yet")
