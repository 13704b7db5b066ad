"""How well a build used its workers: CPU seconds per viewpoint (overall and per stage), busy share, idle time.

Computed from the build flow's summary (its wall time and the `timeline` of its tasks' intervals on the workers:
the codebook training and each tile's task or extract and finish tasks, each timed inside the task) and the number
of workers; `spotter build` prints it and benchmarks record it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any


@dataclass(frozen=True)
class BuildThroughput:
    """One build's use of its workers.

    busy_share: the tasks' wall time (every task on the timeline: the codebook training and the tiles' tasks,
    each timed inside the task, so Prefect's and Dask's work around a task is not in it) over workers x the flow's
    wall time. orchestration_share = 1 - busy_share: the workers' idle share of the flow, split (in worker-seconds)
    into `idle_lead_in_s` (from the flow's start to each worker's first task: planning, submission, a worker's
    task start-up), `idle_between_s` (between two tasks of a worker: per-task overhead, and waits for work such as
    a codebook still training) and `idle_tail_s` (from each worker's last task to the flow's end: the other
    workers' last tiles, publishing the last tile); a worker process that ran no task is idle all the flow long
    (`idle_unused_s`). Workers are told apart by process: after a lost worker its restarted process counts as one
    more, so the split (not busy_share) overstates the idle time of such a build. codebook_alone_s: the wall time
    in which the codebook trained and no tile task ran.
    cpu_share: the tasks' CPU time (all threads of the worker during the task) over workers x the flow's wall
    time. cpu_s_per_viewpoint: the tile tasks' CPU seconds per viewpoint (the codebook's are `codebook_cpu_s`).
    startup_s: the time before the flow (the Prefect server and the Dask cluster starting), outside these shares;
    `viewpoints_per_s_run` counts it in.
    """

    workers: int
    flow_s: float
    startup_s: float
    codebook_s: float
    codebook_cpu_s: float
    codebook_alone_s: float
    tile_task_s: float
    tile_task_cpu_s: float
    viewpoints: int
    viewpoints_per_s: float
    viewpoints_per_s_run: float
    cpu_s_per_viewpoint: float | None
    busy_share: float
    orchestration_share: float
    idle_lead_in_s: float
    idle_between_s: float
    idle_tail_s: float
    idle_unused_s: float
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


@dataclass(frozen=True)
class WorkerIdle:
    """Idle worker-seconds of a build's timeline, by where in the flow they fall (see BuildThroughput)."""

    lead_in_s: float
    between_s: float
    tail_s: float
    unused_s: float


def worker_idle(timeline: list[dict[str, Any]], workers: int, flow_start: float, flow_s: float) -> WorkerIdle:
    """Where the workers stood idle during the flow [flow_start, flow_start + flow_s] (epoch seconds), from the
    tasks' intervals (`worker`, `started_at`, `ended_at`); each worker process runs one task at a time."""
    flow_end = flow_start + flow_s
    by_worker: dict[str, list[tuple[float, float]]] = {}
    for i in timeline:
        by_worker.setdefault(i["worker"], []).append((i["started_at"], i["ended_at"]))
    lead_in = between = tail = 0.0
    for spans in by_worker.values():
        spans.sort()
        lead_in += max(0.0, spans[0][0] - flow_start)
        tail += max(0.0, flow_end - max(end for _, end in spans))
        reached = spans[0][1]
        for start, end in spans[1:]:
            between += max(0.0, start - reached)
            reached = max(reached, end)
    return WorkerIdle(lead_in, between, tail, max(0, workers - len(by_worker)) * flow_s)


def alone_s(interval: dict[str, Any], others: list[dict[str, Any]]) -> float:
    """The part of `interval` (`started_at`, `ended_at`) that none of `others` overlaps, in seconds."""
    start, end = interval["started_at"], interval["ended_at"]
    covered, reached = 0.0, start
    for o in sorted(others, key=lambda o: o["started_at"]):
        lo, hi = max(o["started_at"], reached), min(o["ended_at"], end)
        if hi > lo:
            covered += hi - lo
            reached = hi
    return (end - start) - covered


def build_throughput(summary: dict[str, Any], workers: int, startup_s: float = 0.0) -> BuildThroughput:
    """The throughput of a build flow's `summary` (`build_region`'s return value) run on `workers` workers;
    `startup_s`: how long the Prefect server and the Dask cluster took to start before the flow."""
    built = summary["built"]
    flow_s = max(float(summary["flow_s"]), 1e-9)
    timeline = summary.get("timeline", [])
    codebook = [i for i in timeline if i["task"] == "codebook"]
    tiles = [i for i in timeline if i["task"] == "tile"]
    task_s = sum(b["seconds"] for b in built)
    cpu_s = sum(b["cpu_seconds"] for b in built)
    codebook_s = sum(i["seconds"] for i in codebook)
    codebook_cpu_s = sum(i["cpu_seconds"] for i in codebook)
    n = int(sum(b["viewpoints"] for b in built))
    stages: dict[str, float] = {}
    for b in built:
        for stage, sec in b.get("stage_cpu_seconds", {}).items():
            stages[stage] = stages.get(stage, 0.0) + sec
    if built and all("stage_cpu_seconds" in b for b in built):
        stages["other"] = cpu_s - sum(stages.values())
    w = max(workers, 1)
    busy = (task_s + codebook_s) / (w * flow_s)
    idle = worker_idle(timeline, w, float(summary.get("flow_started_at", 0.0)), flow_s)
    return BuildThroughput(
        workers=workers,
        flow_s=flow_s,
        startup_s=startup_s,
        codebook_s=codebook_s,
        codebook_cpu_s=codebook_cpu_s,
        codebook_alone_s=sum(alone_s(c, tiles) for c in codebook),
        tile_task_s=task_s,
        tile_task_cpu_s=cpu_s,
        viewpoints=n,
        viewpoints_per_s=n / flow_s,
        viewpoints_per_s_run=n / (flow_s + startup_s),
        cpu_s_per_viewpoint=cpu_s / n if n else None,
        busy_share=busy,
        orchestration_share=1.0 - busy,
        idle_lead_in_s=idle.lead_in_s,
        idle_between_s=idle.between_s,
        idle_tail_s=idle.tail_s,
        idle_unused_s=idle.unused_s,
        cpu_share=(cpu_s + codebook_cpu_s) / (w * flow_s),
        stage_cpu_s_per_viewpoint={k: v / n for k, v in stages.items()} if n else {},
    )
