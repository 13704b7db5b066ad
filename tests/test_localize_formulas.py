"""Each localizer formula against hand-computed values: radius, gate, σ_r, KF step, Procrustes, GPS heading."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from spotter.camera import Camera, Intrinsics, Pose
from spotter.config import LocalizerConfig
from spotter.localize.engine import fuse_gaussians
from spotter.localize.kalman import (
    KalmanFilter2D,
    OdometryAligner,
    fallback_process_sigma,
    measurement_sigma,
    procrustes_rotation,
    robust_sigma,
)
from spotter.localize.output import heading_quaternion
from spotter.localize.pose import solve_pnp, unique_correspondences
from spotter.localize.priors import (
    GpsHeading,
    GpsMotion,
    SearchRadius,
    angle_diff_deg,
    gate_threshold_free,
    gate_threshold_gps,
)

CFG = LocalizerConfig()


def test_radius_starts_at_paper_values():
    r = SearchRadius(CFG)
    assert r.radius(gps_sigma_m=5.0) == pytest.approx(15.0 + 5.0)
    assert r.radius(None) == pytest.approx(38.0)


def test_radius_reaches_floor_after_five_successes():
    r = SearchRadius(CFG)
    for expected in (0.85, 0.7225, 0.614125, 0.52200625):
        r.record(True)
        assert r.scale == pytest.approx(expected)
    r.record(True)  # 0.85^5 = 0.4437 -> floor 0.5
    assert r.scale == 0.5
    assert r.radius(None) == pytest.approx(19.0)
    assert r.radius(10.0) == pytest.approx(17.5)


def test_radius_reaches_ceiling_after_three_failures():
    r = SearchRadius(CFG)
    r.record(False)
    r.record(False)
    assert r.scale == pytest.approx(1.69)
    r.record(False)  # 2.197 -> ceiling 2.0
    assert r.scale == 2.0
    assert r.radius(None) == pytest.approx(76.0)
    assert r.radius(30.0) == pytest.approx(60.0)


def test_gate_gps_mode():
    # σ + min(1.5 v, v_max) Δt + 22
    assert gate_threshold_gps(CFG, 5.0, 1.0, 0.2) == pytest.approx(5.0 + 1.5 * 0.2 + 22.0)
    assert gate_threshold_gps(CFG, 5.0, 2.0, 0.2) == pytest.approx(5.0 + 2.5 * 0.2 + 22.0)  # capped at v_max
    assert gate_threshold_gps(CFG, 0.0, None, 1.0) == pytest.approx(2.5 + 22.0)  # unknown speed = v_max


def test_gate_free_mode():
    assert gate_threshold_free(CFG, 4.0) == pytest.approx(2.5 * 4.0 + 22.0)
    assert gate_threshold_free(CFG, 0.0) == pytest.approx(22.0)


def test_sigma_r_formula_and_clipping():
    paper = dataclasses.replace(CFG, sigma_r_ref_inliers=0)
    assert measurement_sigma(paper, 10.0, 4) == pytest.approx(15.0)  # 3·10/√4
    assert measurement_sigma(paper, 2.0, 100) == pytest.approx(2.0)  # 0.6 -> floor 2
    assert measurement_sigma(paper, 100.0, 1) == pytest.approx(50.0)  # 300 -> ceiling 50
    assert measurement_sigma(paper, 7.0, 9) == pytest.approx(7.0)
    assert measurement_sigma(paper, 2.0, 20) == pytest.approx(2.0)  # 1.34 -> floor 2


def test_sigma_r_grows_as_the_inliers_fall_below_the_reference_count():
    assert CFG.sigma_r_ref_inliers == 60
    assert measurement_sigma(CFG, 2.0, 20) == pytest.approx(6.0)  # 2 · 60 / 20 beats 3·2/√20 = 1.34
    assert measurement_sigma(CFG, 2.0, 40) == pytest.approx(3.0)  # 2 · 60 / 40
    assert measurement_sigma(CFG, 2.0, 120) == pytest.approx(2.0)  # 1.0 -> floor 2
    assert measurement_sigma(CFG, 40.0, 25) == pytest.approx(24.0)  # 3·40/√25 = 24 beats 2 · 60 / 25 = 4.8
    assert measurement_sigma(CFG, 2.0, 1) == pytest.approx(50.0)  # 120 -> ceiling 50


def test_fallback_process_noise():
    assert fallback_process_sigma(CFG, 2.0, 0.2) == pytest.approx(2.5 * math.sqrt(0.4))


def test_kalman_predict_update_by_hand():
    kf = KalmanFilter2D(np.array([100.0, 200.0]), CFG.sigma_p0_m)
    assert np.allclose(kf.P, 400.0 * np.eye(2))
    kf.predict(0.5, np.array([1.0, -2.0]))
    assert np.allclose(kf.x, [101.0, 198.0])
    assert np.allclose(kf.P, 400.25 * np.eye(2))
    x, P = kf.updated(np.array([111.0, 188.0]), 5.0)
    gain = 400.25 / (400.25 + 25.0)
    assert np.allclose(x, [101.0 + gain * 10.0, 198.0 - gain * 10.0])
    assert np.allclose(P, (1.0 - gain) * 400.25 * np.eye(2))
    assert np.allclose(kf.x, [101.0, 198.0])  # not committed yet
    kf.commit(x, P)
    assert kf.sigma_m == pytest.approx(math.sqrt((1.0 - gain) * 400.25))


def _rot(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


def test_procrustes_recovers_known_rotation():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(12, 2)) * 10
    dst = src @ _rot(37.0).T + np.array([5e5, 4.6e6])
    R = procrustes_rotation(src, dst)
    assert np.allclose(R, _rot(37.0), atol=1e-9)
    # a mirrored target still yields a proper rotation
    assert np.linalg.det(procrustes_rotation(src, src * [1, -1])) == pytest.approx(1.0)


def test_odometry_aligner_fits_after_five_pairs_over_five_metres_then_freezes_with_no_window():
    al = OdometryAligner(dataclasses.replace(CFG, odometry_window_m=0.0, procrustes_min_span_m=5.0))  # the paper's rule
    R_true = _rot(-60.0)
    world0 = np.array([1000.0, 2000.0])
    for k in range(6):
        if k:
            al.step(1.2, 0.0)  # 1.2 m per step along odometry x
        al.add_fix(world0 + R_true @ al.odo_pos)
        if k < 4:
            assert al.rotation is None  # < 5 pairs
    assert al.rotation is not None  # 5th pair spans 4.8 m < 5 m, the 6th spans 6.0 m
    assert np.allclose(al.to_world(1.0, 0.0), R_true @ [1.0, 0.0])
    frozen = al.rotation.copy()
    al.step(0.0, 3.0)
    al.add_fix(world0 + _rot(10.0) @ al.odo_pos)
    assert np.array_equal(al.rotation, frozen)


def _angle_deg(R: np.ndarray) -> float:
    return math.degrees(math.atan2(R[1, 0], R[0, 0]))


def test_odometry_aligner_drops_a_look_alike_fix_from_its_window_fit():
    al = OdometryAligner(CFG)  # a 50 m window, pairs farther than 3 m from the fit dropped
    R_true, world0 = _rot(25.0), np.array([500.0, 100.0])
    for k in range(12):
        if k:
            al.step(1.0, 0.5 * (k % 3 == 0))
        fix = world0 + R_true @ al.odo_pos
        al.add_fix(fix + ([20.0, -15.0] if k == 8 else 0.0))  # frame 8 locked onto a facade 25 m away
    assert _angle_deg(al.rotation) == pytest.approx(25.0, abs=1e-9)


def test_odometry_aligner_follows_heading_drift_over_its_window():
    from spotter.sim.odometry import OdometryModel, simulate_odometry

    t = np.arange(0.0, 180.0, 0.2)  # 3 min walking east at 1.4 m/s, then north
    xy = np.where(t[:, None] < 90, np.stack([1.4 * t, 0 * t], 1), np.stack([126 + 0 * t, 1.4 * (t - 90)], 1))
    model = OdometryModel(drift_rate_sigma_deg_min=0.0, drift_walk_deg_sqrt_s=0.0, scale_sigma=0.0)
    rng = np.random.default_rng(3)
    d_odo, truth = simulate_odometry(model, t, xy, rng)
    drift = 4.0  # deg/min, added here so the test knows it exactly
    angle = np.radians(drift * t / 60.0)
    c, s = np.cos(angle), np.sin(angle)
    d_odo = np.stack([c * d_odo[:, 0] - s * d_odo[:, 1], s * d_odo[:, 0] + c * d_odo[:, 1]], 1)
    fits = {}
    for window in (0.0, 50.0):
        al = OdometryAligner(dataclasses.replace(CFG, odometry_window_m=window))
        for k in range(1, len(t)):
            al.step(*d_odo[k])
            if k % 5 == 0:  # a PnP fix each second, 0.5 m noise
                al.add_fix(xy[k] + rng.normal(0.0, 0.5, 2))
        fits[window] = _angle_deg(al.rotation)
    # R_odo maps odometry to UTM: it undoes the frame rotation plus the drift accumulated by then (12° at 3 min)
    expected_end = -(truth.frame_rotation_deg + drift * 3.0)
    frozen_err = abs((fits[0.0] - expected_end + 180) % 360 - 180)
    window_err = abs((fits[50.0] - expected_end + 180) % 360 - 180)
    assert frozen_err > 10.0  # fitted in the first seconds: misses the 11.7° drifted since
    assert window_err < 2.0  # the last 50 m (36 s, 2.4° of drift) fitted: about half of it in the mean


def test_odometry_aligner_waits_for_span():
    al = OdometryAligner(CFG)  # 5 pairs spanning 1.5 m of odometry path
    R_true = _rot(40.0)
    for _ in range(8):
        al.step(0.2, 0.0)
        al.add_fix(R_true @ al.odo_pos)
    assert al.rotation is None  # 8 pairs, but 1.4 m of motion between the first and the last
    al.step(0.2, 0.0)
    al.add_fix(R_true @ al.odo_pos)
    assert al.rotation is not None  # 1.6 m
    assert _angle_deg(al.rotation) == pytest.approx(40.0, abs=1e-9)


def test_gps_heading_walking_east_and_trust():
    h = GpsHeading(CFG)
    for k in range(31):  # 6 s at 5 FPS, 1.4 m/s east
        h.add(k * 0.2, 1.4 * k * 0.2, 0.0, 0.0)
    m = h.estimate()
    assert m.heading_deg == pytest.approx(90.0)
    assert m.speed_mps == pytest.approx(1.4)
    assert len(h.fixes) == 31
    h.add(6.4, 1.4 * 6.4, 0.0, 0.0)
    assert h.fixes[0][0] == pytest.approx(0.4)  # older than 6 s dropped


def test_gps_heading_untrusted_below_two_metres_and_under_noise():
    h = GpsHeading(CFG)
    for k in range(10):  # 1.8 m north in 1.8 s
        h.add(k * 0.2, 0.0, 0.2 * k, 0.0)
    assert h.estimate().heading_deg is None
    noisy = GpsHeading(CFG)
    rng = np.random.default_rng(0)
    for k in range(31):
        e, n = rng.normal(0, 30.0, size=2)
        noisy.add(k * 0.2, e, n, 30.0)
    assert noisy.estimate().heading_deg is None  # 30 m jitter is not 2 m of motion
    assert noisy.estimate().speed_mps is None


def test_angle_difference_wraps():
    assert angle_diff_deg(350.0, 10.0) == pytest.approx(20.0)
    assert angle_diff_deg(90.0, 270.0) == pytest.approx(180.0)
    assert np.allclose(angle_diff_deg(np.array([0.0, 200.0]), 90.0), [90.0, 110.0])


def test_tum_quaternion_from_heading():
    assert heading_quaternion(90.0) == pytest.approx((0.0, 0.0, 0.0, 1.0))  # facing east = yaw 0
    s = math.sqrt(0.5)
    assert heading_quaternion(0.0) == pytest.approx((0.0, 0.0, s, s))  # north = yaw +90°


def test_sqpnp_recovers_pose_in_utm():
    K = Intrinsics.from_fov(640, 360, 90.0)
    C = np.array([431_000.0, 4_581_000.0, 1.6])
    cam = Camera(K, Pose.from_heading(C, 30.0, 2.0))
    rng = np.random.default_rng(3)
    # facade points 15-25 m ahead
    fwd = np.array([math.sin(math.radians(30)), math.cos(math.radians(30)), 0.0])
    right = np.array([math.cos(math.radians(30)), -math.sin(math.radians(30)), 0.0])
    X = C + fwd * rng.uniform(15, 25, (200, 1)) + right * rng.uniform(-10, 10, (200, 1))
    X[:, 2] = rng.uniform(0, 12, 200)
    uv, z = cam.project(X)
    uv = uv + rng.normal(0, 0.5, uv.shape)
    uv[:40] = rng.uniform(0, 640, (40, 2))  # 20 % outliers
    res = solve_pnp(CFG, K, uv, X)
    assert res is not None
    assert math.hypot(res.easting - C[0], res.northing - C[1]) < 0.3
    assert abs(res.up - 1.6) < 0.3
    assert angle_diff_deg(res.heading_deg, 30.0) < 1.0
    assert 150 <= res.inliers <= 170
    assert res.rmse_px < 1.0
    assert res.tilt_deg == pytest.approx(2.0, abs=0.5)  # pitched 2°, no roll: the image-down axis is 2° off gravity


def test_fused_prior_is_the_product_of_gaussians():
    c, s = fuse_gaussians(np.array([0.0, 0.0]), 3.0, np.array([10.0, 0.0]), 4.0)
    assert np.allclose(c, [10.0 * 9 / 25, 0.0])  # weight on b = σa² / (σa² + σb²)
    assert s == pytest.approx(12.0 / 5.0)  # sqrt(9·16/25)


def test_unique_correspondences_keeps_most_confident():
    q = np.array([3, 1, 3, 2])
    xyz = np.arange(12, dtype=float).reshape(4, 3)
    conf = np.array([0.2, 0.5, 0.9, 0.1])
    qi, X = unique_correspondences(q, xyz, conf)
    assert qi.tolist() == [1, 2, 3]
    assert X[2].tolist() == [6.0, 7.0, 8.0]


def test_gps_heading_needs_three_standard_errors_and_a_plausible_speed():
    # 6 fixes, 1 s apart, sigma 1 m: Sxx = 17.5, slope SE = 1/√17.5 m/s, displacement SE over 5 s = 1.195 m
    se = 5.0 / math.sqrt(17.5)
    for speed, trusted in ((0.70, False), (0.75, True)):  # 3·SE = 3.586 m: 3.5 m of motion is not enough, 3.75 is
        h = GpsHeading(CFG)
        for k in range(6):
            h.add(float(k), 0.0, speed * k, 1.0)
        assert (h.estimate().heading_deg is not None) is trusted, (speed * 5.0, 3 * se)
    fast = GpsHeading(CFG)
    for k in range(6):  # 5.1 m/s > 2·v_max = 5 m/s: outlying fixes, not walking
        fast.add(float(k), 5.1 * k, 0.0, 1.0)
    assert fast.estimate() == GpsMotion(None, None)


def test_gps_consistency_threshold_and_divergence():
    from spotter.localize.priors import GpsConsistency

    check = GpsConsistency(CFG)
    # offsets of 40 m east from fixes with sigma 30: 3·30/√n + 15 = 105, 78.6, 67.0 m for n = 1, 2, 3
    for k, expected in enumerate((105.0, 15.0 + 90.0 / math.sqrt(2), 15.0 + 90.0 / math.sqrt(3))):
        check.add(float(k), np.array([140.0, 0.0]), np.array([100.0, 0.0]), 30.0)
        assert check.threshold() == pytest.approx(expected)
        assert not check.diverged()  # n < 3 never diverges; at n = 3, 40 m < 67 m
    far = GpsConsistency(CFG)
    for k in range(3):  # the filter locked 120 m from where the fixes scatter (±30 m around the truth)
        far.add(float(k), np.array([30.0 * (-1) ** k, 0.0]), np.array([120.0, 0.0]), 30.0)
    assert far.diverged()  # |mean offset| = 110 m > 67 m
    for k in range(3, 14):  # the window keeps 10 s: the old offsets age out
        far.add(float(k), np.array([120.0, 0.0]), np.array([120.0, 0.0]), 30.0)
    assert len(far.offsets) == 11 and not far.diverged()


def test_robust_sigma_grows_sigma_r_beyond_k_standard_deviations_by_hand():
    kf = KalmanFilter2D(np.zeros(2), 3.0)  # σ_KF 3, σ_r 4: s = 5, k = 3: the threshold is 15 m
    cfg = dataclasses.replace(LocalizerConfig(), innovation_huber_k=3.0)
    assert robust_sigma(cfg, kf, np.array([0.0, 30.0]), 4.0) == pytest.approx(8.0)  # 4 · 30 / 15
    assert robust_sigma(cfg, kf, np.array([9.0, 12.0]), 4.0) == pytest.approx(4.0)  # 15 m: not beyond
    assert robust_sigma(LocalizerConfig(innovation_huber_k=0.0), kf, np.array([0.0, 300.0]), 4.0) == 4.0


def test_odometry_aligner_starts_from_pnp_headings_until_the_pairs_fit():
    al = OdometryAligner(CFG)  # the walking direction over the last 1 m of odometry path
    R_true = _rot(40.0)  # odometry -> UTM
    north = R_true.T @ np.array([0.0, 1.0])  # a walk due north, seen in the odometry frame
    for _ in range(3):
        al.step(*(0.3 * north))
    al.add_fix(R_true @ al.odo_pos, 0.0)
    assert al.rotation is None  # 0.9 m walked: too short to tell a direction
    al.step(*(0.3 * north))
    al.add_fix(R_true @ al.odo_pos, 0.0)  # 1.2 m walked, looking where the walk goes
    assert not al.fitted and _angle_deg(al.rotation) == pytest.approx(40.0, abs=1e-9)
    al.step(*(0.3 * north))
    al.add_fix(R_true @ al.odo_pos, 20.0)  # a glance 20° aside: the circular mean of 40° and 20° more
    assert not al.fitted and _angle_deg(al.rotation) == pytest.approx(30.0, abs=1e-9)
    for _ in range(4):
        al.step(*(0.3 * north))
        al.add_fix(R_true @ al.odo_pos, 90.0)
    # 7 pairs spanning 1.8 m: the pairs' fit replaces the headings' (90° glances no longer count)
    assert al.fitted and _angle_deg(al.rotation) == pytest.approx(40.0, abs=1e-9)
    off = OdometryAligner(dataclasses.replace(CFG, odometry_heading_path_m=0.0))  # the paper: pairs only
    for _ in range(6):
        off.step(*(0.2 * north))
    off.add_fix(R_true @ off.odo_pos, 0.0)
    assert off.rotation is None
