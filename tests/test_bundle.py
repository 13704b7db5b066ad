"""Bundles: area/delta selection, TUF export and verification, reading members without unpacking, and every
refusal (tampered, rolled back, wrong root, expired, unsigned member) before anything is loaded."""

from __future__ import annotations

import json
import zipfile
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from tuf.api.metadata import Metadata

from spotter.catalog import tuf_repo
from spotter.catalog.bundle import select_around, select_bbox, write_bundle
from spotter.catalog.folder import Catalog, StagedTile
from spotter.catalog.records import record_for_tile
from spotter.errors import InputError
from spotter.fileio import file_lock
from spotter.geo import Projector, TileKey
from spotter.tiles.bundle import BundleSource, BundleTrust
from spotter.tiles.schema import VIEWPOINT_FIELDS, TileData, TileGraph
from spotter.tiles.store import write_tile

EPSG = 32631
TIDS = [f"{EPSG}_{4300 + i}_{45900 + j}_100" for i in range(2) for j in range(2)]


def make_tile(tid: str, seed: int = 0) -> TileData:
    """A small valid tile (2 viewpoints x 4 keypoints) with deterministic contents."""
    rng = np.random.default_rng(seed)
    key = TileKey.parse(tid)
    vps = {n: np.array(["x", "y"]) if k == "U" else np.zeros(2, k) for n, k in VIEWPOINT_FIELDS.items()}
    vps["capture_date"] = np.array(["2024-05-01", "2024-06-01"])
    return TileData(
        tile_id=tid,
        epsg=EPSG,
        origin=key.origin,
        size_m=key.size_m,
        viewpoints=vps,
        global_desc=np.full((2, 4), 0.5, np.float16),
        kp_offsets=np.array([0, 4, 8]),
        kp_xy=rng.uniform(0, 100, (8, 2)).astype(np.float32),
        kp_desc=rng.normal(size=(8, 8)).astype(np.float16),
        kp_xyz=rng.uniform(0, 50, (8, 3)).astype(np.float32),
        kp_conf=np.ones(8, np.float32),
        graph=TileGraph(np.array(["a"]), np.zeros((1, 2)), np.zeros((0, 2), np.int32), np.zeros(0, np.float32)),
        attrs={"config_hash": "cfgA", "codebook_id": "cbA", "built_at": datetime.now(UTC).isoformat()},
    )


def publish(cat: Catalog, tids: list[str], seed: int = 0) -> int:
    staged = []
    for t in tids:
        tile = make_tile(t, seed)
        path = cat.staging_path(t, "t")
        sha = write_tile(tile, path)
        staged.append(StagedTile(path, record_for_tile(tile, sha, path.stat().st_size, "r", "sim")))
    return cat.publish(staged)


@pytest.fixture
def cat(tmp_path) -> Catalog:
    c = Catalog.create(tmp_path / "cat")
    np.savez(c.codebooks_dir / "cbA.npz", centers=np.eye(4, dtype=np.float32))
    c.set_region("r", {"config": {"features": {"backend": "xfeat"}, "global_desc": {"backend": "vlad"}}})
    publish(c, TIDS)
    return c


def init_repo(cat: Catalog, where: Path) -> Path:
    """Make `cat` a TUF repository (root key kept in `where`, outside the catalog); returns its root.json."""
    where.mkdir(parents=True, exist_ok=True)
    return tuf_repo.init_repository(cat.root, where / "root.pem")


def signed_path(cat: Catalog, tile_id: str) -> str:
    """The TUF target path the catalog's newest region role signs the tile under (its member name in a bundle)."""
    tdir = cat.root / "tuf"
    newest = max(tdir.glob("*.region-r.json"), key=lambda p: int(p.name.split(".")[0]))
    targets = Metadata.from_file(str(newest)).signed.targets
    return next(path for path, t in targets.items() if t.custom.get("tile_id") == tile_id)


@pytest.fixture
def root_json(cat, tmp_path) -> Path:
    """The catalog made a TUF repository; the root.json a device is provisioned with."""
    return init_repo(cat, tmp_path / "offline")


def centre_of(tid: str) -> tuple[float, float]:
    e0, n0, e1, n1 = TileKey.parse(tid).bounds
    lat, lon = Projector(EPSG).to_latlon((e0 + e1) / 2, (n0 + n1) / 2)
    return float(lat), float(lon)


