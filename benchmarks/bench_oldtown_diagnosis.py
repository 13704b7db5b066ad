"""Why SpotterGPS frames are more than 5 m off in the honest world: every frame classified, per layout and setting.

Not a test. Per layout (default: oldtown, eixample) this makes, through the CLI as tests/test_localize_seeds.py does,
the `typical` city (seed 0), that test's small database (SMALL_BUILD below; `--spacing` changes its viewpoint
spacing, `--canyon-spacing` samples street canyons more densely: `sampling.canyon_spacing_m`, default 0 = off, the
uniform spacing of docs/bench/oldtown-diagnosis.json) and sequence sets of 12 s at 5 FPS, 480x270, with the paper
suite's GPS model of the layout (`--sets SEED:COUNT,...`; default 7:4, the test's own four, and 11:8, eight held-out
ones), all kept under --work so a later run only localizes. Then SpotterGPS runs on the
recorded GPS (σ 0) once per variant (`--variants NAME=JSON`, localizer overrides on the default profile; the
variants of one sequence share one FrameMemo, so features, verifications and poses are computed once), and every
frame falls in one class:

- `ok`: within 5 m of the truth;
- `no_filter`: no confirmed PnP position yet, the estimate is the GPS prior (fix);
- `pnp_wrong_accepted`: localized on a PnP position more than 5 m off;
- `pnp_right_filter_off`: localized on a PnP position within 5 m, the filter still more than 5 m off;
- `gate_rejected`, `unconfirmed`: a PnP position rejected by the jump gate / awaiting confirmation;
- `coast_unaligned`: no PnP position, the filter predicts without the odometry rotation R_odo (it stands still);
- `coast_aligned`: no PnP position, the filter follows the aligned odometry.

It also reports the PnP positions' error by inlier count, the error of the fitted R_odo against the sequence's
hidden odometry rotation (gt.json, evaluation only) and, over the frames more than 5 m off, what the search saw:
whether the truth lay inside the search window, the distance from the truth to the nearest database viewpoint,
whether that viewpoint's position was among the candidates matched, and the best candidate's homography inliers (a
PnP needs `min_pnp_inliers`; the engine's `_attempt` and `_match` are wrapped on the instance to record them).
Run: .venv/bin/python benchmarks/bench_oldtown_diagnosis.py --work /tmp/oldtown-diag
     [--layouts oldtown eixample] [--sets 7:4,11:8] [--spacing 30] [--canyon-spacing 0 [--canyon-facade 8]]
     [--out docs/bench/oldtown-diagnosis.json]
(docs/bench/oldtown-diagnosis-dense.json: --layouts oldtown --spacing 15, a database with viewpoints every 15 m;
docs/bench/oldtown-diagnosis-canyon.json: --canyon-spacing 15, every 15 m on edges a median under 8 m from a facade.)
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import Counter
from pathlib import Path

import numpy as np

from spotter.bench.machine import write_raw_report
from spotter.bench.suites import GPS_MEDIUM, GPS_POOR
from spotter.config import SpotterConfig
from spotter.geo import Projector
from spotter.localize.engine import FrameResult
from spotter.localize.memo import FrameMemo
from spotter.localize.run import build_localizer, frame_inputs
from spotter.localize.sequence import read_ground_truth, read_sequence
from spotter.localize.tilestore import TileStore
from spotter.sampling import canyon_edges
from spotter.sim.city import load_region

LAYOUTS = {"eixample": GPS_MEDIUM, "oldtown": GPS_POOR}
# tests/test_localize_seeds.py's SMALL_BUILD: 30 m spacing, 4 views everywhere, 480x360 crops, 1024 keypoints
SMALL_BUILD = {
    "sampling": {"spacing_m": 30.0, "views_segment": 4, "views_intersection": 4, "dedup_radius_m": 15.0},
    "imagery": {"width": 480, "height": 360},
    "features": {"db_max_keypoints": 1024},
    "global_desc": {"clusters": 16, "pca_dim": 0, "codebook_samples": 12000, "codebook_images": 16},
}
VARIANTS = {"before (odometry span 5 m)": {"procrustes_min_span_m": 5.0}, "default": {}}
CLASSES = (
    "ok",
    "no_filter",
    "pnp_wrong_accepted",
    "pnp_right_filter_off",
    "gate_rejected",
    "unconfirmed",
    "coast_unaligned",
    "coast_aligned",
)
NEAR_M = 5.0
INLIER_BINS = ((0, 25), (25, 35), (35, 50), (50, 10**9))


def _cli(*args) -> None:
    from spotter.cli import main

    try:
        main([str(a) for a in args])
    except SystemExit as exc:
        if exc.code not in (0, None):
            raise RuntimeError(f"spotter {' '.join(map(str, args))} exited {exc.code}") from exc


def build_settings(spacing_m: float, canyon_spacing_m: float = 0.0, canyon_facade_m: float = 8.0) -> dict:
    """SMALL_BUILD with viewpoints every `spacing_m` (de-duplicated within half of it, at most 15 m), every
    `canyon_spacing_m` in street canyons (0: off)."""
    sampling = SMALL_BUILD["sampling"] | {"spacing_m": spacing_m, "dedup_radius_m": min(15.0, spacing_m / 2.0)}
    sampling |= {"canyon_spacing_m": canyon_spacing_m} | (
        {"canyon_facade_m": canyon_facade_m} if canyon_spacing_m else {}
    )
    return SMALL_BUILD | {"sampling": sampling}


def catalog_name(spacing_m: float, canyon_spacing_m: float = 0.0, canyon_facade_m: float = 8.0) -> str:
    name = "catalog" if spacing_m == 30.0 else f"catalog-s{spacing_m:g}"
    return name + (f"-c{canyon_spacing_m:g}f{canyon_facade_m:g}" if canyon_spacing_m else "")


def prepare(work: Path, layout: str, sets: list[tuple[int, int]], settings: dict, catalog: str) -> Path:
    """The layout's city, small database (`settings`, in work/layout/`catalog`) and sequence sets under work/layout
    (made once)."""
    gps, root = LAYOUTS[layout], work / layout
    city, cat = root / "city", root / catalog
    conf = root / f"small-{catalog}.yaml"
    root.mkdir(parents=True, exist_ok=True)
    if not (city / "city.json").exists():
        _cli("sim", "city", "--layout", layout, "--seed", 0, "--out", city)
    for seed, count in sets:
        seqs = root / f"seqs-{seed}"
        if len(list(seqs.glob("*/frames.csv"))) < count:
            _cli(
                "sim", "sequences", "--city", city, "--count", count, "--seconds", 12.0, "--seed", seed,
                "--width", 480, "--height", 270, "--gps-sigma", gps["sigma"], "--gps-bias", gps["bias"],
                "--multipath" if gps["multipath"] else "--no-multipath", "--gps-hz", gps["hz"], "--out", seqs,
            )  # fmt: skip
    if not (cat / "catalog.json").exists():
        conf.write_text(json.dumps(settings))  # JSON is YAML
        _cli("build", "--region", city, "--imagery", "sim", "--catalog", cat, "--workers", 1, "--config", conf)
    return root


def _angle_deg(rotation: np.ndarray) -> float:
    return math.degrees(math.atan2(rotation[1, 0], rotation[0, 0]))


def classify(res: FrameResult, err: float, pnp_err: float | None, tracking: bool, aligned: bool) -> str:
    """The class of one frame (see the module docstring)."""
    if err <= NEAR_M:
        return "ok"
    if res.status == "rejected_by_gate":
        return "gate_rejected"
    if res.status == "unconfirmed":
        return "unconfirmed"
    if not tracking:
        return "no_filter"
    if res.status == "localized":
        return "pnp_wrong_accepted" if pnp_err is not None and pnp_err > NEAR_M else "pnp_right_filter_off"
    return "coast_aligned" if aligned else "coast_unaligned"


def run_sequence(
    store: TileStore, folder: Path, cfg: SpotterConfig, memo: FrameMemo, viewpoints: np.ndarray
) -> list[dict]:
    """SpotterGPS over one sequence, frame by frame: each frame's class, the R_odo error and what the search saw
    (`viewpoints`: every database viewpoint position, UTM)."""
    seq = read_sequence(folder)
    loc = build_localizer(store, seq, "gps", cfg, memo=memo)
    gt = read_ground_truth(folder / "gt.csv")
    odo = json.loads((folder / "gt.json").read_text())["odometry"]
    proj = Projector(store.epsg)
    seen: dict = {}
    attempt, match = loc._attempt, loc._match

    def observed_attempt(feats, gdesc, window, prior, ms):
        seen["window"] = None if window is None else (window.centre.copy(), window.radius_m)
        return attempt(feats, gdesc, window, prior, ms)

    def observed_match(index, feats, rows, sims):
        verified = match(index, feats, rows, sims)
        seen["tried"] = index.xy[[v.row for v in verified]]
        seen["best_inliers"] = max((v.inliers for v in verified), default=0)
        return verified

    loc._attempt, loc._match = observed_attempt, observed_match
    rows = []
    for fin, g in zip(frame_inputs(seq, store.epsg, loc.K), gt, strict=True):
        seen.clear()
        res = loc.process(fin)
        ge, gn = (float(v) for v in proj.to_utm(g.lat, g.lon))
        err = math.hypot(res.easting - ge, res.northing - gn) if res.easting is not None else math.inf
        pnp_err = None if res.pnp_easting is None else math.hypot(res.pnp_easting - ge, res.pnp_northing - gn)
        rot = loc.aligner.rotation
        rot_err = None
        if rot is not None:  # the odometry frame is the world turned by frame_rotation + drift; R_odo turns it back
            true = -(odo["frame_rotation_deg"] + odo["drift_rate_deg_min"] * (fin.t - gt[0].t) / 60.0)
            rot_err = abs((_angle_deg(rot) - true + 180.0) % 360.0 - 180.0)
        cls = classify(res, err, pnp_err, loc.kf is not None, rot is not None)
        truth = np.array([ge, gn])
        nearest = float(np.min(np.linalg.norm(viewpoints - truth, axis=1)))
        window, tried = seen.get("window"), seen.get("tried", np.zeros((0, 2)))
        rows.append(
            {
                "err": err,
                "pnp_err": pnp_err,
                "inliers": res.inliers,
                "class": cls,
                "rot_err": rot_err,
                "truth_in_window": window is not None and float(np.linalg.norm(window[0] - truth)) <= window[1],
                "nearest_viewpoint_m": nearest,
                "nearest_tried": len(tried) > 0
                and float(np.min(np.linalg.norm(tried - truth, axis=1))) <= nearest + 0.5,
                "best_inliers": seen.get("best_inliers", 0),
            }
        )
    return rows


def summarise(per_seq: dict[str, list[dict]]) -> dict:
    """Pooled recall, mean APE, class shares, PnP error by inliers and R_odo error over a set's frames."""
    rows = [r for seq in per_seq.values() for r in seq]
    err = np.array([r["err"] for r in rows])
    classes = Counter(r["class"] for r in rows)
    pnp = [(r["pnp_err"], r["inliers"], r["class"]) for r in rows if r["pnp_err"] is not None]
    bins = {}
    for lo, hi in INLIER_BINS:
        e = np.array([p[0] for p in pnp if lo <= p[1] < hi])
        key = f"{lo}-{hi - 1}" if hi < 10**9 else f"{lo}+"
        bins[key] = {"n": len(e)} | (
            {"median_m": round(float(np.median(e)), 2), "share_over_5m": round(float(np.mean(e > NEAR_M)), 3)}
            if len(e)
            else {}
        )
    rot = np.array([r["rot_err"] for r in rows if r["rot_err"] is not None])
    off = [r for r in rows if r["err"] > NEAR_M]
    search = None
    if off:
        nearest = np.array([r["nearest_viewpoint_m"] for r in off])
        best = np.array([r["best_inliers"] for r in off])
        search = {
            "frames": len(off),
            "truth_in_window": round(float(np.mean([r["truth_in_window"] for r in off])), 3),
            "nearest_viewpoint_median_m": round(float(np.median(nearest)), 1),
            "nearest_viewpoint_over_15m": round(float(np.mean(nearest > 15.0)), 3),
            "nearest_viewpoint_matched": round(float(np.mean([r["nearest_tried"] for r in off])), 3),
            "best_homography_inliers_median": float(np.median(best)),
            "best_homography_inliers_under_20": round(float(np.mean(best < 20)), 3),
            "with_pnp_position": round(float(np.mean([r["pnp_err"] is not None for r in off])), 3),
        }
    return {
        "frames": len(rows),
        "r5": round(float(np.mean(err <= 5.0)), 3),
        "r10": round(float(np.mean(err <= 10.0)), 3),
        "ape_mean_m": round(float(err[np.isfinite(err)].mean()), 3),
        "per_sequence_r5": {k: round(float(np.mean([r["err"] <= 5.0 for r in v])), 3) for k, v in per_seq.items()},
        "classes": {c: {"frames": classes[c], "share": round(classes[c] / len(rows), 3)} for c in CLASSES},
        "pnp_positions": len(pnp),
        "pnp_error_by_inliers": bins,
        "frames_over_5m_search": search,
        "frames_with_rodo": len(rot),
        "rodo_error_deg": (
            {"median": round(float(np.median(rot)), 1), "p90": round(float(np.percentile(rot, 90)), 1)}
            if len(rot)
            else None
        ),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True, help="folder for the cities, databases and sequences")
    ap.add_argument("--layouts", nargs="+", default=["oldtown", "eixample"], choices=sorted(LAYOUTS))
    ap.add_argument("--sets", default="7:4,11:8", help="sequence sets as SEED:COUNT,...")
    ap.add_argument("--spacing", type=float, default=30.0, help="database viewpoint spacing (m), SMALL_BUILD's 30")
    ap.add_argument("--canyon-spacing", type=float, default=0.0, help="viewpoint spacing (m) in street canyons, 0 off")
    ap.add_argument("--canyon-facade", type=float, default=8.0, help="median facade distance (m) of a canyon edge")
    ap.add_argument("--variants", nargs="*", default=None, help="NAME=JSON localizer overrides (default: before/after)")
    ap.add_argument("--out", type=Path, default=Path("docs/bench/oldtown-diagnosis.json"))
    args = ap.parse_args(argv)
    sets = [(int(s), int(c)) for s, c in (item.split(":") for item in args.sets.split(","))]
    variants = VARIANTS if args.variants is None else dict(v.split("=", 1) for v in args.variants)
    variants = {k: json.loads(v) if isinstance(v, str) else v for k, v in variants.items()}
    settings = build_settings(args.spacing, args.canyon_spacing, args.canyon_facade)
    catalog = catalog_name(args.spacing, args.canyon_spacing, args.canyon_facade)
    out: dict = {
        "build": settings,
        "sets": [f"seed {s}, {c} sequences" for s, c in sets],
        "variants": variants,
    }
    for layout in args.layouts:
        root = prepare(args.work, layout, sets, settings, catalog)
        store = TileStore.open(root / catalog)
        index = store.index([t.tile_id for t in store.scan()])
        viewpoints = index.xy[index.n_keypoints >= SpotterConfig().localizer.min_homography_inliers]
        out[layout] = {"viewpoints": len(viewpoints)}
        if args.canyon_spacing:  # the street canyons of the map the build received (the city's mapped map)
            mapped = load_region(str(root / "city")).mapped
            canyons = canyon_edges(mapped, args.canyon_facade)
            out[layout]["canyon_edges"] = {"canyons": len(canyons), "edges": mapped.roads.number_of_edges()}
        for seed, count in sets:
            folders = sorted(p.parent for p in (root / f"seqs-{seed}").glob("*/frames.csv"))[:count]
            memos = {f.name: FrameMemo() for f in folders}
            for name, overrides in variants.items():
                cfg = SpotterConfig.load(None, {"localizer": overrides}, "default")
                per_seq = {f.name: run_sequence(store, f, cfg, memos[f.name], viewpoints) for f in folders}
                s = summarise(per_seq)
                out[layout].setdefault(f"seed {seed}", {})[name] = s
                print(f"{layout} seed {seed} {name}: R@5 {s['r5']:.3f} mean APE {s['ape_mean_m']:.2f} m", flush=True)
    write_raw_report(args.out, " ".join(["python", "benchmarks/bench_oldtown_diagnosis.py", *sys.argv[1:]]), out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
