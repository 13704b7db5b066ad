"""Evaluation: APE in UTM against gt.csv by frame, mean/median, R@3/5/10, FPS, the CLI's JSON and plot."""

from __future__ import annotations

import json

import numpy as np
import pytest

from spotter.eval.metrics import score, track_lost
from spotter.eval.trajectory import read_trajectory
from spotter.geo import Projector
from spotter.localize.sequence import read_ground_truth

EPSG = 32631
P = Projector(EPSG)
E0, N0 = 431_000.0, 4_581_000.0
# estimate errors per frame (metres east of the truth); frame 4 has no estimate, frame 5 has no row at all
ERR = {"0": 1.0, "1": 2.0, "2": 4.0, "3": 12.0, "4": None}


def write_files(tmp_path):
    gt_rows, pred_rows = [], []
    header = "frame,t,lat,lon,easting,northing,epsg,heading_deg,status,inliers,sigma_r_m,pnp_easting,pnp_northing"
    for k in range(6):
        e, n = E0 + 10 * k, N0
        lat, lon = (float(v) for v in P.to_latlon(e, n))
        gt_rows.append(f"{k},{0.2 * k},{lat:.10f},{lon:.10f},90")
        f = str(k)
        if f not in ERR:
            continue
        if ERR[f] is None:
            pred_rows.append(f"{k},{0.2 * k},,,,,{EPSG},,no_prior,0,,,,3,,,40,1,30,5,1,100")
        else:
            pe = e + ERR[f]
            plat, plon = (float(v) for v in P.to_latlon(pe, n))
            cells = f"{k},{0.2 * k},{plat},{plon},{pe},{n},{EPSG},90,localized,50,2,{pe},{n}"
            pred_rows.append(cells + ",3,,,40,1,30,5,1,100")
    extra = "candidates,gps_lat,gps_lon,ms_features,ms_retrieval,ms_matching,ms_pose,ms_filter,ms_total"
    (tmp_path / "gt.csv").write_text("frame,t,lat,lon,heading_deg\n" + "\n".join(gt_rows) + "\n")
    (tmp_path / "pred.csv").write_text(f"{header},{extra}\n" + "\n".join(pred_rows) + "\n")
    return tmp_path / "pred.csv", tmp_path / "gt.csv"


def test_scores_by_hand(tmp_path):
    pred, gt = write_files(tmp_path)
    s = score(read_trajectory(pred), read_ground_truth(gt))
    assert s.frames == 6 and s.frames_with_estimate == 4
    assert s.ape_mean == pytest.approx((1 + 2 + 4 + 12) / 4, abs=1e-3)
    assert s.ape_median == pytest.approx(3.0, abs=1e-3)
    assert s.r3 == pytest.approx(2 / 6) and s.r5 == pytest.approx(3 / 6) and s.r10 == pytest.approx(3 / 6)
    assert s.fps == pytest.approx(10.0)  # five rows with 100 ms each


def test_evaluate_cli_json_and_plot(tmp_path, run_cli):
    pred, gt = write_files(tmp_path)
    png = tmp_path / "traj.png"
    r = run_cli("evaluate", "--pred", pred, "--gt", gt, "--plot", png, "--json")
    assert r.code == 0, r.err
    data = json.loads(r.out)
    assert set(data) >= {"ape_mean", "ape_median", "r3", "r5", "r10", "fps", "frames"}
    assert data["frames"] == 6 and data["r3"] == pytest.approx(1 / 3)
    assert png.stat().st_size > 5000 and png.read_bytes()[:4] == b"\x89PNG"
    text = run_cli("evaluate", "--pred", pred, "--gt", gt)
    assert text.code == 0 and "R@5 0.500" in text.out


def test_evaluate_plot_draws_buildings_from_a_map(tmp_path, run_cli):
    import networkx as nx
    from shapely.geometry import box

    from spotter.mapdata import Building, MapData, MapSource

    pred, gt = write_files(tmp_path)
    MapData(EPSG, [Building("b", box(E0, N0 + 5, E0 + 30, N0 + 20), 12.0)], nx.Graph(), MapSource("t", "0")).save(
        tmp_path
    )
    from spotter.eval.footprints import find_footprints

    polys = find_footprints(gt, EPSG)
    assert len(polys) == 1 and polys[0].area == pytest.approx(450.0, rel=1e-3)
    r = run_cli("evaluate", "--pred", pred, "--gt", gt, "--plot", tmp_path / "p.png")
    assert r.code == 0, r.err


def test_footprints_from_the_simulator_city_named_in_gt_json(tmp_path):
    from spotter.eval.footprints import find_footprints
    from spotter.sim.city import SimCity

    city = SimCity.build("eixample", 0)
    (tmp_path / "gt.csv").write_text("frame,t,lat,lon\n")
    (tmp_path / "gt.json").write_text(json.dumps({"city": {"layout": "eixample", "seed": 0, "epsg": city.map.epsg}}))
    polys = find_footprints(tmp_path / "gt.csv", city.map.epsg)
    assert len(polys) == len(city.map.buildings)
    assert find_footprints(tmp_path / "gt.csv", city.map.epsg + 1) is None


def test_evaluate_errors_are_one_line(tmp_path, run_cli):
    pred, gt = write_files(tmp_path)
    r = run_cli("evaluate", "--pred", tmp_path / "nope.csv", "--gt", gt)
    assert r.code == 2 and r.err.strip() == f"spotter: error: {tmp_path / 'nope.csv'}: file not found"
    (tmp_path / "bad.csv").write_text("frame,t\n0,0\n")
    r = run_cli("evaluate", "--pred", tmp_path / "bad.csv", "--gt", gt)
    assert r.code == 2 and "missing column(s) easting, northing, epsg, status" in r.err
    other = tmp_path / "other.csv"
    other.write_text("frame,t,lat,lon\nzz,0,41.3,2.1\n")
    r = run_cli("evaluate", "--pred", pred, "--gt", other)
    assert r.code == 2 and "share no frame ids" in r.err


def test_ape_uses_utm_metres():
    from spotter.eval.metrics import frame_errors
    from spotter.eval.trajectory import PredictedPose
    from spotter.localize.sequence import GroundTruthPose

    lat, lon = (float(v) for v in P.to_latlon(E0, N0))
    p = [PredictedPose("0", 0.0, E0 + 3.0, N0 + 4.0, EPSG, "localized", None, None, None)]
    fe = frame_errors(p, [GroundTruthPose("0", 0.0, lat, lon, None)])
    assert fe.ape[0] == pytest.approx(5.0, abs=1e-6)
    assert np.allclose(fe.gt_xy[0], [E0, N0], atol=1e-6)


@pytest.mark.parametrize(
    ("ape", "lost"),
    [
        ([50.0, 20.0, 9.0] + [11.0] * 14 + [2.0], False),  # 14 frames beyond after the first within: kept
        ([50.0, 9.0] + [11.0] * 15, True),  # 15 in a row beyond after the first within: lost
        ([30.0] * 40, True),  # never within 10 m
        ([9.0] + [np.nan] * 15, True),  # frames without an estimate count as beyond
        ([40.0] * 30 + [10.0] + [12.0] * 14, False),  # a late lock is kept; 10 m is within
    ],
)
def test_track_lost_by_hand(ape, lost):
    assert track_lost(np.array(ape)) is lost
