"""Prefect flows on Dask: region builds (local cluster and an external `dask scheduler`), resume, refresh, bundles."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from spotter.catalog.folder import Catalog
from spotter.config import SpotterConfig
from spotter.errors import InputError
from spotter.fileio import sha256_file
from spotter.geo import Projector, TileKey
from spotter.region import RegionSpec
from spotter.tasks.codebook import sample_viewpoints

# A sparse eixample: 28 viewpoints of 320x240 over 12 tiles of 150 m (a few per tile).
SMALL = {
    "sampling": {"spacing_m": 120.0, "views_segment": 1, "views_intersection": 2},
    "imagery": {"width": 320, "height": 240},
    "features": {"db_max_keypoints": 256},
    "global_desc": {"clusters": 8, "pca_dim": 0, "codebook_samples": 2000, "codebook_images": 6},
    "tiles": {"size_m": 150.0},
}


def small_config() -> SpotterConfig:
    return SpotterConfig().override(SMALL)


def check_catalog_against_disk(cat: Catalog) -> None:
    """Every record matches its file (size, sha256) and the tile's own counts; nothing else is published."""
    from spotter.tiles.store import read_tile

    assert cat.verify() == []
    for rec in cat.records():
        path = cat.tile_path(rec.tile_id)
        assert rec.sha256 == sha256_file(path) and rec.bytes == path.stat().st_size
        tile = read_tile(path)
        assert (rec.n_viewpoints, rec.n_keypoints) == (tile.n_viewpoints, len(tile.kp_xy))
        assert rec.config_hash == tile.attrs["config_hash"] == small_config().hash()
        assert rec.codebook_id == tile.attrs["codebook_id"] == cat.info()["regions"]["eixample"]["codebook_id"]
    current = {n for r in cat.records() for n in (f"{r.tile_id}.zarr.zip", f"{r.tile_id}.{r.sha256}.zarr.zip")}
    names = {p.name for p in cat.tiles_dir.iterdir()}  # each record's object and alias; else superseded objects
    assert current <= names and names - current == {k.rsplit("/", 1)[-1] for k in cat.garbage()}
    assert {n.split(".", 1)[0] for n in names - current} <= {r.tile_id for r in cat.records()}
    assert list(cat.staging_dir.glob("*.zarr.zip")) == []


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> tuple[Path, dict]:
    """One build of the small eixample with 2 local Dask worker processes (shared by the tests below)."""
    from spotter.flows.run import run_build

    root = tmp_path_factory.mktemp("flows") / "cat"
    seen = []
    summary = run_build(
        RegionSpec.make("eixample", None, None, "sim"),
        root,
        small_config(),
        workers=2,
        on_start=lambda ui, dash: seen.append((ui, dash)),
    )
    assert seen and seen[0][0].startswith("http://127.0.0.1:") and seen[0][1].startswith("http://127.0.0.1:")
    return root, summary


@pytest.mark.slow
def test_build_region_on_two_local_workers(built):
    root, summary = built
    cat = Catalog.open(root)
    assert summary["failed"] == {} and summary["tiles_planned"] == len(summary["built"]) >= 4
    assert summary["viewpoints"] == sum(r.n_viewpoints + r.n_failures for r in cat.records())
    assert cat.version == len(summary["built"]) + 0  # one catalog version per published tile
    check_catalog_against_disk(cat)
    region = cat.info()["regions"]["eixample"]
    assert region["config_hash"] == small_config().hash() and region["codebooks"][0]["version"] == 1
    assert (root / "codebooks" / f"{region['codebook_id']}.npz").is_file()
    t = summary["throughput"]  # the build's use of its workers, from the tasks' own clocks
    assert t["workers"] == 2 and t["viewpoints"] == summary["viewpoints"] and t["codebook_s"] > 0
    assert 0 < t["busy_share"] <= 1 and t["orchestration_share"] == pytest.approx(1 - t["busy_share"], abs=1e-3)
    idle = t["idle_lead_in_s"] + t["idle_between_s"] + t["idle_tail_s"] + t["idle_unused_s"]
    assert idle == pytest.approx(2 * t["flow_s"] * t["orchestration_share"], abs=0.01)  # the idle time, all placed
    assert t["startup_s"] > 0 and t["viewpoints_per_s_run"] < t["viewpoints_per_s"]
    # the codebook trained while the other worker extracted tiles, the tiles longest first
    timeline = summary["timeline"]
    (codebook,) = [i for i in timeline if i["task"] == "codebook"]
    tiles = [i for i in timeline if i["task"] == "tile"]
    assert len(tiles) == 2 * len(summary["built"])  # each tile's extract and finish
    assert {i["worker"] for i in timeline} == {i["worker"] for i in tiles} and len({i["worker"] for i in tiles}) == 2
    assert min(i["started_at"] for i in tiles) < codebook["ended_at"] and t["codebook_alone_s"] < t["codebook_s"]
    for b in summary["built"]:  # its extract, then its finish, which waited for the codebook
        extract, finish = sorted((i for i in tiles if i["tile_id"] == b["tile_id"]), key=lambda i: i["started_at"])
        assert extract["ended_at"] <= finish["started_at"] and finish["started_at"] >= codebook["ended_at"]
    sizes = {b["tile_id"]: b["viewpoints"] for b in summary["built"]}
    assert sizes[min(tiles, key=lambda i: i["started_at"])["tile_id"]] == max(sizes.values())
    stages = t["stage_cpu_s_per_viewpoint"]
    assert {"setup", "fetch", "extract", "lift", "filter", "write", "other"} <= set(stages) and stages["fetch"] > 0
    assert t["cpu_s_per_viewpoint"] == pytest.approx(sum(stages.values()), rel=1e-2)


