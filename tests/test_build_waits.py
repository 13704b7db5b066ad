"""Bounded waits of a build: tiles are taken as they finish and a stalled build fails naming its tiles; each
Dask cluster gets a scratch folder of its own (two builds of same-named catalogs do not share one)."""

from __future__ import annotations

import os
import threading
import time
import uuid
from pathlib import Path

import pytest

from spotter.flows.build_region import BuildStalled, finished
from spotter.flows.runtime import dask_cluster


class Future:
    """The part of a Prefect future that `finished` uses: a task run id and a done callback."""

    def __init__(self, finish_after_s: float | None) -> None:
        self.task_run_id = uuid.uuid4()
        self._callbacks = []
        self._done = False
        self._lock = threading.Lock()
        if finish_after_s is not None:
            threading.Timer(finish_after_s, self._finish).start()

    def _finish(self) -> None:
        with self._lock:
            self._done = True
            callbacks = list(self._callbacks)
        for fn in callbacks:
            fn(self)

    def add_done_callback(self, fn) -> None:
        with self._lock:
            if not self._done:
                self._callbacks.append(fn)
                return
        fn(self)


def test_finished_yields_tiles_in_the_order_they_finish():
    futures = [Future(0.3), Future(0.0), Future(0.15)]
    names = {f.task_run_id: f"tile{k}" for k, f in enumerate(futures)}
    time.sleep(0.05)  # tile1 is done before the wait starts
    assert [names[f.task_run_id] for f in finished(futures, names, stall_timeout_s=5)] == ["tile1", "tile2", "tile0"]


def test_a_build_with_no_tile_finishing_fails_naming_the_unfinished_tiles():
    futures = [Future(0.0), Future(None), Future(None)]
    names = {f.task_run_id: f"32631_{k}_1_250" for k, f in enumerate(futures)}
    got = []
    start = time.monotonic()
    with pytest.raises(BuildStalled) as exc:
        for f in finished(futures, names, stall_timeout_s=0.5):
            got.append(names[f.task_run_id])
            time.sleep(0.8)  # publishing the tile takes longer than the stall bound: it is not counted
    assert got == ["32631_0_1_250"]
    assert str(exc.value) == "build stalled: no tile finished in 0.5 s; unfinished: 32631_1_1_250, 32631_2_1_250"
    assert 1.2 < time.monotonic() - start < 5.0


def test_each_cluster_has_a_scratch_folder_of_its_own_removed_at_the_end(tmp_path):
    from dask.distributed import LocalCluster

    base = tmp_path / "spotter-dask-catalog"
    before = os.environ.get("DASK_TEMPORARY_DIRECTORY")
    with LocalCluster(n_workers=0, processes=False, dashboard_address=None) as scheduler:
        with dask_cluster(1, scheduler.scheduler_address, base):
            first = Path(os.environ["DASK_TEMPORARY_DIRECTORY"])
            with dask_cluster(1, scheduler.scheduler_address, base):
                second = Path(os.environ["DASK_TEMPORARY_DIRECTORY"])
                assert first.is_dir() and second.is_dir()
            assert os.environ["DASK_TEMPORARY_DIRECTORY"] == str(first) and not second.exists()
    assert first != second and first.parent == second.parent == base
    assert not first.exists() and os.environ.get("DASK_TEMPORARY_DIRECTORY") == before
