"""Where a build runs: one Prefect API for the whole build and a Dask cluster (local processes or remote).

With no PREFECT_API_URL configured, every Dask worker process would start its own temporary Prefect
server (NOTES.md); instead one `prefect server start` subprocess on 127.0.0.1 serves the build and is
stopped at the end. Telemetry is off; Dask's scratch space goes under the given folder.
"""

from __future__ import annotations

import asyncio
import fcntl
import json
import logging
import os
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from spotter.errors import InputError

SERVER_START_TIMEOUT_S = 120.0
CLUSTER_CLOSE_TIMEOUT_S = 60.0  # how long local workers get to exit on their own at the end of a build
WORKER_START_TIMEOUT_S = 300.0  # a local worker that has not reached the scheduler by then fails the start
CATALOG_ENV = "SPOTTER_CATALOG"  # the catalog folder a deployment run uses when no catalog_dir is given
REFRESH_LOCK = ".refresh.lock"  # in the catalog folder: held by the one refresh running on it


def catalog_from_env(catalog_dir: str | None) -> str:
    """`catalog_dir`, else $SPOTTER_CATALOG; neither is bad input (a deployment run fails with this line)."""
    value = catalog_dir or os.environ.get(CATALOG_ENV)
    if not value:
        raise InputError(f"no catalog: pass catalog_dir or set {CATALOG_ENV}")
    return value


class RefreshBusy(InputError):
    """Another refresh holds the catalog's refresh lock."""


@contextmanager
def refresh_lock(catalog_root: Path) -> Iterator[None]:
    """Hold the catalog's refresh lock (fcntl, non-blocking) for the block; a held lock raises RefreshBusy.

    The lock lives with the open file, so a refresh that dies (killed, crashed) releases it at once. The
    holder's pid and start time are written into the file for the message the next one sees.
    """
    path = Path(catalog_root) / REFRESH_LOCK
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _lock_holder(fd)
            raise RefreshBusy(f"another refresh of {catalog_root} is running{holder}") from None
        os.ftruncate(fd, 0)
        os.pwrite(
            fd,
            json.dumps({"pid": os.getpid(), "since": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}).encode(),
            0,
        )
        try:
            yield
        finally:
            os.ftruncate(fd, 0)
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


def _lock_holder(fd: int) -> str:
    try:
        info = json.loads(os.pread(fd, 4096, 0) or b"{}")
        return f" (pid {int(info['pid'])} since {info['since']})"
    except (ValueError, KeyError, TypeError):
        return ""