def rezip(src: Path, dst: Path, replace: dict[str, bytes] | None = None, add: dict[str, bytes] | None = None):
    """Copy a bundle, replacing or adding members (how an attacker or a bad disk would alter it)."""
    replace, add = replace or {}, add or {}
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for name in zin.namelist():
            zout.writestr(name, replace.get(name, zin.read(name)))
        for name, data in add.items():
            zout.writestr(name, data)
    return dst


def test_selection_by_radius_and_bbox(cat):
    lat, lon = centre_of(TIDS[0])
    assert [r.tile_id for r in select_around(cat.records(), lat, lon, 30)] == [TIDS[0]]
    # neighbours at 50 m edge distance come in, the diagonal one (70.7 m) does not
    assert [r.tile_id for r in select_around(cat.records(), lat, lon, 60)] == TIDS[:3]
    lat1, lon1 = centre_of(TIDS[3])
    box = (lon1 - 1e-4, lat1 - 1e-4, lon1 + 1e-4, lat1 + 1e-4)
    assert [r.tile_id for r in select_bbox(cat.records(), box)] == [TIDS[3]]


def test_radius_bundle_exports_the_tuf_metadata_and_loads_without_unpacking(cat, root_json, tmp_path):
    lat, lon = centre_of(TIDS[0])
    out = tmp_path / "out" / "area.bundle"
    written = write_bundle(cat, select_around(cat.records(), lat, lon, 60), out)
    assert written == {
        "snapshot_version": 1,
        "catalog_version": 1,
        "since_version": None,
        "tiles": TIDS[:3],
        "codebooks": ["cbA"],
    }
    with zipfile.ZipFile(out) as zf:
        infos = {i.filename: i for i in zf.infolist()}
        # the metadata exactly as the repository serves it
        for name in ("1.root.json", "timestamp.json", "1.snapshot.json", "1.targets.json", "1.region-r.json"):
            assert zf.read(f"tuf/{name}") == (cat.root / "tuf" / name).read_bytes()
    assert all(i.compress_type == zipfile.ZIP_STORED for i in infos.values())
    assert sorted(n for n in infos if not n.startswith("tuf/")) == ["codebooks/cbA.npz"] + sorted(
        signed_path(cat, t) for t in TIDS[:3]
    )
    before = sorted(p for p in tmp_path.rglob("*"))
    with BundleSource(out, BundleTrust(root=root_json)) as src:
        assert src.tile_ids() == TIDS[:3] and src.version == 1
        tile = src.read_tile(TIDS[1])
        assert np.array_equal(tile.kp_xyz, make_tile(TIDS[1]).kp_xyz)
        assert src.tile_header(TIDS[2])["tile_id"] == TIDS[2]
        assert np.array_equal(np.load(__import__("io").BytesIO(src.codebook_bytes("cbA")))["centers"], np.eye(4))
        with pytest.raises(InputError, match=f"tile {TIDS[3]} is not in bundle area.bundle"):
            src.read_tile(TIDS[3])
    assert sorted(p for p in tmp_path.rglob("*")) == before  # nothing unpacked to disk


def test_bundles_need_a_tuf_repository_and_a_trusted_root(cat, tmp_path):
    with pytest.raises(InputError) as err:
        write_bundle(cat, cat.records(), tmp_path / "b.bundle")
    assert str(err.value) == f"catalog {cat.root} is not a TUF repository yet: run `spotter keys init` first"
    assert not (tmp_path / "b.bundle").exists()
    init_repo(cat, tmp_path / "offline")
    write_bundle(cat, cat.records(), tmp_path / "b.bundle")
    with pytest.raises(InputError) as err:
        BundleSource(tmp_path / "b.bundle")
    assert str(err.value) == (
        "bundle b.bundle: no trusted root: pass --root ROOT_JSON (the catalog's tuf/root.json, handed to the "
        "device out of band)"
    )
    with pytest.raises(InputError) as err:
        BundleSource(tmp_path / "b.bundle", BundleTrust(root=tmp_path / "none.json"))
    assert str(err.value) == f"root metadata not found: {tmp_path / 'none.json'}"


