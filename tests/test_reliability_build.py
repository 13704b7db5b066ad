"""Faults during a build: a Dask worker SIGKILLed mid-tile, the whole flow process killed, the disk filling up.

After each, every published tile verifies against its checksum, no half-written tile is visible, and a re-run
builds exactly the tiles that are missing, skipping (not rebuilding) the ones already done.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import psutil
import pytest
from test_bundle import TIDS, make_tile, publish

from spotter.catalog.folder import Catalog, StagedTile
from spotter.catalog.records import record_for_tile
from spotter.config import SpotterConfig
from spotter.fileio import sha256_file
from spotter.region import RegionSpec
from spotter.tiles.store import write_tile

SMALL = {
    "sampling": {"spacing_m": 120.0, "views_segment": 1, "views_intersection": 2},
    "imagery": {"width": 160, "height": 120},
    "features": {"backend": "sift", "db_max_keypoints": 128},
    "global_desc": {"clusters": 4, "pca_dim": 0, "codebook_samples": 500, "codebook_images": 4},
    "tiles": {"size_m": 150.0},
}
SPEC = RegionSpec.make("eixample", None, None, "sim")


def cfg() -> SpotterConfig:
    return SpotterConfig().override(SMALL)


def snapshot(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): sha256_file(p) for p in sorted(root.rglob("*")) if p.is_file()}


def check_consistent(cat: Catalog) -> None:
    """Every record's file verifies and loads; tiles/ holds nothing else (no half-written or stray tile)."""
    from spotter.tiles.store import read_tile

    assert cat.verify() == []
    names = {p.name for p in cat.tiles_dir.iterdir()}
    current = {n for r in cat.records() for n in (f"{r.tile_id}.zarr.zip", f"{r.tile_id}.{r.sha256}.zarr.zip")}
    # besides each record's object and its alias, only objects of publishes that never switched the manifest
    assert current <= names and names - current == {k.rsplit("/", 1)[-1] for k in cat.garbage()}
    for rec in cat.records():
        assert read_tile(cat.tile_path(rec.tile_id)).n_viewpoints == rec.n_viewpoints
    info = cat.info()
    assert [h["version"] for h in info["history"]] == list(range(1, info["version"] + 1))
    assert {r.version for r in cat.records()} <= set(range(1, info["version"] + 1))


def check_resume(root: Path) -> dict:
    """Re-run the build: it builds exactly the planned tiles that are not published, and keeps the others."""
    from spotter.flows.run import run_build

    cat = Catalog.open(root)
    before = {r.tile_id: (r.version, r.sha256) for r in cat.records()}
    summary = run_build(SPEC, root, cfg(), workers=1)
    built = [b["tile_id"] for b in summary["built"]]
    assert summary["failed"] == {} and summary["tiles_skipped"] == len(before)
    assert set(built).isdisjoint(before) and len(built) + len(before) == summary["tiles_planned"]
    after = {r.tile_id: (r.version, r.sha256) for r in cat.records()}
    assert {t: after[t] for t in before} == before  # nothing that was done is rebuilt
    check_consistent(cat)
    # a killed attempt may leave a staged file nobody publishes; the age-based clean-up removes it harmlessly
    cat.clean_staging(older_than_s=0)
    assert list(cat.staging_dir.iterdir()) == []
    check_consistent(cat)
    return summary


def when(predicate: Callable[[], bool], action: Callable[[], None], timeout_s: float = 600) -> threading.Thread:
    """Run `action` once `predicate` holds (polled every 0.1 s) in a background thread."""

    def watch() -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate():
                action()
                return
            time.sleep(0.1)

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    return thread


def published(root: Path, at_least: int) -> Callable[[], bool]:
    def check() -> bool:
        try:
            return json.loads((root / "catalog.json").read_text())["version"] >= at_least
        except (OSError, ValueError, KeyError):
            return False

    return check


# ---- disk full --------------------------------------------------------------------------------------------


@pytest.fixture
def cat(tmp_path) -> Catalog:
    c = Catalog.create(tmp_path / "cat")
    publish(c, TIDS)
    return c


def _stage(cat: Catalog, tid: str, seed: int) -> StagedTile:
    tile = make_tile(tid, seed)
    path = cat.staging_path(tid, f"s{seed}")
    sha = write_tile(tile, path)
    return StagedTile(path, record_for_tile(tile, sha, path.stat().st_size, "r", "sim"))


