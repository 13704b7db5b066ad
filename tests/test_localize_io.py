"""Sequence/ground-truth parsing errors, trajectory writers (CSV contract, GeoJSON, TUM), slim-import check."""

from __future__ import annotations

import csv
import json

import cv2
import numpy as np
import pytest

from spotter.errors import InputError
from spotter.localize.engine import FrameResult
from spotter.localize.output import CONTRACT_COLUMNS, write_all
from spotter.localize.sequence import read_ground_truth, read_sequence

CAMERA = {"width": 64, "height": 36, "fx": 32.0, "fy": 32.0, "cx": 32.0, "cy": 18.0}


def make_sequence(folder, rows, header="frame,t,image,gps_lat,gps_lon,gps_sigma,odo_dx,odo_dy", camera=CAMERA):
    (folder / "frames").mkdir(parents=True, exist_ok=True)
    (folder / "camera.json").write_text(json.dumps(camera))
    for i in range(3):
        cv2.imwrite(str(folder / "frames" / f"{i:04d}.png"), np.full((36, 64, 3), 40 * i, np.uint8))
    (folder / "frames.csv").write_text(header + "\n" + "\n".join(rows) + "\n")
    return folder


GOOD = [
    "0,0.0,frames/0000.png,41.39,2.16,5,,",
    "1,0.2,frames/0001.png,,,,0.3,0.0",
    "2,0.4,frames/0002.png,41.39001,2.16,5,0.3,0.1",
]


def test_reads_a_sequence_with_optional_gps_and_odometry(tmp_path):
    seq = read_sequence(make_sequence(tmp_path, GOOD))
    assert seq.intrinsics.width == 64 and seq.intrinsics.fx == 32.0
    assert [f.frame for f in seq.frames] == ["0", "1", "2"]
    assert seq.frames[0].gps.sigma_m == 5.0 and seq.frames[0].odo is None
    assert seq.frames[1].gps is None and seq.frames[1].odo == (0.3, 0.0)
    assert seq.has_gps


def test_sequence_without_gps_columns(tmp_path):
    rows = ["0,0.0,frames/0000.png", "1,0.2,frames/0001.png"]
    seq = read_sequence(make_sequence(tmp_path, rows, header="frame,t,image"))
    assert not seq.has_gps and all(f.odo is None for f in seq.frames)


@pytest.mark.parametrize(
    ("rows", "header", "camera", "message"),
    [
        (GOOD, "frame,image,gps_lat", CAMERA, "frames.csv: missing column(s) t"),
        (["0,abc,frames/0000.png,,,,,"], None, CAMERA, "frames.csv row 2: t must be a number, got 'abc'"),
        (["0,0,frames/0009.png,,,,,"], None, CAMERA, "frames.csv row 2: image not found: frames/0009.png"),
        (["0,0,frames/0000.png,41.3,,5,,"], None, CAMERA, "row 2: gps_lon empty while gps_lat group is partly given"),
        (["0,0,frames/0000.png,95,2,5,,"], None, CAMERA, "row 2: gps_lat/gps_lon out of range (95.0, 2.0)"),
        (["0,0,frames/0000.png,41,2,-1,,"], None, CAMERA, "row 2: gps_sigma must be >= 0, got -1.0"),
        (["0,0,frames/0000.png,,,,,", "0,1,frames/0001.png,,,,,"], None, CAMERA, "row 3: duplicate frame '0'"),
        ([], None, CAMERA, "frames.csv: no frames"),
        (GOOD, None, {**CAMERA, "fx": -1}, "camera.json: fx must be positive, got -1"),
        (GOOD, None, {"width": 64}, "camera.json: missing height, fx, fy, cx, cy"),
    ],
)
def test_sequence_errors_name_the_file_and_row(tmp_path, rows, header, camera, message):
    folder = make_sequence(tmp_path, rows, header or "frame,t,image,gps_lat,gps_lon,gps_sigma,odo_dx,odo_dy", camera)
    with pytest.raises(InputError) as exc:
        read_sequence(folder)
    assert message in str(exc.value)
    assert "\n" not in str(exc.value)


def test_camera_json_not_json(tmp_path):
    make_sequence(tmp_path, GOOD)
    (tmp_path / "camera.json").write_text("{width: 3")
    with pytest.raises(InputError, match=r"camera.json: not valid JSON"):
        read_sequence(tmp_path)


def test_ground_truth(tmp_path):
    p = tmp_path / "gt.csv"
    p.write_text("frame,t,lat,lon,heading_deg\n0,0.0,41.39,2.16,90\n1,0.2,41.39001,2.16,\n")
    gt = read_ground_truth(p)
    assert gt[0].heading_deg == 90.0 and gt[1].heading_deg is None and gt[1].lat == 41.39001
    p.write_text("frame,t,lat\n0,0,1\n")
    with pytest.raises(InputError, match="gt.csv: missing column"):
        read_ground_truth(p)


def _result(frame, t, e, n, status, pnp=None):
    return FrameResult(
        frame,
        t,
        e,
        n,
        45.0 if e is not None else None,
        status,
        50 if pnp else 0,
        2.0 if pnp else None,
        pnp[0] if pnp else None,
        pnp[1] if pnp else None,
        3,
        e,
        n,
        {"features": 40.0, "retrieval": 1.0, "matching": 30.0, "pose": 5.0, "filter": 0.1},
    )


