"""The per-mode policies (spotter.localize.policies) and the track state (spotter.localize.track) against
hand-computed windows, gate thresholds, predictions and lost-track transitions, through their public methods."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from spotter.config import LocalizerConfig
from spotter.localize.engine import MODES, FrameInput
from spotter.localize.kalman import KalmanFilter2D
from spotter.localize.policies import NO_MOTION, FramePrior, FreePolicy, Gate, GpsPolicy, policy_for
from spotter.localize.priors import AcquisitionPrior, GpsMotion, SearchWindow
from spotter.localize.track import TrackState

CFG = LocalizerConfig()


def frame(t: float, gps=None, odo=None) -> FrameInput:
    return FrameInput(f"{t:g}", t, None, gps, odo)


def prior_of(fix, motion: GpsMotion = NO_MOTION) -> FramePrior:
    return FramePrior(fix, motion)


def seen(policy, state: TrackState, fin: FrameInput):
    """The first steps of a frame as the engine runs them: clock, sensor readings, the mode's prior."""
    dt, dt_succ = state.advance(fin.t)
    state.observe(fin.t, dt, fin.gps, fin.odo)
    return policy.observe(state, fin), dt, dt_succ


def aligned(state: TrackState) -> None:
    """Fit the odometry rotation: 6 steps of 1 m odometry-east, seen as 1 m north in UTM (a 90° turn)."""
    for k in range(1, 7):
        state.aligner.step(1.0, 0.0)
        state.aligner.add_fix(np.array([0.0, float(k)]))
    assert state.aligner.to_world(1.0, 0.0) == pytest.approx([0.0, 1.0])


# ---- modes and the track state ----------------------------------------------------------------------------


def test_each_mode_has_its_policy_and_only_gps_free_keeps_a_start():
    assert MODES == ("gps", "free")
    start = AcquisitionPrior(1.0, 2.0, 3.0)
    gps, free = policy_for("gps", CFG), policy_for("free", CFG)
    assert isinstance(gps, GpsPolicy) and isinstance(free, FreePolicy)
    assert gps.new_track(start).acquire is None  # GPS mode: each frame's fix is the prior
    assert free.new_track(start).acquire is start and free.new_track(None).acquire is None
    assert free.searches_without_prior and not gps.searches_without_prior


def test_track_state_clock_and_acceptance():
    state = TrackState.initial(CFG)
    assert not state.tracking and state.radius.scale == CFG.lambda_init
    assert state.advance(1.0) == (0.0, 0.0)  # the first frame: no Δt, the success clock starts here
    assert state.advance(1.2) == pytest.approx((0.2, 0.2))
    assert state.is_backwards(1.1) and not state.is_backwards(1.2)
    state.rejected.append((1.2, np.zeros(2)))
    state.accept(1.2, np.array([5.0, 6.0]), 2.0, 45.0, None, CFG.sigma_p0_m, with_odometry=False)
    assert state.tracking and state.kf.x.tolist() == [5.0, 6.0] and state.kf.sigma_m == pytest.approx(20.0)
    assert state.t_success == 1.2 and state.heading_deg == 45.0 and state.rejected == []
    assert state.radius.scale == pytest.approx(0.85) and len(state.pnp_motion.fixes) == 1
    assert len(state.aligner.pairs) == 0  # no odometry on that frame: nothing to pair
    assert state.advance(2.0) == pytest.approx((0.8, 0.8))
    post = state.kf.updated(np.array([7.0, 6.0]), 2.0)
    state.accept(2.0, np.array([7.0, 6.0]), 2.0, 50.0, post, CFG.sigma_p0_m, with_odometry=True)
    assert state.kf.x == pytest.approx(post[0]) and len(state.aligner.pairs) == 1


def test_a_confirmed_filter_starts_from_both_agreeing_positions():
    state = TrackState.initial(CFG)
    state.agreed = (1.0, np.array([0.0, 0.0]), 4.0)  # the pending position the second one confirmed
    state.accept(1.2, np.array([3.0, 0.0]), 3.0, 0.0, None, CFG.sigma_p0_m, with_odometry=False, v_max_mps=2.5)
    # P⁻ = 4² + (2.5·0.2)² = 16.25, gain 16.25 / (16.25 + 9), P⁺ = 16.25·9 / 25.25
    assert state.kf.x == pytest.approx([3.0 * 16.25 / 25.25, 0.0])
    assert state.kf.sigma_m == pytest.approx(math.sqrt(16.25 * 9.0 / 25.25)) and state.agreed is None