@pytest.mark.parametrize("where", ["tile object", "manifest"])
def test_disk_full_while_publishing_changes_no_published_file(cat, monkeypatch, where):
    """ENOSPC while a tile object or the next manifest is written: old tiles, records and versions stay."""
    staged = [_stage(cat, TIDS[1], 7), _stage(cat, TIDS[2], 7)]
    before = snapshot(cat.tiles_dir), {r.tile_id: r.sha256 for r in cat.records()}, cat.version
    real_write = Path.write_bytes

    def copy_until_full(src, dst):  # the disk fills up partway through the tile object's temp file
        real_write(Path(dst), Path(src).read_bytes()[:100])
        raise OSError(errno.ENOSPC, "No space left on device")

    def write_until_full(self, data):  # ... or partway through the next manifest's temp file
        if self.parent.name != "manifests":
            return real_write(self, data)
        real_write(self, data[:10])
        raise OSError(errno.ENOSPC, "No space left on device")

    if where == "tile object":
        monkeypatch.setattr("spotter.tiles.objstore.shutil.copyfile", copy_until_full)
    else:
        monkeypatch.setattr(Path, "write_bytes", write_until_full)
    with pytest.raises(OSError, match="No space left on device"):
        cat.publish(staged)
    after = snapshot(cat.tiles_dir)
    assert {k: after.get(k) for k in before[0]} == before[0]  # every published file as it was
    assert ({r.tile_id: r.sha256 for r in cat.records()}, cat.version) == before[1:]
    uploaded = {f"tiles/{k}" for k in set(after) - set(before[0])}
    assert (
        set(cat.garbage())
        == uploaded
        == (
            set()
            if where == "tile object"
            else {f"tiles/{s.record.tile_id}.{s.record.sha256}.zarr.zip" for s in staged}
        )
    )
    assert cat.verify() == [] and all(s.path.is_file() for s in staged)  # staged files kept for the retry
    assert [p.name for p in cat.root.rglob("*.tmp")] == []  # no half-written temp file left behind
    monkeypatch.undo()
    old = {f"tiles/{t}.{sha}.zarr.zip" for t, sha in before[1].items() if t in (TIDS[1], TIDS[2])}
    assert cat.publish(staged) == 2 and cat.verify() == [] and set(cat.garbage()) == old  # superseded only
    assert cat.record(TIDS[1]).sha256 == staged[0].record.sha256


def test_disk_full_while_writing_catalog_json_leaves_no_temp_file(cat, monkeypatch):
    import builtins

    real_open = builtins.open

    def full_open(path, mode="r", *a, **k):
        fh = real_open(path, mode, *a, **k)
        if "w" in mode and str(path).endswith(".tmp") and "catalog.json" in str(path):
            fh.close()
            raise OSError(errno.ENOSPC, "No space left on device")
        return fh

    before = (cat.root / "catalog.json").read_bytes()
    monkeypatch.setattr(builtins, "open", full_open)
    with pytest.raises(OSError, match="No space left"):
        cat.set_region("x", {"spec": {}})
    monkeypatch.undo()
    assert (cat.root / "catalog.json").read_bytes() == before
    assert sorted(p.name for p in cat.root.iterdir() if p.name.startswith(".catalog.json")) == []


def _mount_tmpfs(path: Path, size_kb: int) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_kb}k", "tmpfs", str(path)], capture_output=True)
    return res.returncode == 0


