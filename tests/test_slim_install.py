"""The slim device install, for real: a virtual environment of its own with the core dependencies only (no
pipeline extra: no Prefect, Dask, osmnx, geopandas or pyarrow), running `spotter sync` against a served
repository and `spotter localize` on a catalog folder, a bundle and the synced device store. Also: the wheel
installs tasks, flows and catalog under the spotter namespace only."""

from __future__ import annotations

import csv
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PIPELINE_ONLY = ("prefect", "prefect-dask", "dask", "distributed", "osmnx", "geopandas", "pyarrow", "pyrosm")

pytestmark = pytest.mark.slow


def _run(*cmd, cwd=None) -> subprocess.CompletedProcess:
    res = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, cwd=cwd, timeout=540)
    assert res.returncode == 0, f"{' '.join(map(str, cmd))} exited {res.returncode}: {res.stderr[-2000:]}"
    return res


@pytest.mark.timeout(600)
def test_the_wheel_has_no_top_level_tasks_flows_or_catalog(tmp_path):
    _run(sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", ROOT, "-w", tmp_path)
    (wheel,) = tmp_path.glob("spotter-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert sorted({n.split("/")[0] for n in names}) == ["spotter", f"{wheel.name.split('-py3')[0]}.dist-info"]
    for pkg in ("catalog", "tasks", "flows"):
        assert f"spotter/{pkg}/__init__.py" in names
    assert "spotter/catalog/tuf_repo.py" in names and "spotter/flows/build_region.py" in names


@pytest.fixture(scope="module")
def slim(tmp_path_factory) -> Path:
    """A fresh venv (no system site-packages) with torch 2.13.0 first (a CPU wheel) and the core install."""
    venv = tmp_path_factory.mktemp("slim") / "venv"
    _run(sys.executable, "-m", "venv", venv)
    pip = venv / "bin" / "pip"
    # --no-compile: byte-compiling torch's and the dependencies' modules at install is half the install's time
    _run(pip, "install", "-q", "--no-compile", "torch==2.13.0")
    _run(pip, "install", "-q", "--no-compile", "-e", ROOT)
    installed = {line.split("==")[0].lower() for line in _run(pip, "freeze").stdout.splitlines()}
    assert not installed & set(PIPELINE_ONLY)
    return venv


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> dict[str, Path]:
    """Built with the full install (this test's own environment): a city, its catalog (a TUF repository), a
    query sequence, and a bundle around its start."""
    from spotter.catalog.bundle import select_around, write_bundle
    from spotter.catalog.folder import Catalog
    from spotter.catalog.tuf_repo import init_repository
    from spotter.localize.sequence import read_ground_truth

    root = tmp_path_factory.mktemp("slimdata")
    spotter = Path(sys.executable).parent / "spotter"
    city, cat, seqs = root / "city", root / "catalog", root / "seqs"
    # a small part of central Helsinki (about 330 m across): a whole-city build takes many minutes on 2 shared cores
    box = "24.940,60.168,24.946,60.171"
    _run(spotter, "sim", "city", "--layout", "helsinki", "--bbox", box, "--seed", 0, "--out", city)
    _run(spotter, "build", "--region", city, "--imagery", "sim", "--catalog", cat, "--workers", 2)
    args = ("--count", 1, "--seconds", 6, "--gps-sigma", 5, "--seed", 1, "--out", seqs)
    _run(spotter, "sim", "sequences", "--city", city, *args)
    seq = sorted(p.parent for p in seqs.glob("*/frames.csv"))[0]
    first = read_ground_truth(seq / "gt.csv")[0]
    catalog = Catalog.open(cat)
    root_json = init_repository(cat, root / "offline-root.pem")  # the repository signs the bundle too
    bundle = root / "area.bundle"
    write_bundle(catalog, select_around(catalog.records(), first.lat, first.lon, 300.0), bundle)
    return {"catalog": cat, "seq": seq, "bundle": bundle, "root_json": root_json, "start": f"{first.lat},{first.lon}"}


def _localized(csv_path: Path) -> tuple[int, int]:
    with open(csv_path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    return len(rows), sum(r["status"] == "localized" for r in rows)


@pytest.mark.timeout(2400)
def test_slim_install_syncs_and_localizes_from_a_catalog_a_bundle_and_a_device_store(slim, data, tmp_path):
    from spotter.catalog.tuf_repo import serve_repository

    spotter = slim / "bin" / "spotter"
    device = tmp_path / "device"
    with serve_repository(data["catalog"]) as url:
        res = _run(
            spotter,
            "sync",
            "--repo",
            url,
            "--around",
            data["start"],
            "--radius",
            300,
            "--dir",
            device,
            "--root",
            data["root_json"],
            cwd=tmp_path,
        )
    assert res.stdout.startswith("synced to snapshot 1: ")
    bundle_trust = ("--root", data["root_json"], "--trusted", tmp_path / "bundle-trust")
    for name, db, trust in (
        ("catalog", data["catalog"], ()),
        ("bundle", data["bundle"], bundle_trust),
        ("device", device, ()),
    ):
        out = tmp_path / f"{name}.csv"
        args = ("--db", db, *trust, "--sequence", data["seq"], "--mode", "gps", "--out", out)
        _run(spotter, "localize", *args, cwd=tmp_path)
        frames, localized = _localized(out)
        assert frames == 30 and localized > 0, (name, frames, localized)