def test_track_state_records_the_latest_fix_and_the_odometry():
    state = TrackState.initial(CFG)
    state.observe(0.0, 0.0, (10.0, 20.0, 3.0), (1.0, 0.0))
    state.observe(0.2, 0.2, None, (0.5, 0.0))
    assert state.last_fix == (0.0, 10.0, 20.0, 3.0) and len(state.gps_motion.fixes) == 1
    assert state.aligner.odo_pos.tolist() == [1.5, 0.0] and state.aligner.odo_path_m == 1.5


# ---- confirmation (both modes) ------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", MODES)
def test_acquisition_needs_two_agreeing_pnp_positions(mode):
    policy, state = policy_for(mode, CFG), TrackState.initial(CFG)
    assert not policy.confirmed(state, 0.0, np.array([0.0, 0.0]))
    # reach after 0.4 s: 2.5·0.4 + 5 = 6 m
    assert not policy.confirmed(state, 0.4, np.array([6.1, 0.0]))  # too far: it becomes the pending one
    assert state.pending[0] == 0.4 and state.pending[1].tolist() == [6.1, 0.0]
    assert policy.confirmed(state, 0.8, np.array([6.1, 5.9]))  # 5.9 m from (6.1, 0) within 6 m
    assert state.pending is None
    assert not policy.confirmed(state, 1.0, np.array([0.0, 0.0]))
    assert not policy.confirmed(state, 1.0 + CFG.confirm_window_s + 0.1, np.array([0.0, 0.0]))  # too late
    # PnP positions of known σ_r: the reach grows by confirm_sigma_k·√(σ1² + σ2²) = 2·5 = 10 m
    assert not policy.confirmed(state, 10.0, np.array([0.0, 0.0]), 3.0)
    assert policy.confirmed(state, 10.2, np.array([15.4, 0.0]), 4.0)  # 15.4 <= 0.5 + 5 + 10
    assert state.agreed[0] == 10.0 and state.agreed[2] == 3.0  # the filter starts from both
    assert not policy.confirmed(state, 11.0, np.array([0.0, 0.0]), 3.0)
    assert not policy.confirmed(state, 11.2, np.array([15.6, 0.0]), 4.0)  # 15.6 > 15.5: and weaker, so it waits
    assert state.pending[0] == 11.0  # the stronger pending one stays (confirm_keep_stronger)
    assert policy.confirmed(state, 11.4, np.array([0.5, 0.0]), 3.0)
    assert not policy.confirmed(state, 12.0, np.array([0.0, 0.0]), 3.0)
    assert not policy.confirmed(state, 15.1, np.array([60.0, 0.0]), 4.0)  # the pending one expired: replaced
    assert state.pending[0] == 15.1
    paper = policy_for(mode, dataclasses.replace(CFG, confirm_window_s=0.0))
    fresh = TrackState.initial(CFG)
    assert paper.confirmed(fresh, 0.0, np.array([0.0, 0.0])) and fresh.pending is None  # the first one starts it


# ---- GPS mode ----------------------------------------------------------------------------------------------


def test_gps_prior_is_the_fix_or_the_latest_fix_aged_until_the_filter_exists():
    raw = dataclasses.replace(CFG, gps_prior_smoothing=False)  # the current reading, not the smoothed fixes
    policy, state = GpsPolicy(raw), TrackState.initial(raw)
    prior, _, _ = seen(policy, state, frame(0.0))
    assert prior.fix is None and policy.window(state, prior, 0.0) is None  # no fix yet, no filter: no prior
    prior, _, _ = seen(policy, state, frame(0.2, gps=(10.0, 20.0, 3.0)))
    assert prior.fix == (10.0, 20.0, 3.0)
    prior, _, _ = seen(policy, state, frame(0.6))  # 1 Hz GPS: σ 3 + 2.5·0.4 m
    assert prior.fix == pytest.approx((10.0, 20.0, 4.0)) and policy.aged_fix(state, 1.2) == pytest.approx(
        (10.0, 20.0, 5.5)
    )
    state.kf = KalmanFilter2D(np.array([11.0, 20.0]), 2.0)
    prior, _, _ = seen(policy, state, frame(0.8))
    assert prior.fix is None  # the filter holds: a frame without a fix searches around it
    held = GpsPolicy(dataclasses.replace(raw, hold_gps_fix=True))  # the paper: the latest fix, its own σ, always
    prior, _, _ = seen(held, state, frame(1.0))
    assert prior.fix == (10.0, 20.0, 3.0)


