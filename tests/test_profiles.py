"""Named configurations (`spotter.profiles`): `default` and `paper`, applied before the YAML file and the CLI flags; the
engine switches the paper profile turns; the README table of every default that differs from the paper."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from test_localize_engine import E0, N0, K, Replay, global_of, make_localizer, walk

from spotter.config import LocalizerConfig, SpotterConfig
from spotter.errors import InputError
from spotter.localize.engine import FrameInput
from spotter.localize.priors import GpsConsistency, GpsHeading
from spotter.profiles import PAPER, PROFILES, check_imagery, profile_overrides

ROOT = Path(__file__).resolve().parents[1]

# the paper profile, written out from Sections III-IV of the paper (and the stand-ins named in spotter.profiles)
EXPECTED_PAPER = {
    "sampling": {"canyon_spacing_m": 0.0},
    "features": {"backend": "xfeat", "matcher": "lightglue", "db_max_keypoints": 10_000, "query_max_keypoints": 1024},
    "global_desc": {"backend": "vlad", "clusters": 64, "pca_dim": 0},
    "lift": {"mask": "sim", "depth": "sim", "max_neighbours": 0, "register_map": False},
    "localizer": {
        "fuse_gps_prior": False,
        "hold_gps_fix": True,
        "track_prediction": False,
        "gps_motion_checks": False,
        "gps_check_min_fixes": 0,
        "confirm_window_s": 0.0,
        "start_sigma_k": 0.0,
        "acquire_window_growth": False,
        "cold_start_top_k": 10,
        "coverage_places": 0,
        "coverage_reach_m": 0.0,
        "lost_rejections": 0,
        "lost_after_s": 0.0,
        "min_pnp_inliers": 6,
        "max_camera_height_m": 0.0,
        "gate_on_filtered": True,
        "gate_filter_sigma": False,
        "odometry_window_m": 0.0,
        "procrustes_min_span_m": 5.0,
        "odometry_heading_path_m": 0.0,
        "gps_odometry_prediction": False,
        "gps_update": False,
        "sigma_r_ref_inliers": 0,
        "innovation_huber_k": 0.0,
        "sigma_q_odo_m": 0.5,
        "gps_prior_smoothing": False,
    },
}


def test_profiles_are_named_overrides_with_the_exact_paper_rules():
    assert set(PROFILES) == {"default", "paper"}
    assert PROFILES["default"] == {}
    assert PAPER == EXPECTED_PAPER
    cfg = SpotterConfig.load(None, None, "paper")
    for section, values in EXPECTED_PAPER.items():
        for key, value in values.items():
            assert getattr(getattr(cfg, section), key) == value, f"{section}.{key}"
    # nothing else moves: every other setting keeps the default's value
    base, paper = SpotterConfig().to_dict(), cfg.to_dict()
    changed = {(s, k) for s in base for k in base[s] if base[s][k] != paper[s][k]}
    differ = {(s, k) for s, v in EXPECTED_PAPER.items() for k in v if SpotterConfig().to_dict()[s][k] != v[k]}
    assert changed == differ
    assert SpotterConfig.load().hash() == SpotterConfig().hash()  # `default` is the defaults
    assert cfg.hash() != SpotterConfig().hash()
    assert cfg.hash() == SpotterConfig.for_profile("paper").hash()  # stable
    profile_overrides("paper")["features"]["backend"] = "sift"  # a copy: editing it leaves the profile alone
    assert PAPER["features"]["backend"] == "xfeat"


def test_profile_applies_before_the_yaml_file_and_the_flags(tmp_path):
    yml = tmp_path / "c.yaml"
    yml.write_text("features:\n  db_max_keypoints: 4000\nlocalizer:\n  top_k: 7\n")
    cfg = SpotterConfig.load(yml, {"features": {"backend": "sift"}}, "paper")
    assert cfg.features.db_max_keypoints == 4000 and cfg.localizer.top_k == 7  # the file beats the profile
    assert cfg.features.backend == "sift" and cfg.features.matcher == "lightglue"  # the flag beats both
    assert cfg.localizer.gate_on_filtered is True  # the rest of the profile stays


def test_unknown_profile_is_one_line_naming_the_choices(run_cli, tmp_path):
    with pytest.raises(InputError, match=r"^unknown profile 'fast' \(choose from default, paper\)$"):
        SpotterConfig.load(None, None, "fast")
    seq = tmp_path / "seq"
    seq.mkdir()
    for args, choices in (
        (("build", "--region", "helsinki", "--catalog", tmp_path / "c"), "default, paper"),
        (("localize", "--db", tmp_path, "--sequence", seq, "--out", tmp_path / "o.csv"), "default, paper"),
        (("bench", "--suite", "smoke", "--out", tmp_path / "b"), "both, default, paper"),
    ):
        r = run_cli(*args, "--profile", "fast")
        assert r.code == 2, r
        assert r.err.strip() == f"spotter: error: unknown profile 'fast' (choose from {choices})"


def test_profile_flag_is_on_build_localize_and_bench_and_documented(run_cli):
    for cmd in ("build", "localize", "bench"):
        r = run_cli(cmd, "--help")
        assert r.code == 0
        text = " ".join(r.out.split())
        assert "--profile" in text and "paper" in text and "default" in text, cmd
    readme = (ROOT / "README.md").read_text()
    for cmd in ("build", "localize", "bench"):
        assert re.search(rf"`spotter {cmd} [^`]*--profile", readme), cmd


def test_readme_lists_every_default_that_differs_from_the_paper():
    readme = (ROOT / "README.md").read_text()
    section = readme.split("## Profiles: default vs paper", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in section.splitlines() if line.startswith("| `")]
    named = {m for line in rows for m in re.findall(r"`([a-z_]+\.[a-z_]+)`", line.split("|")[1])}
    base = SpotterConfig().to_dict()
    differ = {f"{s}.{k}" for s, v in EXPECTED_PAPER.items() for k in v if base[s][k] != v[k]}
    assert differ <= named, sorted(differ - named)


def test_simulator_stand_ins_refuse_other_imagery_in_one_line():
    paper = SpotterConfig.for_profile("paper")
    check_imagery(paper, "sim", "paper")
    check_imagery(SpotterConfig(), "gsv")
    with pytest.raises(InputError) as exc:
        check_imagery(paper, "gsv", "paper")
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith("lift.mask 'sim' and lift.depth 'sim' need --imagery sim, got 'gsv'")
    assert "langsam" in msg and "depthmap" in msg


# ---- the engine switches the paper profile turns -------------------------------------------------------------------

PAPER_LOC = SpotterConfig.for_profile("paper").localizer


@pytest.fixture(scope="module")
def world():
    from test_localize_engine import World

    return World()


@pytest.fixture(scope="module")
def tile(world):
    from test_localize_engine import build_tile

    return build_tile(world)


def test_paper_gps_prior_is_the_latest_fix_on_every_frame(world, tile):
    """SpotterGPS: the first accepted PnP starts the filter; a frame without a fix searches around the latest fix
    (not the filter), so one wrong fix leaves the frames after it without candidates until the next fix."""
    replay = Replay()
    frames, truth = walk(world, replay, 6)
    out = {}
    for name, cfg in (("paper", PAPER_LOC), ("default", LocalizerConfig())):
        loc = make_localizer(tile, replay, "gps", cfg=cfg)
        statuses = []
        for (k, t, img), C in zip(frames, truth, strict=True):
            gps = (C[0], C[1], 3.0) if k < 3 else (E0 + 2000.0, N0, 3.0) if k == 3 else None
            statuses.append(loc.process(FrameInput(str(k), t, img, gps)).status)
        out[name] = statuses
    assert out["paper"] == ["localized", "localized", "localized", "no_candidates", "no_candidates", "no_candidates"]
    # default: confirmation first, then a frame without a fix searches around the filter
    assert out["default"][:3] == ["unconfirmed", "localized", "localized"] and out["default"][4:] == ["localized"] * 2
    loc = make_localizer(tile, replay, "gps", cfg=PAPER_LOC)
    loc.process(FrameInput("0", 0.0, frames[0][2], (truth[0][0], truth[0][1], 3.0)))
    assert loc.policy.aged_fix(loc.track, 5.0) == pytest.approx((truth[0][0], truth[0][1], 3.0))  # own σ, not aged


def test_paper_gate_judges_the_filtered_position(world, tile):
    """A PnP position 40 m off passes the paper's gate (the filtered position moves K·40 m < τ) and fails this
    project's (the raw position is 40 m > τ = σ_GPS + v·Δt + 22 m)."""
    replay = Replay()
    frames, truth = walk(world, replay, 4)
    f, idx = world.view((E0 + 70.0, N0 + 3.0, 1.6), 20.0, 0.04, 0.7, 900)
    jump = replay.add(99, f, global_of(f, world, idx))
    gate = {}
    for name, cfg in (("paper", PAPER_LOC), ("default", LocalizerConfig(fuse_gps_prior=False))):
        loc = make_localizer(tile, replay, "gps", cfg=cfg)
        for (k, t, img), C in zip(frames, truth, strict=True):
            loc.process(FrameInput(str(k), t, img, (C[0], C[1], 2.0)))
        before = loc.kf.x.copy()
        res = loc.process(FrameInput("j", 0.8, jump, (E0 + 70.0, N0 + 3.0, 2.0)))
        assert res.pnp_easting == pytest.approx(E0 + 70.0, abs=0.5)
        tau = 2.0 + LocalizerConfig().v_max_mps * 0.2 + 22.0
        assert math.hypot(res.pnp_easting - before[0], res.pnp_northing - before[1]) > tau
        gate[name] = res.status
        if name == "paper":
            moved = math.hypot(res.easting - before[0], res.northing - before[1])
            assert 1.0 < moved < tau
    assert gate == {"paper": "localized", "default": "rejected_by_gate"}


