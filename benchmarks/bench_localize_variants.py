"""Localizer accuracy of configuration variants over sequence sets, both modes (a benchmark, not a test).

Takes catalogs that `spotter build` wrote and the sequence folders that `spotter sim sequences` wrote for their
cities (--catalog NAME CATALOG SEQUENCES, repeatable), and variants given as NAME=JSON (SpotterConfig overrides,
e.g. 'int8={"localizer": {"match_precision": "int8"}}'). Every sequence is localized with SpotterGPS and GPS-free
Spotter (from the sequence's first GPS fix, the default start) once per variant, the variants interleaved sequence
by sequence so they share the machine's load, and scored with the bench's scoring (spotter.bench.scoring). Writes
the rows (pooled and per set: mean and median APE, R@3/5/10 m, frames with an estimate, localized frames, ms per
stage) with the machine to --out.

    .venv/bin/python benchmarks/bench_localize_variants.py --catalog eixample DB SEQS --catalog oldtown DB SEQS \
        --variant 'float32={"localizer": {"match_precision": "float32"}}' 'int8={}' --out docs/bench/localize-int8.json
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from spotter.bench.machine import write_raw_report
from spotter.bench.scoring import pooled_scores
from spotter.config import SpotterConfig
from spotter.localize.engine import STAGES
from spotter.localize.output import write_all
from spotter.localize.run import localize_sequence

MODES = ("gps", "free")
KEYS = ("ape_mean", "ape_median", "r3", "r5", "r10", "with_estimate", "frames")


def sequences(folder: Path) -> list[Path]:
    """The sequence folders (with ground truth) under `folder`."""
    return sorted(p for p in folder.glob("seq_*") if (p / "gt.csv").is_file())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--catalog", nargs=3, action="append", required=True, metavar=("NAME", "CATALOG", "SEQUENCES"))
    ap.add_argument("--variant", nargs="+", required=True, help="NAME=JSON SpotterConfig overrides ('{}': default)")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    variants = {}
    for spec in args.variant:
        name, _, text = spec.partition("=")
        try:
            variants[name] = SpotterConfig().override(json.loads(text or "{}"))
        except json.JSONDecodeError as exc:
            raise SystemExit(f"bench_localize_variants: variant '{name}' is not JSON: {exc}") from exc
    sets = {name: (Path(db), sequences(Path(folder))) for name, db, folder in args.catalog}
    for name, (db, seqs) in sets.items():
        if not (db / "catalog.json").is_file() or not seqs:
            raise SystemExit(f"bench_localize_variants: no catalog at {db} or no sequences for '{name}'")
    runs: dict[tuple[str, str, str], list[tuple[Path, Path]]] = {}
    stats: dict[tuple[str, str], dict[str, list[float]]] = {}
    with tempfile.TemporaryDirectory(prefix="spotter-variants-") as tmp:
        for set_name, (db, seqs) in sets.items():
            for seq in seqs:
                for mode in MODES:
                    for vname, cfg in variants.items():
                        results, epsg = localize_sequence(db, seq, mode, cfg)
                        csv = Path(tmp) / vname / mode / f"{set_name}-{seq.name}.csv"
                        write_all(csv, results, epsg)
                        runs.setdefault((vname, mode, set_name), []).append((csv, seq / "gt.csv"))
                        acc = stats.setdefault((vname, mode), {"localized": [], **{s: [] for s in STAGES}})
                        acc["localized"] += [float(r.status == "localized") for r in results]
                        for s in STAGES:
                            acc[s] += [r.ms.get(s, 0.0) for r in results[1:]]
                        print(f"{vname:>10} {mode:>4} {set_name}/{seq.name}: {len(results)} frames", flush=True)
        rows = []
        for vname in variants:
            for mode in MODES:
                per_set = {s: pooled_scores(runs[vname, mode, s]) for s in sets}
                pooled = pooled_scores([r for s in sets for r in runs[vname, mode, s]])
                acc = stats[vname, mode]
                rows.append(
                    {
                        "variant": vname,
                        "mode": mode,
                        **{k: pooled[k] for k in KEYS},
                        "localized_share": float(np.mean(acc["localized"])),
                        "ms_per_stage": {s: float(np.mean(acc[s])) for s in STAGES},
                        "per_set": {s: {k: v[k] for k in KEYS} for s, v in per_set.items()},
                    }
                )
                print(json.dumps(rows[-1]), flush=True)
    payload = {
        "catalogs": {n: str(db) for n, (db, _) in sets.items()},
        "sequences": {n: len(seqs) for n, (_, seqs) in sets.items()},
        "variants": {spec.partition("=")[0]: json.loads(spec.partition("=")[2] or "{}") for spec in args.variant},
        "rows": rows,
    }
    write_raw_report(args.out, " ".join(["python", *sys.argv]), payload)


if __name__ == "__main__":
    main()