def test_gps_prior_until_the_filter_starts_is_the_smoothed_fixes():
    policy, state = GpsPolicy(CFG), TrackState.initial(CFG)
    prior, _, _ = seen(policy, state, frame(0.0, gps=(0.0, 0.0, 30.0)))
    assert prior.fix == pytest.approx((0.0, 0.0, 30.0))  # the first fix as it is
    # a frame without a fix: the walk (odometry 1 m) grows the variance by 1 m², the position stays
    prior, _, _ = seen(policy, state, frame(0.2, odo=(0.6, 0.8)))
    assert prior.fix == pytest.approx((0.0, 0.0, math.sqrt(901.0)))
    # the next fix, 20 m east, after a walk of v_max·Δt = 0.5 m (no odometry), at σ = 2 × 30
    # (gps_update_sigma_scale; within 3 s, no Huber weight): gain 901.25 / (901.25 + 3600)
    prior, _, _ = seen(policy, state, frame(0.4, gps=(20.0, 0.0, 30.0)))
    gain = 901.25 / (901.25 + 3600.0)
    assert prior.fix == pytest.approx((20.0 * gain, 0.0, math.sqrt(901.25 * (1 - gain))))
    # without odometry the walk is v_max·Δt: 0.5 m over 0.2 s
    before = prior.fix[2]
    prior, _, _ = seen(policy, state, frame(0.6))
    assert prior.fix[2] == pytest.approx(math.sqrt(before**2 + 0.5**2))
    state.kf = KalmanFilter2D(np.array([11.0, 20.0]), 2.0)  # once the filter holds: the frame's own fix, raw
    prior, _, _ = seen(policy, state, frame(0.8, gps=(5.0, 6.0, 30.0)))
    assert prior.fix == (5.0, 6.0, 30.0)
    assert state.gps_track.estimate()[0] != 5.0  # the smoothed track still took it


def test_gps_windows_by_hand():
    policy, state = GpsPolicy(CFG), TrackState.initial(CFG)
    w = policy.window(state, prior_of((10.0, 20.0, 5.0)), 0.0)
    assert w.centre.tolist() == [10.0, 20.0] and w.radius_m == pytest.approx(15.0 + 5.0)
    assert not w.along_streets and w.gate_m is None
    state.kf = KalmanFilter2D(np.array([10.0, 0.0]), 4.0)
    # fused: weights 16/25 and 9/25, σ = √(9·16/25) = 2.4 m
    w = policy.window(state, prior_of((0.0, 0.0, 3.0)), 0.0)
    assert w.centre == pytest.approx([3.6, 0.0]) and w.radius_m == pytest.approx(15.0 + 2.4)
    raw = GpsPolicy(dataclasses.replace(CFG, fuse_gps_prior=False)).window(state, prior_of((0.0, 0.0, 3.0)), 0.0)
    assert raw.centre.tolist() == [0.0, 0.0] and raw.radius_m == pytest.approx(18.0)
    state.radius.record(True)  # λ 0.85
    w = policy.window(state, prior_of(None), 0.0)  # no fix: around the filter
    assert w.centre.tolist() == [10.0, 0.0] and w.radius_m == pytest.approx(15.0 * 0.85 + 4.0)


