"""The build summary's throughput block on hand-built timelines: CPU-s per viewpoint, shares, the workers' idle time."""

import pytest

from spotter.flows.build_region import longest_first
from spotter.flows.throughput import alone_s, build_throughput, worker_idle

T0 = 1_000_000.0  # the flow's start, epoch seconds


def _span(task, worker, start, end, cpu=None, **extra):
    return {
        "task": task,
        "worker": worker,
        "started_at": T0 + start,
        "ended_at": T0 + end,
        "seconds": end - start,
        "cpu_seconds": (end - start) if cpu is None else cpu,
        **extra,
    }


def _tile(tile_id, spans, viewpoints, stages):
    return {
        "tile_id": tile_id,
        "seconds": sum(s["seconds"] for s in spans),
        "cpu_seconds": sum(s["cpu_seconds"] for s in spans),
        "viewpoints": viewpoints,
        "stage_cpu_seconds": stages,
    }


def test_a_codebook_trained_while_the_other_worker_extracts():
    # w1 trains the codebook 0.5-3.0 s, then extracts b 3.5-7 and finishes it 7.5-8; w2 extracts a 1-4, finishes
    # it 4-5 and is idle until the flow ends at 10 s. The codebook runs alone 0.5-1 s.
    spans = {
        "a": [_span("tile", "w2", 1.0, 4.0, 2.5), _span("tile", "w2", 4.0, 5.0, 1.0)],
        "b": [_span("tile", "w1", 3.5, 7.0, 3.0), _span("tile", "w1", 7.5, 8.0, 0.5)],
    }
    codebook = _span("codebook", "w1", 0.5, 3.0, 2.0)
    summary = {
        "flow_s": 10.0,
        "flow_started_at": T0,
        "built": [
            _tile("a", spans["a"], 20, {"fetch": 2.0, "extract": 1.0}),
            _tile("b", spans["b"], 30, {"fetch": 2.5, "extract": 0.5}),
        ],
        "timeline": [codebook, *spans["a"], *spans["b"]],
    }
    t = build_throughput(summary, workers=2, startup_s=2.5)
    assert t.viewpoints == 50 and t.viewpoints_per_s == pytest.approx(5.0)
    assert t.viewpoints_per_s_run == pytest.approx(50 / 12.5)
    assert t.cpu_s_per_viewpoint == pytest.approx(7.0 / 50) and t.codebook_cpu_s == pytest.approx(2.0)
    busy_s = 4.0 + 4.0 + 2.5  # the tiles' tasks and the codebook's
    assert t.busy_share == pytest.approx(busy_s / 20) and t.orchestration_share == pytest.approx(1 - busy_s / 20)
    assert t.codebook_s == pytest.approx(2.5) and t.codebook_alone_s == pytest.approx(0.5)
    # idle worker-seconds: lead-in w1 0.5 + w2 1.0, between w1 0.5 + 0.5, tail w1 2 + w2 5
    assert (t.idle_lead_in_s, t.idle_between_s, t.idle_tail_s, t.idle_unused_s) == pytest.approx((1.5, 1.0, 7.0, 0))
    assert busy_s + t.idle_lead_in_s + t.idle_between_s + t.idle_tail_s == pytest.approx(2 * 10.0)
    assert t.cpu_share == pytest.approx((7.0 + 2.0) / 20)
    assert t.stage_cpu_s_per_viewpoint == pytest.approx({"fetch": 0.09, "extract": 0.03, "other": 0.02})
    assert t.to_dict()["busy_share"] == 0.525


def test_a_worker_that_ran_nothing_is_idle_the_whole_flow():
    idle = worker_idle([_span("tile", "w1", 0.0, 4.0)], workers=3, flow_start=T0, flow_s=5.0)
    assert (idle.lead_in_s, idle.between_s, idle.tail_s, idle.unused_s) == (0.0, 0.0, 1.0, 10.0)


def test_the_codebooks_time_alone_counts_each_overlap_once():
    codebook = _span("codebook", "w1", 0.0, 10.0)
    tiles = [_span("tile", "w2", 2.0, 5.0), _span("tile", "w3", 4.0, 6.0), _span("tile", "w2", 9.0, 12.0)]
    assert alone_s(codebook, tiles) == pytest.approx(10.0 - 4.0 - 1.0)
    assert alone_s(codebook, []) == pytest.approx(10.0)


def test_a_build_with_nothing_to_do():
    t = build_throughput({"flow_s": 1.5, "flow_started_at": T0, "built": [], "timeline": []}, workers=2)
    assert t.viewpoints == 0 and t.cpu_s_per_viewpoint is None and t.stage_cpu_s_per_viewpoint == {}
    assert t.busy_share == 0 and t.idle_unused_s == pytest.approx(3.0) and t.codebook_alone_s == 0


def test_tiles_run_longest_first():
    groups = {"t1": [0] * 3, "t2": [0] * 9, "t3": [0] * 3, "t4": [0] * 5}
    assert longest_first(["t1", "t2", "t3", "t4"], groups) == ["t2", "t4", "t1", "t3"]
    assert longest_first(["t3", "t1"], groups) == ["t1", "t3"]