@pytest.mark.slow
def test_rerun_skips_current_tiles_and_resumes_a_lost_one(built, tmp_path):
    from spotter.flows.run import run_build

    root = tmp_path / "cat"
    shutil.copytree(built[0], root)
    cat = Catalog.open(root)
    gone = cat.records()[1].tile_id
    cat.tile_path(gone).write_bytes(b"half-written")  # as if a crash had damaged it
    before = {r.tile_id: r.version for r in cat.records()}
    summary = run_build(RegionSpec.make("eixample", None, None, "sim"), root, small_config(), workers=1)
    assert [b["tile_id"] for b in summary["built"]] == [gone]
    assert summary["tiles_skipped"] == len(before) - 1
    after = {r.tile_id: r.version for r in cat.records()}
    assert after[gone] == max(before.values()) + 1
    assert {t: v for t, v in after.items() if t != gone} == {t: v for t, v in before.items() if t != gone}
    check_catalog_against_disk(cat)


def _start(cmd: list[str], log: Path) -> subprocess.Popen:
    env = {
        **os.environ,
        "DASK_TEMPORARY_DIRECTORY": str(log.parent / "dask"),
        "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
    }
    env.pop("PREFECT_API_URL", None)  # workers learn the flow's API from the task's settings context
    return subprocess.Popen(cmd, stdout=open(log, "wb"), stderr=subprocess.STDOUT, env=env)


@pytest.mark.slow
def test_build_through_an_external_dask_scheduler(tmp_path, run_cli):
    from dask.distributed import Client

    from spotter.flows.runtime import free_port

    dask = str(Path(sys.executable).with_name("dask"))
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    procs = [
        _start(
            [
                dask,
                "scheduler",
                "--host",
                "127.0.0.1",
                "--port",
                str(port),
                "--dashboard-address",
                f"127.0.0.1:{free_port()}",
            ],
            tmp_path / "scheduler.log",
        )
    ]
    try:
        for k in range(2):
            procs.append(
                _start(
                    [dask, "worker", address, "--nthreads", "1", "--host", "127.0.0.1", "--no-dashboard"],
                    tmp_path / f"worker{k}.log",
                )
            )
        deadline = time.monotonic() + 90
        while True:
            try:
                with Client(address, timeout="5s") as client:
                    client.wait_for_workers(2, timeout=60)
                    worker_pids = set(client.run(os.getpid).values())
                break
            except OSError:
                assert time.monotonic() < deadline, "dask scheduler did not come up"
                time.sleep(1)
        config = tmp_path / "small.yaml"
        config.write_text(json.dumps(SMALL))  # JSON is YAML
        res = run_cli(
            "build",
            "--region",
            "eixample",
            "--imagery",
            "sim",
            "--catalog",
            tmp_path / "cat",
            "--dask-address",
            address,
            "--config",
            config,
        )
        assert res.code == 0, res.err
        summary = json.loads(res.out)
        assert summary["failed"] == {} and len(summary["built"]) >= 4
        assert "Dask dashboard: http://127.0.0.1:" in res.err and "Prefect UI: http://127.0.0.1:" in res.err
        check_catalog_against_disk(Catalog.open(tmp_path / "cat"))
        assert len(worker_pids) == 2 and os.getpid() not in worker_pids
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            p.wait(30)