def test_gps_gate_uses_the_tighter_of_fix_and_filter_sigma():
    policy, state = GpsPolicy(CFG), TrackState.initial(CFG)
    state.kf = KalmanFilter2D(np.zeros(2), 3.0)
    prev = np.array([1.0, 2.0])
    gate = policy.gate(state, prior_of((0.0, 0.0, 30.0), GpsMotion(None, 1.0)), prev, 0.2, 0.2, None)
    assert gate.reference is prev and gate.threshold_m == pytest.approx(3.0 + 1.5 * 0.2 + 22.0)  # σ_KF 3 < σ_GPS 30
    gate0 = policy.gate(state, prior_of((0.0, 0.0, 0.0), GpsMotion(None, 1.0)), prev, 0.2, 0.2, None)
    assert gate0.threshold_m == pytest.approx(0.0 + 0.3 + 22.0)  # a perfect fix
    paper = GpsPolicy(dataclasses.replace(CFG, gate_filter_sigma=False))
    gate = paper.gate(state, prior_of((0.0, 0.0, 30.0), GpsMotion(None, 1.0)), prev, 0.2, 0.2, None)
    assert gate.threshold_m == pytest.approx(30.0 + 0.3 + 22.0)
    state.kf = None  # no filter: from the fix, an unknown speed counting as v_max
    gate = policy.gate(state, prior_of((5.0, 6.0, 30.0)), None, 0.2, 0.2, None)
    assert gate.reference.tolist() == [5.0, 6.0] and gate.threshold_m == pytest.approx(30.0 + 2.5 * 0.2 + 22.0)
    assert gate.rejects(np.array([5.0, 6.0 + 53.0])) and not gate.rejects(np.array([5.0, 6.0 + 52.0]))
    assert not Gate(None, 0.0).rejects(np.array([1e6, 0.0]))  # no reference: nothing is gated


def test_gps_prediction_by_hand():
    policy, state = GpsPolicy(CFG), TrackState.initial(CFG)
    state.kf = KalmanFilter2D(np.zeros(2), 2.0)
    fin = frame(1.0)
    policy.predict(state, fin, prior_of(None, GpsMotion(90.0, 1.0)), 0.2, 0.2)  # 1 m/s due east for 0.2 s
    assert state.kf.x == pytest.approx([0.2, 0.0]) and state.kf.P[0, 0] == pytest.approx(4.0 + 0.5**2)
    policy.predict(state, fin, prior_of(None, GpsMotion(0.0, 9.0)), 0.2, 0.2)  # the speed clips to v_max
    assert state.kf.x == pytest.approx([0.2, 0.5])
    policy.predict(state, fin, prior_of(None, GpsMotion(None, 1.0)), 0.2, 0.2)  # no heading, no track: random walk
    assert state.kf.x == pytest.approx([0.2, 0.5]) and state.kf.P[0, 0] == pytest.approx(4.0 + 3 * 0.25)


def test_prediction_falls_back_to_the_pnp_track_when_the_gps_heading_is_untrusted():
    state = TrackState.initial(CFG)
    for k in range(26):  # 5 s walking due east at 1.4 m/s, positions with sigma_r = 2 m
        state.pnp_motion.add(0.2 * k, 1.4 * 0.2 * k, 0.0, 2.0)
    policy = GpsPolicy(CFG)
    untrusted = GpsMotion(None, None)
    m = policy.prediction_motion(state, 5.2, untrusted)
    assert m.heading_deg == pytest.approx(90.0, abs=1e-6) and m.speed_mps == pytest.approx(1.4, rel=1e-6)
    gps = GpsMotion(10.0, 1.0)
    assert policy.prediction_motion(state, 5.2, gps) is gps  # a trusted GPS heading wins
    assert policy.prediction_motion(state, 5.0 + CFG.heading_window_s + 0.1, untrusted) is untrusted  # stale
    off = GpsPolicy(dataclasses.replace(CFG, track_prediction=False))
    assert off.prediction_motion(state, 5.2, untrusted) is untrusted
    # GPS-free: the prediction is the odometry's, never the PnP track's
    state.kf = KalmanFilter2D(np.zeros(2), 2.0)
    FreePolicy(CFG).predict(state, frame(5.2), prior_of(None, untrusted), 0.2, 0.2)
    assert state.kf.x.tolist() == [0.0, 0.0]


def test_divergence_drops_the_filter_and_restarts_the_search():
    policy, state = GpsPolicy(CFG), TrackState.initial(CFG)
    state.pnp_motion.add(0.0, 120.0, 0.0, 2.0)
    state.radius.record(True)
    state.kf = KalmanFilter2D(np.array([120.0, 0.0]), 2.0)
    assert [policy.diverged(state, float(k), (0.0, 0.0, 30.0)) for k in range(3)] == [False, False, True]
    assert state.kf is None and len(state.pnp_motion.fixes) == 0 and state.radius.scale == CFG.lambda_init
    assert len(state.gps_check.offsets) == 0


