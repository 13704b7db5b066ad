"""Shared fixtures: a CLI runner that goes through `spotter.cli.main` (exit codes, one-line errors); time limits."""

from __future__ import annotations

import os
from dataclasses import dataclass

import pytest

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
# The suite runs on 2 cores that other work shares. Importing spotter first sets passive OpenMP waiting (see
# spotter/__init__.py) before any test module imports torch: on busy cores one XFeat extraction at 320x240 took
# 1126 ms with spinning idle threads and 63 ms without; the subprocesses (CLI builds, Dask workers) inherit it.
import spotter  # noqa: E402, F401

# pyproject's `timeout` (300 s) is for ordinary tests. A test marked slow (a real multi-process build, the
# load test, end to end) gets this instead unless it sets its own @pytest.mark.timeout: the slowest took
# 3.4 min alone on 2 loaded cores (the two concurrent builds) and a module's first test also pays for its
# module-scoped fixture (a whole database build), so the limit is generous; a hang still ends in 20 minutes
# with the test's name instead of stalling the run.
SLOW_TIMEOUT_S = 1200


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.get_closest_marker("slow") is not None and item.get_closest_marker("timeout") is None:
            item.add_marker(pytest.mark.timeout(SLOW_TIMEOUT_S))


@pytest.fixture(scope="session", autouse=True)
def one_prefect_server(request, tmp_path_factory):
    """One Prefect API for every in-process build and refresh of a run that includes slow tests.

    Without PREFECT_API_URL each `run_build` starts and stops an embedded `prefect server start` of its own
    (about 18 s on quiet cores, 82 s at load 30 on 2 cores), a dozen times in the suite. With it configured they
    take the product's other documented path (the configured API). The embedded server stays covered: the
    tests that run `spotter build` as a subprocess drop PREFECT_API_URL from its environment.
    """
    if os.environ.get("PREFECT_API_URL") or not any(i.get_closest_marker("slow") for i in request.session.items):
        yield None
        return
    from spotter.flows.runtime import prefect_api

    with prefect_api(tmp_path_factory.mktemp("prefect-home")) as api:
        yield api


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
