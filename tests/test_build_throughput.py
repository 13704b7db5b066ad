"""The build summary's throughput block: CPU-s per viewpoint, per stage, busy and orchestration shares."""

import pytest

from spotter.flows.throughput import build_throughput


def _tile(seconds, cpu, viewpoints, stages):
    return {"seconds": seconds, "cpu_seconds": cpu, "viewpoints": viewpoints, "stage_cpu_seconds": stages}


def test_shares_and_per_viewpoint_costs_of_a_two_worker_build():
    summary = {
        "flow_s": 10.0,
        "codebook_s": 2.0,
        "built": [
            _tile(6.0, 5.0, 20, {"fetch": 2.0, "extract": 1.0}),
            _tile(8.0, 7.0, 30, {"fetch": 3.0, "extract": 2.0}),
        ],
    }
    t = build_throughput(summary, workers=2)
    assert t.viewpoints == 50 and t.viewpoints_per_s == pytest.approx(5.0)
    assert t.cpu_s_per_viewpoint == pytest.approx(12.0 / 50)
    assert t.busy_share == pytest.approx((6 + 8 + 2) / 20) and t.orchestration_share == pytest.approx(0.2)
    assert t.cpu_share == pytest.approx(12 / 20)
    assert t.stage_cpu_s_per_viewpoint == pytest.approx({"fetch": 0.1, "extract": 0.06, "other": 0.08})
    assert t.to_dict()["busy_share"] == 0.8


def test_a_build_with_nothing_to_do():
    t = build_throughput({"flow_s": 1.5, "codebook_s": 0.5, "built": []}, workers=2)
    assert t.viewpoints == 0 and t.cpu_s_per_viewpoint is None and t.stage_cpu_s_per_viewpoint == {}
    assert t.busy_share == pytest.approx(0.5 / 3.0)