def test_writers_follow_the_contract(tmp_path):
    res = [
        _result("0", 0.0, 431000.0, 4581000.0, "localized", (431000.5, 4581000.5)),
        _result("1", 0.2, None, None, "no_prior"),
        _result("2", 0.4, 431001.0, 4581000.0, "too_few_inliers"),
    ]
    paths = write_all(tmp_path / "out" / "traj.csv", res, 32631)
    with open(paths["csv"]) as fh:
        rows = list(csv.reader(fh))
    assert tuple(rows[0][: len(CONTRACT_COLUMNS)]) == CONTRACT_COLUMNS
    assert rows[0][len(CONTRACT_COLUMNS)] == "candidates" and rows[0][-1] == "ms_total"
    r0 = dict(zip(rows[0], rows[1], strict=True))
    assert r0["status"] == "localized" and r0["epsg"] == "32631" and r0["pnp_easting"] == "431000.500"
    assert float(r0["lat"]) == pytest.approx(41.3779, abs=1e-3) and float(r0["ms_total"]) == pytest.approx(76.1)
    r1 = dict(zip(rows[0], rows[2], strict=True))
    assert r1["lat"] == "" and r1["easting"] == "" and r1["pnp_easting"] == "" and r1["status"] == "no_prior"
    gj = json.loads(paths["geojson"].read_text())
    assert gj["features"][0]["geometry"]["type"] == "LineString"
    assert [f["properties"]["status"] for f in gj["features"][1:]] == ["localized", "too_few_inliers"]
    tum = paths["tum"].read_text().splitlines()
    assert len(tum) == 2
    vals = [float(v) for v in tum[0].split()]
    assert len(vals) == 8 and vals[:3] == [0.0, 431000.0, 4581000.0]
    assert np.linalg.norm(vals[4:]) == pytest.approx(1.0)


def test_localize_cli_rejects_bad_input_in_one_line(tmp_path, run_cli):
    seq = make_sequence(tmp_path / "seq", GOOD)
    out = tmp_path / "t.csv"
    r = run_cli("localize", "--db", tmp_path / "nodb", "--sequence", seq, "--out", out)
    assert r.code == 2 and r.err.strip() == (
        f"spotter: error: database not found: {tmp_path / 'nodb'} (expected a catalog folder or a bundle file)"
    )
    r = run_cli("localize", "--db", tmp_path, "--sequence", seq, "--out", out, "--mode", "fly")
    assert r.code == 2 and "--mode must be one of gps, free, got 'fly'" in r.err
    r = run_cli("localize", "--db", tmp_path, "--sequence", seq, "--out", tmp_path / "t.txt")
    assert r.code == 2 and "--out must be a .csv file" in r.err
    free = ("localize", "--db", tmp_path, "--sequence", seq, "--out", out, "--mode", "free")
    r = run_cli(*free, "--start", "north")
    assert r.code == 2 and "--start expects LAT,LON[,SIGMA_M] or 'none', got 'north'" in r.err
    r = run_cli(*free, "--start", "41.39,2.16,-3")
    assert r.code == 2 and "--start SIGMA_M must be >= 0, got -3" in r.err
    r = run_cli(*free, "--start", "41.39,2.16,far")
    assert r.code == 2 and "--start SIGMA_M must be a number of metres, got 'far'" in r.err
    r = run_cli("localize", "--db", tmp_path, "--sequence", seq, "--out", out, "--start", "41.39,2.16")
    assert r.code == 2 and "--start applies to --mode free" in r.err
    r = run_cli("localize", "--db", tmp_path, "--sequence", tmp_path / "noseq", "--out", out)
    assert r.code == 2 and "sequence folder not found" in r.err
    assert not out.exists()


def test_start_defaults_to_the_first_gps_fix_and_never_the_ground_truth(tmp_path):
    from spotter.localize.start import DEFAULT_SIGMA_M, parse_start, resolve_start

    rows = ["0,0.0,frames/0000.png,,,,,", "1,0.2,frames/0001.png,41.39,2.16,7.5,,", *GOOD[2:]]
    seq = read_sequence(make_sequence(tmp_path / "late", rows))
    (tmp_path / "late" / "gt.csv").write_text("frame,t,lat,lon\n0,0.0,41.5,2.5\n")  # read by nobody
    start = resolve_start(parse_start(None), seq)
    assert (start.kind, start.lat, start.lon, start.sigma_m, start.t) == ("first_gps_fix", 41.39, 2.16, 7.5, 0.2)
    prior = start.prior(32631)
    assert prior.sigma_m == 7.5 and prior.t == 0.2 and prior.growth_m(0.0, 2.5) == pytest.approx(0.5)
    no_gps = read_sequence(make_sequence(tmp_path / "nogps", ["0,0.0,frames/0000.png"], header="frame,t,image"))
    assert resolve_start(parse_start(None), no_gps).kind == "none"
    kidnapped = resolve_start(parse_start(" None "), seq)
    assert kidnapped.kind == "none" and kidnapped.prior(32631) is None
    given = resolve_start(parse_start("41.4,2.17"), seq)
    assert (given.kind, given.lat, given.sigma_m, given.t) == ("given", 41.4, DEFAULT_SIGMA_M, None)
    assert parse_start("41.4,2.17,30").sigma_m == 30.0
    assert given.prior(32631).anchored(1.5).t == 1.5