def free_port() -> int:
    """A TCP port that is free on 127.0.0.1 right now."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _healthy(api_url: str) -> bool:
    try:
        with urllib.request.urlopen(f"{api_url}/health", timeout=1.0) as resp:
            return resp.status == 200
    except OSError:
        return False


@dataclass
class PrefectApi:
    """The Prefect API a build talks to, and its UI address."""

    api_url: str
    ui_url: str
    embedded: bool


@contextmanager
def prefect_api(home: Path | None = None) -> Iterator[PrefectApi]:
    """Use the configured PREFECT_API_URL, or run one embedded server for the duration of the block."""
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    configured = os.environ.get("PREFECT_API_URL")
    if configured:
        yield PrefectApi(configured, configured.removesuffix("/api"), embedded=False)
        return
    home = Path(home or tempfile.mkdtemp(prefix="spotter-prefect-"))
    home.mkdir(parents=True, exist_ok=True)
    port = free_port()
    api_url = f"http://127.0.0.1:{port}/api"
    env = {**os.environ, "PREFECT_HOME": str(home), "PREFECT_SERVER_ANALYTICS_ENABLED": "false"}
    log = open(home / "server.log", "wb")  # noqa: SIM115 - closed in finally, after the server stops
    cmd = [sys.executable, "-m", "prefect", "server", "start", "--host", "127.0.0.1", "--port", str(port)]
    proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + SERVER_START_TIMEOUT_S
        while not _healthy(api_url):
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"embedded Prefect server did not start; see {home / 'server.log'}")
            time.sleep(0.3)
        from prefect.settings import PREFECT_API_URL, temporary_settings

        os.environ["PREFECT_API_URL"] = api_url  # inherited by local Dask worker processes
        try:
            with temporary_settings({PREFECT_API_URL: api_url}):
                yield PrefectApi(api_url, f"http://127.0.0.1:{port}", embedded=True)
                _flush_prefect_logs()
        finally:
            os.environ.pop("PREFECT_API_URL", None)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()


def _flush_prefect_logs() -> None:
    """Send buffered run logs to the API before the embedded server stops."""
    from prefect.logging.handlers import APILogWorker

    APILogWorker.drain_all(timeout=5)


@dataclass
class DaskCluster:
    """The scheduler a build submits to and its dashboard address."""

    address: str
    dashboard: str
    workers: int


def _cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


@contextmanager
def dask_cluster(workers: int, address: str | None, scratch: Path) -> Iterator[DaskCluster]:
    """Connect to `address`, or start a LocalCluster of `workers` single-threaded processes on 127.0.0.1.

    Dask's scratch space is a fresh folder under `scratch` for this cluster alone, removed at the end: two
    builds of catalogs with the same name (two tests, two users) never share worker folders or Dask's locks.
    """
    scratch.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="build-", dir=scratch, ignore_cleanup_errors=True) as own:
        with _dask_temporary_directory(Path(own)):
            yield from _cluster(workers, address, Path(own))


@contextmanager
def _dask_temporary_directory(folder: Path) -> Iterator[None]:
    """Point Dask (this process's config, and worker processes through the env var) at `folder`, then restore."""
    import dask

    before = os.environ.get("DASK_TEMPORARY_DIRECTORY")
    os.environ["DASK_TEMPORARY_DIRECTORY"] = str(folder)
    try:
        with dask.config.set({"temporary-directory": str(folder)}):
            yield
    finally:
        if before is None:
            os.environ.pop("DASK_TEMPORARY_DIRECTORY", None)
        else:
            os.environ["DASK_TEMPORARY_DIRECTORY"] = before


def _cluster(workers: int, address: str | None, scratch: Path) -> Iterator[DaskCluster]:
    from dask.distributed import Client, LocalCluster

    if address:
        try:
            client = Client(address, timeout="10s")
        except OSError as exc:
            raise InputError(f"cannot reach the Dask scheduler at {address}: {exc}") from None
        with client:
            n = len(client.scheduler_info(n_workers=-1)["workers"])
            yield DaskCluster(address, client.dashboard_link, n)
        return
    if workers < 1:
        raise InputError(f"--workers must be at least 1, got {workers}")
    # Prefect's logging setup re-enables distributed's INFO chatter in this process; the bar owns the terminal.
    logging.getLogger("distributed").setLevel(logging.WARNING)
    cluster = LocalCluster(
        n_workers=workers,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address="127.0.0.1:0",
        local_directory=str(scratch),
        silence_logs=logging.WARNING,
        death_timeout=WORKER_START_TIMEOUT_S,  # a worker process that cannot reach the scheduler gives up
        # each worker's torch gets its share of the cores: N processes x all cores thrash on a small machine
        env={"SPOTTER_TORCH_THREADS": os.environ.get("SPOTTER_TORCH_THREADS", str(max(1, _cores() // workers)))},
    )
    try:
        yield DaskCluster(cluster.scheduler_address, cluster.dashboard_link, workers)
    finally:
        close_local_cluster(cluster)


def close_local_cluster(cluster: Any, timeout_s: float = CLUSTER_CLOSE_TIMEOUT_S) -> None:
    """Close a LocalCluster workers first, each to the end, then the scheduler.

    `LocalCluster.close()` gives each worker process 4 s to exit before its nanny kills it and then stops the
    scheduler; a busy worker that outlives that (a loaded machine, torch and Prefect threads to wind down) still
    sends heartbeats to a scheduler that is gone and logs `distributed.worker - ERROR - Failed to communicate
    with scheduler during heartbeat` with a traceback after a successful build. So each nanny first closes its
    worker with `timeout_s` to spare, and only then does the cluster close the scheduler.
    """

    async def close_workers() -> None:
        nannies = list(cluster.workers.values())
        await asyncio.gather(*(n.close(timeout=timeout_s) for n in nannies), return_exceptions=True)

    try:
        cluster.sync(close_workers)
    finally:
        cluster.close(timeout=timeout_s)


def scratch_dir(root: Path) -> Path:
    """Where builds of this catalog keep Dask's scratch space (each cluster in a folder of its own inside):
    under the system temp dir, named after the catalog (keeps the catalog clean)."""
    return Path(tempfile.gettempdir()) / f"spotter-dask-{Path(root).resolve().name}"
