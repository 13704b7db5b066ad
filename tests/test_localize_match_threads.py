"""Candidates verified on threads (`localizer.match_threads`): the same verified list, in similarity order, with the
early stop applied per batch as when they are verified one after the other."""

from __future__ import annotations

import dataclasses
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest
from test_localize_engine import K, Replay, World, build_tile, make_localizer, walk

from spotter.config import LocalizerConfig
from spotter.errors import InputError
from spotter.localize import verify
from spotter.localize.engine import FrameInput, Localizer


def _stub_localizer(cfg: LocalizerConfig, inliers: list[int]) -> tuple[Localizer, list[tuple[int, str]]]:
    """A Localizer whose verification of row r returns `inliers[r]` inliers (after a short sleep, so threads
    overlap) and records (row, thread name)."""
    loc = Localizer.__new__(Localizer)
    loc.cfg, loc.K, loc.memo = cfg, K, None
    calls: list[tuple[int, str]] = []

    def fake_verify(tile, v, feats, qsize, row, sim):
        calls.append((row, threading.current_thread().name))
        time.sleep(0.002 * (row % 3))
        n = inliers[row]
        idx = np.arange(n, dtype=np.int64)
        return verify.Verified(row, sim, idx, idx.copy(), np.ones(n, np.float32), n)

    loc._verify = fake_verify
    return loc, calls


def _match(cfg: LocalizerConfig, inliers: list[int]) -> tuple[list[tuple[int, int]], list[tuple[int, str]]]:
    loc, calls = _stub_localizer(cfg, inliers)
    n = len(inliers)
    index = SimpleNamespace(tiles=[None], tile=np.zeros(n, np.int64), local=np.arange(n))
    rows = np.arange(n, dtype=np.int64)
    out = loc._match(index, None, rows, np.linspace(1.0, 0.5, n).astype(np.float32))
    return [(v.row, v.inliers) for v in out], calls


# (inliers per candidate in similarity order, batch size, candidates the early stop keeps)
CASES = [
    ([50, 60, 5, 0, 70, 80], 3, 3),  # two strong ones in the first batch: stop after it
    ([50, 0, 5, 0, 70, 80, 90], 3, 6),  # the second strong one in batch 2
    ([0, 0, 0, 0, 0, 0, 0], 3, 7),  # never: every candidate
    ([45, 45, 45, 45], 2, 2),
    ([0, 41, 0, 0, 40, 0, 0, 0, 0, 0], 4, 8),
    ([90], 3, 1),
]


@pytest.mark.parametrize(("inliers", "batch", "kept"), CASES)
@pytest.mark.parametrize("threads", [2, 3])
def test_threaded_verification_equals_the_serial_list(inliers, batch, kept, threads):
    cfg = LocalizerConfig(batch_size=batch, early_stop_candidates=2, early_stop_inliers=40)
    serial, serial_calls = _match(dataclasses.replace(cfg, match_threads=1), inliers)
    threaded, calls = _match(dataclasses.replace(cfg, match_threads=threads), inliers)
    assert serial == [(r, inliers[r]) for r in range(kept)]
    assert threaded == serial
    assert [r for r, _ in serial_calls] == list(range(kept))
    assert all(name == threading.current_thread().name for _, name in serial_calls)
    assert len(inliers) == 1 or all(name.startswith("spotter-match") for _, name in calls)
    # begun beyond the stop: at most one candidate per other thread
    assert kept <= len(calls) <= min(len(inliers), kept + threads - 1)


def test_negative_match_threads_is_refused():
    with pytest.raises(InputError, match="^localizer.match_threads must be 0 \\(one per core\\) or more, got -1$"):
        make_localizer(build_tile(World(n=200)), Replay(), "gps", cfg=LocalizerConfig(match_threads=-1))


def test_a_walk_gives_the_same_records_serial_and_threaded():
    world = World()
    tile = build_tile(world)
    replay = Replay()
    frames, truth = walk(world, replay, 8)
    rng = np.random.default_rng(3)
    fixes = [(C[0] + rng.normal(0, 4), C[1] + rng.normal(0, 4), 5.0) for C in truth]
    records = {}
    for threads in (1, 2):
        loc = make_localizer(tile, replay, "gps", cfg=LocalizerConfig(match_threads=threads))
        out = [loc.process(FrameInput(str(k), t, img, gps)) for (k, t, img), gps in zip(frames, fixes, strict=True)]
        records[threads] = [dataclasses.replace(r, ms={}) for r in out]
    assert records[1] == records[2]
    assert [r.status for r in records[2]] == ["unconfirmed"] + ["localized"] * 7
