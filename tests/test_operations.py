"""Scheduled operations as docs/operations.md describes them: serve options, one refresh per catalog, the
nothing-stale fast path, and (slow, real, on loopback) the operator's work-pool path and a served schedule
whose overlapping runs build no tile twice and whose stop leaves nothing running and nothing staged."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest

from spotter.catalog.folder import Catalog
from spotter.catalog.tuf_repo import init_repository
from spotter.errors import InputError

ROOT = Path(__file__).resolve().parents[1]
# A tiny eixample: 4 tiles of 300 m, 36 viewpoints of 160x120, one view per sample.
TINY = {
    "sampling": {"spacing_m": 300.0, "views_segment": 1, "views_intersection": 1},
    "imagery": {"width": 160, "height": 120},
    "features": {"db_max_keypoints": 128},
    "global_desc": {"clusters": 4, "pca_dim": 0, "codebook_samples": 500, "codebook_images": 4},
    "tiles": {"size_m": 300.0},
}


def serve_main(*args: object) -> None:
    from spotter.flows.serve import main

    main([str(a) for a in args])


# ---- fast -----------------------------------------------------------------------------------------------


def test_served_deployments_carry_checked_options(tmp_path):
    from spotter.flows.serve import deployments

    Catalog.create(tmp_path / "cat")
    init_repository(tmp_path / "cat", tmp_path / "root.pem")  # the repository signs the bundles
    deps = deployments(
        str(tmp_path / "cat"),
        refresh_cron="15 2 * * *",
        max_age_days=7,
        bundle_out=str(tmp_path / "b.bundle"),
        bundle_bbox="2.1,41.3,2.2,41.4",
    )
    assert [(d.flow_name, d.name) for d in deps] == [
        ("refresh-stale", "serve-refresh"),
        ("ship-bundle", "serve-bundle"),
    ]
    refresh, bundle = deps
    assert refresh.schedules[0].schedule.cron == "15 2 * * *"
    root = str((tmp_path / "cat").resolve())
    assert refresh.parameters == {"catalog_dir": root, "max_age_days": 7, "workers": 2, "dask_address": None}
    assert bundle.schedules[0].schedule.cron == "0 4 * * 1"
    assert bundle.parameters == {
        "catalog_dir": root,
        "out": str((tmp_path / "b.bundle").resolve()),
        "bbox": "2.1,41.3,2.2,41.4",
    }
    for dep in deps:
        assert dep.concurrency_limit == 1
        assert dep.concurrency_options.collision_strategy.value == "CANCEL_NEW"


def test_serve_refuses_bad_options_at_start(tmp_path, capsys):
    cat = tmp_path / "cat"
    Catalog.create(cat)
    bundle = ["--bundle-out", tmp_path / "b.bundle", "--bundle-bbox", "0,0,1,1"]
    cases = [
        (["--catalog", tmp_path / "none"], f"catalog folder not found (no catalog.json): {tmp_path / 'none'}"),
        (["--catalog", cat, "--bundle-out", tmp_path / "b.bundle"], "--bundle-out needs --bundle-bbox W,S,E,N"),
        (["--catalog", cat, "--bundle-bbox", "0,0,1,1"], "--bundle-bbox needs --bundle-out"),
        (["--catalog", cat, "--cron", "every night"], "--cron 'every night' is not a valid cron expression"),
        (["--catalog", cat, "--max-age", "-1"], "--max-age must be at least 0 days, got -1"),
        (["--catalog", cat, "--workers", "0"], "--workers must be at least 1, got 0"),
        (
            ["--catalog", cat, "--bundle-out", tmp_path / "no" / "b.bundle", "--bundle-bbox", "0,0,1,1"],
            f"--bundle-out folder not found: {tmp_path / 'no'}",
        ),
        (
            ["--catalog", cat, *bundle],
            f"catalog {cat} is not a TUF repository yet: run `spotter keys init` first",
        ),
        (["--catalog"], "argument --catalog: expected one argument"),
        (
            ["--catalog", cat, "--bundle-sign", tmp_path / "k.pem"],
            "unrecognized arguments: --bundle-sign " + str(tmp_path / "k.pem"),
        ),
    ]
    for args, message in cases:
        with pytest.raises(SystemExit) as exc:
            serve_main(*args)
        err = capsys.readouterr().err
        assert (exc.value.code, err) == (2, f"spotter: error: {message}\n"), args


def test_one_refresh_per_catalog(tmp_path):
    from spotter.flows.runtime import RefreshBusy, refresh_lock

    Catalog.create(tmp_path / "cat")
    with refresh_lock(tmp_path / "cat"):
        with pytest.raises(RefreshBusy) as exc:
            with refresh_lock(tmp_path / "cat"):
                pass
        assert str(exc.value).startswith(f"another refresh of {tmp_path / 'cat'} is running (pid {os.getpid()} since ")
    with refresh_lock(tmp_path / "cat"):  # released at the end of the block
        pass


def test_refresh_cli_refused_while_another_refresh_runs(tmp_path, run_cli):
    from spotter.flows.runtime import refresh_lock

    Catalog.create(tmp_path / "cat")
    with refresh_lock(tmp_path / "cat"):
        res = run_cli("refresh", "--catalog", tmp_path / "cat")
    assert res.code == 2 and res.err.strip().startswith(
        f"spotter: error: another refresh of {tmp_path / 'cat'} is running (pid "
    )
    assert "Prefect UI" not in res.err


def test_refresh_with_nothing_stale_starts_no_server(tmp_path, monkeypatch):
    import spotter.flows.run as run

    def no_server(*args, **kwargs):
        raise AssertionError("a server or cluster was started")

    monkeypatch.setattr(run, "prefect_api", no_server)
    monkeypatch.setattr(run, "dask_cluster", no_server)
    Catalog.create(tmp_path / "cat")
    assert run.run_refresh(tmp_path / "cat", max_age_days=0) == {"stale": {}, "builds": []}


def test_deployment_paths_come_from_the_environment(tmp_path, monkeypatch):
    from spotter.flows.runtime import catalog_from_env
    from spotter.flows.serve import deploy_environment

    for var in ("SPOTTER_CATALOG", "SPOTTER_BUNDLE_OUT", "SPOTTER_DASK_ADDRESS"):
        monkeypatch.delenv(var, raising=False)
    with pytest.raises(InputError) as exc:
        deploy_environment()
    assert str(exc.value) == "set SPOTTER_CATALOG to the catalog folder before `prefect deploy`"
    with pytest.raises(InputError) as exc:
        catalog_from_env(None)
    assert str(exc.value) == "no catalog: pass catalog_dir or set SPOTTER_CATALOG"
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("SPOTTER_CATALOG", "cat")
    monkeypatch.setenv("SPOTTER_BUNDLE_OUT", "out/x.bundle")
    monkeypatch.setenv("SPOTTER_DASK_ADDRESS", "tcp://10.0.0.1:8786")
    root = tmp_path.resolve()
    assert deploy_environment() == {
        "catalog": str(root / "cat"),
        "bundle_out": str(root / "out" / "x.bundle"),
        "dask_address": "tcp://10.0.0.1:8786",
    }
    assert catalog_from_env(None) == "cat" and catalog_from_env("other") == "other"


def test_run_staging_files_are_the_runs_own(tmp_path):
    from spotter.flows.refresh import run_staging_files

    cat = Catalog.create(tmp_path / "cat")
    mine, other = "32631_1_2", "32631_3_4"
    old = cat.staging_dir / f"{mine}.aaaa.zarr.zip"
    old.write_bytes(b"x")
    os.utime(old, (time.time() - 3600, time.time() - 3600))  # a crashed attempt from before this run
    since = time.time() - 5
    new = [cat.staging_dir / f"{mine}.bbbb.zarr.zip", cat.staging_dir / f".{mine}.cccc.zarr.zip.dd.tmp"]
    for p in [*new, cat.staging_dir / f"{other}.eeee.zarr.zip"]:
        p.write_bytes(b"x")
    assert run_staging_files(cat, [mine], since) == sorted(new)


# ---- slow: real Prefect server, work pool, worker and `flows.serve` on loopback ----------------------------


def _env(home: Path, api_url: str | None = None, **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    env.update(
        PREFECT_HOME=str(home),
        PREFECT_SERVER_ANALYTICS_ENABLED="false",
        DASK_TEMPORARY_DIRECTORY=str(home / "dask"),
        SPOTTER_TORCH_THREADS="1",
        **extra,
    )
    if api_url:
        env["PREFECT_API_URL"] = api_url
    return env


def _prefect(*args: str, env: dict[str, str], timeout: float = 180) -> subprocess.CompletedProcess:
    cmd = [str(Path(sys.executable).with_name("prefect")), "--no-prompt", *args]
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """`prefect server start` on a free loopback port with its own PREFECT_HOME (the docs' first step)."""
    from spotter.flows.runtime import _healthy, free_port

    home = tmp_path_factory.mktemp("prefect-home")
    port = free_port()
    api = f"http://127.0.0.1:{port}/api"
    log = open(home / "server.log", "wb")  # noqa: SIM115 - closed below
    cmd = [
        str(Path(sys.executable).with_name("prefect")),
        "server",
        "start",
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
    ]
    proc = subprocess.Popen(cmd, env=_env(home), stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 150
        while not _healthy(api):
            assert proc.poll() is None and time.monotonic() < deadline, (home / "server.log").read_text()[-2000:]
            time.sleep(0.5)
        yield home, api
    finally:
        from prefect.logging.handlers import APILogWorker

        APILogWorker.drain_all(timeout=5)  # this process's run logs reach the server before it stops
        proc.terminate()
        proc.wait(30)
        log.close()


@pytest.fixture(scope="module")
def tiny(tmp_path_factory, server) -> Path:
    """A tiny built eixample (4 tiles), built through the server (so no second server starts)."""
    from spotter.config import SpotterConfig
    from spotter.flows.run import run_build
    from spotter.region import RegionSpec

    home, api = server
    root = tmp_path_factory.mktemp("ops") / "cat"
    from prefect.settings import PREFECT_API_URL, temporary_settings

    old = os.environ.get("PREFECT_API_URL")
    os.environ["PREFECT_API_URL"] = api  # for the Dask worker processes
    try:
        with temporary_settings({PREFECT_API_URL: api}):
            spec = RegionSpec.make("eixample", None, None, "sim")
            summary = run_build(spec, root, SpotterConfig().override(TINY), workers=2)
    finally:
        if old is None:
            os.environ.pop("PREFECT_API_URL", None)
        else:
            os.environ["PREFECT_API_URL"] = old
    assert summary["failed"] == {} and len(summary["built"]) >= 3
    return root


def _copy_with_one_old_tile(src: Path, dst: Path) -> tuple[Catalog, str]:
    """A copy of the catalog whose first tile was built long ago (stale by --max-age 30)."""
    import shutil

    shutil.copytree(src, dst)
    cat = Catalog.open(dst)
    records = cat.records()
    old = records[0].tile_id
    records[0] = dataclasses.replace(records[0], built_at="2020-01-01T00:00:00+00:00")
    cat.update_records(records)
    return cat, old


def _builds_of(cat: Catalog, since_version: int) -> dict[str, int]:
    counts: dict[str, int] = {}
    for entry in cat.info()["history"]:
        if entry["version"] > since_version:
            for tile in entry["tiles"]:
                counts[tile] = counts.get(tile, 0) + 1
    return counts


def _staged(cat: Catalog) -> list[str]:
    return sorted(p.name for p in cat.staging_dir.iterdir())


def _dashboards(log: Path) -> list[str]:
    """The Dask dashboard addresses the runs logged: every cluster a run starts binds 127.0.0.1, free ports."""
    import re

    return re.findall(r"Dask dashboard is available at (http://[^/\s]+)/", log.read_text())


@pytest.mark.slow
@pytest.mark.timeout(720)  # includes the module's server start and tiny build (about 3 minutes on 2 busy cores)
def test_operator_path_pool_deploy_worker_run(server, tiny, tmp_path):
    """docs/operations.md, "Work pool", to the letter: pool, `prefect deploy --all`, worker, `deployment run`."""
    home, api = server
    cat, old = _copy_with_one_old_tile(tiny, tmp_path / "cat")
    before = {r.tile_id: r for r in cat.records()}
    top = cat.version
    env = _env(home, api, SPOTTER_CATALOG=str(cat.root))
    res = _prefect("work-pool", "create", "spotter", "--type", "process", env=env)
    assert res.returncode == 0, res.stdout + res.stderr
    res = _prefect("deploy", "--all", env=env)
    assert res.returncode == 0, res.stdout + res.stderr
    log = open(tmp_path / "worker.log", "wb")  # noqa: SIM115 - closed below
    worker = subprocess.Popen(
        [str(Path(sys.executable).with_name("prefect")), "worker", "start", "--pool", "spotter"],
        cwd=tmp_path,  # the deployment, not the worker's folder, says where the code is
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    try:
        params = json.dumps({"max_age_days": 30, "workers": 1})
        res = _prefect(
            "deployment", "run", "refresh-stale/nightly-refresh", "--params", params, "--watch", env=env, timeout=330
        )
        assert res.returncode == 0, res.stdout + res.stderr + (tmp_path / "worker.log").read_text()[-3000:]
        assert "Flow run finished successfully in 'Completed'" in res.stdout
    finally:
        _stop(worker)
        log.close()
    after = {r.tile_id: r for r in cat.records()}
    assert _builds_of(cat, top) == {old: 1}  # exactly the stale tile, once
    assert after[old].version == top + 1 and after[old].built_at > "2020-01-01"
    assert all(after[t] == before[t] for t in before if t != old)
    assert cat.verify() == [] and _staged(cat) == []
    dashboards = _dashboards(tmp_path / "worker.log")
    assert dashboards and all(d.startswith("http://127.0.0.1:") and d != "http://127.0.0.1:8787" for d in dashboards)
    # prefect.yaml's parameters came from the environment of `prefect deploy`: no container path reached a run
    res = _prefect("deployment", "inspect", "refresh-stale/nightly-refresh", env=env)
    assert res.returncode == 0 and f"'{cat.root}'" in res.stdout and "/opt/spotter" not in res.stdout


def _stop(worker: subprocess.Popen) -> None:
    """Ctrl-C the worker as an operator would; killed if it has not shut down a minute later (on 2 cores at load 10
    a worker once took longer than that to exit after its run had completed)."""
    worker.send_signal(signal.SIGINT)
    try:
        worker.wait(60)
    except subprocess.TimeoutExpired:
        worker.kill()
        worker.wait(30)


def _flow_runs(api: str, deployment: str):
    from prefect import get_client
    from prefect.client.schemas.filters import DeploymentFilter, DeploymentFilterName
    from prefect.settings import PREFECT_API_URL, temporary_settings

    with temporary_settings({PREFECT_API_URL: api}), get_client(sync_client=True) as client:
        return client.read_flow_runs(deployment_filter=DeploymentFilter(name=DeploymentFilterName(any_=[deployment])))


def _trigger(api: str, name: str, parameters: dict | None = None, scheduled_time: datetime | None = None):
    """Create a run of deployment `name` (due now, or at `scheduled_time`) without waiting for it."""
    from prefect.deployments import run_deployment
    from prefect.settings import PREFECT_API_URL, temporary_settings

    with temporary_settings({PREFECT_API_URL: api}):
        return run_deployment(name=name, parameters=parameters or {}, scheduled_time=scheduled_time, timeout=0)


def _wait(predicate, timeout: float, what: str, step: float = 1.0):
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(step)


@pytest.mark.slow
@pytest.mark.timeout(720)  # includes the module fixtures when run alone
def test_served_schedule_overlapping_runs_and_stop(server, tiny, tmp_path):
    """A 1-minute served schedule. Instead of waiting minutes for cron runs to pile up, two runs of the served
    deployment are triggered at once (the scheduled ones join in when due): one rebuilds the stale tile, the
    others are cancelled (deployment concurrency limit, or the catalog's refresh lock) and no tile is built
    twice. Then a run is stopped midway by stopping `serve` with Ctrl-C (SIGINT)."""
    home, api = server
    cat, old = _copy_with_one_old_tile(tiny, tmp_path / "cat")
    top = cat.version
    env = _env(home, api)
    log = open(tmp_path / "serve.log", "wb")  # noqa: SIM115 - closed below
    cmd = [sys.executable, "-m", "spotter.flows.serve", "--catalog", str(cat.root), "--cron", "* * * * *"]
    serve = subprocess.Popen(
        [*cmd, "--max-age", "30", "--workers", "1"], cwd=tmp_path, env=env, stdout=log, stderr=subprocess.STDOUT
    )
    name = "refresh-stale/serve-refresh"
    try:
        _wait(lambda: b"serving refresh-stale/serve-refresh" in (tmp_path / "serve.log").read_bytes(), 120, "serve")

        # both runs are due at the same instant, so the runner picks them up in one poll whatever the time between
        # the two calls (a run due at once could finish before the runner's next poll picked up the other)
        due = datetime.now(UTC) + timedelta(seconds=15)

        def registered():
            try:
                return _trigger(api, name, scheduled_time=due)
            except Exception:  # noqa: BLE001 - not registered yet
                return None

        first = _wait(registered, 60, "the served deployment")
        second = _trigger(api, name, scheduled_time=due)
        ids = {first.id, second.id}

        def settled():
            runs = [r for r in _flow_runs(api, "serve-refresh") if r.id in ids]
            return runs if all(r.state.is_final() for r in runs) and len(runs) == 2 else None

        runs = _wait(settled, 300, "both runs to finish", step=2.0)
        states = [(r.state.type.value, r.state.message) for r in runs]
        # both were picked up in one poll: one (or a cron run that was already going) held the slot
        assert "CANCELLED" in [t for t, _ in states] and not {"FAILED", "CRASHED"} & {t for t, _ in states}, states
        _wait(lambda: _builds_of(cat, top), 300, "the stale tile to be rebuilt", step=2.0)
        assert _builds_of(cat, top) == {old: 1}  # the stale tile once, whichever run rebuilt it

        # stop serve while a run is rebuilding a tile: the run ends Cancelled and leaves no staging files
        records = cat.records()
        victim = records[1].tile_id
        records[1] = dataclasses.replace(records[1], built_at="2020-01-01T00:00:00+00:00")
        cat.update_records(records)

        def log_text() -> str:
            return (tmp_path / "serve.log").read_text()

        building = log_text().count("eixample: 1 tiles to build")
        _trigger(api, name)

        def refreshing():
            running = [r for r in _flow_runs(api, "serve-refresh") if r.state.is_running()]
            return running if running and log_text().count("eixample: 1 tiles to build") > building else None

        (stopped,) = _wait(refreshing, 180, "a run to start rebuilding the tile")  # its Dask cluster is up
        time.sleep(2)
        assert victim not in _builds_of(cat, top), "the tile was done before the stop; nothing was interrupted"
        serve.send_signal(signal.SIGINT)
        assert serve.wait(90) == 0
    finally:
        if serve.poll() is None:
            serve.kill()
            serve.wait(30)
        log.close()
    runs = _flow_runs(api, "serve-refresh")
    assert [r for r in runs if r.state.is_running() or r.state.is_pending()] == [], [(r.name, r.state) for r in runs]
    stopped = next(r for r in runs if r.id == stopped.id)
    assert stopped.state.is_cancelled() and stopped.state.message == "Runner is shutting down."
    assert _staged(cat) == []
    assert cat.verify() == [] and max(_builds_of(cat, top).values()) == 1
    dashboards = _dashboards(tmp_path / "serve.log")
    assert dashboards and all(d.startswith("http://127.0.0.1:") and d != "http://127.0.0.1:8787" for d in dashboards)
    assert victim not in _builds_of(cat, top)  # stopped before its tile was published
    assert cat.region("eixample")  # the catalog is intact and still opens


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_refresh_run_that_finds_the_catalog_busy_ends_cancelled(server, tmp_path):
    from prefect.settings import PREFECT_API_URL, temporary_settings

    from spotter.flows.refresh import refresh_stale
    from spotter.flows.runtime import refresh_lock

    home, api = server
    cat = Catalog.create(tmp_path / "cat")
    with temporary_settings({PREFECT_API_URL: api}), refresh_lock(cat.root):
        state = refresh_stale(str(cat.root), return_state=True)
    assert state.is_cancelled()
    assert state.message.startswith(f"another refresh of {cat.root} is running (pid {os.getpid()} since ")
