"""The frame memo: runs over the same frames reuse features, verifications and poses, and only the priors differ."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from spotter.bench.runner import NATIVE, SequenceRun, variant_memo
from spotter.bench.scoring import pooled_scores
from spotter.localize.engine import FrameInput, FrameResult
from spotter.localize.memo import FrameMemo
from spotter.localize.output import write_all
from tests.test_localize_engine import Replay, World, build_tile, make_localizer, walk


@pytest.fixture(scope="module")
def world():
    return World()


@pytest.fixture(scope="module")
def tile(world):
    return build_tile(world)


def _run(tile, replay, frames, truth, shift: float, memo: FrameMemo | None) -> list[FrameResult]:
    loc = make_localizer(tile, replay, "gps")
    loc.memo = memo
    return [
        loc.process(FrameInput(str(k), t, img, (C[0] + shift, C[1] - shift, 5.0)))
        for (k, t, img), C in zip(frames, truth, strict=True)
    ]


def _positions(results: list[FrameResult]) -> list[tuple]:
    return [(r.status, r.inliers, r.pnp_easting, r.pnp_northing, r.easting, r.northing) for r in results]


def test_a_second_run_over_the_same_frames_reuses_every_stage(world, tile):
    replay = Replay()
    frames, truth = walk(world, replay, 10)
    memo = FrameMemo()
    first = _run(tile, replay, frames, truth, 0.0, memo)
    stored, misses = len(memo), memo.misses
    # every frame: its features, at least one verified candidate and its pose
    assert misses == stored >= 3 * len(frames) and memo.hits == 0
    again = _run(tile, replay, frames, truth, 0.0, memo)
    assert memo.misses == misses and len(memo) == stored  # nothing new was computed
    assert _positions(again) == _positions(first)


def test_a_variant_with_other_gps_gets_the_same_poses_as_a_fresh_run(world, tile):
    replay = Replay()
    frames, truth = walk(world, replay, 10)
    memo = FrameMemo()
    _run(tile, replay, frames, truth, 0.0, memo)
    hits = memo.hits
    shifted = _run(tile, replay, frames, truth, 3.0, memo)
    fresh = _run(tile, replay, frames, truth, 3.0, None)
    assert memo.hits > hits + len(frames)  # the features of every frame, and verifications
    for a, b, C in zip(shifted, fresh, truth, strict=True):
        assert a.status == b.status and a.inliers == b.inliers
        assert math.hypot(a.pnp_easting - C[0], a.pnp_northing - C[1]) < 0.5
        assert math.hypot(a.pnp_easting - b.pnp_easting, a.pnp_northing - b.pnp_northing) < 0.01


def _run_of(variant: str, native_key: str) -> SequenceRun:
    folder = Path("/nonexistent") / variant
    return SequenceRun("set", "seq_000", variant, folder, f"{native_key}-{variant}", folder, native_key)


def test_variants_of_one_sequence_share_a_memo_per_database_and_native_runs_get_none():
    memos: dict = {}
    assert variant_memo(memos, _run_of(NATIVE, "a"), "db1") is None
    m1 = variant_memo(memos, _run_of("noise-5", "a"), "db1")
    assert variant_memo(memos, _run_of("sigma-30", "a"), "db1") is m1
    m2 = variant_memo(memos, _run_of("noise-5", "a"), "db2")
    assert m2 is not m1 and len(memos) == 2
    m3 = variant_memo(memos, _run_of("noise-5", "b"), "db1")  # the next sequence: the previous one's memos go
    assert m3 is not m1 and list(memos) == [("b", "db1")]


def test_an_untimed_run_has_no_fps(tmp_path):
    gt = tmp_path / "gt.csv"
    gt.write_text("frame,t,lat,lon,heading_deg\n0,0.0,60.17,24.94,0.0\n1,0.2,60.17,24.94,0.0\n")
    timed = [
        FrameResult(str(k), 0.2 * k, 385_000.0, 6_671_000.0, 0.0, "localized", ms={"features": 50.0}) for k in (0, 1)
    ]
    untimed = [FrameResult(r.frame, r.t, r.easting, r.northing, 0.0, "localized") for r in timed]
    write_all(tmp_path / "timed.csv", timed, 32635)
    write_all(tmp_path / "untimed.csv", untimed, 32635)
    assert pooled_scores([(tmp_path / "timed.csv", gt)])["fps"] == 20.0
    scores = pooled_scores([(tmp_path / "untimed.csv", gt)])
    assert scores["fps"] is None and scores["ms_per_stage"] is None and scores["frames"] == 2
    assert np.isfinite(scores["ape_mean"])
