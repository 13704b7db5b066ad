"""`spotter bench`: the smoke suite end to end through the CLI, resumability, and the baselines' arithmetic."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from spotter.bench.baselines import gps_only, odometry_only, umeyama_sim2
from spotter.bench.gps_noise import recorded_noise, sequence_head, with_gps_sigma, with_recorded_gps_noise
from spotter.bench.methods import suite_methods
from spotter.bench.runner import chosen_methods, run_settings
from spotter.bench.stamps import read_stamp, settings_key, write_stamp
from spotter.bench.suites import SUITES, get_suite
from spotter.config import SpotterConfig
from spotter.errors import InputError
from spotter.geo import Projector
from spotter.localize.engine import STAGES
from spotter.localize.sequence import read_ground_truth, read_sequence

SCORE_KEYS = {
    "ape_mean",
    "ape_median",
    "r3",
    "r5",
    "r10",
    "fps",
    "ms_per_frame",
    "ms_per_stage",
    "reference_ms",
    "frames",
    "with_estimate",
}
DB_KEYS = {
    "viewpoints",
    "tiles",
    "bytes",
    "bytes_per_viewpoint",
    "build_seconds",
    "viewpoints_per_second",
    "landmark_error_m",
    "filtered_share",
}
EPSG = 32635  # Helsinki's UTM zone
ORIGIN = (385_000.0, 6_672_000.0)


def _write_sequence(folder: Path, xy: np.ndarray, gps_every: int = 5, odo: np.ndarray | None = None) -> None:
    """A minimal sequence folder on a known track: frames.csv (GPS every `gps_every` frames), gt.csv, camera.json."""
    proj = Projector(EPSG)
    (folder / "frames").mkdir(parents=True)
    cv2.imwrite(str(folder / "frames" / "grey.jpg"), np.full((48, 64, 3), 128, np.uint8))
    (folder / "camera.json").write_text(json.dumps({"width": 64, "height": 48, "fx": 50, "fy": 50, "cx": 32, "cy": 24}))
    lat, lon = proj.to_latlon(xy[:, 0], xy[:, 1])
    with open(folder / "frames.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["frame", "t", "image", "gps_lat", "gps_lon", "gps_sigma", "odo_dx", "odo_dy"])
        for k in range(len(xy)):
            fix = [f"{lat[k]:.9f}", f"{lon[k]:.9f}", "4.00"] if k % gps_every == 0 else ["", "", ""]
            step = ["", ""] if odo is None or k == 0 else [f"{odo[k, 0]:.6f}", f"{odo[k, 1]:.6f}"]
            w.writerow([k, f"{0.2 * k:.3f}", "frames/grey.jpg", *fix, *step])
    with open(folder / "gt.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["frame", "t", "lat", "lon", "heading_deg"])
        for k in range(len(xy)):
            w.writerow([k, f"{0.2 * k:.3f}", f"{lat[k]:.9f}", f"{lon[k]:.9f}", "90.0"])


def _track(n: int = 50) -> np.ndarray:
    """A walk east at 1.4 m/s (5 FPS) that turns north halfway."""
    steps = np.tile([[0.28, 0.0]], (n, 1))
    steps[n // 2 :] = [0.0, 0.28]
    steps[0] = 0.0
    return np.asarray(ORIGIN) + np.cumsum(steps, axis=0)


def test_suites_are_named_dicts_with_the_paper_layouts_and_sigmas():
    assert set(SUITES) == {"smoke", "quick", "paper"}
    paper = get_suite("paper")
    assert {c["layout"] for c in paper["cities"].values()} == {"helsinki", "eixample", "oldtown"}
    assert sum(s["count"] for s in paper["sequences"].values()) >= 6
    assert min(s["seconds"] for s in paper["sequences"].values()) >= 120
    assert paper["sigmas"] == [0.0, 5.0, 10.0, 20.0, 30.0]
    sig = sorted(s["gps"]["sigma"] for s in paper["sequences"].values())
    assert sig[0] < sig[-1]  # GPS quality differs per layout
    with pytest.raises(InputError, match="unknown suite 'huge' \\(choose from smoke, quick, paper\\)"):
        get_suite("huge")
    assert paper["worlds"] == ["typical", "none", "poor"]
    assert get_suite("paper", "none")["worlds"] == ["none"]
    assert get_suite("paper", "typical, none")["worlds"] == ["typical", "none"]  # the first is the main world
    with pytest.raises(InputError, match="^unknown world 'ideal' \\(choose from none, typical, poor\\)$"):
        get_suite("paper", "typical,ideal")
    with pytest.raises(InputError, match="^a world is named twice in 'none,none'$"):
        get_suite("paper", "none,none")


def test_a_suite_narrows_to_the_named_backends_and_its_profiles_with_it():
    assert get_suite("paper", backend="xfeat")["backends"] == ["xfeat"]
    assert get_suite("paper", backend="sift, xfeat")["backends"] == ["sift", "xfeat"]  # the first is Spotter's
    assert get_suite("paper", backend="sift,xfeat")["profiles"]["paper"]["backends"] == ["xfeat"]
    with pytest.raises(InputError, match="^suite 'paper' has no backend 'aliked' \\(choose from xfeat, sift\\)$"):
        get_suite("paper", backend="xfeat,aliked")
    with pytest.raises(InputError, match="^a backend is named twice in 'xfeat,xfeat'$"):
        get_suite("paper", backend="xfeat,xfeat")
    with pytest.raises(InputError, match="^suite 'paper': profile 'paper' runs none of the backends sift$"):
        get_suite("paper", backend="sift")


def test_stamps_reuse_only_matching_keys(tmp_path):
    out = tmp_path / "thing"
    out.mkdir()
    key = settings_key({"a": 1, "b": [2, 3]})
    assert key == settings_key({"b": [2, 3], "a": 1})  # key order does not matter
    assert read_stamp(out, key) is None
    write_stamp(out, key, build_seconds=12.5)
    assert read_stamp(out, key)["build_seconds"] == 12.5
    assert read_stamp(out, settings_key({"a": 2})) is None


def test_gps_only_holds_the_last_fix(tmp_path):
    xy = _track(12)
    _write_sequence(tmp_path / "s", xy, gps_every=5)
    res = gps_only(read_sequence(tmp_path / "s"), EPSG)
    assert [r.status for r in res[:6]] == ["gps_fix", "gps_held", "gps_held", "gps_held", "gps_held", "gps_fix"]
    for k, r in enumerate(res):
        held = xy[(k // 5) * 5]
        assert math.hypot(r.easting - held[0], r.northing - held[1]) < 0.01


def test_umeyama_recovers_a_known_similarity():
    rng = np.random.default_rng(0)
    src = rng.normal(0, 20, (30, 2))
    a = math.radians(37.0)
    R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    dst = 1.2 * src @ R.T + [100.0, -50.0]
    s, R_est, t = umeyama_sim2(src, dst)
    assert s == pytest.approx(1.2, abs=1e-9)
    np.testing.assert_allclose(R_est, R, atol=1e-9)
    np.testing.assert_allclose(t, [100.0, -50.0], atol=1e-7)


def test_odometry_only_is_aligned_to_ground_truth(tmp_path):
    xy = _track(40)
    a = math.radians(30.0)  # the odometry frame is rotated against east-north
    R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    odo = np.diff(xy, axis=0, prepend=xy[:1]) @ R.T
    _write_sequence(tmp_path / "s", xy, odo=odo)
    seq = read_sequence(tmp_path / "s")
    from spotter.localize.sequence import read_ground_truth

    res = odometry_only(seq, read_ground_truth(tmp_path / "s" / "gt.csv"), EPSG)
    err = [math.hypot(r.easting - p[0], r.northing - p[1]) for r, p in zip(res, xy, strict=True)]
    assert max(err) < 0.01  # drift-free odometry in a rotated frame aligns exactly


def test_gps_sigma_variant_has_white_noise_of_that_sigma(tmp_path):
    xy = _track(400)
    _write_sequence(tmp_path / "src", xy, gps_every=1)
    dst = with_gps_sigma(tmp_path / "src", tmp_path / "dst", 10.0, seed=7, rate_hz=5.0)
    assert (dst / "frames").is_symlink() and (dst / "gt.csv").is_file()
    seq = read_sequence(dst)
    proj = Projector(EPSG)
    fixes = np.array([proj.to_utm(f.gps.lat, f.gps.lon) for f in seq.frames])
    err = fixes - xy
    assert abs(err.mean()) < 1.5  # zero-mean (no bias)
    assert np.std(err) == pytest.approx(10.0, rel=0.1)
    assert {f.gps.sigma_m for f in seq.frames} == {10.0}
    again = with_gps_sigma(tmp_path / "src", tmp_path / "dst2", 10.0, seed=7, rate_hz=5.0)
    assert (again / "frames.csv").read_text() == (dst / "frames.csv").read_text()  # deterministic
    zero = read_sequence(with_gps_sigma(tmp_path / "src", tmp_path / "dst0", 0.0, seed=7, rate_hz=1.0))
    has = [f.gps is not None for f in zero.frames]
    assert sum(has) == 80  # 1 Hz on a 5 FPS sequence of 80 s
    f0 = zero.frames[0].gps
    e, n = proj.to_utm(f0.lat, f0.lon)
    assert math.hypot(e - xy[0, 0], n - xy[0, 1]) < 0.01


def _fixes(folder: Path) -> tuple[np.ndarray, list[str]]:
    """UTM fixes of a sequence's frames that have one, and every frame's gps_sigma cell ('' without a fix)."""
    seq = read_sequence(folder)
    proj = Projector(EPSG)
    xy = np.array([proj.to_utm(f.gps.lat, f.gps.lon) for f in seq.frames if f.gps is not None])
    with open(folder / "frames.csv", newline="") as fh:
        return xy, [r["gps_sigma"] for r in csv.DictReader(fh)]


def test_recorded_gps_noise_is_seeded_gaussian_noise_on_the_sequences_own_fixes(tmp_path):
    """The paper's ablation: N(0, σ²) per axis added to each recorded fix (σ = 0: the recorded GPS), the reported σ
    the root sum of squares of the recorded one and σ; statistics computed by hand from the written file."""
    xy = _track(2000)
    recorded = xy + np.random.default_rng(1).normal(0, 4.0, xy.shape)  # a recorded GPS track, off the truth
    _write_sequence(tmp_path / "src", recorded, gps_every=2)  # 1000 fixes, reported sigma 4.00, every other frame
    src_xy, src_sigma = _fixes(tmp_path / "src")
    assert len(src_xy) == 1000 and src_sigma.count("") == 1000

    dst = with_recorded_gps_noise(tmp_path / "src", tmp_path / "n10", 10.0, seed=11)
    assert (dst / "frames").is_symlink() and (dst / "gt.csv").read_text() == (tmp_path / "src" / "gt.csv").read_text()
    out_xy, out_sigma = _fixes(dst)
    d = out_xy - src_xy  # the noise added, in metres
    n = len(d)
    mean, std = d.sum(axis=0) / n, np.sqrt(((d - d.sum(axis=0) / n) ** 2).sum(axis=0) / (n - 1))
    assert np.all(np.abs(mean) < 3 * 10.0 / math.sqrt(n))  # zero mean: within 3 standard errors (0.95 m)
    assert np.all(np.abs(std / 10.0 - 1.0) < 3 / math.sqrt(2 * n))  # σ per axis within 3 standard errors (6.7 %)
    r_axes = float(((d[:, 0] - mean[0]) * (d[:, 1] - mean[1])).sum() / ((n - 1) * std[0] * std[1]))
    r_lag = float(np.corrcoef(d[:-1, 0], d[1:, 0])[0, 1])
    assert abs(r_axes) < 3 / math.sqrt(n) and abs(r_lag) < 3 / math.sqrt(n)  # independent axes, white in time
    np.testing.assert_allclose(d, recorded_noise(n, 10.0, 11), atol=1e-3)  # the documented draws, in row order
    # frames without a fix keep none; each fix reports sqrt(4² + 10²) = 10.77 m
    assert [c == "" for c in out_sigma] == [c == "" for c in src_sigma]
    assert {c for c in out_sigma if c} == {"10.77"}
    # a 3-4-5 case by hand: recorded 4 m, added 3 m -> 5 m reported
    _, five = _fixes(with_recorded_gps_noise(tmp_path / "src", tmp_path / "n3", 3.0, seed=7))
    assert {c for c in five if c} == {"5.00"}

    again = with_recorded_gps_noise(tmp_path / "src", tmp_path / "n10b", 10.0, seed=11)
    assert (again / "frames.csv").read_text() == (dst / "frames.csv").read_text()  # deterministic per seed
    other = with_recorded_gps_noise(tmp_path / "src", tmp_path / "n10c", 10.0, seed=12)
    assert (other / "frames.csv").read_text() != (dst / "frames.csv").read_text()
    zero = with_recorded_gps_noise(tmp_path / "src", tmp_path / "n0", 0.0, seed=7)
    assert (zero / "frames.csv").read_text() == (tmp_path / "src" / "frames.csv").read_text()  # σ = 0: recorded GPS
    with pytest.raises(InputError, match="GPS sigma must be >= 0"):
        with_recorded_gps_noise(tmp_path / "src", tmp_path / "neg", -1.0, seed=7)


def test_sequence_head_keeps_the_first_seconds_of_frames_and_truth(tmp_path):
    _write_sequence(tmp_path / "src", _track(50))  # 50 frames at 5 FPS: t = 0.0 ... 9.8 s
    head = sequence_head(tmp_path / "src", tmp_path / "head", 3.0)
    assert (head / "frames").is_symlink()
    frames, truth = read_sequence(head).frames, read_ground_truth(head / "gt.csv")
    assert [f.frame for f in frames] == [g.frame for g in truth] == [str(k) for k in range(15)]  # t < 3 s
    whole = (tmp_path / "src" / "frames.csv").read_text().splitlines()
    assert (head / "frames.csv").read_text().splitlines() == whole[:16]  # header and the same rows, unchanged
    with pytest.raises(InputError, match="^a sequence head must be > 0 s long, got 0$"):
        sequence_head(tmp_path / "src", tmp_path / "zero", 0.0)


def test_run_stamps_ignore_scheduling_only_settings_and_profiles_pick_methods():
    cfg = SpotterConfig()
    off = cfg.override({"localizer": {"prefetch_features": False}})
    assert run_settings(off) == run_settings(cfg)  # the same features either way: earlier runs stay valid
    assert run_settings(cfg.override({"localizer": {"min_pnp_inliers": 7}})) != run_settings(cfg)
    methods = suite_methods(["xfeat", "sift"])
    assert list(chosen_methods(methods, ["Spotter", "SpotterGPS"])) == ["SpotterGPS", "Spotter"]  # the suite's order
    assert chosen_methods(methods, None) == methods
    with pytest.raises(InputError, match="^unknown method 'Spotter GPS' in the suite's profile entry \\(choose from "):
        chosen_methods(methods, ["Spotter GPS"])


def test_bench_cli_refuses_bad_suite_and_out_in_one_line(run_cli, tmp_path):
    r = run_cli("bench", "--suite", "huge", "--out", tmp_path / "o")
    assert r.code == 2
    assert r.err.strip() == "spotter: error: unknown suite 'huge' (choose from smoke, quick, paper)"
    (tmp_path / "file").write_text("x")
    r = run_cli("bench", "--suite", "smoke", "--out", tmp_path / "file")
    assert r.code == 2
    assert r.err.strip() == f"spotter: error: --out must be a folder, got the file {tmp_path / 'file'}"


def _check_scores(s: dict) -> None:
    assert set(s) == SCORE_KEYS
    assert s["frames"] > 0
    for k in ("r3", "r5", "r10"):
        assert 0.0 <= s[k] <= s["with_estimate"] <= 1.0
    for k in ("ape_mean", "ape_median", "fps"):
        assert s[k] is None or math.isfinite(s[k])


@pytest.mark.slow
def test_smoke_suite_end_to_end_and_reused(run_cli, tmp_path):
    out = tmp_path / "bench"
    r = run_cli("bench", "--suite", "smoke", "--out", out)
    assert r.code == 0, r.err
    assert (out / "results.json").is_file() and (out / "results.md").is_file()
    pngs = sorted((out / "plots").glob("*.png"))
    assert {p.name for p in pngs} >= {"ape-vs-sigma.png", "ape-cdf.png", "trajectory-helsinki-tiny-seq_000.png"}
    data = json.loads((out / "results.json").read_text())
    assert set(data) == {
        "suite",
        "world",
        "profile",
        "machine",
        "methods",
        "per_set",
        "per_sequence",
        "gps_ablation",
        "gps_ablation_regenerated",
        "gps_ablation_per_set",
        "database",
        "paper_profile",
    }
    assert data["suite"] == "smoke" and data["world"] == "typical" and data["profile"] == "default"
    assert {"cpu", "cores", "ram_gib", "torch_threads", "reference", "reference_ms"} <= set(data["machine"])
    assert data["machine"]["reference_ms"] > 0
    assert set(data["methods"]) == {
        "SpotterGPS",
        "Spotter",
        "Spotter (kidnapped)",
        "GPS only",
        "AnyLocGPS",
        "AnyLoc",
        "Odometry",
    }
    starts = {name: s.pop("start") for name, s in data["methods"].items() if "start" in s}
    for s in data["methods"].values():
        _check_scores(s)
    # GPS-free Spotter starts from the sequence's first GPS fix with the σ that fix reports, never the truth
    first_fix = next(f.gps for f in read_sequence(out / "sequences" / "helsinki-tiny" / "seq_000").frames if f.gps)
    assert set(starts) == {"Spotter", "Spotter (kidnapped)"}
    assert starts["Spotter"]["kind"] == "first_gps_fix" and starts["Spotter"]["sigma_m"] == first_fix.sigma_m
    assert 0.0 < starts["Spotter"]["offset_m"] < 40.0 and starts["Spotter"]["sequences"] == 1
    assert starts["Spotter (kidnapped)"] == {"kind": "none", "sigma_m": None, "offset_m": None, "sequences": 1}
    gps = data["methods"]["SpotterGPS"]
    assert gps["fps"] > 0 and set(gps["ms_per_stage"]) == set(STAGES)
    assert sum(gps["ms_per_stage"].values()) == pytest.approx(gps["ms_per_frame"], rel=1e-3)
    assert gps["reference_ms"] == data["machine"]["reference_ms"]  # timed in this invocation, beside its reference
    # the main ablation adds noise to the sequence's own recorded GPS: σ = 0 is the recorded GPS itself
    assert set(data["gps_ablation"]) == {"0", "30"}
    assert data["gps_ablation"]["0"]["GPS only"] == data["methods"]["GPS only"]
    coarse = data["gps_ablation"]["30"].pop("Spotter")  # GPS-free from the σ = 30 m variant's first fix
    assert coarse.pop("start")["sigma_m"] == pytest.approx(math.hypot(first_fix.sigma_m, 30.0), abs=0.006)
    _check_scores(coarse)
    assert set(data["gps_ablation_regenerated"]) == {"30"}  # the second table: GPS regenerated from the truth
    for per in (*data["gps_ablation"].values(), *data["gps_ablation_regenerated"].values()):
        assert set(per) == {"SpotterGPS", "GPS only", "AnyLocGPS"}
        for s in per.values():
            _check_scores(s)
    assert data["gps_ablation"]["0"]["GPS only"]["ape_mean"] < data["gps_ablation"]["30"]["GPS only"]["ape_mean"]
    # the σ variants reuse the native frames' work through a frame memo, so they are not timed
    assert data["gps_ablation"]["30"]["SpotterGPS"]["fps"] is None and coarse["fps"] is None
    # one set of one sequence: per set and per sequence are the pooled scores
    assert set(data["per_set"]) == {"helsinki-tiny"} and set(data["per_sequence"]) == {"helsinki-tiny/seq_000"}
    assert data["per_set"]["helsinki-tiny"] == data["per_sequence"]["helsinki-tiny/seq_000"]
    assert data["per_set"]["helsinki-tiny"] == data["methods"]
    assert data["gps_ablation_per_set"]["30"]["helsinki-tiny"]["SpotterGPS"] == data["gps_ablation"]["30"]["SpotterGPS"]
    # the paper profile beside them: its own database, the suite's methods for it, the same keys, on the first 4 s
    paper = data["paper_profile"]
    assert set(paper) == {
        "seconds_per_sequence",
        "methods",
        "per_set",
        "per_sequence",
        "gps_ablation",
        "gps_ablation_regenerated",
        "gps_ablation_per_set",
        "database",
        "default_on_same_frames",
    }
    assert set(paper["methods"]) == set(data["methods"]) - {"Odometry"} and paper["seconds_per_sequence"] == 4.0
    assert paper["gps_ablation"] == {} and paper["gps_ablation_regenerated"] == {}  # smoke: native sequences only
    # 8 s at 5 FPS, the head: 20 of 40 frames; the default on those frames, and GPS only (which no profile changes,
    # and is causal) scores the same on them in both profiles
    same = paper.pop("default_on_same_frames")
    assert data["methods"]["SpotterGPS"]["frames"] == 40 and paper["methods"]["SpotterGPS"]["frames"] == 20
    assert set(same["methods"]) == set(paper["methods"]) and same["methods"]["Spotter"]["frames"] == 20
    drop = ("fps", "ms_per_frame", "ms_per_stage", "start")
    assert {k: v for k, v in same["methods"]["GPS only"].items() if k not in drop} == {
        k: v for k, v in paper["methods"]["GPS only"].items() if k not in drop
    }
    assert same["per_set"]["helsinki-tiny"]["Spotter"] == {
        k: v for k, v in same["methods"]["Spotter"].items() if k != "start"
    }
    for s in paper["methods"].values():
        s.pop("start", None)
        _check_scores(s)
    assert paper["methods"]["SpotterGPS"]["ms_per_stage"]["matching"] > 0
    assert set(paper["database"]) == DB_KEYS and paper["database"]["viewpoints"] == db_viewpoints(data)
    assert paper["database"]["filtered_share"]["consistent"] == 0.0  # no multi-view check in the paper profile
    paper_db = out / "worlds" / "typical" / "profiles" / "paper" / "db" / "helsinki-tiny-xfeat"
    assert (paper_db / "catalog.json").is_file()
    db = data["database"]
    assert set(db) == DB_KEYS and db["tiles"] >= 1 and db["viewpoints"] > 0
    assert db["bytes_per_viewpoint"] == pytest.approx(db["bytes"] / db["viewpoints"])
    err = db["landmark_error_m"]
    assert err["points"] > 0 and 0.0 < err["median"] <= err["p90"]
    assert all(0.0 <= v < 1.0 for v in db["filtered_share"].values())
    md = (out / "results.md").read_text()
    assert "Table III" in md and "Table IV" in md and "first GPS fix" in md and "× reference" in md
    assert "own recorded GPS" in md and "Table IV-b — GPS regenerated from the ground truth" in md
    assert "# Profile `paper`" in md and "Table III — overall accuracy and speed, profile paper" in md
    assert "Run on the first 4 s of every sequence only" in md and "## Profile `default` on the same frames" in md
    assert "### Table III per sequence set (layout): mean APE (m) / R@5 m (%) / R@10 m (%)" in md

    catalog = out / "worlds" / "typical" / "db" / "helsinki-tiny-xfeat"
    before = (json.loads((catalog / "catalog.json").read_text())["version"], (catalog / "catalog.parquet").read_bytes())
    r2 = run_cli("bench", "--suite", "smoke", "--out", out)
    assert r2.code == 0, r2.err
    assert r2.err.count("database helsinki-tiny-xfeat: reused") == 2  # both profiles' databases
    after = (json.loads((catalog / "catalog.json").read_text())["version"], (catalog / "catalog.parquet").read_bytes())
    assert after == before  # no rebuild: same catalog version and records
    again = json.loads((out / "results.json").read_text())
    assert {n: {k: v for k, v in s.items() if k != "start"} for n, s in again["methods"].items()} == data["methods"]
    assert {n: {k: v for k, v in s.items() if k != "start"} for n, s in again["paper_profile"]["methods"].items()} == (
        paper["methods"]
    )  # reused
    # the reused runs keep the reference they were timed beside, whatever this invocation measured
    assert again["methods"]["SpotterGPS"]["reference_ms"] == data["machine"]["reference_ms"]


def db_viewpoints(data: dict) -> int:
    return data["database"]["viewpoints"]


def test_pooled_scores_give_time_per_frame_and_per_stage_from_the_trajectory(tmp_path):
    from spotter.bench.scoring import pooled_scores
    from spotter.localize.engine import FrameResult
    from spotter.localize.output import write_csv

    proj = Projector(32631)
    e0, n0 = 430_000.0, 4_590_000.0
    stage_ms = [dict.fromkeys(STAGES, 1.0) | {"features": 10.0}, dict.fromkeys(STAGES, 3.0) | {"features": 30.0}]
    rows = [
        FrameResult(str(k), 0.2 * k, e0 + d, n0, 0.0, "localized", ms=ms)
        for k, (d, ms) in enumerate(zip((1.0, 4.0), stage_ms, strict=True))
    ]
    write_csv(tmp_path / "pred.csv", rows, 32631)
    lat, lon = proj.to_latlon(e0, n0)
    (tmp_path / "gt.csv").write_text(f"frame,t,lat,lon\n0,0.0,{lat},{lon}\n1,0.2,{lat},{lon}\n")
    s = pooled_scores([(tmp_path / "pred.csv", tmp_path / "gt.csv")])
    assert set(s) == SCORE_KEYS
    # frame totals 14 and 42 ms (four stages at 1 or 3 ms, features at 10 or 30 ms)
    assert s["ms_per_frame"] == pytest.approx(28.0) and s["fps"] == pytest.approx(1000 / 28.0)
    assert s["ms_per_stage"] == pytest.approx(dict.fromkeys(STAGES, 2.0) | {"features": 20.0})
    assert s["ape_mean"] == pytest.approx(2.5, abs=1e-3) and s["r3"] == 0.5 and s["r5"] == 1.0
    assert s["reference_ms"] is None  # no stamp: no bench invocation timed it


def test_pooled_scores_divide_by_the_reference_their_runs_were_timed_beside(tmp_path):
    from spotter.bench.scoring import pooled_scores
    from spotter.bench.stamps import write_stamp
    from spotter.localize.engine import FrameResult
    from spotter.localize.output import write_csv

    proj = Projector(32631)
    e0, n0 = 430_000.0, 4_590_000.0
    lat, lon = proj.to_latlon(e0, n0)
    runs = []
    # run a: 3 timed frames, timed beside a 40 ms reference; run b: 1 timed frame beside 60 ms; run c: untimed
    for name, frames, ref in (("a", 3, 40.0), ("b", 1, 60.0), ("c", 2, 90.0)):
        ms = dict.fromkeys(STAGES, 1.0) if name != "c" else {}
        rows = [FrameResult(str(k), 0.2 * k, e0, n0, 0.0, "localized", ms=ms) for k in range(frames)]
        write_csv(tmp_path / f"{name}.csv", rows, 32631)
        write_stamp(tmp_path / f"{name}.csv", "k", reference_ms=ref)
        gt = "frame,t,lat,lon\n" + "".join(f"{k},{0.2 * k},{lat},{lon}\n" for k in range(frames))
        (tmp_path / f"{name}.gt.csv").write_text(gt)
        runs.append((tmp_path / f"{name}.csv", tmp_path / f"{name}.gt.csv"))
    # frame-weighted over the timed runs only: (3 * 40 + 1 * 60) / 4 = 45 ms; the untimed run's 90 ms counts not
    assert pooled_scores(runs)["reference_ms"] == pytest.approx(45.0)
    assert pooled_scores(runs[2:])["reference_ms"] is None
    # a timed run whose stamp has no reference (made before references were recorded) leaves the ratio unknown
    write_stamp(runs[1][0], "k")
    assert pooled_scores(runs)["reference_ms"] is None


def test_scores_per_set_and_per_sequence_pool_the_frames_of_each(tmp_path):
    from spotter.bench.methods import MethodSpec
    from spotter.bench.runner import NATIVE, BenchState, scores_by
    from spotter.localize.engine import FrameResult
    from spotter.localize.output import write_csv

    proj = Projector(32631)
    e0, n0 = 430_000.0, 4_590_000.0
    lat, lon = proj.to_latlon(e0, n0)
    runs = []
    # errors (m) per frame: set a has two sequences (1, 2) and (4, 12), set b one (7, 20)
    for set_name, seq, errors in (
        ("a", "seq_000", (1.0, 2.0)),
        ("a", "seq_001", (4.0, 12.0)),
        ("b", "seq_000", (7.0, 20.0)),
    ):
        folder = tmp_path / "runs" / "spottergps" / set_name / seq
        folder.mkdir(parents=True)
        rows = [FrameResult(str(k), 0.2 * k, e0 + d, n0, 0.0, "localized") for k, d in enumerate(errors)]
        write_csv(folder / f"{NATIVE}.csv", rows, 32631)
        (folder / "gt.csv").write_text(f"frame,t,lat,lon\n0,0.0,{lat},{lon}\n1,0.2,{lat},{lon}\n")
        runs.append((folder / f"{NATIVE}.csv", folder / "gt.csv"))
    state = BenchState("t", {}, tmp_path, {})
    state.methods = {"SpotterGPS": MethodSpec("SpotterGPS", lambda inp: [], "xfeat", True, "")}
    state.runs = {("SpotterGPS", NATIVE): runs}
    per_set = scores_by(state, NATIVE, "set")
    assert set(per_set) == {"a", "b"}
    a, b = per_set["a"]["SpotterGPS"], per_set["b"]["SpotterGPS"]
    assert a["ape_mean"] == pytest.approx(19.0 / 4, abs=1e-3) and a["r5"] == 0.75 and a["r10"] == 0.75
    assert b["ape_mean"] == pytest.approx(13.5, abs=1e-3) and b["r5"] == 0.0 and b["r10"] == 0.5
    per_seq = scores_by(state, NATIVE, "sequence")
    assert set(per_seq) == {"a/seq_000", "a/seq_001", "b/seq_000"}
    assert per_seq["a/seq_001"]["SpotterGPS"]["ape_mean"] == pytest.approx(8.0, abs=1e-3)
    with pytest.raises(ValueError, match="level must be 'set' or 'sequence', got 'city'"):
        scores_by(state, NATIVE, "city")


def test_the_reference_extraction_is_timed_on_this_machine():
    from spotter.bench.machine import reference_ms

    ms = reference_ms(rounds=1)
    assert ms is not None and 0.0 < ms < 600_000.0


def test_gps_free_start_record_and_which_variants_a_method_runs_on(tmp_path):
    from test_localize_io import make_sequence

    from spotter.bench.methods import start_record, suite_methods
    from spotter.bench.runner import NATIVE, _runs_on

    proj = Projector(32631)
    e0, n0 = 430_000.0, 4_590_000.0
    gts = []
    for i, (de, sigma) in enumerate(((3.0, 4.0), (0.0, 6.0))):
        lat, lon = proj.to_latlon(e0 + de, n0 + 4.0)  # the first fix, 5 m and 4 m from the truth
        folder = make_sequence(tmp_path / f"s{i}", [f"0,0.0,frames/0000.png,{lat},{lon},{sigma},,"])
        tlat, tlon = proj.to_latlon(e0, n0)
        (folder / "gt.csv").write_text(f"frame,t,lat,lon\n0,0.0,{tlat},{tlon}\n")
        gts.append(folder / "gt.csv")
    rec = start_record("default", gts)
    assert rec["kind"] == "first_gps_fix" and rec["sigma_m"] == 5.0 and rec["sequences"] == 2
    assert rec["offset_m"] == pytest.approx(4.5, abs=1e-3)
    assert start_record("none", gts) == {"kind": "none", "sigma_m": None, "offset_m": None, "sequences": 2}
    methods = suite_methods(["xfeat"])
    free, kidnapped, gps = methods["Spotter"], methods["Spotter (kidnapped)"], methods["SpotterGPS"]
    assert _runs_on(free, NATIVE, "sigma-30") and _runs_on(free, "sigma-30", "sigma-30")
    assert not _runs_on(free, "sigma-5", "sigma-30") and not _runs_on(kidnapped, "sigma-30", "sigma-30")
    assert _runs_on(gps, "sigma-5", "sigma-30")
