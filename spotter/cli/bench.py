"""`spotter bench`: the paper's tables on the simulator."""

from __future__ import annotations

from pathlib import Path

import typer

from spotter.errors import NotBuiltError


def bench(
    suite: str = typer.Option("quick", help="quick | paper"),
    out: Path = typer.Option(..., help="Output folder for results.json, results.md and plots."),
) -> None:
    """Build databases, run every method on simulated sequences and write the paper's tables."""
    raise NotBuiltError("spotter bench is not built yet")
