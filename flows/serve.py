"""Scheduled deployments served from one long-running process (`python -m spotter.flows.serve --catalog DIR`).

`flow.serve`-style: no work pool needed; the process polls the Prefect API named by PREFECT_API_URL and runs
the refresh (and, optionally, a bundle) on their cron schedules. Its deployments are `refresh-stale/serve-refresh`
and `ship-bundle/serve-bundle`: names of their own, so serving never replaces (or, on stop, pauses) the
work-pool deployments of prefect.yaml (`nightly-refresh`, `weekly-bundle`, `build-region`).

Every option is checked when the schedule is registered, not when it fires: bad input exits 2 with one line.
One refresh runs at a time (deployment concurrency limit 1, collision strategy CANCEL_NEW: a run that comes
due while the previous one still runs is cancelled, the next schedule picks up what is still stale), and the
catalog's refresh lock refuses any other refresh of the same catalog. SIGINT or SIGTERM stops the process
gracefully: its in-flight runs are cancelled (their state says "Runner is shutting down."), each cleans its
staging files, and its schedules are paused.

Deploy-time helper: `deploy_environment` is the build step prefect.yaml runs on `prefect deploy`; it reads the
paths the work-pool deployments need from the environment, so prefect.yaml carries no machine's paths.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import signal
import sys
from pathlib import Path
from typing import Any, NoReturn

from spotter.errors import InputError

DEFAULT_REFRESH_CRON = "0 3 * * *"  # 03:00 every day
DEFAULT_BUNDLE_CRON = "0 4 * * 1"  # 04:00 every Monday
REFRESH_DEPLOYMENT = "serve-refresh"
BUNDLE_DEPLOYMENT = "serve-bundle"
BUNDLE_OUT_ENV = "SPOTTER_BUNDLE_OUT"
DASK_ADDRESS_ENV = "SPOTTER_DASK_ADDRESS"


def one_at_a_time() -> Any:
    """The deployment concurrency limit of every refresh deployment: 1 run, a colliding one is cancelled."""
    from prefect.client.schemas.objects import ConcurrencyLimitConfig, ConcurrencyLimitStrategy

    return ConcurrencyLimitConfig(limit=1, collision_strategy=ConcurrencyLimitStrategy.CANCEL_NEW)


def _check_cron(cron: str, option: str) -> None:
    from prefect.client.schemas.schedules import CronSchedule

    try:
        CronSchedule(cron=cron, timezone="UTC")
    except ValueError:
        raise InputError(f"{option} {cron!r} is not a valid cron expression") from None


def check_options(
    catalog_dir: str,
    refresh_cron: str,
    max_age_days: float | None,
    workers: int,
    dask_address: str | None,
    bundle_out: str | None,
    bundle_bbox: str | None,
    bundle_cron: str,
) -> None:
    """Refuse what a scheduled run would fail on, before anything is registered (InputError, one line)."""
    from spotter.catalog.folder import Catalog
    from spotter.catalog.tuf_repo import require_repository
    from spotter.geo import parse_bbox

    Catalog.open(catalog_dir)
    _check_cron(refresh_cron, "--cron")
    if max_age_days is not None and max_age_days < 0:
        raise InputError(f"--max-age must be at least 0 days, got {max_age_days:g}")
    if dask_address is None and workers < 1:
        raise InputError(f"--workers must be at least 1, got {workers}")
    if bundle_out is None:
        if bundle_bbox is not None:
            raise InputError("--bundle-bbox needs --bundle-out")
        return
    if bundle_bbox is None:
        raise InputError("--bundle-out needs --bundle-bbox W,S,E,N")
    parse_bbox(bundle_bbox)
    _check_cron(bundle_cron, "--bundle-cron")
    if not Path(bundle_out).resolve().parent.is_dir():
        raise InputError(f"--bundle-out folder not found: {Path(bundle_out).parent}")
    require_repository(catalog_dir)  # bundles are signed by the catalog's TUF repository


def deployments(
    catalog_dir: str,
    refresh_cron: str = DEFAULT_REFRESH_CRON,
    max_age_days: float | None = 30.0,
    workers: int = 2,
    dask_address: str | None = None,
    bundle_out: str | None = None,
    bundle_bbox: str | None = None,
    bundle_cron: str = DEFAULT_BUNDLE_CRON,
) -> list[Any]:
    """The checked RunnerDeployments: a cron refresh of `catalog_dir`, plus a cron bundle with `bundle_out`."""
    from spotter.flows.bundle import ship_bundle
    from spotter.flows.refresh import refresh_stale

    check_options(
        catalog_dir,
        refresh_cron,
        max_age_days,
        workers,
        dask_address,
        bundle_out,
        bundle_bbox,
        bundle_cron,
    )
    catalog = str(Path(catalog_dir).resolve())  # the served process may change its working directory
    out = [
        refresh_stale.to_deployment(
            name=REFRESH_DEPLOYMENT,
            cron=refresh_cron,
            parameters={
                "catalog_dir": catalog,
                "max_age_days": max_age_days,
                "workers": workers,
                "dask_address": dask_address,
            },
            concurrency_limit=one_at_a_time(),
            tags=["spotter", "refresh"],
        )
    ]
    if bundle_out:
        out.append(
            ship_bundle.to_deployment(
                name=BUNDLE_DEPLOYMENT,
                cron=bundle_cron,
                parameters={
                    "catalog_dir": catalog,
                    "out": str(Path(bundle_out).resolve()),
                    "bbox": bundle_bbox,
                },
                concurrency_limit=one_at_a_time(),
                tags=["spotter", "bundle"],
            )
        )
    return out


def serve_until_stopped(deps: list[Any]) -> None:
    """Serve `deps` until SIGINT or SIGTERM; either stops gracefully (in-flight runs cancelled, schedules paused).

    prefect.serve cancels in-flight runs only on SIGTERM; on Ctrl-C it drops them and leaves them RUNNING. Here
    both signals take the SIGTERM path.
    """
    from prefect.runner import Runner

    runner = Runner(name=f"spotter-serve-{os.getpid()}", pause_on_shutdown=True)
    for dep in deps:
        runner.add_deployment(dep)
    signal.signal(signal.SIGINT, runner.handle_sigterm)
    names = ", ".join(f"{d.flow_name}/{d.name}" for d in deps)
    print(f"serving {names}; stop with Ctrl-C or SIGTERM", file=sys.stderr, flush=True)
    asyncio.run(runner.start())


def deploy_environment() -> dict[str, str | None]:
    """prefect.yaml's build step: the work-pool deployments' paths, from the environment of `prefect deploy`.

    $SPOTTER_CATALOG (required), $SPOTTER_BUNDLE_OUT (default `bundles/latest.bundle` beside the catalog; the
    bundle is signed by the catalog's TUF repository) and $SPOTTER_DASK_ADDRESS (a Dask scheduler; without it
    each run starts a local cluster on 127.0.0.1). Relative paths are made absolute; a missing $SPOTTER_CATALOG
    fails the deploy.
    """
    from spotter.flows.runtime import CATALOG_ENV

    catalog = os.environ.get(CATALOG_ENV)
    if not catalog:
        raise InputError(f"set {CATALOG_ENV} to the catalog folder before `prefect deploy`")
    root = Path(catalog).resolve()
    out = os.environ.get(BUNDLE_OUT_ENV) or str(root.parent / "bundles" / "latest.bundle")
    return {
        "catalog": str(root),
        "bundle_out": str(Path(out).resolve()),
        "dask_address": os.environ.get(DASK_ADDRESS_ENV) or None,
    }


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        """Usage errors in one line, exit 2 (as the spotter CLI)."""
        self.exit(2, f"spotter: error: {message}\n")


def main(argv: list[str] | None = None) -> None:
    """Parse and check the command line, then serve the deployments until stopped."""
    parser = _Parser(prog="python -m spotter.flows.serve", description=__doc__.splitlines()[0])
    parser.add_argument("--catalog", required=True, help="Catalog folder to keep fresh.")
    parser.add_argument("--cron", default=DEFAULT_REFRESH_CRON, help="Refresh schedule (cron, UTC).")
    parser.add_argument("--max-age", type=float, default=30.0, help="Rebuild tiles older than this many days.")
    parser.add_argument("--workers", type=int, default=2, help="Local Dask workers per run.")
    parser.add_argument("--dask-address", default=None, help="An existing Dask scheduler instead.")
    parser.add_argument(
        "--bundle-out",
        default=None,
        help="Also write this bundle on --bundle-cron (the catalog's TUF repository signs it).",
    )
    parser.add_argument("--bundle-bbox", default=None, help="W,S,E,N of the bundle (needed with --bundle-out).")
    parser.add_argument("--bundle-cron", default=DEFAULT_BUNDLE_CRON, help="Bundle schedule (cron, UTC).")
    args = parser.parse_args(argv)
    try:
        deps = deployments(
            args.catalog,
            args.cron,
            args.max_age,
            args.workers,
            args.dask_address,
            args.bundle_out,
            args.bundle_bbox,
            args.bundle_cron,
        )
    except InputError as exc:
        parser.exit(2, f"spotter: error: {exc}\n")
    serve_until_stopped(deps)


if __name__ == "__main__":
    main()
