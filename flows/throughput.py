"""How well a build used its workers: CPU seconds per viewpoint (overall and per stage), busy share, orchestration.

Computed from the build flow's summary (its wall time, the codebook wait, each tile task's wall and CPU seconds
and CPU seconds per stage) and the number of workers; `spotter build` prints it and benchmarks record it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any


@dataclass(frozen=True)
class BuildThroughput:
    """One build's use of its workers.

    busy_share: the tasks' wall time (tiles, and the flow's wait for the codebook, which runs alone) over
    workers x the flow's wall time. orchestration_share: the flow's wall time not covered by tasks spread over the
    workers, (flow_s - task_s / workers) / flow_s = 1 - busy_share: setup, scheduling, publishing, and workers
    idle while the codebook trains or the last tiles finish. cpu_share: the tile tasks' CPU time (all threads of
    the worker during the task) over workers x the flow's wall time.
    """

    workers: int
    flow_s: float
    codebook_s: float
    tile_task_s: float
    tile_task_cpu_s: float
    viewpoints: int
    viewpoints_per_s: float
    cpu_s_per_viewpoint: float | None
    busy_share: float
    orchestration_share: float
    cpu_share: float
    stage_cpu_s_per_viewpoint: dict[str, float]

    def to_dict(self) -> dict[str, Any]:
        """Rounded values for the build summary's JSON."""
        d = asdict(self)
        for k, v in d.items():
            if isinstance(v, float):
                d[k] = round(v, 4)
        d["stage_cpu_s_per_viewpoint"] = {k: round(v, 4) for k, v in self.stage_cpu_s_per_viewpoint.items()}
        return d


def build_throughput(summary: dict[str, Any], workers: int) -> BuildThroughput:
    """The throughput of a build flow's `summary` (`build_region`'s return value) run on `workers` workers."""
    built = summary["built"]
    flow_s = max(float(summary["flow_s"]), 1e-9)
    codebook_s = float(summary.get("codebook_s", 0.0))
    task_s = sum(b["seconds"] for b in built)
    cpu_s = sum(b["cpu_seconds"] for b in built)
    n = int(sum(b["viewpoints"] for b in built))
    stages: dict[str, float] = {}
    for b in built:
        for stage, sec in b.get("stage_cpu_seconds", {}).items():
            stages[stage] = stages.get(stage, 0.0) + sec
    if built and all("stage_cpu_seconds" in b for b in built):
        stages["other"] = cpu_s - sum(stages.values())
    busy = (task_s + codebook_s) / (max(workers, 1) * flow_s)
    return BuildThroughput(
        workers=workers,
        flow_s=flow_s,
        codebook_s=codebook_s,
        tile_task_s=task_s,
        tile_task_cpu_s=cpu_s,
        viewpoints=n,
        viewpoints_per_s=n / flow_s,
        cpu_s_per_viewpoint=cpu_s / n if n else None,
        busy_share=busy,
        orchestration_share=1.0 - busy,
        cpu_share=cpu_s / (max(workers, 1) * flow_s),
        stage_cpu_s_per_viewpoint={k: v / n for k, v in stages.items()} if n else {},
    )
