"""The catalog on object storage (moto's S3 server on loopback): lock-free publishing by two processes at once,
a publish killed midway, the device reader and the CLI over s3://, and the documented DuckDB query."""

from __future__ import annotations

import json
import multiprocessing
import os
import re
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from spotter.catalog.folder import Catalog
from spotter.tiles.catalogdir import CatalogDirSource
from tests.test_catalog import EPSG, TIDS, make_tile, stage

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture(scope="module")
def s3(tmp_path_factory):
    """A moto S3 server on 127.0.0.1 and the standard AWS variables pointing at it; yields a bucket factory."""
    pytest.importorskip("moto")
    port = _free_port()
    log = open(tmp_path_factory.mktemp("moto") / "moto.log", "wb")  # noqa: SIM115 - closed below
    proc = subprocess.Popen(
        [sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)], stdout=log, stderr=log
    )
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while True:
        try:
            urllib.request.urlopen(f"{url}/moto-api/", timeout=1).close()
            break
        except OSError:
            assert proc.poll() is None and time.monotonic() < deadline, "moto server did not start"
            time.sleep(0.2)
    env = {
        "AWS_ENDPOINT_URL": url,
        "AWS_ACCESS_KEY_ID": "testing",
        "AWS_SECRET_ACCESS_KEY": "testing",
        "AWS_REGION": "us-east-1",
        "SPOTTER_WORK_DIR": str(tmp_path_factory.mktemp("work")),
    }
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    import boto3

    client = boto3.client("s3")
    made = []

    def bucket(name: str) -> str:
        client.create_bucket(Bucket=name)
        made.append(name)
        return f"s3://{name}/cat"

    try:
        yield bucket
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
        proc.terminate()
        proc.wait(20)
        log.close()


def test_publish_read_verify_and_records_over_s3(s3):
    url = s3("pub")
    cat = Catalog.create(url)
    assert cat.is_remote and cat.version == 0 and cat.records() == []
    tiles = [make_tile(t, seed=i) for i, t in enumerate(TIDS)]
    assert cat.publish([stage(cat, t) for t in tiles]) == 1
    assert cat.publish([stage(cat, make_tile(TIDS[1], n_vp=3, seed=9), token="u")]) == 2
    recs = {r.tile_id: r for r in Catalog.open(url).records()}
    assert sorted(recs) == sorted(TIDS) and recs[TIDS[1]].version == 2 and recs[TIDS[1]].n_viewpoints == 3
    assert cat.verify() == [] and len(cat.garbage()) == 1  # the superseded first TIDS[1]
    assert list(cat.staging_dir.iterdir()) == []
    import boto3

    keys = sorted(o["Key"] for o in boto3.client("s3").list_objects_v2(Bucket="pub")["Contents"])
    assert [k for k in keys if not k.startswith(("cat/tiles/", "cat/manifests/"))] == [
        "cat/catalog.json",
        "cat/catalog.parquet",
        "cat/records.json",
    ]
    assert sum(k.startswith("cat/manifests/") for k in keys) == 3  # seq 0 (created), 1, 2
    # the device reader over s3:// (obstore only, no pyarrow): tiles verified against their sha256
    src = CatalogDirSource(url)
    assert src.tile_ids() == sorted(TIDS) and src.version == 2
    assert src.read_tile(TIDS[1]).n_viewpoints == 3 and src.tile_header(TIDS[0])["tile_id"] == TIDS[0]
    from spotter.localize.tilestore import open_source

    assert open_source(url).tile_ids() == sorted(TIDS)  # what `spotter localize --db s3://...` opens


def test_a_missing_bucket_is_one_line_bad_input(s3):
    from spotter.errors import InputError

    with pytest.raises(InputError, match=r"^s3://nobucket/cat: no such bucket"):
        Catalog.create("s3://nobucket/cat")