def test_gps_track_is_lost_only_by_frames_with_their_own_fix():
    policy, state = GpsPolicy(CFG), TrackState.initial(CFG)
    state.kf = KalmanFilter2D(np.array([120.0, 0.0]), 2.0)
    assert not any(policy.track_lost(state, frame(float(k)), 100.0) for k in range(5))  # no fix: never, any Δt
    assert len(state.gps_check.offsets) == 0
    lost = [policy.track_lost(state, frame(float(k), gps=(0.0, 0.0, 30.0)), 0.0) for k in range(3)]
    assert lost == [False, False, True] and not state.tracking
    assert not policy.rejected(state, 3.0, np.array([0.0, 0.0]))  # a gate rejection never loses a GPS track


# ---- GPS-free ----------------------------------------------------------------------------------------------


def test_free_windows_by_hand():
    policy, state = FreePolicy(CFG), TrackState.initial(CFG, AcquisitionPrior(100.0, 200.0, 10.0, 0.0))
    prior, _, _ = seen(policy, state, frame(2.0))
    assert prior.fix is None and prior.motion == GpsMotion(None, None)
    # acquiring, 2 s after the start held: growth 5 m; radius 38 + 1.5·10 + 5, gate 1.5·10 + 5 + 22
    w = policy.window(state, prior, 2.0)
    assert w.centre.tolist() == [100.0, 200.0] and w.radius_m == pytest.approx(58.0) and w.gate_m == pytest.approx(42.0)
    assert not w.along_streets
    frozen = FreePolicy(dataclasses.replace(CFG, acquire_window_growth=False)).window(state, prior, 2.0)
    assert frozen.radius_m == pytest.approx(53.0) and frozen.gate_m == pytest.approx(42.0)
    k3 = dataclasses.replace(CFG, start_sigma_k=3.0)
    wide = FreePolicy(k3).window(TrackState.initial(k3, AcquisitionPrior(100.0, 200.0, 10.0, 0.0)), prior, 2.0)
    assert wide.radius_m == pytest.approx(73.0) and wide.gate_m == pytest.approx(57.0)  # 38 + 3·10 + 5, 3·10 + 5 + 22
    state.kf = KalmanFilter2D(np.array([5.0, 5.0]), 2.0)
    state.radius.record(False)  # λ 1.3
    w = policy.window(state, prior, 2.0)  # tracking: 38·λ around the filter, along the streets
    assert w.centre.tolist() == [5.0, 5.0] and w.radius_m == pytest.approx(38.0 * 1.3)
    assert w.along_streets and w.gate_m is None
    kidnapped = TrackState.initial(CFG)
    assert policy.window(kidnapped, prior, 2.0) is None  # nothing to centre on: the whole database


def test_free_gates_by_hand():
    policy, state = FreePolicy(CFG), TrackState.initial(CFG)
    acquiring = SearchWindow(np.array([100.0, 200.0]), 73.0, gate_m=57.0)
    gate = policy.gate(state, prior_of(None), None, 0.2, 2.0, acquiring)
    assert gate.reference.tolist() == [100.0, 200.0] and gate.threshold_m == 57.0
    prev = np.array([1.0, 1.0])
    gate = policy.gate(state, prior_of(None), prev, 0.2, 0.4, SearchWindow(prev, 38.0, along_streets=True))
    assert gate.reference is prev and gate.threshold_m == pytest.approx(2.5 * 0.4 + 22.0)  # v_max·Δt_succ + 22
    assert not policy.gate(state, prior_of(None), None, 0.2, 0.4, None).rejects(np.array([1e6, 0.0]))  # kidnapped


def test_free_start_is_anchored_and_carried_along_the_odometry_while_acquiring():
    policy, state = FreePolicy(CFG), TrackState.initial(CFG, AcquisitionPrior(100.0, 200.0, 10.0))
    seen(policy, state, frame(3.0, odo=(1.0, 0.0)))
    assert state.acquire == AcquisitionPrior(100.0, 200.0, 10.0, 3.0)  # t0: the first frame; no alignment yet
    aligned(state)
    seen(policy, state, frame(3.2, odo=(1.0, 0.0)))
    assert state.acquire == AcquisitionPrior(100.0, 201.0, 10.0, 3.0)  # odometry east is UTM north
    state.kf = KalmanFilter2D(np.zeros(2), 2.0)
    seen(policy, state, frame(3.4, odo=(1.0, 0.0)))
    assert state.acquire.northing == 201.0  # tracking: the acquisition prior is not used, not moved


