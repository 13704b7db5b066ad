"""Benchmark: what bounds the landmark error in a world with map and pose error, and what denser imagery would buy.

On the viewpoints `bench_lifting.py` uses (the busiest tile of a simulated city), with the map as mapped and the
crops' reported poses, it measures (truth only to score, and for the oracles, which no lifter can have):
- raycast onto the mapped walls; onto the map shifted by its true mean building shift near the viewpoints; onto
  the map shifted by the best of a grid of translations (oracle); onto every building moved back by its own true
  shift (oracle): how much of the error a whole-map registration can remove, and how much is per building;
- how many viewpoints have a neighbour with overlapping frusta at the sampling's spacing, and how many of those
  pairs survive multiview's re-posing (the rest are look-alike facades);
- denser imagery: for every third viewpoint, two companion crops from the panos about 10 m along its street
  (same heading), multiview-lifted against them, then the facade-distance filter; raycast at the same points; and
  the two fused along each point (weights of the map's and the poses' per-axis σ).
Usage: python benchmarks/bench_lifting_floor.py [--layout eixample] [--world typical] [--viewpoints 48]
       [--out docs/bench/lifting-floor.json]
"""

from __future__ import annotations

import argparse
import copy
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import shapely
import shapely.affinity

from spotter.bench.machine import write_raw_report
from spotter.config import SpotterConfig
from spotter.eval.landmarks import summarise, surface_distance
from spotter.imagery.sim import SimProvider
from spotter.mapdata import MapData
from spotter.pipeline import default_extractor, default_matcher, extract_view
from spotter.sim.city import SimCity
from spotter.sim.maperror import MapErrorModel
from spotter.sim.poseerror import PoseErrorModel
from spotter.tiling import plan_region
from spotter.vision.facade_filter import facade_distance_keep
from spotter.vision.lift import LiftView, WallIndex
from spotter.vision.lift.multiview import MultiviewLifter
from spotter.vision.lift.neighbours import select_neighbours
from spotter.vision.lift.raycast_lifter import RaycastLifter
from spotter.vision.lift.relpose import refine_neighbour
from spotter.vision.masks import get_masker

COMPANION_STEP_M = 10.0  # the simulator's pano spacing along a street
GRID_M = np.arange(-1.5, 1.51, 0.5)


def _moved(map_data: MapData, shift: dict[str, tuple[float, float]] | tuple[float, float]) -> WallIndex:
    """Walls of a copy of the map with every building (or each by its id) translated."""
    out = copy.deepcopy(map_data)
    for b in out.buildings:
        dx, dy = shift[b.id] if isinstance(shift, dict) else shift
        b.footprint = shapely.affinity.translate(b.footprint, dx, dy)
    return WallIndex.from_map(out)


def _raycast_error(walls: WallIndex, views: list[LiftView], truth, max_depth: float) -> np.ndarray:
    lifter = RaycastLifter(walls, max_depth)
    errs = []
    for v in views:
        lf = lifter.lift(v, [])
        errs.append(surface_distance(lf.xyz[lf.valid], truth))
    return np.concatenate(errs)


def _companions(view: LiftView, provider: SimProvider, edges, tree, extractor, masker, cfg) -> list[LiftView]:
    """Crops from the panos COMPANION_STEP_M before and after the view along its (mapped) street, same heading."""
    vp = view.crop.viewpoint
    here = shapely.Point(vp.easting, vp.northing)
    line = edges[int(tree.nearest(here))]
    s = line.project(here)
    a = np.asarray(line.interpolate(max(0.0, s - 1.0)).coords[0])
    b = np.asarray(line.interpolate(min(line.length, s + 1.0)).coords[0])
    u = (b - a) / max(float(np.linalg.norm(b - a)), 1e-9)
    out = []
    for sign in (-1.0, 1.0):
        e, n = vp.easting + sign * COMPANION_STEP_M * u[0], vp.northing + sign * COMPANION_STEP_M * u[1]
        crop = provider.fetch(replace(vp, sample_id=f"{vp.sample_id}_c{int(sign)}", easting=e, northing=n))
        if crop.pano_id != view.crop.pano_id:
            feats, _ = extract_view(extractor, crop.image, masker.mask(crop), cfg)
            out.append(LiftView(crop, feats))
    return out