def test_delta_bundle_holds_only_changed_tiles_and_verifies_the_same_way(cat, root_json, tmp_path):
    v2 = publish(cat, [TIDS[2]], seed=5)
    written = write_bundle(cat, cat.records(), tmp_path / "delta.bundle", since=1)
    assert v2 == 2 and written["since_version"] == 1 and written["tiles"] == [TIDS[2]]
    src = BundleSource(tmp_path / "delta.bundle", BundleTrust(root=root_json))
    assert src.tile_ids() == [TIDS[2]] and src.version == 2
    assert np.array_equal(src.read_tile(TIDS[2]).kp_xy, make_tile(TIDS[2], 5).kp_xy)
    with pytest.raises(InputError, match="no tiles to bundle in that area since version 2"):
        write_bundle(cat, cat.records(), tmp_path / "none.bundle", since=2)


@pytest.fixture
def bundle(cat, root_json, tmp_path) -> Path:
    out = tmp_path / "b.bundle"
    write_bundle(cat, cat.records(), out)
    return out


def refusal(bundle: Path, trust: BundleTrust) -> str:
    with pytest.raises(InputError) as err:
        BundleSource(bundle, trust)
    assert "\n" not in str(err.value)
    return str(err.value)


def test_refuses_path_traversal_before_writing(bundle, root_json, tmp_path):
    trust = BundleTrust(root=root_json)
    bad = rezip(bundle, tmp_path / "bad.bundle", add={"../evil.txt": b"x"})
    assert refusal(bad, trust) == "bundle bad.bundle: unsafe member path '../evil.txt' refused"
    assert not (tmp_path.parent / "evil.txt").exists()
    for name in ("/abs.txt", "tiles/../../x", "c:\\win.txt"):
        assert "unsafe member path" in refusal(rezip(bundle, tmp_path / "bad2.bundle", add={name: b"x"}), trust)