def test_free_prediction_by_hand():
    policy, state = FreePolicy(CFG), TrackState.initial(CFG)
    aligned(state)
    state.kf = KalmanFilter2D(np.zeros(2), 2.0)
    policy.predict(state, frame(1.0, odo=(2.0, 0.0)), prior_of(None), 0.2, 0.2)
    assert state.kf.x == pytest.approx([0.0, 2.0]) and state.kf.P[0, 0] == pytest.approx(4.0 + 0.2**2)
    policy.predict(state, frame(1.2), prior_of(None), 0.2, 0.8)  # no odometry: σ_q = 2.5·√(0.8·0.2) = 1 m
    assert state.kf.x == pytest.approx([0.0, 2.0]) and state.kf.P[0, 0] == pytest.approx(4.04 + 1.0)


def tracking_state(t_success: float = 0.0) -> TrackState:
    state = TrackState.initial(CFG)
    state.kf = KalmanFilter2D(np.zeros(2), 2.0)
    state.t_success = t_success
    state.pnp_motion.add(t_success, 0.0, 0.0, 2.0)
    return state


def test_free_track_is_lost_after_lost_after_s_without_a_success():
    policy = FreePolicy(CFG)
    state = tracking_state()
    assert not policy.track_lost(state, frame(8.0), 8.0) and state.tracking  # not beyond 8 s yet
    assert policy.track_lost(state, frame(8.2), 8.2)
    # re-acquired from the filter's last position, σ = σ_KF + v_max·Δt_succ = 2 + 2.5·8.2
    assert not state.tracking and state.pending is None and len(state.pnp_motion.fixes) == 0
    assert state.acquire == AcquisitionPrior(0.0, 0.0, pytest.approx(2.0 + 2.5 * 8.2), 8.2)
    never = FreePolicy(dataclasses.replace(CFG, lost_after_s=0.0))
    assert not never.track_lost(tracking_state(), frame(100.0), 100.0)


def test_free_track_is_lost_after_four_agreeing_rejections():
    policy = FreePolicy(CFG)
    state = tracking_state()
    z = np.array([60.0, 0.0])
    lost = [policy.rejected(state, t, z) for t in (1.0, 1.2, 1.4, 1.6)]
    assert lost == [False, False, False, True] and not state.tracking and state.rejected == []
    # σ = σ_KF + v_max·Δt_succ + |seen − x̂| / k = 2 + 2.5·1.6 + 60/1.5
    assert state.acquire == AcquisitionPrior(0.0, 0.0, pytest.approx(46.0), 1.6)
    assert not policy.rejected(state, 1.8, z) and state.rejected == []  # acquiring: no run is counted


def test_free_track_survives_rejections_that_disagree():
    policy = FreePolicy(CFG)
    state = tracking_state()
    places = [np.array([60.0, 0.0]), np.array([120.0, 0.0])]
    assert not any(policy.rejected(state, 1.0 + 0.2 * k, places[k % 2]) for k in range(8))
    assert state.tracking and len(state.rejected) == 4  # the last four only
    # each within 2.5·Δt + 5 m of the latest: a place 1 m further on each frame agrees, 6 m further does not
    for step, lost in ((1.0, True), (6.0, False)):
        state = tracking_state()
        run = [policy.disowned(state, 1.0 + 0.2 * k, np.array([60.0 + step * k, 0.0])) for k in range(4)]
        assert run == [False, False, False, lost]
    off = FreePolicy(dataclasses.replace(CFG, lost_rejections=0))
    state = tracking_state()
    assert not any(off.rejected(state, 1.0 + 0.2 * k, places[0]) for k in range(8)) and state.tracking