def test_paper_heading_is_trusted_after_two_metres_without_the_noise_test():
    cfg = LocalizerConfig()
    fixes = [(0.2 * k, E0 + 0.1 * k, N0, 30.0) for k in range(31)]  # 3 m east in 6 s under σ = 30 m fixes
    for gate_cfg, trusted in ((cfg, False), (PAPER_LOC, True)):
        est = GpsHeading(gate_cfg)
        for fx in fixes:
            est.add(*fx)
        m = est.estimate()
        assert (m.heading_deg is not None) == trusted
        if trusted:
            assert m.heading_deg == pytest.approx(90.0, abs=1e-6) and m.speed_mps == pytest.approx(0.5)
    fast = GpsHeading(PAPER_LOC)  # 12 m/s: the project ignores it as outlying fixes, the paper caps v at v_max later
    for k in range(6):
        fast.add(float(k), E0 + 12.0 * k, N0, 5.0)
    assert fast.estimate().heading_deg == pytest.approx(90.0) and fast.estimate().speed_mps == pytest.approx(12.0)


def test_paper_has_no_gps_consistency_reacquisition():
    for cfg, diverges in ((LocalizerConfig(), True), (PAPER_LOC, False)):
        check = GpsConsistency(cfg)
        for k in range(5):
            check.add(float(k), np.array([E0 + 100.0, N0]), np.array([E0, N0]), 3.0)
        assert check.diverged() is diverges