@pytest.mark.slow
def test_disk_filling_up_mid_build_then_resume(tmp_path, monkeypatch):
    """The catalog on a small tmpfs fills up during the build; what got published verifies, the rest resumes."""
    from spotter.flows import build_region
    from spotter.flows.run import run_build

    # no task retries here (they would only wait on a disk that stays full): the test is about what is left
    for name in ("build_tile_task", "extract_tile_task", "finish_tile_task"):
        monkeypatch.setattr(build_region, name, getattr(build_region, name).with_options(retries=0))
    mnt = tmp_path / "small"
    if not _mount_tmpfs(mnt, 400):  # the whole build needs ~1.2 MB: a few tiles fit
        pytest.skip("needs root and tmpfs mounts to make a small filesystem")
    try:
        try:
            summary = run_build(SPEC, mnt / "cat", cfg(), workers=1)
            assert summary["failed"], "the small filesystem did not fill up"
            assert all("No space left on device" in why for why in summary["failed"].values())
        except OSError as exc:  # the flow itself hit ENOSPC while publishing: it stops, consistent
            assert exc.errno == errno.ENOSPC
        cat = Catalog.open(mnt / "cat")
        check_consistent(cat)
        assert [p.name for p in cat.tiles_dir.iterdir() if not p.name.endswith(".zarr.zip")] == []
        assert list(cat.staging_dir.glob(".*.tmp")) == []  # write_tile removed its half-written temp files
        shutil.copytree(mnt / "cat", tmp_path / "roomy")  # the operator frees space (moves the catalog)
    finally:
        subprocess.run(["umount", str(mnt)], check=False)
    check_resume(tmp_path / "roomy")


# ---- killed processes -------------------------------------------------------------------------------------


def _dask_worker_processes() -> list[psutil.Process]:
    """This process's LocalCluster workers (multiprocessing spawn children)."""
    return [p for p in psutil.Process().children() if "spawn_main" in " ".join(p.cmdline())]


@pytest.mark.slow
def test_dask_worker_sigkilled_mid_tile(tmp_path):
    """SIGKILL one of two workers while tiles are in flight: Dask reschedules its tile; the run completes."""
    from spotter.flows.run import run_build

    root = tmp_path / "cat"
    killed: list[int] = []

    def kill_one() -> None:
        workers = _dask_worker_processes()
        if workers:
            killed.append(workers[0].pid)
            os.kill(workers[0].pid, signal.SIGKILL)

    watcher = when(published(root, 1), kill_one)
    summary = run_build(SPEC, root, cfg(), workers=2)
    watcher.join(5)
    assert killed, "no worker was killed"
    assert not psutil.pid_exists(killed[0]) or psutil.Process(killed[0]).status() == psutil.STATUS_ZOMBIE
    cat = Catalog.open(root)
    check_consistent(cat)
    assert len(summary["built"]) + len(summary["failed"]) == summary["tiles_planned"]
    check_resume(root)  # whatever the kill cost is built now, nothing else


@pytest.mark.slow
def test_flow_process_killed_then_rerun(tmp_path):
    """SIGKILL the whole `spotter build` (CLI, Prefect server, Dask workers) after two tiles; re-run resumes."""
    root = tmp_path / "cat"
    (tmp_path / "small.json").write_text(json.dumps(SMALL))
    env = {**os.environ, "PREFECT_SERVER_ANALYTICS_ENABLED": "false", "TMPDIR": str(tmp_path)}
    env.pop("PREFECT_API_URL", None)
    cmd = [
        str(Path(sys.executable).with_name("spotter")),
        "build",
        "--region",
        "eixample",
        "--catalog",
        str(root),
        "--workers",
        "2",
        "--config",
        str(tmp_path / "small.json"),
    ]
    with open(tmp_path / "build.log", "wb") as log:
        proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    deadline = time.monotonic() + 600
    while not published(root, 2)() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
    assert proc.poll() is None, "the build ended before it could be killed"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(30)
    cat = Catalog.open(root)
    n_done = len(cat.records())
    check_consistent(cat)
    summary = check_resume(root)
    assert n_done >= 2 and summary["tiles_skipped"] == n_done and summary["built"]


def test_staging_leftovers_of_a_killed_attempt_are_never_published(cat):
    """A staging file from a crashed attempt (old, never checksummed into a record) is cleaned, not published."""
    leftover = cat.staging_path(TIDS[0], "crashed")
    leftover.write_bytes(b"PK\x03\x04 half a tile")
    half = cat.staging_dir / f".{leftover.name}.k1l2.tmp"  # write_tile's temp name, process killed mid-write
    half.write_bytes(b"PK\x03\x04")
    for path in (leftover, half):
        os.utime(path, (time.time() - 7200, time.time() - 7200))
    fresh = _stage(cat, TIDS[1], 3)  # a live attempt of another build: younger than an hour, kept
    assert cat.clean_staging() == 2 and not leftover.exists() and not half.exists() and fresh.path.exists()
    assert cat.verify() == [] and np.all([r.version == 1 for r in cat.records()])