def test_free_lost_track_widens_with_time_since_the_loss():
    """Re-acquiring, the window grows at v_max from the time of the loss (`AcquisitionPrior.t`)."""
    policy = FreePolicy(CFG)
    state = tracking_state()
    policy.track_lost(state, frame(10.0), 10.0)
    sigma = 2.0 + 2.5 * 10.0
    for t, growth in ((10.0, 0.0), (12.0, 5.0)):
        w = policy.window(state, prior_of(None), t)
        assert w.radius_m == pytest.approx(38.0 + CFG.start_sigma_k * sigma + growth)
        assert w.gate_m == pytest.approx(CFG.start_sigma_k * sigma + growth + 22.0)
    assert math.isclose(state.acquire.t, 10.0)


# ---- SpotterGPS: odometry prediction and the GPS fix as a measurement -------------------------------------------


def test_gps_prediction_follows_the_aligned_odometry_when_the_frame_has_it():
    policy, state = GpsPolicy(CFG), TrackState.initial(CFG)
    aligned(state)  # odometry-east is UTM-north
    state.kf = KalmanFilter2D(np.zeros(2), 2.0)
    east = prior_of(None, GpsMotion(90.0, 1.0))  # a trusted GPS heading due east: the odometry wins over it
    policy.predict(state, frame(1.0, odo=(0.3, 0.0)), east, 0.2, 0.2)
    assert state.kf.x == pytest.approx([0.0, 0.3]) and state.kf.P[0, 0] == pytest.approx(4.0 + 0.2**2)
    policy.predict(state, frame(1.2), east, 0.2, 0.2)  # a frame without odometry: the GPS heading, σ_q = v_max·Δt
    assert state.kf.x == pytest.approx([0.2, 0.3]) and state.kf.P[0, 0] == pytest.approx(4.0 + 0.04 + 0.25)
    paper = GpsPolicy(dataclasses.replace(CFG, gps_odometry_prediction=False))
    paper.predict(state, frame(1.4, odo=(0.3, 0.0)), east, 0.2, 0.2)
    assert state.kf.x == pytest.approx([0.4, 0.3])


def test_gps_prediction_without_an_alignment_keeps_the_gps_heading():
    policy, state = GpsPolicy(CFG), TrackState.initial(CFG)
    state.kf = KalmanFilter2D(np.zeros(2), 2.0)
    policy.predict(state, frame(1.0, odo=(0.3, 0.0)), prior_of(None, GpsMotion(0.0, 1.0)), 0.2, 0.2)
    assert state.kf.x == pytest.approx([0.0, 0.2])


def test_the_heading_bootstrapped_alignment_moves_the_gps_free_filter_only():
    def bootstrapped() -> TrackState:  # 1 m walked odometry-east, the camera looking due north: R_odo 90°
        state = TrackState.initial(CFG)
        for _ in range(5):
            state.aligner.step(0.2, 0.0)
        state.accept(1.0, np.zeros(2), 2.0, 0.0, None, CFG.sigma_p0_m, with_odometry=True)
        assert not state.aligner.fitted and state.aligner.to_world(1.0, 0.0) == pytest.approx([0.0, 1.0])
        return state

    free = bootstrapped()
    FreePolicy(CFG).predict(free, frame(1.2, odo=(0.3, 0.0)), prior_of(None), 0.2, 0.2)
    assert free.kf.x == pytest.approx([0.0, 0.3])  # GPS-free walks on with its walker
    gps = bootstrapped()
    GpsPolicy(CFG).predict(gps, frame(1.2, odo=(0.3, 0.0)), prior_of(None, GpsMotion(90.0, 1.0)), 0.2, 0.2)
    assert gps.kf.x == pytest.approx([0.2, 0.0])  # SpotterGPS waits for the fitted R_odo: the GPS heading


def carried_walk(mode: str, seconds: float) -> tuple:
    """A pending PnP position at the origin (σ_r 3 m, the camera looking due north), then `seconds` of walking 0.3 m
    per 0.2 s frame odometry-east (no R_odo yet): the policy and the state."""
    policy, state = policy_for(mode, CFG), TrackState.initial(CFG)
    seen(policy, state, frame(0.0))
    assert not policy.confirmed(state, 0.0, np.zeros(2), 3.0, 0.0)
    for k in range(1, round(seconds / 0.2) + 1):
        seen(policy, state, frame(0.2 * k, odo=(0.3, 0.0)))
    return policy, state


