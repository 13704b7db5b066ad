"""Benchmark: the query's working scale, fixed 640 px vs matched to the database's focal length in pixels.

For each scene: render a street's facades as posed photos at a high resolution (`spotter.sim.photos`), build the
database with `spotter build --imagery folder:PHOTOS` (no OSM file: multiview lifting), then localize the
held-back photos (`spotter localize`'s code path) with each setting of SETTINGS: `localizer.query_scale: fixed`
(downscaled to `localizer.query_width`, 640 px), `database` (the query's fx matched to the tiles' `focal_px`, never
below `query_width_min`, 640 px: the default) and `database_down` (matched down to 320 px too). A setting that
gives the same working width as one already run is not run again (`same_as`).
Per frame it records the status, inliers, the raw PnP position's error against the true camera centre and the
engine's milliseconds; per setting the working width and a summary. With `--street-view` (default) it also runs
the quick suite's street-view case with each setting: its Helsinki blocks built from 480x360 sim crops (90°, a coarser
database than a 640-px query) and SpotterGPS on its two 20 s sequences at 640x360, scored by APE. Writes the raw
numbers as JSON.
Each scene is rendered at every width of `--widths` (height 3/4 of it; textures at `--ppm` per 640 px), W for
photos and held-back photos alike, or W/Q for a database of W-px photos and Q-px held-back ones.
Usage: python benchmarks/bench_query_scale.py [--scenes eixample:0,helsinki:0] [--widths 1280,1920,480/1280]
       [--fov 70] [--photos 21] [--held-step 1] [--ppm 48] [--no-street-view] [--out docs/bench/query-scale.json]
(`--scenes eixample:0 --widths 640 --photos 11 --held-step 2 --ppm 32 --no-street-view` is the scene of
tests/test_folder_build_e2e.py: docs/bench/folder-build.json.)
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from spotter.bench.machine import write_raw_report
from spotter.config import SpotterConfig
from spotter.localize.run import localize_sequence, query_camera
from spotter.localize.sequence import read_sequence
from spotter.localize.tilestore import TileStore
from spotter.sim.city import SimCity
from spotter.sim.photos import write_photo_scene

# the fixed width; the default (the database's scale, never below 640 px); matched both ways (down to 320 px)
SETTINGS = {
    "fixed": {"query_scale": "fixed"},
    "database": {"query_scale": "database"},
    "database_down": {"query_scale": "database", "query_width_min": 320},
}


def frame_rows(results, truth: dict[str, list[float]]) -> list[dict]:
    """Per frame: status, inliers, raw PnP error (m, None without a PnP position), engine ms."""
    rows = []
    for r in results:
        err = None
        if r.pnp_easting is not None:
            err = float(np.hypot(r.pnp_easting - truth[r.frame][0], r.pnp_northing - truth[r.frame][1]))
        rows.append({"frame": r.frame, "status": r.status, "inliers": r.inliers, "pnp_error_m": err, "ms": r.ms_total})
    return rows


def summary(rows: list[dict]) -> dict:
    """Frames with a PnP position, within 0.1 / 0.5 m, the median error of those, mean ms per frame."""
    errs = np.array([r["pnp_error_m"] for r in rows if r["pnp_error_m"] is not None])
    return {
        "frames": len(rows),
        "with_pnp": int(len(errs)),
        "within_0_1m": int(np.sum(errs <= 0.1)),
        "within_0_5m": int(np.sum(errs <= 0.5)),
        "median_pnp_error_m": float(np.median(errs)) if len(errs) else None,
        "mean_ms": float(np.mean([r["ms"] for r in rows])),
    }


def run_scene(city: SimCity, seed: int, width: int, held: int, args: argparse.Namespace, work: Path) -> dict:
    """Render, build and localize one scene (`width`-px photos, `held`-px held-back ones) with each setting."""
    folder = work / f"{city.layout}-{seed}-{width}-{held}"
    height, ppm = width * 3 // 4, args.ppm * max(width, held) / 640
    scene = write_photo_scene(
        city,
        folder,
        width,
        height,
        args.fov,
        args.photos,
        seed=seed,
        held_width=held,
        held_step=args.held_step,
        ppm=ppm,
    )
    catalog = folder / "catalog"
    tic = time.perf_counter()
    build = [str(Path(sys.executable).parent / "spotter"), "build", "--imagery", f"folder:{scene.photos}"]
    subprocess.run([*build, "--catalog", str(catalog), "--workers", "1"], check=True, capture_output=True)
    build_s = time.perf_counter() - tic
    truth = json.loads((scene.held / "poses.json").read_text())["frames"]
    out = {
        "photos": len(scene.cameras),
        "held_back": len(scene.held_cameras),
        "width": width,
        "height": height,
        "held_width": held,
        "held_height": held * 3 // 4,
        "texture_ppm": ppm,
        "build_seconds": build_s,
    }
    widths: dict[int, str] = {}
    for setting, options in SETTINGS.items():
        cfg = SpotterConfig().override({"localizer": options})
        store = TileStore.open(catalog)
        query_width = query_camera(read_sequence(scene.held).intrinsics, store.header(), cfg).width
        if query_width in widths:  # the same working width as a setting already run: the same result
            out[setting] = {"query_width": query_width, "same_as": widths[query_width]}
            continue
        widths[query_width] = setting
        results, _ = localize_sequence(catalog, scene.held, "gps", cfg)
        rows = frame_rows(results, truth)
        out[setting] = {
            "db_focal_px": store.header().get("focal_px"),
            "query_width": query_width,
            "summary": summary(rows),
            "frames": rows,
        }
        print(
            f"{city.layout}:{seed} {width}/{held} px {setting} (query {out[setting]['query_width']} px): "
            f"{json.dumps(out[setting]['summary'])}",
            flush=True,
        )
    return out


def run_street_view(work: Path) -> dict:
    """The quick suite's city, database settings and sequences (spotter.bench.suites), SpotterGPS per setting."""
    import yaml

    from spotter.bench.suites import SUITES
    from spotter.cli.localize import score_files
    from spotter.localize.output import write_all

    suite = SUITES["quick"]
    city_spec, seq_spec = suite["cities"]["helsinki-small"], suite["sequences"]["helsinki-small"]
    cli = str(Path(sys.executable).parent / "spotter")
    city, seqs, catalog, conf = work / "sv-city", work / "sv-seqs", work / "sv-catalog", work / "sv.yaml"
    bbox = ",".join(str(v) for v in city_spec["bbox"])
    gps = seq_spec["gps"]
    conf.write_text(yaml.safe_dump(city_spec["build"]))
    steps = [
        ["sim", "city", "--layout", city_spec["layout"], "--bbox", bbox, "--seed", str(city_spec["seed"])],
        ["sim", "sequences", "--city", str(city), "--count", str(seq_spec["count"]), "--seconds"],
        ["build", "--region", str(city), "--imagery", "sim", "--catalog", str(catalog), "--config", str(conf)],
    ]
    steps[0] += ["--out", str(city)]
    steps[1] += [str(seq_spec["seconds"]), "--seed", str(seq_spec["seed"]), "--width", str(seq_spec["width"])]
    steps[1] += ["--height", str(seq_spec["height"]), "--gps-sigma", str(gps["sigma"]), "--gps-bias", str(gps["bias"])]
    steps[1] += ["--gps-hz", str(gps["hz"]), "--out", str(seqs)]
    tic = time.perf_counter()
    for step in steps:
        subprocess.run([cli, *step], check=True, capture_output=True)
    out: dict = {"city": city_spec, "sequences": seq_spec, "setup_seconds": time.perf_counter() - tic}
    widths: dict[int, str] = {}
    folders = sorted(seqs.glob("seq_*"))
    for setting, options in SETTINGS.items():
        cfg = SpotterConfig().override({"localizer": options})
        store = TileStore.open(catalog)
        width = query_camera(read_sequence(folders[0]).intrinsics, store.header(), cfg).width
        if width in widths:
            out[setting] = {"query_width": width, "same_as": widths[width]}
            continue
        widths[width] = setting
        per_seq = {}
        for folder in folders:
            results, epsg = localize_sequence(catalog, folder, "gps", cfg)
            paths = write_all(work / f"sv-{setting}-{folder.name}.csv", results, epsg)
            scores = score_files(paths["csv"], folder / "gt.csv").to_dict()
            statuses = {s: sum(r.status == s for r in results) for s in sorted({r.status for r in results})}
            per_seq[folder.name] = {"query_width": width, "scores": scores, "statuses": statuses}
        out[setting] = {"db_focal_px": store.header().get("focal_px"), "sequences": per_seq}
        print(f"street view {setting}: {json.dumps(per_seq)}", flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="eixample:0,helsinki:0", help="LAYOUT:SEED,... (simulated cities)")
    ap.add_argument("--widths", default="1280,1920,480/1280", help="photo widths W (photos and queries) or W/Q")
    ap.add_argument("--fov", type=float, default=70.0)
    ap.add_argument("--photos", type=int, default=21)
    ap.add_argument("--held-step", type=int, default=1, help="hold back a photo between every Nth pair")
    ap.add_argument("--ppm", type=float, default=48.0, help="facade texture pixels per metre for 640-px photos")
    ap.add_argument("--street-view", action=argparse.BooleanOptionalAction, default=True)
    ap.add_argument("--out", type=Path, default=Path("docs/bench/query-scale.json"))
    args = ap.parse_args()
    scenes = {}
    with tempfile.TemporaryDirectory(prefix="spotter-query-scale-") as tmp:
        for item in filter(None, args.scenes.split(",")):
            layout, seed = item.split(":")
            city = SimCity.build(layout, int(seed), map_error="none")
            for spec in args.widths.split(","):
                width, _, held = spec.partition("/")
                scenes[f"{item}@{spec}"] = run_scene(city, int(seed), int(width), int(held or width), args, Path(tmp))
        street_view = run_street_view(Path(tmp)) if args.street_view else None
    command = " ".join(["python", "benchmarks/bench_query_scale.py", *sys.argv[1:]])
    settings = {"fov_deg": args.fov, "photos": args.photos, "held_step": args.held_step, "ppm_per_640px": args.ppm}
    write_raw_report(args.out, command, {"settings": settings, "scenes": scenes, "street_view": street_view})


if __name__ == "__main__":
    main()