def test_paper_pnp_has_no_camera_height_check():
    from spotter.camera import Camera, Pose
    from spotter.localize.pose import solve_pnp

    rng = np.random.default_rng(0)
    X = np.stack([E0 + rng.uniform(-10, 10, 200), N0 + 30 + rng.uniform(-2, 2, 200), rng.uniform(0, 40, 200)], axis=1)
    cam = Camera(K, Pose.from_heading(np.array([E0, N0, 25.0]), 0.0, 0.0))  # a camera 25 m up
    uv, _ = cam.project(X)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < K.width) & (uv[:, 1] >= 0) & (uv[:, 1] < K.height)
    assert inside.sum() > 50
    assert solve_pnp(LocalizerConfig(), K, uv[inside], X[inside]) is None
    res = solve_pnp(PAPER_LOC, K, uv[inside], X[inside])
    assert res is not None and res.up == pytest.approx(25.0, abs=0.1)


def test_cli_build_and_localize_apply_the_profile_before_config_and_flags(run_cli, tmp_path, monkeypatch):
    import spotter.cli.build as build_cli
    import spotter.cli.localize as localize_cli

    seen = {}
    monkeypatch.setattr(
        build_cli, "build_region", lambda spec, cat, cfg, w, d: seen.update(build=cfg) or {"failed": {}}
    )
    monkeypatch.setattr(localize_cli, "localize_to_files", lambda db, seq, mode, out, cfg, *a: seen.update(loc=cfg))
    yml = tmp_path / "c.yaml"
    yml.write_text("localizer:\n  top_k: 7\n")
    r = run_cli(
        "build", "--region", "eixample", "--catalog", tmp_path / "c", "--profile", "paper", "--features", "sift"
    )
    assert r.code == 0, r.err
    want = SpotterConfig.load(None, {"features": {"backend": "sift"}}, "paper")
    assert seen["build"] == want and seen["build"].hash() != SpotterConfig().hash()
    seq = tmp_path / "seq"
    seq.mkdir()
    r = run_cli("localize", "--db", tmp_path, "--sequence", seq, "--out", tmp_path / "o.csv", "--profile", "paper",
                "--config", yml)  # fmt: skip
    assert r.code == 0, r.err
    assert seen["loc"] == SpotterConfig.load(yml, None, "paper") and seen["loc"].localizer.top_k == 7
    # the simulator's labels and depth are the paper profile's stand-ins: other imagery is refused before any build
    seen.clear()
    r = run_cli("build", "--region", "eixample", "--imagery", "gsv", "--catalog", tmp_path / "g", "--profile", "paper")
    assert r.code == 2 and "build" not in seen
    assert r.err.startswith("spotter: error: lift.mask 'sim' and lift.depth 'sim' need --imagery sim, got 'gsv'")
    assert len(r.err.strip().splitlines()) == 1