def test_gps_free_carries_a_pending_position_along_the_odometry():
    # after 1.2 m the walk's direction (odometry-east) is turned onto the pending frame's heading (north); after 5 s
    # (7.5 m) the pending position is carried to (0, 7.5) with 3.75 m more reach: 5 + 2·√(3² + 3²) + 3.75 = 17.24 m
    policy, state = carried_walk("free", 5.0)
    where, extra = policy.carried(state, 5.0)
    assert where == pytest.approx([0.0, 7.5]) and extra == pytest.approx(3.75)
    assert policy.confirmed(state, 5.0, np.array([0.0, 17.5]), 3.0, 0.0)  # 10 m from it, 5 s after it
    assert state.agreed[0] == 5.0 and state.agreed[1] == pytest.approx([0.0, 7.5])
    assert state.agreed[2] == pytest.approx(6.75)
    policy, state = carried_walk("free", 5.0)
    assert not policy.confirmed(state, 5.0, np.array([17.5, 7.5]), 3.0, 0.0)  # 17.5 m east of it: the new pending
    assert state.pending[0] == 5.0
    policy, state = carried_walk("free", CFG.confirm_odometry_s + 0.2)  # carried for at most confirm_odometry_s
    assert policy.carried(state, CFG.confirm_odometry_s + 0.2) is None
    policy, state = carried_walk("gps", 5.0)  # SpotterGPS does not carry it
    assert policy.carried(state, 5.0) is None
    assert not policy.confirmed(state, 5.0, np.array([0.0, 7.5]), 3.0, 0.0)


def test_gps_fix_of_the_frame_is_fused_into_the_filter():
    plain = dataclasses.replace(CFG, innovation_huber_k=0.0, gps_update_sigma_scale=1.0)
    state = TrackState.initial(plain)
    state.kf = KalmanFilter2D(np.zeros(2), 2.0)  # P = 4 I
    GpsPolicy(plain).measure(state, frame(1.0, gps=(10.0, 0.0, 2.0)))  # gain 4 / (4 + 4) = 0.5
    assert state.kf.x == pytest.approx([5.0, 0.0]) and state.kf.P[0, 0] == pytest.approx(2.0)
    scaled = GpsPolicy(dataclasses.replace(plain, gps_update_sigma_scale=1.5))  # σ 3: gain 2 / (2 + 9)
    scaled.measure(state, frame(1.2, gps=(16.0, 0.0, 2.0)))
    assert state.kf.x == pytest.approx([5.0 + 11.0 * 2.0 / 11.0, 0.0]) and state.kf.P[0, 0] == pytest.approx(18 / 11)
    before = state.kf.x.copy()
    GpsPolicy(CFG).measure(state, frame(1.4))  # no fix of its own: nothing is fused
    GpsPolicy(dataclasses.replace(CFG, gps_update=False)).measure(state, frame(1.6, gps=(0.0, 0.0, 2.0)))
    FreePolicy(CFG).measure(state, frame(1.8, gps=(0.0, 0.0, 2.0)))  # GPS-free never reads a fix
    assert state.kf.x.tolist() == before.tolist()


def test_gps_fix_is_fused_at_twice_its_sigma_and_down_weighted_far_off_the_filter():
    assert CFG.gps_update_sigma_scale == 2.0 and CFG.innovation_huber_k == 3.0
    state = TrackState.initial(CFG)
    state.kf = KalmanFilter2D(np.zeros(2), 4.0)  # P = 16 I
    GpsPolicy(CFG).measure(state, frame(1.0, gps=(6.0, 0.0, 1.5)))  # σ 3, within 3·5 m: gain 16 / (16 + 9)
    assert state.kf.x == pytest.approx([6.0 * 16 / 25, 0.0]) and state.kf.P[0, 0] == pytest.approx(16 * 9 / 25)
    state.kf = KalmanFilter2D(np.zeros(2), 4.0)  # fix σ 1.5 -> 3: s = 5, beyond k·s = 15 m its σ grows
    GpsPolicy(CFG).measure(state, frame(1.2, gps=(60.0, 0.0, 1.5)))  # σ 3 · 60 / 15 = 12: gain 16 / (16 + 144)
    assert state.kf.x == pytest.approx([6.0, 0.0]) and state.kf.P[0, 0] == pytest.approx(16 * 144 / 160)