@pytest.mark.slow
def test_refresh_rebuilds_exactly_the_tiles_with_newer_imagery(built, tmp_path):
    from spotter.flows.run import run_refresh

    root = tmp_path / "cat"
    shutil.copytree(built[0], root)
    cat = Catalog.open(root)
    before = {r.tile_id: r for r in cat.records()}
    marked = sorted(before)[:2]
    newer = {t: "2099-01-01" for t in marked}
    summary = run_refresh(root, workers=2, newer_imagery=newer)
    assert sorted(summary["stale"]) == marked
    assert all(r[0].startswith("newer imagery (2099-01-01 > ") for r in summary["stale"].values())
    assert [b["tile_id"] for b in summary["builds"][0]["built"]] == marked
    after = {r.tile_id: r for r in cat.records()}
    top = max(r.version for r in before.values())
    assert sorted(after[t].version for t in marked) == [top + 1, top + 2]
    assert all(after[t].version == before[t].version for t in before if t not in marked)
    check_catalog_against_disk(cat)


@pytest.mark.slow
def test_stale_after_a_region_config_change(built, tmp_path, run_cli):
    from spotter.catalog.stale import find_stale_tiles

    root = tmp_path / "cat"
    shutil.copytree(built[0], root)
    cat = Catalog.open(root)
    assert find_stale_tiles(str(root)) == []
    entry = cat.region("eixample")
    entry["config"]["features"]["db_max_keypoints"] = 300
    cat.set_region("eixample", entry)
    new_hash = SpotterConfig.from_dict(entry["config"]).hash()
    stale = find_stale_tiles(str(root))
    assert sorted(s.tile_id for s in stale) == sorted(r.tile_id for r in cat.records())
    assert stale[0].reasons == [f"config {small_config().hash()} != {new_hash}"]
    res = run_cli("catalog", "stale", "--catalog", root, "--json", "--max-age", "0")
    rows = json.loads(res.out)["stale"]
    assert res.code == 0 and len(rows) == len(stale) and rows[0]["reasons"][0].startswith("older than 0 days")


@pytest.mark.slow
def test_stale_under_another_profile(built, tmp_path):
    from spotter.catalog.stale import find_stale_tiles

    root = tmp_path / "cat"
    shutil.copytree(built[0], root)
    cat = Catalog.open(root)
    grid = {"tiles": {"size_m": small_config().tiles.size_m}}
    paper = SpotterConfig.load(None, grid, "paper").hash()
    stale = find_stale_tiles(str(root), profile="paper")
    assert sorted(s.tile_id for s in stale) == sorted(r.tile_id for r in cat.records())
    assert stale[0].reasons == [f"config {small_config().hash()} != {paper}"]
    assert find_stale_tiles(str(root)) == []  # without a profile each region keeps the settings it was built with


def test_refresh_profile_settings_and_refusals(tmp_path, run_cli):
    from spotter.catalog.stale import region_config

    stored = SpotterConfig().override({"tiles": {"size_m": 500.0}})
    entry = {"config": stored.to_dict(), "spec": RegionSpec(name="x", region="eixample").to_dict()}
    assert region_config(entry, None) == stored
    paper = region_config(entry, None, "paper")
    assert paper == SpotterConfig.load(None, {"tiles": {"size_m": 500.0}}, "paper")
    assert paper.features.db_max_keypoints == 10_000 and paper.tiles.size_m == 500.0
    (tmp_path / "more.yaml").write_text("features:\n  db_max_keypoints: 4000\n")
    on_top = region_config(entry, str(tmp_path / "more.yaml"), "paper")
    assert on_top.features.db_max_keypoints == 4000 and on_top.localizer == paper.localizer
    street_view = {**entry, "spec": RegionSpec(name="x", region="eixample", imagery="gsv").to_dict()}
    with pytest.raises(
        InputError, match=r"^lift.mask 'sim' and lift.depth 'sim' need --imagery sim, got 'gsv' \(profile 'paper'"
    ):
        region_config(street_view, None, "paper")
    (tmp_path / "cat").mkdir()
    res = run_cli("refresh", "--catalog", tmp_path / "cat", "--profile", "nosuch")
    assert (res.code, res.err) == (2, "spotter: error: unknown profile 'nosuch' (choose from default, paper)\n")


