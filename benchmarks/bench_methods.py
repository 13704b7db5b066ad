"""Per-sequence scores of chosen bench methods on a bench output folder (a benchmark, not a test).

`spotter bench` pools its scores over sequences and runs every method on every σ variant. This script is for
measuring one change quickly: it reuses the databases and sequences that `spotter bench --suite SUITE --out DIR`
built, runs only the named methods on the named variants of one sequence set, and scores each sequence
alone. It writes the raw scores (with the per-status frame counts) to --json.

    .venv/bin/python benchmarks/bench_methods.py --bench DIR --json scores.json SpotterGPS:native Spotter:sigma-30
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from spotter.bench.methods import RunInputs, suite_methods
from spotter.bench.runner import city_config
from spotter.bench.scoring import pooled_scores
from spotter.bench.suites import get_suite
from spotter.localize.output import write_all


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bench", type=Path, required=True, help="output folder of a `spotter bench` run")
    ap.add_argument("--suite", default="quick")
    ap.add_argument("--set", dest="set_name", default=None, help="sequence set (default: the suite's first)")
    ap.add_argument("--world", default="typical")
    ap.add_argument("--json", type=Path, required=True, help="raw scores to write")
    ap.add_argument("runs", nargs="+", help="METHOD:VARIANT, VARIANT native or sigma-<σ>")
    args = ap.parse_args()
    suite = get_suite(args.suite)
    set_name = args.set_name or next(iter(suite["sequences"]))
    spec = suite["sequences"][set_name]
    backend = suite["backends"][0]
    cfg = city_config(suite["cities"][spec["city"]], backend)
    methods = suite_methods([backend])
    db = args.bench / "worlds" / args.world / "db" / f"{spec['city']}-{backend}"
    out: dict[str, dict] = {}
    csv_dir = args.json.with_suffix("")
    csv_dir.mkdir(parents=True, exist_ok=True)
    for run in args.runs:
        name, variant = run.rsplit(":", 1)
        root = args.bench / "sequences" / set_name / ("" if variant == "native" else variant)
        for folder in sorted(p.parent for p in root.glob("seq_*/frames.csv")):
            tic = time.perf_counter()
            inputs = RunInputs(folder, folder / "gt.csv", db, cfg, lambda: None)
            results = methods[name].run(inputs)
            csv = csv_dir / f"{name.replace(' ', '_')}-{variant}-{folder.name}.csv"
            write_all(csv, results, inputs.whole_store.epsg)
            s = pooled_scores([(csv, folder / "gt.csv")])
            s["wall_s"] = time.perf_counter() - tic
            s["statuses"] = {k: sum(r.status == k for r in results) for k in sorted({r.status for r in results})}
            out[f"{name}|{variant}|{folder.name}"] = s
            print(
                f"{name} {variant} {folder.name}: APE {s['ape_mean']} R@5 {s['r5']} R@10 {s['r10']} "
                f"estimate {s['with_estimate']} {s['statuses']}",
                flush=True,
            )
            args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