def run(layout: str, world: str, viewpoints: int, cfg: SpotterConfig) -> dict:
    """Every measurement above on one world's viewpoints."""
    city = SimCity.build(layout, seed=0, map_error=world)
    provider = SimProvider(city)
    groups = plan_region(city.mapped, cfg)
    tile_id = max(groups, key=lambda t: len(groups[t]))
    lc = cfg.lift
    walls = WallIndex.from_map(city.mapped)
    truth = city.map.walls()
    masker = get_masker(lc.mask, walls, lc.max_depth_m)
    extractor, matcher = default_extractor(cfg), default_matcher(cfg)
    tic = time.perf_counter()
    views = []
    for vp in groups[tile_id][:viewpoints]:
        crop = provider.fetch(vp)
        views.append(LiftView(crop, extract_view(extractor, crop.image, masker.mask(crop), cfg)[0]))
    out: dict = {"tile": tile_id, "viewpoints": len(views), "extract_seconds": time.perf_counter() - tic}

    true_by_id = {b.id: b.footprint.centroid for b in city.map.buildings}
    centres = np.array([v.crop.camera.pose.C[:2] for v in views])
    near = shapely.box(*(centres.min(0) - 30.0), *(centres.max(0) + 30.0))
    own = {
        b.id: (true_by_id[b.id].x - b.footprint.centroid.x, true_by_id[b.id].y - b.footprint.centroid.y)
        for b in city.mapped.buildings
    }
    mean = np.mean([own[b.id] for b in city.mapped.buildings if b.footprint.intersects(near)], axis=0)

    def scored(index: WallIndex, on: list[LiftView]) -> dict:
        return summarise(_raycast_error(index, on, truth, lc.max_depth_m)).to_dict()

    sample = views[::4]
    grid = {(float(dx), float(dy)): scored(_moved(city.mapped, (dx, dy)), sample) for dx in GRID_M for dy in GRID_M}
    best = min(grid, key=lambda k: grid[k]["median"])
    out["raycast"] = {
        "mapped": scored(walls, views),
        "mapped_on_every_4th_viewpoint": scored(walls, sample),
        "mean_shift_removed": scored(_moved(city.mapped, (float(mean[0]), float(mean[1]))), views),
        "mean_shift_m": mean.tolist(),
        "best_translation_oracle_on_every_4th_viewpoint": {"shift_m": list(best), **grid[best]},
        "per_building_oracle": scored(_moved(city.mapped, own), views),
    }

    cameras = [v.crop.camera for v in views]
    nbrs = [
        select_neighbours(cameras, i, lc.neighbour_radius_m, lc.min_baseline_m, lc.max_neighbours)
        for i in range(len(views))
    ]
    pairs = reposed = 0
    size = (views[0].crop.image.shape[1], views[0].crop.image.shape[0])
    for i, js in enumerate(nbrs):
        for j in js:
            m = matcher.match(views[i].features, views[j].features, size, size)
            pairs += 1
            if len(m) and refine_neighbour(
                cameras[i], views[i].features.keypoints[m.idx0], cameras[j], views[j].features.keypoints[m.idx1]
            ):
                reposed += 1
    out["sampling"] = {
        "spacing_m": cfg.sampling.spacing_m,
        "viewpoints_with_a_neighbour": sum(1 for n in nbrs if n),
        "neighbour_pairs": pairs,
        "pairs_reposed": reposed,
    }

    edges = [d["geometry"] for _, _, d in city.mapped.roads.edges(data=True)]
    tree = shapely.STRtree(edges)
    lifter = MultiviewLifter(
        matcher, lc.max_depth_m, lc.max_reproj_px, lc.min_parallax_deg, lc.multiview_max_deviation_m
    )
    ray = RaycastLifter(walls, lc.max_depth_m)
    sigma_map = MapErrorModel.level(world).shift_sigma_m
    sigma_pose = PoseErrorModel.level(world).position_sigma_m
    w = sigma_map**2 / max(sigma_map**2 + sigma_pose**2, 1e-12)  # weight of the triangulated point
    errs: dict[str, list[np.ndarray]] = {k: [] for k in ("lifted", "facade_kept", "raycast_there", "fused")}
    n_views = n_comp = 0
    for view in views[::3]:
        comps = _companions(view, provider, edges, tree, extractor, masker, cfg)
        n_views += 1
        n_comp += len(comps)
        lf = lifter.lift(view, comps)
        rf = ray.lift(view, [])
        keep = lf.valid & facade_distance_keep(lf.xyz, walls, lc.tau_dist_m)
        both = keep & rf.valid
        errs["lifted"].append(surface_distance(lf.xyz[lf.valid], truth))
        errs["facade_kept"].append(surface_distance(lf.xyz[keep], truth))
        errs["raycast_there"].append(surface_distance(rf.xyz[both], truth))
        errs["fused"].append(surface_distance(rf.xyz[both] + w * (lf.xyz[both] - rf.xyz[both]), truth))
    out["dense_companions"] = {
        "views": n_views,
        "companion_crops": n_comp,
        "step_m": COMPANION_STEP_M,
        "fused_weight_of_triangulation": w,
        **{k: summarise(np.concatenate(v)).to_dict() for k, v in errs.items()},
    }
    for k in ("lifted", "facade_kept"):
        out["dense_companions"][k]["per_view"] = out["dense_companions"][k]["points"] / max(1, n_views)
    out["seconds"] = time.perf_counter() - tic
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--layout", default="eixample")
    ap.add_argument("--world", default="typical")
    ap.add_argument("--viewpoints", type=int, default=48)
    ap.add_argument("--out", type=Path, default=Path("docs/bench/lifting-floor.json"))
    args = ap.parse_args()
    result = run(args.layout, args.world, args.viewpoints, SpotterConfig())
    command = "python benchmarks/bench_lifting_floor.py " + " ".join(
        f"--{k} {v}" for k, v in vars(args).items() if k != "out"
    )
    write_raw_report(args.out, command, {"layout": args.layout, "world": args.world, **result})


if __name__ == "__main__":
    main()