@pytest.mark.slow
def test_bundle_cli_radius_and_delta_load_in_bundlesource(built, tmp_path, run_cli):
    from spotter.catalog.tuf_repo import is_initialised
    from spotter.tiles.bundle import BundleSource, BundleTrust

    root = Path(built[0])
    cat = Catalog.open(root)
    first = cat.records()[0]
    e0, n0, e1, n1 = TileKey.parse(first.tile_id).bounds
    lat, lon = Projector(first.epsg).to_latlon((e0 + e1) / 2, (n0 + n1) / 2)
    args = ("bundle", "--catalog", root, "--around", f"{lat},{lon}", "--radius", "10", "--out", tmp_path / "a.bundle")
    if not is_initialised(root):
        res = run_cli(*args)
        assert res.code == 2 and res.err == (
            f"spotter: error: catalog {root} is not a TUF repository yet: run `spotter keys init` first\n"
        )
        assert run_cli("keys", "init", "--catalog", root, "--root-key-out", tmp_path / "root.pem").code == 0
    res = run_cli(*args)
    assert res.code == 0, res.err
    assert json.loads(res.out)["tiles"] == [first.tile_id]
    trust = BundleTrust(root=root / "tuf" / "root.json")
    with BundleSource(tmp_path / "a.bundle", trust) as src:
        tile = src.read_tile(first.tile_id)
        assert tile.n_viewpoints == first.n_viewpoints and src.version == json.loads(res.out)["snapshot_version"]
        assert src.codebook_bytes(first.codebook_id) == cat.codebook_path(first.codebook_id).read_bytes()
    latest = max(cat.records(), key=lambda r: r.version)
    res = run_cli(
        "bundle",
        "--catalog",
        root,
        "--bbox",
        "-180,-80,180,84",
        "--since",
        str(latest.version - 1),
        "--out",
        tmp_path / "d.bundle",
    )
    assert res.code == 0 and json.loads(res.out)["tiles"] == [latest.tile_id]
    assert BundleSource(tmp_path / "d.bundle", trust).tile_ids() == [latest.tile_id]


def test_region_spec_rejects_bad_input(tmp_path):
    with pytest.raises(InputError, match="give exactly one of --region or --osm"):
        RegionSpec.make(None, None, None, "sim")
    with pytest.raises(InputError, match="region 'atlantis' is neither helsinki, eixample, oldtown nor a sim city"):
        RegionSpec.make("atlantis", None, None, "sim")
    with pytest.raises(InputError, match="has west >= east"):
        RegionSpec.make("helsinki", None, "24.95,60.16,24.93,60.17", "sim")
    with pytest.raises(InputError, match="OSM file not found"):
        RegionSpec.make(None, str(tmp_path / "x.osm"), None, "sim")
    spec = RegionSpec.make("helsinki", None, "24.935,60.163,24.950,60.171", "gsv")
    assert RegionSpec.from_dict(json.loads(json.dumps(spec.to_dict()))) == spec


def test_cli_bad_input_exits_2(tmp_path, run_cli):
    from spotter.catalog.tuf_repo import init_repository

    res = run_cli("build", "--region", "eixample", "--bbox", "1,2,3", "--catalog", tmp_path / "c")
    assert res.code == 2 and res.err.strip() == "spotter: error: bbox must be W,S,E,N in degrees, got '1,2,3'"
    res = run_cli("refresh", "--catalog", tmp_path / "none")
    assert res.code == 2 and "catalog folder not found (no catalog.json)" in res.err
    res = run_cli("bundle", "--catalog", tmp_path / "none", "--bbox", "0,0,1,1", "--out", tmp_path / "b")
    assert res.code == 2 and "catalog folder not found (no catalog.json)" in res.err
    Catalog.create(tmp_path / "c")
    res = run_cli("bundle", "--catalog", tmp_path / "c", "--around", "41.4,2.15", "--out", tmp_path / "b")
    assert res.code == 2 and res.err.strip() == "spotter: error: --around needs --radius"
    res = run_cli("bundle", "--catalog", tmp_path / "c", "--bbox", "0,0,1,1", "--out", tmp_path / "b")
    assert res.code == 2 and res.err.strip() == (
        f"spotter: error: catalog {tmp_path / 'c'} is not a TUF repository yet: run `spotter keys init` first"
    )
    init_repository(tmp_path / "c", tmp_path / "root.pem")
    res = run_cli("bundle", "--catalog", tmp_path / "c", "--bbox", "0,0,1,1", "--out", tmp_path / "b")
    assert res.code == 2 and res.err.strip() == "spotter: error: no tiles to bundle in that area"
    assert not (tmp_path / "b").exists()
    res = run_cli("refresh", "--catalog", tmp_path / "c", "--workers", "0")
    assert res.code == 2 and res.err.strip() == "spotter: error: --workers must be at least 1, got 0"