def test_cli_list_show_and_stac_over_s3(s3, run_cli, tmp_path):
    import shapely

    url = s3("cli")
    cat = Catalog.create(url)
    cat.publish([stage(cat, make_tile(t)) for t in TIDS])
    res = run_cli("catalog", "list", "--catalog", url, "--json")
    assert res.code == 0, res.err
    rows = {t["tile_id"]: t for t in json.loads(res.out)["tiles"]}
    for tid in TIDS:
        want = shapely.from_wkb(cat.record(tid).geometry).bounds
        assert rows[tid]["bbox"] == pytest.approx(want, abs=1e-7)
    w, s, e, n = rows[TIDS[0]]["bbox"]
    assert 2.1 < w < e < 2.2 and 41.4 < s < n < 41.5  # 430 km E, 4590 km N in UTM 31N: Barcelona
    shown = json.loads(run_cli("catalog", "show", TIDS[0], "--catalog", url, "--json").out)
    assert shown["bbox"] == rows[TIDS[0]]["bbox"]
    res = run_cli("catalog", "stac", "--catalog", url, "--out", tmp_path / "stac")
    assert res.code == 0 and json.loads(res.out)["validated"] == 5, res.err
    item = json.loads(next((tmp_path / "stac").rglob(f"{TIDS[0]}.json")).read_text())
    assert item["assets"]["tile"]["href"] == f"{url}/tiles/{TIDS[0]}.{cat.record(TIDS[0]).sha256}.zarr.zip"
    res = run_cli("catalog", "list", "--catalog", "s3://cli/none")
    assert res.code == 2 and res.err.strip().endswith("catalog not found (no catalog.json): s3://cli/none")
    res = run_cli("catalog", "list", "--catalog", "ftp://x/y")
    assert res.code == 2 and "unsupported catalog URL 'ftp://x/y'" in res.err


def _publisher(url: str, worker: int, n: int, after_version: int = 0) -> None:
    cat = Catalog(url)
    deadline = time.monotonic() + 600
    while cat.version < after_version and time.monotonic() < deadline:  # start once the other writer published
        time.sleep(0.2)
    for k in range(n):
        tid = f"{EPSG}_{5000 + worker}_{46000 + k}_100"
        cat.publish([stage(cat, make_tile(tid, seed=k), region=f"w{worker}", token=f"{worker}-{k}")])


def _publish_from_two_processes(url: str, n: int) -> None:
    """Two spawned processes publish `n` tiles each into `url` at the same time; both must exit 0."""
    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_publisher, args=(url, w, n)) for w in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
        assert p.exitcode == 0


def test_two_processes_publishing_into_s3_at_once_lose_no_record(s3):
    url = s3("two")
    Catalog.create(url)
    _publish_from_two_processes(url, 6)
    cat = Catalog.open(url)
    assert len(cat.records()) == 12 and cat.version == 12
    assert sorted(r.version for r in cat.records()) == list(range(1, 13))  # no version taken twice
    assert sorted(t for h in cat.info()["history"] for t in h["tiles"]) == sorted(r.tile_id for r in cat.records())
    assert cat.verify() == [] and cat.garbage() == []
    assert json.loads(cat.store.get("records.json"))["version"] == 12  # the views caught up


def _killed_publisher(url: str, at: str) -> None:
    """Publish one tile and die by SIGKILL at `at`: right before the manifest switch, or right after it."""
    from spotter.tiles.objstore import ObjectStore

    cat = Catalog(url)
    if at == "switch":
        real = ObjectStore.create

        def create(self, key, data):
            if key.startswith("manifests/"):
                os.kill(os.getpid(), 9)
            return real(self, key, data)

        ObjectStore.create = create
    else:
        Catalog._write_views = lambda self: os.kill(os.getpid(), 9)
    cat.publish([stage(cat, make_tile(TIDS[0], n_vp=4, seed=5), token="k")])


@pytest.mark.parametrize("at", ["switch", "views"])
def test_a_publish_killed_midway_leaves_the_previous_version_readable(s3, at):
    url = s3(f"kill-{at}")
    cat = Catalog.create(url)
    cat.publish([stage(cat, make_tile(t)) for t in TIDS])
    before = {r.tile_id: r.sha256 for r in cat.records()}
    proc = multiprocessing.get_context("spawn").Process(target=_killed_publisher, args=(url, at))
    proc.start()
    proc.join(120)
    assert proc.exitcode == -9
    src = CatalogDirSource(url)  # what a device reads: the previous version, every tile verified
    assert src.version == 1 and all(src.read_tile(t).n_viewpoints == 2 for t in TIDS)
    cat = Catalog.open(url)
    assert cat.verify() == []
    if at == "switch":  # the tile object went up, the manifest never switched: version 1 as it was
        assert cat.version == 1 and {r.tile_id: r.sha256 for r in cat.records()} == before
        garbage = cat.garbage()
        assert len(garbage) == 1 and cat.prune_objects() == []  # too young: it could be a publish in flight
        assert cat.prune_objects(older_than_s=0) == garbage and cat.garbage() == []
    else:  # switched, views not rewritten: the manifest is the truth, and the next writer brings the views up
        assert cat.version == 2 and cat.record(TIDS[0]).n_viewpoints == 4
        Catalog.create(url)
        assert CatalogDirSource(url).version == 2 and CatalogDirSource(url).read_tile(TIDS[0]).n_viewpoints == 4


def _doc_query() -> str:
    text = (ROOT / "docs" / "catalog.md").read_text()
    return re.search(r"```sql\n(.*?)```", text, re.S).group(1)


