"""`spotter demo`: the whole chain on the simulator with the default backends."""

from __future__ import annotations

from pathlib import Path

import typer

from spotter.errors import NotBuiltError


def demo(
    workdir: Path = typer.Option(Path("demo-out"), help="Folder for the demo's city, database and results."),
) -> None:
    """Simulate a city, build its database, localize a query sequence and score it."""
    raise NotBuiltError("spotter demo is not built yet")
