"""Shared fixtures: a CLI runner that goes through `spotter.cli.main` (exit codes, one-line errors)."""

from __future__ import annotations

import os
from dataclasses import dataclass

import pytest

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")


@dataclass
class CliResult:
    code: int
    out: str
    err: str


@pytest.fixture
def run_cli(capsys):
    """Run `spotter ARGS...` in-process and return exit code, stdout and stderr."""
    from spotter.cli import main

    def run(*args: str) -> CliResult:
        try:
            main([str(a) for a in args])
            code = 0
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 1
        cap = capsys.readouterr()
        return CliResult(code, cap.out, cap.err)

    return run
