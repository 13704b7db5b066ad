"""results.json and results.md of a suite run, in the paper's layout (Table III, Table IV, database size and cost)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from spotter.bench.runner import BenchState
from spotter.fileio import atomic_write_json, atomic_write_text

SCORE_HEAD = "| APE mean (m) | APE median (m) | R@3m (%) | R@5m (%) | R@10m (%) | FPS | frames | with estimate (%) |"
SCORE_RULE = "|---:|---:|---:|---:|---:|---:|---:|---:|"


def _num(v: float | None, digits: int = 2) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def _score_cells(s: dict[str, Any]) -> str:
    pct = [_num(None if s[k] is None else 100.0 * s[k], 1) for k in ("r3", "r5", "r10")]
    return (
        f"| {_num(s['ape_mean'])} | {_num(s['ape_median'])} | {' | '.join(pct)} | {_num(s['fps'], 1)} | {s['frames']} "
        f"| {_num(100.0 * s['with_estimate'], 1)} |"
    )


def _bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024.0
    return f"{n:.1f} GiB"


def _speed_lines(data: dict[str, Any], machine: dict[str, Any]) -> list[str]:
    """Per-stage time of each timed method, and its frame time as a multiple of the reference extraction measured by
    the invocation that timed its runs (a rescored or resumed suite keeps each run's own yardstick)."""
    timed = {name: s for name, s in data["methods"].items() if s.get("ms_per_stage")}
    if not timed:
        return []
    stages = list(next(iter(timed.values()))["ms_per_stage"])
    lines = [
        "",
        f"Time per frame (ms) by stage; the reference is {machine.get('reference', '–')}, timed by the bench "
        f"invocation that timed each method's runs ({_num(machine.get('reference_ms'), 1)} ms in this one).",
        "",
    ]
    lines += [
        f"| Method | {' | '.join(stages)} | total | reference | × reference |",
        "|---" + "|---:" * (len(stages) + 3) + "|",
    ]
    for name, s in timed.items():
        ref = s.get("reference_ms")
        ratio = s["ms_per_frame"] / ref if ref and s["ms_per_frame"] else None
        cells = " | ".join(_num(s["ms_per_stage"][k], 1) for k in stages)
        lines.append(f"| {name} | {cells} | {_num(s['ms_per_frame'], 1)} | {_num(ref, 1)} | {_num(ratio, 2)} |")
    return lines


NOISE_TITLE = (
    "## Table IV — GPS-noise ablation (the paper's protocol: zero-mean Gaussian noise σ per axis added to each "
    "sequence's own recorded GPS; σ = 0 is the recorded GPS; each fix reports sqrt(σ_recorded² + σ²))"
)
REGENERATED_TITLE = (
    "## Table IV-b — GPS regenerated from the ground truth with white noise σ (not the paper's protocol: the recorded "
    "bias and multipath are gone; each fix reports σ)"
)


def _tables(data: dict[str, Any], machine: dict[str, Any], suffix: str = "") -> list[str]:
    """Table III (with the speed by stage), Table IV and Table IV-b of one profile's results."""
    lines = [
        f"## Table III — overall accuracy and speed{suffix}",
        "",
        f"| Method {SCORE_HEAD}",
        f"|---{SCORE_RULE}",
    ]
    lines += [f"| {name} {_score_cells(s)}" for name, s in data["methods"].items()]
    lines += _speed_lines(data, machine)
    lines += _place_lines(data, suffix)
    for title, key in ((NOISE_TITLE, "gps_ablation"), (REGENERATED_TITLE, "gps_ablation_regenerated")):
        if not data.get(key):
            continue
        lines += ["", title.replace(" (", f"{suffix} (", 1) if suffix else title, ""]
        lines += [f"| σ (m) | Method {SCORE_HEAD}", f"|---:|---{SCORE_RULE}"]
        for sigma, per_method in data[key].items():
            lines += [f"| {sigma} | {name} {_score_cells(s)}" for name, s in per_method.items()]
    return lines


def _place_lines(data: dict[str, Any], suffix: str = "") -> list[str]:
    """Mean APE / R@5 m / R@10 m of every method per sequence set (layout) and per sequence, native GPS."""
    lines: list[str] = []
    for key, title in (("per_set", "per sequence set (layout)"), ("per_sequence", "per sequence")):
        groups = data.get(key) or {}
        names = list(dict.fromkeys(n for per in groups.values() for n in per))
        if not names:
            continue
        lines += [
            "",
            f"### Table III {title}{suffix}: mean APE (m) / R@5 m (%) / R@10 m (%)",
            "",
            f"| {'Set' if key == 'per_set' else 'Sequence'} | {' | '.join(names)} |",
            "|---" * (len(names) + 1) + "|",
        ]
        for group, per in groups.items():
            cells = [
                f"{_num(s['ape_mean'])} / {_num(100.0 * s['r5'], 1)} / {_num(100.0 * s['r10'], 1)}"
                if (s := per.get(n)) is not None
                else "–"
                for n in names
            ]
            lines.append(f"| {group} | {' | '.join(cells)} |")
    return lines


def _database_rows(states: list[BenchState]) -> list[str]:
    lines = [
        "| Profile | City | Backend | Tiles | Viewpoints | Size | Bytes/viewpoint | Build (s) | Viewpoints/s | Built |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    for state in states:
        for db in state.databases:
            st = db.stats
            per_vp = st["bytes"] / st["viewpoints"] if st["viewpoints"] else None
            rate = st["viewpoints"] / db.build_seconds if db.build_seconds > 0 else None
            lines.append(
                f"| {state.profile} | {db.city} | {db.backend} | {st['tiles']} | {st['viewpoints']} | "
                f"{_bytes(st['bytes'])} | {_num(per_vp, 0)} | {db.build_seconds:.0f} | {_num(rate, 2)} | "
                f"{'reused' if db.reused else 'this run'} |"
            )
    return lines


def markdown(
    state: BenchState, data: dict[str, Any], plots: list[Path], extra: dict[str, BenchState] | None = None
) -> str:
    """The results.md text: set-up, Table III, Table IV (and IV-b), database, each other profile's tables (results.json
    `<profile>_profile`), sequences, method notes and plots."""
    extra = extra or {}
    m = data["machine"]
    every = [state, *extra.values()]
    beside = ", ".join(f"`{p}`" for p in extra)
    lines = [
        f"# Spotter benchmark — suite `{data['suite']}`",
        "",
        f"Machine: {m['cpu']}, {m['cores']} cores, {m['ram_gib']} GiB RAM, torch {m['torch']} with "
        f"{m['torch_threads']} threads, {m['os']}; 1-min load average {m['load_avg_1m']} at the start "
        "(the CPUs may be shared, so speeds are lower bounds).",
        f"Wall time of this run: {sum(s.wall_seconds for s in every):.0f} s "
        f"({sum(s.reused['done'] for s in every)} runs computed, {sum(s.reused['reused'] for s in every)} reused). "
        "All data is simulated (`spotter.sim`); APE is the horizontal position "
        "error against ground truth over the frames that have an estimate (the last column: how many do), R@k the "
        "fraction of all frames within k m, FPS the localizer's own per-frame time (image decode excluded); – "
        "where a method does no per-frame computation (GPS only, odometry).",
        "",
        f'Profile of these tables: `{data.get("profile", state.profile)}` (`spotter.profiles`, README "Profiles: '
        'default vs paper")'
        + (f"; beside them the tables of profile {beside}, each with its own databases." if extra else "."),
        "",
    ]
    lines += _tables(data, m)
    lines += ["", "## Database size and build cost", ""]
    lines += _database_rows([state, *extra.values()])
    d = data["database"]
    lines += [
        "",
        f"Main database in total (results.json `database`): {d['tiles']} tiles, {d['viewpoints']} viewpoints, "
        f"{_bytes(d['bytes'])}, {_num(d['bytes_per_viewpoint'], 0)} bytes per viewpoint, built in "
        f"{d['build_seconds']:.0f} s ({_num(d['viewpoints_per_second'])} viewpoints/s) through the Prefect "
        "build flow on a local Dask cluster (server and cluster start-up included).",
        "",
        *_quality_lines(d),
        *_world_lines(data),
        *_profile_lines(data, extra),
        "## Sequences",
        "",
        "| Set | City | Sequences | Length (s) | Size | GPS σ (m) | GPS bias σ (m) | Multipath |",
        "|---|---|---:|---:|---|---:|---:|---|",
    ]
    for name, spec in state.suite["sequences"].items():
        g = spec["gps"]
        lines.append(
            f"| {name} | {spec['city']} | {spec['count']} | {spec['seconds']:g} | {spec['width']}x{spec['height']} | "
            f"{g['sigma']:g} | {g['bias']:g} | {'yes' if g['multipath'] else 'no'} |"
        )
    lines += ["", "Build settings per city (overrides of each profile's settings):", ""]
    lines += [f"- {c}: `{json.dumps(s.get('build') or {})}`" for c, s in state.suite["cities"].items()]
    for name in extra:
        more = (state.suite.get("profiles") or {}).get(name, {}).get("build")
        if more:
            lines.append(f"- every city, profile {name}, on top: `{json.dumps(more)}`")
    lines += ["", "## Methods", ""]
    lines += [f"- **{m.name}**: {m.note}." for m in state.methods.values()]
    lines += [f"- Note: {n}." for n in dict.fromkeys(n for s in [state, *extra.values()] for n in s.notes)]
    lines += ["", "## Plots", ""]
    lines += [f"![{p.stem}]({p.relative_to(state.out).as_posix()})" for p in plots]
    return "\n".join(lines) + "\n"


def _profile_lines(data: dict[str, Any], extra: dict[str, BenchState]) -> list[str]:
    """Each other profile's Table III, IV (and IV-b) and its main database's landmark quality."""
    lines: list[str] = []
    for name in extra:
        part = data[f"{name}_profile"]
        lines += [f"# Profile `{name}` (`--profile {name}`: results.json `{name}_profile`)", ""]
        if "seconds_per_sequence" in part:
            lines += [
                f"Run on the first {part['seconds_per_sequence']:g} s of every sequence only (the suite's "
                f"`profiles.{name}` entry), so its rows compare with the last table of this section, profile "
                f"`{data['profile']}` on the same frames, not with the main tables above.",
                "",
            ]
        lines += [*_tables(part, data["machine"], f", profile {name}"), "", *_quality_lines(part["database"])]
        same = part.get(f"{data['profile']}_on_same_frames")
        if same:
            lines += [f"## Profile `{data['profile']}` on the same frames", "", f"| Method {SCORE_HEAD}"]
            lines += [f"|---{SCORE_RULE}", *(f"| {n} {_score_cells(s)}" for n, s in same["methods"].items())]
            lines += [*_place_lines(same, f", profile {data['profile']} on the same frames"), ""]
    return lines


def _quality_lines(d: dict[str, Any]) -> list[str]:
    """Landmark error against the simulator's true walls and the share of points each filter removed."""
    err, share = d.get("landmark_error_m"), d.get("filtered_share")
    if not err:
        return []
    pct = {k: _num(None if v is None else 100.0 * v, 1) for k, v in (share or {}).items()}
    return [
        f"Landmark error (distance of the stored 3D points to the true facades): median {_num(err['median'])} m, "
        f"p90 {_num(err['p90'])} m over {err['points']} points; the OSM facade-distance filter removed "
        f"{pct.get('facade', '–')} % of the lifted points and the multi-view check {pct.get('consistent', '–')} % "
        "of the rest.",
        "",
    ]


def _world_lines(data: dict[str, Any]) -> list[str]:
    """The main world and, when the suite ran others, one row per world: Spotter's accuracy and landmark error."""
    if "world" not in data:
        return []
    lines = [
        f"World: `{data['world']}` (the map and street-view pose errors the databases were built with; "
        "`none` is the exact truth).",
        "",
    ]
    if not data.get("worlds"):
        return lines
    main = {"methods": data["methods"], "per_set": data.get("per_set"), "database": data["database"]}
    rows = {data["world"]: main, **data["worlds"]}
    lines += [
        "## Worlds",
        "",
        "| World | Method | APE mean (m) | R@5m (%) | with estimate (%) | landmark error median / p90 (m) |",
        "|---|---|---:|---:|---:|---|",
    ]
    for world, r in rows.items():
        err = r["database"].get("landmark_error_m") or {}
        for name in ("SpotterGPS", "Spotter"):
            s = r["methods"].get(name)
            if s is None:
                continue
            lines.append(
                f"| {world} | {name} | {_num(s['ape_mean'])} | {_num(100.0 * s['r5'], 1)} | "
                f"{_num(100.0 * s['with_estimate'], 1)} | {_num(err.get('median'))} / {_num(err.get('p90'))} |"
            )
    if not any(r.get("per_set") for r in rows.values()):
        return lines + [""]
    lines += [
        "",
        "Per sequence set (layout): SpotterGPS mean APE (m) / R@5 m (%), Spotter (GPS-free) mean APE (m) / R@10 m (%)",
        "",
        "| World | Set | SpotterGPS | Spotter |",
        "|---|---|---|---|",
    ]
    for world, r in rows.items():
        for group, per in (r.get("per_set") or {}).items():
            gps, free = per.get("SpotterGPS"), per.get("Spotter")
            gps_cell = f"{_num(gps['ape_mean'])} / {_num(100.0 * gps['r5'], 1)}" if gps else "–"
            free_cell = f"{_num(free['ape_mean'])} / {_num(100.0 * free['r10'], 1)}" if free else "–"
            lines.append(f"| {world} | {group} | {gps_cell} | {free_cell} |")
    return lines + [""]


def write_report(
    state: BenchState, data: dict[str, Any], plots: list[Path], extra: dict[str, BenchState] | None = None
) -> tuple[Path, Path]:
    """Write OUT/results.json and OUT/results.md; returns their paths (`extra`: the other profiles' runs)."""
    js, md = state.out / "results.json", state.out / "results.md"
    atomic_write_json(js, data, indent=1)
    atomic_write_text(md, markdown(state, data, plots, extra))
    return js, md
