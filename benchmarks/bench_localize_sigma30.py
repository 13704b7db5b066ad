"""SpotterGPS at σ 0 and σ 30 and GPS-free Spotter from the σ-30 first fix, per localizer variant: where the σ-30 error
comes from.

Not a test. Per layout (default: eixample, oldtown) this makes, with benchmarks/bench_oldtown_diagnosis.py's `prepare`
(the CLI chain of tests/test_localize_seeds.py: the `typical` city, that test's small database with canyon sampling,
sequence sets of 12 s at 5 FPS, 480x270, the paper suite's GPS model of the layout; default sets 7:4, the test's
own four, and 11:4, four held-out ones), each sequence's σ-30 variant (`with_recorded_gps_noise`, seed
1000·SEED + i as the test), then per variant (`--variants NAME=JSON`, localizer overrides on the default profile)
the test's three runs: `gps0` (SpotterGPS on the recorded GPS), `gps30` (on the σ-30 variant), `free30` (GPS-free
from the σ-30 variant's first fix). The runs of one sequence share one FrameMemo (features, verifications and poses
depend on the frames only), kept under --work so a later run only localizes.

Reported per layout, set and variant: pooled mean APE, R@5 m, R@10 m per run kind and per sequence, the GPS-free
tracks lost (the test's rule), and the σ-30 frames split into `no_filter` (no confirmed position: the estimate is
the GPS prior), `filter_off` (the filter more than 10 m off) and `filter_ok`, each with its frames and mean error;
per set and variant the σ-30 / σ-0 ratio of the pooled mean APE over both layouts (issue 15: <= 1.3).
Run: .venv/bin/python benchmarks/bench_localize_sigma30.py --work /tmp/sigma30 [--layouts eixample oldtown]
     [--sets 7:4,11:4] [--variants NAME=JSON ...] [--out docs/bench/localize-sigma30.json]
(docs/bench/localize-sigma30-seed13.json: --sets 13:4 --variants 'k3={"start_sigma_k": 3}' 'default={}', 4 more
sequences per layout.)
"""

from __future__ import annotations

import argparse
import json
import math
import pickle
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_oldtown_diagnosis import LAYOUTS, build_settings, catalog_name, prepare  # noqa: E402

from spotter.bench.gps_noise import with_recorded_gps_noise  # noqa: E402
from spotter.bench.machine import write_raw_report  # noqa: E402
from spotter.config import SpotterConfig  # noqa: E402
from spotter.eval.metrics import track_lost  # noqa: E402
from spotter.geo import Projector  # noqa: E402
from spotter.localize.memo import FrameMemo  # noqa: E402
from spotter.localize.run import build_localizer, frame_inputs  # noqa: E402
from spotter.localize.sequence import read_ground_truth, read_sequence  # noqa: E402
from spotter.localize.tilestore import TileStore  # noqa: E402

SIGMA = 30.0
KINDS = {"gps0": "gps", "gps30": "gps", "free30": "free"}
# before: the acquisition and the GPS prior as at 6f9fbc5 (README's settings table: the five rows of issue 15's σ 30)
VARIANTS = {
    "before": {
        "confirm_sigma_k": 0.0,
        "confirm_fused_start": False,
        "confirm_keep_stronger": False,
        "gps_prior_smoothing": False,
        "start_sigma_k": 3.0,
    },
    "k3": {"start_sigma_k": 3.0},  # the default but the GPS-free acquisition window of 6f9fbc5
    "default": {},
}
CLASSES = ("no_filter", "filter_off", "filter_ok")
LOST_FRAMES, LOST_M = 15, 10.0  # tests/test_localize_seeds.py's lost track: 3 s beyond 10 m, or never within


def run(store: TileStore, folder: Path, mode: str, cfg: SpotterConfig, memo: FrameMemo, truth: np.ndarray):
    """One localization: each frame's error (inf without an estimate) and class."""
    seq = read_sequence(folder)
    loc = build_localizer(store, seq, mode, cfg, memo=memo)
    err, cls = [], []
    for i, fin in enumerate(frame_inputs(seq, store.epsg, loc.K)):
        res = loc.process(fin)
        e = math.inf if res.easting is None else math.hypot(res.easting - truth[i, 0], res.northing - truth[i, 1])
        err.append(e)
        cls.append("no_filter" if loc.kf is None else ("filter_ok" if e <= LOST_M else "filter_off"))
    return np.asarray(err), cls