def test_refuses_a_tampered_target(cat, bundle, root_json, tmp_path):
    member = signed_path(cat, TIDS[1])
    with zipfile.ZipFile(bundle) as zf:
        data = bytearray(zf.read(member))
    data[len(data) // 2] ^= 0xFF
    bad = rezip(bundle, tmp_path / "bad.bundle", replace={member: bytes(data)})
    assert refusal(bad, BundleTrust(root=root_json)).startswith(
        "bundle bad.bundle refused: length or hash mismatch (tampered): "
    )


def test_refuses_a_member_the_repository_does_not_sign(bundle, root_json, tmp_path):
    trust = BundleTrust(root=root_json)
    bad = rezip(bundle, tmp_path / "bad.bundle", add={"tiles/x.zarr.zip": b"x"})
    assert refusal(bad, trust) == "bundle bad.bundle refused: not signed by the repository: tiles/x.zarr.zip"
    bad = rezip(bundle, tmp_path / "bad2.bundle", add={"tuf/evil.json": b"{}"})
    assert refusal(bad, trust) == "bundle bad2.bundle refused: not signed by the repository: tuf/evil.json"


def test_refuses_truncated_file(bundle, root_json, tmp_path):
    data = bundle.read_bytes()
    for cut in (len(data) // 2, len(data) - 10):
        bad = tmp_path / "cut.bundle"
        bad.write_bytes(data[:cut])
        assert "truncated" in refusal(bad, BundleTrust(root=root_json))


def _edit_metadata(bundle: Path, dst: Path, name: str, change) -> Path:
    with zipfile.ZipFile(bundle) as zf:
        doc = json.loads(zf.read(name))
    change(doc)
    return rezip(bundle, dst, replace={name: json.dumps(doc).encode()})


def test_refuses_metadata_edited_after_signing_and_a_wrong_root(cat, bundle, root_json, tmp_path):
    trust = BundleTrust(root=root_json)
    bad = _edit_metadata(bundle, tmp_path / "e.bundle", "tuf/timestamp.json", lambda d: d["signed"].update(version=9))
    assert refusal(bad, trust) == (
        "bundle e.bundle refused: not signed by the trusted keys: timestamp was signed by 0/1 keys"
    )
    bad = _edit_metadata(bundle, tmp_path / "s.bundle", "tuf/1.snapshot.json", lambda d: d["signed"].update(x=1))
    assert refusal(bad, trust).startswith("bundle s.bundle refused: length or hash mismatch (tampered): ")
    other = Catalog.create(tmp_path / "other")
    other_root = init_repo(other, tmp_path / "other-offline")
    assert refusal(bundle, BundleTrust(root=other_root)) == (
        "bundle b.bundle refused: not signed by the trusted keys: timestamp was signed by 0/1 keys"
    )


def test_refuses_unknown_schema_version(cat, root_json, tmp_path):
    records = json.loads(cat.records_json_path.read_text())
    records["tiles"][TIDS[0]]["schema_version"] = 7  # a newer writer's tiles, legitimately signed
    cat.records_json_path.write_text(json.dumps(records))
    with file_lock(cat.lock_path):
        tuf_repo.publish_metadata(cat.root)
    write_bundle(cat, cat.records(), tmp_path / "s.bundle")
    assert refusal(tmp_path / "s.bundle", BundleTrust(root=root_json)) == (
        f"bundle s.bundle: tile {TIDS[0]} has unknown schema_version 7 (this reader supports 1, 2, 3, 4)"
    )


def test_refuses_rollback_against_the_versions_the_device_has_seen(cat, bundle, root_json, tmp_path):
    trusted = tmp_path / "device-trust"
    assert BundleSource(bundle, BundleTrust(root_json, trusted)).version == 1
    publish(cat, TIDS[:1], seed=3)
    write_bundle(cat, cat.records(), tmp_path / "v2.bundle")
    assert BundleSource(tmp_path / "v2.bundle", BundleTrust(trusted_dir=trusted)).version == 2  # remembered
    assert refusal(bundle, BundleTrust(root_json, trusted)) == (
        "bundle b.bundle refused: rollback: timestamp v1 is older than the v2 this device has seen"
    )
    assert BundleSource(bundle, BundleTrust(root=root_json)).version == 1  # without a memory of versions


def test_devices_follow_a_key_rotation_and_refuse_the_revoked_key(cat, bundle, root_json, tmp_path):
    trusted = tmp_path / "device-trust"
    BundleSource(bundle, BundleTrust(root_json, trusted))
    assert tuf_repo.rotate_key(cat.root, "timestamp", tmp_path / "offline" / "root.pem") == 2
    write_bundle(cat, cat.records(), tmp_path / "r2.bundle")
    assert BundleSource(tmp_path / "r2.bundle", BundleTrust(trusted_dir=trusted)).version == 2
    assert json.loads((trusted / "root.json").read_text())["signed"]["version"] == 2
    # an old bundle's timestamp is signed by the revoked key (its snapshot version is not older: no rollback)
    old = _edit_metadata(bundle, tmp_path / "old.bundle", "tuf/timestamp.json", lambda d: None)
    assert refusal(old, BundleTrust(trusted_dir=trusted)) == (
        "bundle old.bundle refused: not signed by the trusted keys: timestamp was signed by 0/1 keys"
    )


def test_expired_targets_are_refused_an_expired_timestamp_is_not(cat, root_json, tmp_path):
    with file_lock(cat.lock_path):  # signed long ago: targets (a year) and timestamp (a day) expired since
        tuf_repo.publish_metadata(cat.root, now=datetime.now(UTC) - timedelta(days=400), force=True)
    write_bundle(cat, cat.records(), tmp_path / "x.bundle")
    assert refusal(tmp_path / "x.bundle", BundleTrust(root=root_json)).startswith(
        "bundle x.bundle refused: expired metadata: targets v2 expired "
    )
    with file_lock(cat.lock_path):  # only the timestamp expired: an offline bundle has no freshness to check
        tuf_repo.publish_metadata(cat.root, now=datetime.now(UTC) - timedelta(days=2), force=True)
    write_bundle(cat, cat.records(), tmp_path / "t.bundle")
    assert BundleSource(tmp_path / "t.bundle", BundleTrust(root=root_json)).tile_ids() == sorted(TIDS)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.data())
def test_fuzzed_bundle_is_refused_or_verified(bundle, root_json, data):
    raw = bytearray(bundle.read_bytes())
    for _ in range(data.draw(st.integers(1, 4))):
        pos = data.draw(st.integers(0, len(raw) - 1))
        raw[pos] = data.draw(st.integers(0, 255))
    fuzzed = bundle.with_name("fuzz.bundle")
    fuzzed.write_bytes(bytes(raw))
    try:
        src = BundleSource(fuzzed, BundleTrust(root=root_json))
    except InputError:
        return
    for tid in src.tile_ids():  # whatever passed verification loads
        assert src.read_tile(tid).tile_id == tid
