"""Benchmark: landmark error per lifting backend in each world (map and street-view pose error level).

Builds the busiest tiles of a simulated city with the `sim` provider (which reports each pano with the world's
pose error and renders the truth) against the map as mapped (the world's OSM error), once per lifter, and scores
every stored landmark against the true walls (`spotter.eval.landmarks`). `--register off,tile,on` builds each lifter
without the map-to-imagery registration (`lift.register_map`), with one shift per tile (`lift.register_local_sigma_m`
0) and as configured (by default a local field), which sees only the tile's crops and the mapped roads;
`--canyon-spacing 0` samples every street every 30 m (as docs/bench/lifting-register.json's tiles); `--viewpoints 0`
takes the whole tile (the registration's evidence is the tile's panos). Crops are
rendered once per world and reused by every build. Each build records its errors' 2 cm histogram; `--pool A.json,B.json`
adds up those of several runs (layouts) into pooled medians and p90s. Writes the raw numbers as JSON.
Usage: python benchmarks/bench_lifting.py [--layout eixample] [--worlds none,typical,poor]
       [--lifters raycast,multiview] [--register off] [--viewpoints 96] [--tile-rank 0] [--config FILE]
       [--canyon-spacing M]
       [--out docs/bench/lifting.json]
       python benchmarks/bench_lifting.py --pool A.json,B.json,... --out POOLED.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from spotter.bench.machine import write_raw_report
from spotter.config import SpotterConfig
from spotter.eval.landmarks import (
    HIST_BINS,
    error_histogram,
    filtered_share,
    summarise,
    summarise_histograms,
    tile_landmark_errors,
)
from spotter.geo import TileKey
from spotter.imagery.base import Crop, Viewpoint
from spotter.imagery.sim import SimProvider
from spotter.pipeline import build_tile, train_codebook
from spotter.sim.city import SimCity
from spotter.tiling import plan_region, tile_graph


class _RenderedOnce:
    """The sim provider with each viewpoint's crop kept, so every build of a world sees the same crops."""

    def __init__(self, provider: SimProvider) -> None:
        self.provider = provider
        self.crops: dict[str, Crop] = {}

    def fetch(self, viewpoint: Viewpoint) -> Crop:
        if viewpoint.id not in self.crops:
            self.crops[viewpoint.id] = self.provider.fetch(viewpoint)
        return self.crops[viewpoint.id]


def run_world(
    layout: str,
    world: str,
    lifters: list[str],
    registers: list[str],
    viewpoints: int,
    cfg: SpotterConfig,
    tile_rank: int = 0,
) -> dict:
    """Landmark error and filter shares of each lifter (without / with map registration) on the same viewpoints."""
    city = SimCity.build(layout, seed=0, map_error=world)
    provider = _RenderedOnce(SimProvider(city))
    groups = plan_region(city.mapped, cfg)
    tile_id = sorted(groups, key=lambda t: (-len(groups[t]), t))[tile_rank]
    vps = groups[tile_id][: viewpoints or None]
    codebook = train_codebook([provider.fetch(v) for v in vps[:: max(1, len(vps) // 8)]], cfg)
    graph = tile_graph(city.mapped, TileKey.parse(tile_id), cfg.tiles.halo_m)
    truth = city.map.walls()
    out = {}
    for lifter in lifters:
        for register in registers:
            name = {"off": lifter, "tile": f"{lifter}+register-tile", "on": f"{lifter}+register"}[register]
            lift = {"depth": lifter, "register_map": register != "off"}
            run = cfg.override({"lift": lift | ({"register_local_sigma_m": 0.0} if register == "tile" else {})})
            tic = time.perf_counter()
            result = build_tile(tile_id, vps, provider, city.mapped, run, codebook, graph, {"imagery": "sim"})
            errors = tile_landmark_errors(result.tile, truth)
            err = summarise(errors)
            hist = error_histogram(errors)
            out[name] = {
                "landmark_error_m": err.to_dict(),
                "filtered_share": filtered_share([result.counts]),
                "landmarks_per_viewpoint": err.points / max(1, len(result.tile.viewpoints["id"])),
                "map_registration": result.tile.attrs.get("map_registration"),
                "seconds": time.perf_counter() - tic,
                "histogram_2cm": {str(i): c for i, c in enumerate(hist) if c},  # bin index -> count
            }
            print(f"{world} {name}: {json.dumps({k: v for k, v in out[name].items() if k != 'histogram_2cm'})}")
    return {"tile": tile_id, "viewpoints": len(vps), "lifters": out}


def _register(value: str) -> str:
    if value not in ("off", "tile", "on"):
        raise SystemExit(f"--register takes off, tile and/or on, got '{value}'")
    return value


def pool(paths: list[Path]) -> dict:
    """Pooled landmark error per world and lifter over several runs' histograms, with each run's own numbers."""
    runs = [json.loads(p.read_text()) for p in paths]
    out: dict[str, dict] = {}
    for run in runs:
        for world, res in run["worlds"].items():
            for name, r in res["lifters"].items():
                entry = out.setdefault(world, {}).setdefault(name, {"histograms": [], "runs": {}})
                hist = [0] * (HIST_BINS + 1)
                for i, c in r["histogram_2cm"].items():
                    hist[int(i)] = c
                entry["histograms"].append(hist)
                entry["runs"][f"{run['layout']} {res['tile']}"] = {
                    "viewpoints": res["viewpoints"],
                    "landmark_error_m": r["landmark_error_m"],
                    "map_registration": r.get("map_registration"),
                }
    return {
        world: {
            name: {"landmark_error_m": summarise_histograms(e.pop("histograms")).to_dict(), **e}
            for name, e in lifters.items()
        }
        for world, lifters in out.items()
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--layout", default="eixample")
    ap.add_argument("--worlds", default="none,typical,poor")
    ap.add_argument("--lifters", default="raycast,multiview")
    ap.add_argument("--register", default="off", help="off, tile, on (comma-separated): registration for each lifter")
    ap.add_argument("--viewpoints", type=int, default=96, help="the first N of the tile (0: all of it)")
    ap.add_argument("--tile-rank", type=int, default=0, help="which tile: 0 the busiest, 1 the next, ...")
    ap.add_argument("--config", type=Path, default=None, help="a SpotterConfig YAML file (defaults otherwise)")
    ap.add_argument("--canyon-spacing", type=float, default=None, help="sampling.canyon_spacing_m (0: uniform)")
    ap.add_argument("--pool", default="", help="comma-separated reports of this script to pool (runs nothing)")
    ap.add_argument("--out", type=Path, default=Path("docs/bench/lifting.json"))
    args = ap.parse_args()
    if args.pool:
        paths = [Path(p) for p in args.pool.split(",")]
        write_raw_report(args.out, f"python benchmarks/bench_lifting.py --pool {args.pool}", {"pooled": pool(paths)})
        return
    cfg = SpotterConfig.load(args.config)
    if args.canyon_spacing is not None:
        cfg = cfg.override({"sampling": {"canyon_spacing_m": args.canyon_spacing}})
    registers = [_register(v) for v in args.register.split(",")]
    lifters = args.lifters.split(",")
    worlds = {
        w: run_world(args.layout, w, lifters, registers, args.viewpoints, cfg, args.tile_rank)
        for w in args.worlds.split(",")
    }
    command = "python benchmarks/bench_lifting.py " + " ".join(
        f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if k not in ("out", "pool") and v is not None
    )
    write_raw_report(args.out, command, {"layout": args.layout, "worlds": worlds})


if __name__ == "__main__":
    main()
