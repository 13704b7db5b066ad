"""Device-side readers under attack: bad bundles are refused before anything is written, and fuzzed bundle,
tile and sequence inputs only ever raise InputError (never another exception, never a hang)."""

from __future__ import annotations

import json
import shutil
import signal
import time
import zipfile
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_bundle import TIDS, init_repo, make_tile, publish, rezip, signed_path

from spotter.catalog.bundle import write_bundle
from spotter.catalog.folder import Catalog
from spotter.errors import InputError
from spotter.localize.sequence import read_sequence
from spotter.localize.tilestore import TileStore
from spotter.tiles.bundle import BundleSource, BundleTrust
from spotter.tiles.store import read_tile, read_tile_header, write_tile

FUZZ = settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
CAMERA = {"width": 64, "height": 36, "fx": 32.0, "fy": 32.0, "cx": 32.0, "cy": 18.0}


@contextmanager
def no_hang(seconds: int = 20):
    """Fail (instead of hanging the suite) if the block runs longer than `seconds`."""

    def expire(*_):
        raise TimeoutError(f"reader ran longer than {seconds} s")

    # pytest-timeout's own limit for the whole test runs on the same SIGALRM timer: put it back afterwards
    old = signal.signal(signal.SIGALRM, expire)
    outer, _ = signal.setitimer(signal.ITIMER_REAL, seconds)
    start = time.monotonic()
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
        if outer > 0:  # what was left of the outer limit (at least a moment, so an expired one still fires)
            signal.setitimer(signal.ITIMER_REAL, max(outer - (time.monotonic() - start), 0.001))


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict[str, Path]:
    """A bundle of four tiles from a TUF repository, the repository's root.json, another repository's, the
    signed path of TIDS[2], and one tile file."""
    root = tmp_path_factory.mktemp("bundles")
    cat = Catalog.create(root / "cat")
    np.savez(cat.codebooks_dir / "cbA.npz", centers=np.eye(4, dtype=np.float32))
    publish(cat, TIDS)
    root_json = init_repo(cat, root / "offline")
    write_bundle(cat, cat.records(), root / "b.bundle")
    other_root = init_repo(Catalog.create(root / "other"), root / "other-offline")
    write_tile(make_tile(TIDS[0]), root / "one.zarr.zip")
    return {
        "root": root,
        "bundle": root / "b.bundle",
        "root_json": root_json,
        "other_root": other_root,
        "member2": signed_path(cat, TIDS[2]),
        "member1": signed_path(cat, TIDS[1]),
        "tile": root / "one.zarr.zip",
    }


def _sequence(folder: Path) -> Path:
    (folder / "frames").mkdir(parents=True)
    (folder / "camera.json").write_text(json.dumps(CAMERA))
    cv2.imwrite(str(folder / "frames" / "0.png"), np.zeros((36, 64, 3), np.uint8))
    (folder / "frames.csv").write_text("frame,t,image\n0,0.0,frames/0.png\n")
    return folder


