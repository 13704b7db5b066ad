"""Benchmark: map-to-imagery registration over many tiles, without rendering: one shift per tile against a local field.

`bench_lifting.py` renders and extracts every crop, minutes per tile; this scores the registration alone on every
tile of several simulated cities in seconds. Each tile's crops are the sim provider's reported cameras (the pano's
reported position and the requested heading: what a build receives), the registration reads them and the mapped
roads (`spotter.vision.lift.registration`), and a 16 x 16 grid of pixel rays per crop is raycast onto the mapped walls
moved by each building's shift and scored against the true walls (`spotter.eval.landmarks`). On the three tiles of
docs/bench/lifting-register.json the grid's error is within 0.04 m of the built tiles' keypoints' (median and p90).
Per tile (`tile_id`), pooled and pooled per city seed (2 cm histograms), for the map as mapped (`off`), one shift
per tile (`tile`, lift.register_local_sigma_m 0), the configured registration (`on`) and each `--local SIGMA:CORR`
field (`local-SIGMA-CORR`: lift.register_local_sigma_m, lift.register_local_corr_m). `--pose-error none` reports the
panos at their true poses while the map stays as mapped: what the registration leaves with exact street-view poses.
Usage: python benchmarks/bench_lifting_registration.py [--layouts eixample,oldtown,helsinki] [--seeds 0,1]
       [--ranks 5] [--world typical] [--pose-error LEVEL] [--local 0.5:60,1.5:60] [--canyon-spacing M]
       [--out docs/bench/lifting-register-tiles.json]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from spotter.bench.machine import write_raw_report
from spotter.config import SpotterConfig
from spotter.eval.landmarks import error_histogram, summarise, summarise_histograms, surface_distance
from spotter.imagery.base import Crop
from spotter.imagery.sim import SimProvider
from spotter.mapdata import Walls
from spotter.pipeline import building_shifts
from spotter.sim.city import SimCity
from spotter.tiling import plan_region
from spotter.vision.lift import WallIndex
from spotter.vision.lift.registration import register_crops, registration_params

GRID = 16  # pixel rays per crop side
MIN_VIEWPOINTS = 20  # smaller tiles (a few samples at a region's edge) are left out


def _grid(width: int, height: int) -> np.ndarray:
    u, v = np.meshgrid(np.linspace(0.03, 0.97, GRID) * width, np.linspace(0.03, 0.97, GRID) * height)
    return np.stack([u.ravel(), v.ravel()], axis=1)


def grid_errors(walls: WallIndex, crops: list[Crop], truth: Walls, max_depth_m: float) -> np.ndarray:
    """Distance to the true walls of each grid ray's hit on `walls`, from every crop's reported camera."""
    out = []
    for crop in crops:
        cam = crop.camera
        uv = _grid(cam.K.width, cam.K.height)
        hits = walls.cast_pixels(cam, uv, max_depth_m)
        if hits.hit.any():
            out.append(surface_distance(cam.unproject(uv[hits.hit], hits.depth[hits.hit]), truth))
    return np.concatenate(out) if out else np.zeros(0)


def reported_crops(provider: SimProvider, viewpoints) -> list[Crop]:
    """Each viewpoint's crop as the provider reports it (camera, pano id, date), with no image rendered."""
    sim, crops = provider.sim, []
    for vp in viewpoints:
        pano = sim.nearest(vp.easting, vp.northing, provider.radius_m)
        if pano is None:
            continue
        cam = sim.camera(pano.pano_id, vp.heading_deg, vp.pitch_deg, vp.fov_deg, vp.width, vp.height)
        crops.append(Crop(vp, np.zeros((1, 1, 3), np.uint8), cam, pano.pano_id, pano.date))
    return crops