def pooled(errs: list[np.ndarray]) -> dict:
    e = np.concatenate(errs)
    finite = e[np.isfinite(e)]
    return {
        "frames": len(e),
        "with_estimate": len(finite),
        "ape_mean": round(float(finite.mean()), 3),
        "r5": round(float(np.mean(e <= 5.0)), 3),
        "r10": round(float(np.mean(e <= 10.0)), 3),
        "per_sequence_ape_mean": [round(float(x[np.isfinite(x)].mean()), 2) for x in errs],
        "per_sequence_r10": [round(float(np.mean(x <= 10.0)), 3) for x in errs],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True, help="folder for the cities, databases, sequences, memos")
    ap.add_argument("--layouts", nargs="+", default=["eixample", "oldtown"], choices=sorted(LAYOUTS))
    ap.add_argument("--sets", default="7:4,11:4", help="sequence sets as SEED:COUNT,...")
    ap.add_argument("--variants", nargs="*", default=None, help="NAME=JSON localizer overrides (default: VARIANTS)")
    ap.add_argument("--out", type=Path, default=Path("docs/bench/localize-sigma30.json"))
    args = ap.parse_args(argv)
    sets = [(int(s), int(c)) for s, c in (item.split(":") for item in args.sets.split(","))]
    variants = (
        VARIANTS if args.variants is None else {k: json.loads(v) for k, v in (a.split("=", 1) for a in args.variants)}
    )
    settings, catalog = build_settings(30.0, 15.0, 8.0), catalog_name(30.0, 15.0, 8.0)
    out: dict = {"build": settings, "sets": [f"seed {s}, {c} sequences" for s, c in sets], "variants": variants}
    errs: dict = {}  # (layout, seed, variant, kind) -> per-sequence errors
    for layout in args.layouts:
        root = prepare(args.work, layout, sets, settings, catalog)
        store = TileStore.open(root / catalog)
        proj = Projector(store.epsg)
        out[layout] = {}
        for seed, count in sets:
            folders = sorted(p.parent for p in (root / f"seqs-{seed}").glob("*/frames.csv"))[:count]
            res: dict = {name: {k: [] for k in KINDS} for name in variants}
            classes: dict = {name: {c: [] for c in CLASSES} for name in variants}
            for i, folder in enumerate(folders):
                noisy = with_recorded_gps_noise(
                    folder, root / f"seqs-{seed}-sigma30" / folder.name, SIGMA, 1000 * seed + i
                )
                memo_path = root / f"memo-{seed}-{folder.name}.pkl"
                memo = pickle.loads(memo_path.read_bytes()) if memo_path.exists() else FrameMemo()
                size = len(memo)
                gt = read_ground_truth(folder / "gt.csv")
                truth = np.array([[float(v) for v in proj.to_utm(g.lat, g.lon)] for g in gt])
                for name, overrides in variants.items():
                    cfg = SpotterConfig.load(None, {"localizer": overrides}, "default")
                    for kind, mode in KINDS.items():
                        e, cls = run(store, folder if kind == "gps0" else noisy, mode, cfg, memo, truth)
                        res[name][kind].append(e)
                        if kind == "gps30":
                            for c in CLASSES:
                                classes[name][c].extend(e[[k == c for k in cls]].tolist())
                if len(memo) != size:
                    memo_path.write_bytes(pickle.dumps(memo))
            for name in variants:
                s = {kind: pooled(v) for kind, v in res[name].items()}
                s["free30_lost"] = [track_lost(e, LOST_M, LOST_FRAMES) for e in res[name]["free30"]]
                s["gps30_classes"] = {
                    c: {"frames": len(v), "ape_mean": round(float(np.mean(v)), 2) if v else None}
                    for c, v in classes[name].items()
                }
                out[layout].setdefault(f"seed {seed}", {})[name] = s
                for kind in KINDS:
                    errs[layout, seed, name, kind] = res[name][kind]
                print(
                    f"{layout} seed {seed} {name}: "
                    + " | ".join(
                        f"{k} {s[k]['ape_mean']:.2f} m R@5 {s[k]['r5']:.3f} R@10 {s[k]['r10']:.3f}" for k in KINDS
                    ),
                    flush=True,
                )
    out["sigma30_over_sigma0"] = {}
    for seed, _ in sets:
        for name in variants:
            a0, a30 = (
                pooled([e for lay in args.layouts for e in errs[lay, seed, name, k]])["ape_mean"]
                for k in ("gps0", "gps30")
            )
            out["sigma30_over_sigma0"][f"seed {seed} {name}"] = {"gps0": a0, "gps30": a30, "ratio": round(a30 / a0, 2)}
            print(f"seed {seed} {name}: σ 30 {a30:.2f} m / σ 0 {a0:.2f} m = x{a30 / a0:.2f}", flush=True)
    write_raw_report(args.out, " ".join(["python", "benchmarks/bench_localize_sigma30.py", *sys.argv[1:]]), out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
