"""Catalog folder: GeoParquet records, atomic publish (also from two processes at once), stale queries, STAC."""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
from datetime import UTC, datetime, timedelta

import numpy as np
import pyarrow.parquet as pq
import pytest
import shapely

from spotter.catalog.folder import Catalog, StagedTile
from spotter.catalog.geometry import tile_polygon
from spotter.catalog.records import record_for_tile
from spotter.catalog.stale import RegionExpectation, StaleTile, find_stale, stale_by_region
from spotter.errors import InputError
from spotter.fileio import sha256_file
from spotter.geo import Projector, TileKey
from spotter.tiles.catalogdir import CatalogDirSource
from spotter.tiles.layout import tile_object_relpath
from spotter.tiles.schema import VIEWPOINT_FIELDS, TileData, TileGraph
from spotter.tiles.store import write_tile

EPSG = 32631


def make_tile(tid: str, n_vp: int = 2, kp_per_vp: int = 5, date: str = "2024-05-01", seed: int = 0) -> TileData:
    """A small valid tile with deterministic contents."""
    rng = np.random.default_rng(seed)
    key = TileKey.parse(tid)
    e0, n0 = key.origin
    vps = {}
    for name, kind in VIEWPOINT_FIELDS.items():
        vps[name] = np.array([f"{name}{i}" for i in range(n_vp)]) if kind == "U" else np.zeros(n_vp, kind)
    vps["easting"] = e0 + 10.0 + np.arange(n_vp)
    vps["northing"] = n0 + 10.0 + np.arange(n_vp)
    vps["capture_date"] = np.array([date] * n_vp)
    n = n_vp * kp_per_vp
    g = rng.normal(size=(n_vp, 8)).astype(np.float32)
    return TileData(
        tile_id=tid,
        epsg=key.epsg,
        origin=(e0, n0),
        size_m=key.size_m,
        viewpoints=vps,
        global_desc=(g / np.linalg.norm(g, axis=1, keepdims=True)).astype(np.float16),
        kp_offsets=np.arange(0, n + 1, kp_per_vp, dtype=np.int64),
        kp_xy=rng.uniform(0, 320, (n, 2)).astype(np.float32),
        kp_desc=rng.normal(size=(n, 16)).astype(np.float16),
        kp_xyz=rng.uniform(0, 50, (n, 3)).astype(np.float32),
        kp_conf=np.ones(n, np.float32),
        graph=TileGraph(np.array(["a", "b"]), np.array([[e0, n0], [e0 + 5, n0]]), np.array([[0, 1]]), np.ones(1)),
        attrs={"config_hash": "cfgA", "codebook_id": "cbA", "built_at": datetime.now(UTC).isoformat()},
    )


def stage(cat: Catalog, tile: TileData, region: str = "r", token: str = "t", **kw) -> StagedTile:
    path = cat.staging_path(tile.tile_id, token)
    sha = write_tile(tile, path)
    return StagedTile(path, record_for_tile(tile, sha, path.stat().st_size, region, "sim", **kw))


TIDS = [f"{EPSG}_{4300 + i}_{45900 + j}_100" for i in range(2) for j in range(2)]


def test_publish_writes_geoparquet_that_matches_the_files(tmp_path):
    cat = Catalog.create(tmp_path / "cat")
    v = cat.publish([stage(cat, make_tile(t, n_vp=i + 1), n_failures=i) for i, t in enumerate(TIDS)])
    assert v == 1 and cat.version == 1
    recs = {r.tile_id: r for r in cat.records()}
    assert sorted(recs) == sorted(TIDS)
    for i, t in enumerate(TIDS):
        r = recs[t]
        path = cat.tile_path(t)
        assert r.sha256 == sha256_file(path) and r.bytes == path.stat().st_size
        assert (r.n_viewpoints, r.n_keypoints, r.n_failures) == (i + 1, (i + 1) * 5, i)
        assert (r.capture_date_min, r.capture_date_max, r.version) == ("2024-05-01", "2024-05-01", 1)
    assert list((tmp_path / "cat" / "staging").iterdir()) == []
    assert cat.verify() == []
    # GeoParquet metadata: WKB polygons in lon/lat, readable by geopandas as a layer
    meta = json.loads(pq.read_schema(cat.parquet_path).metadata[b"geo"])
    assert meta["primary_column"] == "geometry" and meta["columns"]["geometry"]["encoding"] == "WKB"
    # GeoParquet 1.1 bbox covering: a struct column of each polygon's bounds, declared in the metadata
    assert meta["version"] == "1.1.0" and meta["columns"]["geometry"]["covering"] == {
        "bbox": {k: ["bbox", k] for k in ("xmin", "ymin", "xmax", "ymax")}
    }
    boxes = {row["tile_id"]: row["bbox"] for row in pq.read_table(cat.parquet_path).to_pylist()}
    for t in TIDS:
        assert tuple(boxes[t].values()) == shapely.from_wkb(recs[t].geometry).bounds
    import geopandas

    gdf = geopandas.read_parquet(cat.parquet_path)
    assert gdf.crs.to_string() == "OGC:CRS84" and len(gdf) == 4
    lat, lon = Projector(EPSG).to_latlon(4300 * 100 + 50, 45900 * 100 + 50)
    hit = gdf[gdf.contains(shapely.Point(float(lon), float(lat)))]
    assert list(hit.tile_id) == [TIDS[0]]