def run(
    layouts: list[str],
    seeds: list[int],
    ranks: int,
    world: str,
    cfg: SpotterConfig,
    pose_error: str | None = None,
    local: Sequence[tuple[float, float]] = (),
) -> dict:
    """Per tile: its error without, with a per-tile, with the configured registration and with each `local`
    (sigma, corr) field; pooled over all tiles and per city seed. `pose_error` is the panos' reported-pose error
    level (the world's by default)."""
    variants = {
        "off": None,
        "tile": registration_params(cfg.override({"lift": {"register_local_sigma_m": 0.0}}).lift),
        "on": registration_params(cfg.lift),
    }
    for sigma, corr in local:
        lift = {"register_local_sigma_m": sigma, "register_local_corr_m": corr}
        variants[f"local-{sigma:g}-{corr:g}"] = registration_params(cfg.override({"lift": lift}).lift)
    tiles, hists = [], {k: [] for k in variants}
    seed_hists: dict[int, dict[str, list[list[int]]]] = {s: {k: [] for k in variants} for s in seeds}
    for seed in seeds:
        for layout in layouts:
            city = SimCity.build(layout, seed=seed, map_error=world)
            provider = SimProvider(city, seed=seed, pose_error=pose_error)
            groups = plan_region(city.mapped, cfg)
            order = sorted(groups, key=lambda t: (-len(groups[t]), t))[:ranks]
            walls, truth = WallIndex.from_map(city.mapped), city.map.walls()
            for rank, tile_id in enumerate(order):
                crops = reported_crops(provider, groups[tile_id])
                if len(crops) < MIN_VIEWPOINTS:
                    continue
                row = {"seed": seed, "layout": layout, "rank": rank, "tile_id": tile_id, "viewpoints": len(crops)}
                for name, params in variants.items():
                    moved = walls
                    if params is not None:
                        reg = register_crops(crops, city.mapped, params)
                        moved = walls.shifted(building_shifts(reg, city.mapped)[walls.walls.building])
                        row[f"{name}_registration"] = reg.to_dict()
                    errors = grid_errors(moved, crops, truth, cfg.lift.max_depth_m)
                    row[name] = summarise(errors).to_dict()
                    hists[name].append(error_histogram(errors))
                    seed_hists[seed][name].append(hists[name][-1])
                tiles.append(row)
                print(
                    f"{seed} {layout} {rank} {tile_id} {len(crops)} vps: "
                    + " ".join(f"{k} {row[k]['median']:.2f}/{row[k]['p90']:.2f}" for k in variants),
                    flush=True,
                )
    pooled = {k: summarise_histograms(h).to_dict() for k, h in hists.items()}
    print("pooled: " + " ".join(f"{k} {v['median']:.2f}/{v['p90']:.2f}" for k, v in pooled.items()))
    by_seed = {str(s): {k: summarise_histograms(h).to_dict() for k, h in v.items()} for s, v in seed_hists.items()}
    return {"pooled": pooled, "pooled_by_seed": by_seed, "tiles": tiles}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--layouts", default="eixample,oldtown,helsinki")
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--ranks", type=int, default=5, help="the N busiest tiles of each city")
    ap.add_argument("--world", default="typical")
    ap.add_argument("--pose-error", default=None, help="the panos' reported-pose error level (default: the world's)")
    ap.add_argument("--local", default="", help="extra local fields SIGMA:CORR (metres), comma-separated")
    ap.add_argument("--canyon-spacing", type=float, default=None, help="sampling.canyon_spacing_m (0: uniform)")
    ap.add_argument("--out", type=Path, default=Path("docs/bench/lifting-register-tiles.json"))
    args = ap.parse_args()
    cfg = SpotterConfig()
    if args.canyon_spacing is not None:
        cfg = cfg.override({"sampling": {"canyon_spacing_m": args.canyon_spacing}})
    tic = time.perf_counter()
    local = [(float(a), float(b)) for a, b in (v.split(":") for v in args.local.split(",") if v)]
    seeds = [int(s) for s in args.seeds.split(",")]
    result = run(args.layouts.split(","), seeds, args.ranks, args.world, cfg, args.pose_error, local)
    command = "python benchmarks/bench_lifting_registration.py " + " ".join(
        f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if k != "out" and v not in (None, "")
    )
    head = {"world": args.world, "pose_error": args.pose_error or args.world}
    write_raw_report(args.out, command, {**head, **result, "seconds": time.perf_counter() - tic})


if __name__ == "__main__":
    main()