def _files(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*"))


@pytest.mark.parametrize(
    ("name", "tamper", "message"),
    [
        (
            "traversal",
            lambda w, d: rezip(w["bundle"], d, add={"../../evil.txt": b"x"}),
            "unsafe member path '../../evil.txt'",
        ),
        ("absolute", lambda w, d: rezip(w["bundle"], d, add={"/etc/evil": b"x"}), "unsafe member path '/etc/evil'"),
        ("truncated", lambda w, d: d.write_bytes(w["bundle"].read_bytes()[:-200]) and d, "truncated"),
        (
            "tampered",
            lambda w, d: rezip(w["bundle"], d, replace={w["member2"]: b"PK\x05\x06" + b"\x00" * 18}),
            "tampered.bundle refused: length or hash mismatch (tampered): ",
        ),
    ],
)
def test_tampered_bundle_is_refused_by_localize_before_anything_is_written(
    world, tmp_path, run_cli, name, tamper, message
):
    bad = tmp_path / f"{name}.bundle"
    tamper(world, bad)
    seq = _sequence(tmp_path / "seq")
    before = _files(tmp_path)
    out = tmp_path / "out" / "t.csv"
    res = run_cli(
        "localize", "--db", bad, "--root", world["root_json"], "--sequence", seq, "--mode", "free", "--out", out
    )
    assert res.code == 2 and res.err.count("\n") == 1 and message in res.err, res.err
    assert _files(tmp_path) == before  # no trajectory, no folder, nothing extracted beside the bundle
    assert not (tmp_path.parent / "evil.txt").exists() and not Path("/etc/evil").exists()


def test_refused_bundle_never_reaches_the_tile_store(world, tmp_path, monkeypatch):
    """Verification runs in BundleSource's constructor: a tile with a bad hash is never read_tile'd."""
    loads = []
    monkeypatch.setattr("spotter.tiles.store.read_tile", lambda *a, **k: loads.append(a) or None)
    member = world["member1"]
    with zipfile.ZipFile(world["bundle"]) as zf:
        data = bytearray(zf.read(member))
    data[100] ^= 0x01
    bad = rezip(world["bundle"], tmp_path / "bit.bundle", replace={member: bytes(data)})
    with pytest.raises(InputError, match="bit.bundle refused: length or hash mismatch \\(tampered\\)"):
        TileStore(BundleSource(bad, BundleTrust(root=world["root_json"])))
    assert loads == []


def test_rolled_back_and_wrong_root_bundles_are_refused(world, tmp_path):
    trusted = tmp_path / "trusted"
    trusted.mkdir()
    ts = json.loads(zipfile.ZipFile(world["bundle"]).read("tuf/timestamp.json"))
    ts["signed"]["version"] = 5  # the device has seen timestamp v5
    (trusted / "timestamp.json").write_text(json.dumps(ts))
    shutil.copyfile(world["root_json"], trusted / "root.json")
    with pytest.raises(InputError) as err:
        BundleSource(world["bundle"], BundleTrust(trusted_dir=trusted))
    assert str(err.value) == "bundle b.bundle refused: rollback: timestamp v1 is older than the v5 this device has seen"
    with pytest.raises(InputError) as err:
        BundleSource(world["bundle"], BundleTrust(root=world["other_root"]))
    assert str(err.value) == "bundle b.bundle refused: not signed by the trusted keys: timestamp was signed by 0/1 keys"


@FUZZ
@given(st.data())
def test_fuzzed_signed_bundle_never_verifies_with_changed_bytes(world, data):
    """Verified against the trusted root, any byte change is refused (or changes nothing that is read) — never a
    crash."""
    raw = bytearray(world["bundle"].read_bytes())
    pos = data.draw(st.integers(0, len(raw) - 1))
    raw[pos] = (raw[pos] + data.draw(st.integers(1, 255))) % 256
    fuzzed = world["root"] / "fz.bundle"
    fuzzed.write_bytes(bytes(raw))
    with no_hang():
        try:
            src = BundleSource(fuzzed, BundleTrust(root=world["root_json"]))
        except InputError:
            return
        for tid in src.tile_ids():  # a change outside every member (zip padding, timestamps) is harmless
            assert src.read_tile(tid).tile_id == tid
        src.close()


@FUZZ
@given(st.data())
def test_fuzzed_tile_bytes_only_raise_input_error(world, data):
    raw = bytearray(world["tile"].read_bytes())
    for _ in range(data.draw(st.integers(1, 6))):
        pos = data.draw(st.integers(0, len(raw) - 1))
        raw[pos] = data.draw(st.integers(0, 255))
    if data.draw(st.booleans()):
        raw = raw[: data.draw(st.integers(0, len(raw)))]
    with no_hang():
        for reader in (read_tile, read_tile_header):
            try:
                reader(bytes(raw))
            except InputError:
                pass


@FUZZ
@given(data=st.data())
def test_fuzzed_tile_file_only_raises_input_error(world, data, tmp_path):
    raw = bytearray(world["tile"].read_bytes())
    pos = data.draw(st.integers(0, len(raw) - 1))
    raw[pos] = data.draw(st.integers(0, 255))
    path = tmp_path / "fz.zarr.zip"
    path.write_bytes(bytes(raw[: data.draw(st.integers(0, len(raw)))]))
    with no_hang():
        try:
            read_tile(path)
        except InputError:
            pass


CSV_CELLS = st.one_of(
    st.sampled_from(["0", "1", "0.2", "-1", "nan", "inf", "", "frames/0.png", "../x.png", "1e400", "41.4", "x"]),
    st.text(max_size=8),
)


@FUZZ
@given(
    header=st.lists(
        st.sampled_from(["frame", "t", "image", "gps_lat", "gps_lon", "gps_sigma", "odo_dx", "odo_dy", "zz"]),
        max_size=9,
    ),
    rows=st.lists(st.lists(CSV_CELLS, max_size=9), max_size=5),
    junk=st.binary(max_size=40),
    camera=st.one_of(
        st.just(json.dumps(CAMERA)),
        st.dictionaries(
            st.sampled_from(list(CAMERA)), st.one_of(st.integers(-5, 99), st.floats(), st.text(max_size=3))
        ).map(json.dumps),
        st.text(max_size=20),
    ),
)
def test_fuzzed_sequence_only_raises_input_error(tmp_path_factory, header, rows, junk, camera):
    folder = tmp_path_factory.mktemp("seq")
    (folder / "frames").mkdir()
    cv2.imwrite(str(folder / "frames" / "0.png"), np.zeros((36, 64, 3), np.uint8))
    (folder / "camera.json").write_text(camera)
    text = ",".join(header) + "\n" + "\n".join(",".join(r) for r in rows) + "\n"
    (folder / "frames.csv").write_bytes(text.encode("utf-8", "surrogatepass") + junk)
    with no_hang():
        try:
            seq = read_sequence(folder)
        except InputError:
            return
    assert seq.frames and all(b.t > a.t for a, b in zip(seq.frames, seq.frames[1:], strict=False))


def test_localize_loads_only_bundles_its_trusted_root_verifies(world, tmp_path, run_cli):
    seq = _sequence(tmp_path / "seq")
    out = tmp_path / "out.csv"
    base = ("localize", "--sequence", seq, "--mode", "free", "--out", out)
    res = run_cli(*base, "--db", world["bundle"])
    assert res.code == 2 and res.err == (
        "spotter: error: bundle b.bundle: no trusted root: pass --root ROOT_JSON (the catalog's tuf/root.json, "
        "handed to the device out of band)\n"
    )
    res = run_cli(*base, "--db", world["bundle"], "--root", world["other_root"])
    assert res.code == 2 and "not signed by the trusted keys" in res.err and res.err.count("\n") == 1, res.err
    res = run_cli(*base, "--db", world["bundle"], "--root", tmp_path / "missing.json")
    assert res.code == 2 and res.err == f"spotter: error: root metadata not found: {tmp_path / 'missing.json'}\n"
    res = run_cli(*base, "--db", world["root"] / "cat", "--root", world["root_json"])
    assert res.code == 2 and "--root and --trusted verify bundles" in res.err, res.err
    assert not out.exists()
    # the right root verifies: loading goes on past the bundle checks to this fixture's stand-in codebook, and
    # the verified metadata is remembered in --trusted
    trusted = tmp_path / "trusted"
    res = run_cli(*base, "--db", world["bundle"], "--root", world["root_json"], "--trusted", trusted)
    assert "unsupported VLAD codebook format" in res.err and "refused" not in res.err, res.err
    assert sorted(p.name for p in trusted.iterdir()) == ["root.json", "snapshot.json", "timestamp.json"]