def test_tile_polygon_projects_the_utm_square():
    poly = tile_polygon(TIDS[0])
    e, n = Projector(EPSG).to_utm(np.array(poly.exterior.coords)[:, 1], np.array(poly.exterior.coords)[:, 0])
    assert np.allclose([e.min(), n.min(), e.max(), n.max()], [430000, 4590000, 430100, 4590100], atol=1e-3)


def test_republish_bumps_version_and_keeps_other_records(tmp_path):
    cat = Catalog.create(tmp_path / "cat")
    cat.publish([stage(cat, make_tile(t)) for t in TIDS])
    v2 = cat.publish([stage(cat, make_tile(TIDS[1], n_vp=3, seed=9))])
    recs = {r.tile_id: r for r in cat.records()}
    assert v2 == 2 and len(recs) == 4
    assert recs[TIDS[1]].version == 2 and recs[TIDS[1]].n_viewpoints == 3
    assert {recs[t].version for t in TIDS if t != TIDS[1]} == {1}
    assert [r.tile_id for r in cat.records_since(1)] == [TIDS[1]]
    assert [h["tiles"] for h in cat.info()["history"]] == [sorted(TIDS), [TIDS[1]]]
    assert cat.verify() == []


def test_publish_refuses_a_staged_file_that_does_not_match(tmp_path):
    cat = Catalog.create(tmp_path / "cat")
    item = stage(cat, make_tile(TIDS[0]))
    item.path.write_bytes(item.path.read_bytes()[:-3])
    with pytest.raises(InputError, match=f"staged tile {TIDS[0]} does not match its checksum"):
        cat.publish([item])
    assert cat.records() == [] and cat.version == 0


def test_verify_reports_tampered_and_stray_tiles(tmp_path):
    cat = Catalog.create(tmp_path / "cat")
    cat.publish([stage(cat, make_tile(t)) for t in TIDS[:2]])
    cat.tile_path(TIDS[0]).write_bytes(b"junk")
    stray = tmp_path / "stray.zarr.zip"
    sha = write_tile(make_tile(TIDS[3]), stray)
    stray.rename(cat.root / tile_object_relpath(TIDS[3], sha))
    assert cat.verify() == [f"{TIDS[0]}: checksum mismatch", f"{TIDS[3]}.{sha}.zarr.zip: not in the catalog"]


def test_open_missing_catalog_is_input_error(tmp_path):
    with pytest.raises(InputError, match="catalog folder not found"):
        Catalog.open(tmp_path / "nope")
    with pytest.raises(InputError, match="not a tile id"):
        Catalog.create(tmp_path / "c").tile_path("../../etc/passwd")


def _publisher(root: str, worker: int, n: int) -> None:
    cat = Catalog(root)
    for k in range(n):
        tid = f"{EPSG}_{5000 + worker}_{46000 + k}_100"
        cat.publish([stage(cat, make_tile(tid, seed=k), region=f"w{worker}", token=f"{worker}-{k}")])


def test_two_processes_publishing_at_once_lose_no_record(tmp_path):
    root = tmp_path / "cat"
    Catalog.create(root)
    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_publisher, args=(str(root), w, 6)) for w in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
        assert p.exitcode == 0
    cat = Catalog(root)
    assert len(cat.records()) == 12 and cat.version == 12
    assert sorted(r.version for r in cat.records()) == list(range(1, 13))
    assert cat.verify() == []