def test_codebook_sample_is_spread_over_the_region():
    from spotter.imagery.base import Viewpoint

    groups = {
        f"t{k}": [Viewpoint(f"s{k}_{i}", 0, 0, 0, 0, 90, 8, 8, False, f"t{k}") for i in range(5)] for k in range(4)
    }
    picked = sample_viewpoints(groups, 4)
    assert [v.sample_id for v in picked] == ["s0_0", "s1_0", "s2_0", "s3_0"]
    assert len(sample_viewpoints(groups, 100)) == 20


def test_empty_region_fails_before_any_server_starts(tmp_path, run_cli):
    res = run_cli(
        "build", "--region", "helsinki", "--bbox", "24.9001,60.1001,24.9002,60.1002", "--catalog", tmp_path / "c"
    )
    assert (
        res.code == 2
        and res.err.strip().splitlines()[-1] == "spotter: error: Helsinki.osm.pbf: no drive roads in the file"
    )
    assert "Prefect UI" not in res.err and not (tmp_path / "c").exists()


def test_tile_retries_only_transient_errors():
    from prefect.states import Failed

    from spotter.tasks.build import build_tile_task, extract_tile_task, finish_tile_task, retry_transient

    for tile_task in (build_tile_task, extract_tile_task, finish_tile_task):
        assert tile_task.retries == 2 and tile_task.retry_condition_fn is retry_transient
    assert retry_transient(None, None, Failed(data=OSError("connection reset")))
    assert retry_transient(None, None, Failed(data=TimeoutError()))
    assert not retry_transient(None, None, Failed(data=InputError("bad region")))
    assert not retry_transient(None, None, Failed(data=ValueError("broadcast")))


@pytest.mark.slow
def test_osm_region_with_sim_imagery_fails_before_any_server_starts(tmp_path, run_cli):
    osm = Path(__file__).parent / "data" / "small_city.osm"
    res = run_cli("build", "--osm", osm, "--imagery", "sim", "--catalog", tmp_path / "c")
    assert res.code == 2 and "Prefect UI" not in res.err
    assert (
        res.err.strip().splitlines()[-1]
        == "spotter: error: imagery 'sim' needs a simulated city (use --region, not --osm)"
    )


@pytest.mark.slow
def test_refresh_cli_on_a_current_catalog_builds_nothing(built, tmp_path, run_cli):
    root = tmp_path / "cat"
    shutil.copytree(built[0], root)
    before = Catalog.open(root).version
    res = run_cli("refresh", "--catalog", root)
    assert res.code == 0, res.err
    assert json.loads(res.out) == {"stale": {}, "builds": []} and Catalog.open(root).version == before
    (tmp_path / "bad.yaml").write_text("tiles: [1, 2")
    res = run_cli("refresh", "--catalog", root, "--config", tmp_path / "bad.yaml")
    assert res.code == 2 and "is not valid YAML" in res.err and "Prefect UI" not in res.err


@pytest.mark.slow
def test_worker_killed_mid_build_loses_no_tile_and_redoes_none(tmp_path):
    import signal

    import psutil

    from spotter.flows.run import run_build

    killed = []

    def kill_a_worker(progress) -> None:
        if progress.tiles_done == 2 and not killed:
            workers = [p for p in psutil.Process().children(recursive=True) if "spawn_main" in " ".join(p.cmdline())]
            os.kill(workers[0].pid, signal.SIGKILL)
            killed.append(workers[0].pid)

    root = tmp_path / "cat"
    summary = run_build(
        RegionSpec.make("eixample", None, None, "sim"), root, small_config(), workers=2, on_progress=kill_a_worker
    )
    cat = Catalog.open(root)
    assert killed and summary["failed"] == {} and len(summary["built"]) == summary["tiles_planned"]
    assert cat.version == len(cat.records())  # each tile published exactly once: nothing was redone
    assert cat.verify() == []
    # at most the attempt that died between writing its file and returning is left in staging
    assert len(list(cat.staging_dir.glob("*.zarr.zip"))) <= 1