def test_documented_duckdb_query_over_the_catalog(tmp_path):
    duckdb = pytest.importorskip("duckdb")
    cat = Catalog.create(tmp_path / "cat")
    cat.publish([stage(cat, make_tile(t, n_vp=i + 1)) for i, t in enumerate(TIDS)])
    os.chdir(cat.root)  # the documented query reads catalog.parquet from the catalog folder
    try:
        rows = duckdb.sql(_doc_query()).fetchall()
    finally:
        os.chdir(ROOT)
    # tiles whose bbox covering column overlaps the documented area, most viewpoints first
    assert rows == [(TIDS[3], 4), (TIDS[1], 2)]


SMALL = {
    "sampling": {"spacing_m": 300.0, "views_segment": 1, "views_intersection": 1},
    "imagery": {"width": 160, "height": 120},
    "features": {"backend": "sift", "db_max_keypoints": 96},
    "global_desc": {"clusters": 4, "pca_dim": 0, "codebook_samples": 400, "codebook_images": 4},
    "tiles": {"size_m": 300.0},
}  # tests/test_flows.py's small build, sparser: a few tiles of the eixample


@pytest.mark.slow
def test_spotter_build_then_refresh_into_s3_beside_a_second_writer(s3, tmp_path):
    """`spotter build` and `spotter refresh` publish into s3:// (no local folder named `s3:`), the refresh while
    another process publishes into the same catalog: every record of both is there, one version each."""
    url = s3("slow")
    (tmp_path / "small.json").write_text(json.dumps(SMALL))
    env = {**os.environ, "PREFECT_SERVER_ANALYTICS_ENABLED": "false", "TMPDIR": str(tmp_path)}
    env.pop("PREFECT_API_URL", None)
    spotter = str(Path(sys.executable).with_name("spotter"))
    common = ["--catalog", url, "--workers", "1", "--config", str(tmp_path / "small.json")]
    area = ["--region", "eixample"]
    res = subprocess.run([spotter, "build", *area, *common], env=env, cwd=tmp_path, capture_output=True)
    assert res.returncode == 0, res.stderr[-2000:]
    built = sorted(b["tile_id"] for b in json.loads(res.stdout)["built"])
    assert built and not (tmp_path / "s3:").exists()
    cat = Catalog.open(url)
    assert sorted(r.tile_id for r in cat.records()) == built and cat.version == len(built)
    # the second writer publishes while the refresh does (after its first rebuilt tile: the refresh has chosen
    # its stale tiles by then, and the second writer's region is not one a refresh could rebuild)
    other = multiprocessing.get_context("spawn").Process(target=_publisher, args=(url, 7, 4, len(built) + 1))
    refresh = subprocess.Popen(
        [spotter, "refresh", "--max-age", "0", *common[:4]],
        env=env,
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    other.start()
    out, err = refresh.communicate(timeout=600)
    other.join(120)
    assert refresh.returncode == 0 and other.exitcode == 0, err[-2000:]
    rebuilt = sorted(t for b in json.loads(out)["builds"] for t in (x["tile_id"] for x in b["built"]))
    assert rebuilt == built
    cat = Catalog.open(url)
    recs = {r.tile_id: r for r in cat.records()}
    mine = sorted(f"{EPSG}_{5007}_{46000 + k}_100" for k in range(4))
    assert sorted(recs) == sorted(built + mine)  # the refresh's records and the other writer's, none lost
    n = len(built) * 2 + len(mine)
    assert cat.version == n and sorted(h["version"] for h in cat.info()["history"]) == list(range(1, n + 1))
    assert all(recs[t].version > len(built) for t in built) and cat.verify() == []
    assert not (tmp_path / "s3:").exists()


def test_a_file_url_catalog_publishes_and_reads_like_s3(tmp_path, monkeypatch):
    """file:// goes through obstore's local store: the same manifests, switches and device reader as s3://."""
    pytest.importorskip("obstore")
    monkeypatch.setenv("SPOTTER_WORK_DIR", str(tmp_path / "work"))
    url = f"file://{tmp_path / 'cat'}"
    cat = Catalog.create(url)
    assert cat.is_remote and cat.version == 0
    _publish_from_two_processes(url, 3)
    cat = Catalog.open(url)
    assert cat.version == 6 and sorted(r.version for r in cat.records()) == list(range(1, 7))
    assert cat.verify() == []
    assert sorted(p.name for p in (tmp_path / "cat" / "manifests").iterdir())[-1] == "0000000006.json"
    src = CatalogDirSource(url)
    assert src.version == 6 and len(src.tile_ids()) == 6