def test_stale_reasons(tmp_path):
    cat = Catalog.create(tmp_path / "cat")
    old = make_tile(TIDS[0])
    old.attrs["built_at"] = (datetime.now(UTC) - timedelta(days=40)).isoformat()
    other_cfg = make_tile(TIDS[1])
    other_cfg.attrs["config_hash"] = "cfgB"
    cat.publish(
        [stage(cat, old), stage(cat, other_cfg), stage(cat, make_tile(TIDS[2])), stage(cat, make_tile(TIDS[3]))]
    )
    recs = cat.records()
    want = {"r": RegionExpectation("cfgA", "cbA", "")}
    got = {s.tile_id: s.reasons for s in find_stale(recs, want, datetime.now(UTC), max_age_days=30)}
    assert got == {TIDS[0]: ["older than 30 days (40 days)"], TIDS[1]: ["config cfgB != cfgA"]}
    got = find_stale(recs, {"r": RegionExpectation("cfgA", "cbZ", "f00")}, datetime.now(UTC))
    assert len(got) == 4 and got[2].reasons == ["codebook cbA != cbZ", "OSM source changed"]
    newer = {TIDS[2]: "2025-01-01", TIDS[3]: "2024-05-01"}
    got = find_stale(recs, {}, datetime.now(UTC), newer_imagery=newer)
    assert [(s.tile_id, s.reasons) for s in got] == [(TIDS[2], ["newer imagery (2025-01-01 > 2024-05-01)"])]


def test_catalog_dir_source_reads_verified_tiles(tmp_path):
    cat = Catalog.create(tmp_path / "cat")
    tiles = [make_tile(t, seed=i) for i, t in enumerate(TIDS)]
    cat.publish([stage(cat, t) for t in tiles])
    (cat.codebooks_dir / "cbA.npz").write_bytes(b"npz-bytes")
    src = CatalogDirSource(cat.root)
    assert src.tile_ids() == sorted(TIDS) and src.version == 1
    got = src.read_tile(TIDS[2])
    assert np.array_equal(got.kp_xyz, tiles[2].kp_xyz) and got.attrs["codebook_id"] == "cbA"
    assert src.tile_header(TIDS[2])["counts"] == {"viewpoints": 2, "keypoints": 10}
    assert src.codebook_bytes("cbA") == b"npz-bytes"
    cat.tile_path(TIDS[1]).write_bytes(cat.tile_path(TIDS[0]).read_bytes())
    with pytest.raises(InputError, match=f"tile {TIDS[1]}: checksum mismatch with the catalog"):
        src.read_tile(TIDS[1])
    with pytest.raises(InputError, match="not a codebook id"):
        src.codebook_bytes("../x")
    with pytest.raises(InputError, match="catalog folder not found"):
        CatalogDirSource(tmp_path / "none")


def test_stac_export_validates_offline_with_file_and_projection_fields(tmp_path, run_cli):
    from spotter.catalog.stac import validate_stac

    cat = Catalog.create(tmp_path / "cat")
    cat.publish([stage(cat, make_tile(t)) for t in TIDS])
    res = run_cli("catalog", "stac", "--catalog", cat.root, "--out", tmp_path / "stac")
    assert res.code == 0, res.err
    root = tmp_path / "stac" / "catalog.json"
    assert validate_stac(root) == 5  # the catalog and its four items, against installed schemas only
    data = json.loads(root.read_text())
    items = sorted(link["href"] for link in data["links"] if link["rel"] == "item")
    assert data["type"] == "Catalog" and len(items) == 4
    item_path = root.parent / items[0]
    item = json.loads(item_path.read_text())
    rec = cat.record(TIDS[0])
    asset = item["assets"]["tile"]
    assert item["id"] == TIDS[0] and asset["file:checksum"] == "1220" + rec.sha256
    assert asset["file:size"] == rec.bytes and item["properties"]["proj:epsg"] == EPSG
    assert item["bbox"] == pytest.approx(list(shapely.from_wkb(rec.geometry).bounds))
    assert item["properties"]["proj:bbox"] == [430000.0, 4590000.0, 430100.0, 4590100.0]
    assert (item_path.parent / asset["href"]).resolve() == cat.tile_path(TIDS[0]).resolve()
    asset["file:size"] = "big"  # the file extension's schema wants an integer
    item_path.write_text(json.dumps(item))
    import pystac

    with pytest.raises(pystac.STACValidationError):
        validate_stac(root)


