"""SpotterGPS in the ideal world against the honest one: the same suite's sequences, databases built per world.

Not a test. For each world (default: none, typical) this builds or reuses the suite's city and xfeat
database under OUT/worlds/WORLD (the layout `spotter bench` uses, so a `spotter bench --out OUT` run's
folders are reused and vice versa), renders or reuses the sequences (made from the true city, so shared by
the worlds), runs only SpotterGPS on every native sequence and pools the scores. Writes both worlds and the
typical/none ratio of mean APE and difference of R@5 m to --out (docs/bench/worlds.json).
Run: .venv/bin/python benchmarks/bench_worlds.py --out-dir OUT [--suite quick] [--worlds none typical]
     [--out docs/bench/worlds.json]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from spotter.bench.machine import write_raw_report
from spotter.bench.methods import suite_methods
from spotter.bench.runner import (
    NATIVE,
    BenchState,
    city_config,
    ensure_city,
    ensure_database,
    ensure_sequences,
    run_method,
    truth_key,
)
from spotter.bench.scoring import pooled_scores
from spotter.bench.suites import SUITES
from spotter.cli.bench import _catalog_ops


def world_scores(out: Path, suite: dict, world: str) -> dict:
    """SpotterGPS pooled over the suite's native sequences in one world."""
    root = out / "worlds" / world
    state = BenchState("worlds", suite, out, {}, world)
    method = suite_methods(["xfeat"])["SpotterGPS"]
    runs = []
    for set_name, spec in suite["sequences"].items():
        city = spec["city"]
        city_dir, city_key = ensure_city(root, city, suite["cities"][city], world, print)
        cfg = city_config(suite["cities"][city], "xfeat")
        db = ensure_database(
            root, city, city_dir, city_key, cfg, int(suite.get("workers", 2)), _catalog_ops(), [], print
        )
        key = truth_key(suite["cities"][city])
        for run in ensure_sequences(out, set_name, spec, city_dir, key, [], print):
            if run.variant == NATIVE:
                csv = run_method(state, method, db, run, cfg, _no_queries, print)
                runs.append((csv, run.folder / "gt.csv"))
    return pooled_scores(runs)


def _no_queries():
    raise RuntimeError("SpotterGPS describes its own queries")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out-dir", type=Path, required=True, help="working folder (a `spotter bench --out` folder)")
    ap.add_argument("--suite", default="quick", choices=sorted(SUITES))
    ap.add_argument("--worlds", nargs="+", default=["none", "typical"])
    ap.add_argument("--out", type=Path, default=Path("docs/bench/worlds.json"))
    args = ap.parse_args()
    suite = SUITES[args.suite]
    worlds = {w: world_scores(args.out_dir, suite, w) for w in args.worlds}
    payload: dict = {"suite": args.suite, "method": "SpotterGPS", "worlds": worlds}
    if {"none", "typical"} <= set(worlds):
        none, typ = worlds["none"], worlds["typical"]
        payload["typical_over_none_ape_mean"] = typ["ape_mean"] / none["ape_mean"]
        payload["typical_minus_none_r5"] = typ["r5"] - none["r5"]
    command = "python benchmarks/bench_worlds.py " + " ".join(sys.argv[1:])
    write_raw_report(args.out, command, payload)


if __name__ == "__main__":
    main()