def test_catalog_cli_list_show_json(tmp_path, run_cli):
    cat = Catalog.create(tmp_path / "cat")
    cat.publish([stage(cat, make_tile(t, n_vp=2)) for t in TIDS])
    res = run_cli("catalog", "list", "--catalog", cat.root, "--json")
    data = json.loads(res.out)
    assert res.code == 0 and data["version"] == 1
    assert [t["tile_id"] for t in data["tiles"]] == sorted(TIDS) and data["tiles"][0]["n_viewpoints"] == 2
    res = run_cli("catalog", "show", TIDS[1], "--catalog", cat.root, "--json")
    shown = json.loads(res.out)
    assert shown["sha256"] == cat.record(TIDS[1]).sha256 and shown["geometry"].startswith("POLYGON ((")
    res = run_cli("catalog", "show", "32631_1_1_100", "--catalog", cat.root)
    assert res.code == 2 and "tile 32631_1_1_100 is not in the catalog" in res.err
    res = run_cli("catalog", "list", "--catalog", tmp_path / "missing")
    assert res.code == 2 and res.err.strip().endswith(
        f"catalog folder not found (no catalog.json): {tmp_path / 'missing'}"
    )


def test_clean_staging_removes_only_old_leftovers(tmp_path):
    import os
    import time

    cat = Catalog.create(tmp_path / "cat")
    old = [cat.staging_path(TIDS[0], "a"), cat.staging_dir / f".{TIDS[0]}.zarr.zip.x1.tmp"]
    fresh = cat.staging_path(TIDS[1], "b")
    for p in (*old, fresh):
        p.write_bytes(b"x")
    for p in old:
        os.utime(p, (time.time() - 7200, time.time() - 7200))
    assert cat.clean_staging(older_than_s=3600) == 2
    assert [p.name for p in cat.staging_dir.iterdir()] == [fresh.name]


def test_a_format_1_folder_is_migrated_to_manifests_on_open(tmp_path):
    """A folder written before manifests (tiles/<id>.zarr.zip replaced in place, records in catalog.parquet)."""
    from spotter.catalog.geoparquet import write_records

    root = tmp_path / "old"
    (root / "tiles").mkdir(parents=True)
    records = []
    for i, tid in enumerate(TIDS[:2]):
        path = root / "tiles" / f"{tid}.zarr.zip"
        sha = write_tile(make_tile(tid, seed=i), path)
        records.append(
            dataclasses.replace(record_for_tile(make_tile(tid), sha, path.stat().st_size, "r", "sim"), version=i + 1)
        )
    write_records(records, root / "catalog.parquet")
    history = [
        {"version": i + 1, "published_at": "2024-01-01T00:00:00+00:00", "tiles": [r.tile_id]}
        for i, r in enumerate(records)
    ]
    (root / "catalog.json").write_text(json.dumps({"format": 1, "version": 2, "regions": {}, "history": history}))
    cat = Catalog.open(root)
    assert cat.version == 2 and [(r.tile_id, r.sha256, r.version) for r in cat.records()] == [
        (r.tile_id, r.sha256, r.version) for r in records
    ]
    assert cat.verify() == [] and cat.info()["history"] == history and cat.info()["format"] == 2
    assert cat.tile_path(TIDS[0]).name == f"{TIDS[0]}.{records[0].sha256}.zarr.zip"
    assert CatalogDirSource(root).read_tile(TIDS[1]).n_viewpoints == 2
    assert cat.publish([stage(cat, make_tile(TIDS[2]))]) == 3


def test_stale_tiles_group_by_region_and_an_unknown_region_is_refused():
    stale = [StaleTile("t2", "a", ["old"]), StaleTile("t1", "a", ["old"]), StaleTile("t3", "b", ["old"])]
    assert stale_by_region(stale, {"a": {}, "b": {}}) == {"a": ["t1", "t2"], "b": ["t3"]}
    with pytest.raises(InputError, match=r"^tile t3 is stale but its region 'b' has no entry in the catalog"):
        stale_by_region(stale, {"a": {}})
