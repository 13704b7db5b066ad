"""Map-to-imagery registration (`spotter.vision.lift.registration`): the offset of a hand-built map from its pano
positions against hand-computed values, the minimum-evidence fallbacks, and a tile build that lifts onto the
registered walls while seeing only the mapped map and the reported poses."""

from __future__ import annotations

from dataclasses import replace

import networkx as nx
import numpy as np
import pytest
import shapely
import shapely.affinity
from shapely.geometry import LineString, box

from spotter.camera import Camera, Intrinsics, Pose
from spotter.config import LiftConfig, SpotterConfig
from spotter.geo import tile_id
from spotter.imagery.base import Crop, Viewpoint
from spotter.imagery.sim import SimProvider
from spotter.mapdata import Building, MapData, MapSource
from spotter.pipeline import build_tile, train_codebook
from spotter.sim.city import SimCity
from spotter.tiles.schema import TileGraph
from spotter.tiling import plan_region
from spotter.vision.features import get_extractor
from spotter.vision.lift import WallIndex
from spotter.vision.lift.registration import RoadIndex, estimate_offset, register_crops, registration_params
from tests.synthetic import textured

MAP_SHIFT = np.array([0.8, -0.6])  # mapped minus true, metres (east, north)
DEFAULT = registration_params(LiftConfig())  # 3 runs, half a run across, prior and noise σ 1.5 m
WIDE = replace(DEFAULT, prior_sigma_m=1e6)  # no prior: the plain robust fit


def grid_map(shift=(0.0, 0.0), lines=(0.0, 100.0, 200.0), horizontal=True, vertical=True) -> MapData:
    """A 2 x 2 block grid: roads along x and y at `lines` (edges 100 m long between grid nodes), a 60 m square
    building in each block, everything translated by `shift`."""
    g = nx.Graph()
    dx, dy = shift
    for i, a in enumerate(lines):
        for j, b in enumerate(lines):
            g.add_node((i, j), x=a + dx, y=b + dy)
    for i, a in enumerate(lines):
        for j in range(len(lines) - 1):
            b0, b1 = lines[j], lines[j + 1]
            if vertical:  # x = a, from y = b0 to b1
                g.add_edge((i, j), (i, j + 1), geometry=LineString([(a + dx, b0 + dy), (a + dx, b1 + dy)]))
            if horizontal:  # y = a
                g.add_edge((j, i), (j + 1, i), geometry=LineString([(b0 + dx, a + dy), (b1 + dx, a + dy)]))
    blds = []
    for x0 in lines[:-1]:
        for y0 in lines[:-1]:
            fp = shapely.affinity.translate(box(x0 + 20, y0 + 20, x0 + 80, y0 + 80), dx, dy)
            blds.append(Building(f"b{x0:.0f}_{y0:.0f}", fp, 10.0, height_source="tag"))
    return MapData(32631, blds, g, MapSource("grid", "0" * 64))


def panos_on(map_data: MapData, at=(25.0, 50.0, 75.0), lateral=0.0) -> tuple[np.ndarray, list[str]]:
    """Points `at` metres along every road edge (`lateral` metres to its right), one capture run per edge."""
    xy, dates = [], []
    for k, (_, _, d) in enumerate(sorted(map_data.roads.edges(data=True), key=lambda e: str(e[:2]))):
        line = d["geometry"]
        (x0, y0), (x1, y1) = line.coords
        t = np.array([x1 - x0, y1 - y0]) / line.length
        for s in at:
            p = np.asarray(line.interpolate(s).coords[0])
            xy.append(p + lateral * np.array([t[1], -t[0]]))
            dates.append(f"2020-{k % 12 + 1:02d}")
    return np.array(xy), dates


def test_recovers_a_known_map_offset_from_panos_on_the_true_roads():
    """Panos on the true roads, the map shifted by (0.8, -0.6) m: the correction is (-0.8, 0.6) m."""
    xy, dates = panos_on(grid_map())  # the truth: panos on the true centrelines
    mapped = RoadIndex.from_map(grid_map(MAP_SHIFT))
    off = estimate_offset(xy, dates, mapped, WIDE)
    assert off.applied and off.runs == 12 and off.panos == 36
    assert off.weakest_axis_runs == pytest.approx(6.0)  # 6 runs across each axis
    np.testing.assert_allclose(off.shift, -MAP_SHIFT, atol=1e-6)


def test_prior_shrinks_the_fit_by_runs_over_runs_plus_noise_over_prior_squared():
    """With σ_noise = σ_prior and 6 runs across each axis the Gaussian MAP is 6/7 of the plain fit (the robust loss
    bends it by under 5 mm at these residuals)."""
    xy, dates = panos_on(grid_map())
    off = estimate_offset(xy, dates, RoadIndex.from_map(grid_map(MAP_SHIFT)), DEFAULT)
    np.testing.assert_allclose(off.shift, -MAP_SHIFT * 6.0 / 7.0, atol=5e-3)


def test_no_offset_when_the_map_is_true():
    xy, dates = panos_on(grid_map())
    off = estimate_offset(xy, dates, RoadIndex.from_map(grid_map()), WIDE)
    assert off.applied
    np.testing.assert_allclose(off.shift, 0.0, atol=1e-9)


def test_a_run_off_its_road_pulls_the_robust_fit_less_than_least_squares():
    """One run 5 m to the side of its road: 6 runs constrain that axis, so least squares would move 5/6 m along
    it; the robust (Cauchy) fit stays within 0.35 m."""
    xy, dates = panos_on(grid_map())
    mapped = RoadIndex.from_map(grid_map(MAP_SHIFT))
    _, normal, _ = mapped.residuals(xy[:1], WIDE)
    xy = xy.copy()
    xy[[i for i, d in enumerate(dates) if d == dates[0]]] += 5.0 * normal[0]
    off = estimate_offset(xy, dates, mapped, WIDE)
    axis = int(np.argmax(np.abs(normal[0])))
    assert off.applied and abs(off.shift[axis] + MAP_SHIFT[axis]) < 0.35
    assert abs(off.shift[1 - axis] + MAP_SHIFT[1 - axis]) < 1e-6


def test_falls_back_to_no_correction_with_too_few_runs():
    xy, dates = panos_on(grid_map())
    first_two = [i for i, d in enumerate(dates) if d in dates[:4]]  # the panos of two edges (3 each)
    mapped = RoadIndex.from_map(grid_map(MAP_SHIFT))
    off = estimate_offset(xy[first_two], [dates[i] for i in first_two], mapped, DEFAULT)
    assert not off.applied and off.runs == 2 and off.reason == "2 capture runs on mapped roads, fewer than 3"
    np.testing.assert_array_equal(off.shift, [0.0, 0.0])


def test_falls_back_to_no_correction_with_roads_in_one_direction():
    xy, dates = panos_on(grid_map(vertical=False))
    off = estimate_offset(xy, dates, RoadIndex.from_map(grid_map(MAP_SHIFT, vertical=False)), DEFAULT)
    assert not off.applied and off.runs == 6 and off.reason == "roads in one direction only (0.0 runs across them)"
    np.testing.assert_array_equal(off.shift, [0.0, 0.0])


def test_panos_far_from_roads_or_at_intersections_are_not_evidence():
    mapped = RoadIndex.from_map(grid_map(MAP_SHIFT))
    xy, dates = panos_on(grid_map(), at=(3.0, 97.0))  # within 8 m of an edge's end: ambiguous
    assert estimate_offset(xy, dates, mapped, DEFAULT).panos == 0
    xy, dates = panos_on(grid_map(), lateral=9.0)  # beyond the 8 m snap: on no mapped road
    off = estimate_offset(xy, dates, mapped, DEFAULT)
    assert off.panos == 0 and off.reason == "0 capture runs on mapped roads, fewer than 3"


def test_implausibly_large_offset_is_not_applied():
    xy, dates = panos_on(grid_map())
    off = estimate_offset(xy, dates, RoadIndex.from_map(grid_map(MAP_SHIFT)), replace(WIDE, max_shift_m=0.5))
    assert not off.applied and off.reason == "estimate 1.0 m exceeds 0.5 m"


W, H = 160, 120


class GridProvider:
    """Crops of a textured image at the true pano positions of the grid, each looking across its road."""

    name = "grid-test"

    def __init__(self, positions: dict[str, tuple[np.ndarray, float]]) -> None:
        self.positions = positions
        self.image = textured(3)[:H, :W].copy()

    def fetch(self, vp: Viewpoint) -> Crop:
        xy, heading = self.positions[vp.sample_id]
        cam = Camera(Intrinsics.from_fov(W, H, 90.0), Pose.from_heading([xy[0], xy[1], 2.5], heading))
        return Crop(vp, self.image, cam, pano_id=f"p-{vp.sample_id}", capture_date=f"2020-{vp.sample_id[1:3]}")


def grid_build(register: bool, local: bool = False):
    """Build one tile from the grid's panos (reported = true positions) against the shifted map, with one shift per
    tile or (`local`) the configured local field; returns the build, the mapped walls and the tile's crops."""
    truth, mapped = grid_map(), grid_map(MAP_SHIFT)
    xy, dates = panos_on(truth)
    positions, vps = {}, []
    for k, (p, d) in enumerate(zip(xy, dates, strict=True)):
        on_x_road = abs(p[1] - round(p[1] / 100) * 100) < 1e-6  # a road along x: look north or south
        heading = (0.0 if p[1] <= 100 else 180.0) if on_x_road else (90.0 if p[0] <= 100 else 270.0)
        sid = f"s{d[5:7]}{k:03d}"
        positions[sid] = (p, heading)
        vps.append(Viewpoint(sid, p[0], p[1], heading, 0.0, 90.0, W, H, False))
    cfg = SpotterConfig().override(
        {"features": {"backend": "sift"}, "lift": {"register_map": register, "max_neighbours": 0, "tau_dist_m": 0.2}}
    )
    cfg = cfg.override({"lift": {"register_local_sigma_m": LiftConfig().register_local_sigma_m if local else 0.0}})
    cfg = cfg.override({"global_desc": {"clusters": 4, "pca_dim": 0}})
    provider = GridProvider(positions)
    sift = get_extractor("sift")
    codebook = train_codebook([provider.fetch(vps[0])], cfg, extractor=sift)
    graph = TileGraph(np.array(["a"]), np.array([[100.0, 100.0]]), np.zeros((0, 2), np.int32), np.zeros(0, np.float32))
    tid = tile_id(32631, 100.0, 100.0, 250.0)
    res = build_tile(tid, vps, provider, mapped, cfg, codebook, graph, {"imagery": "grid"}, extractor=sift)
    return res, WallIndex.from_map(mapped), [provider.fetch(vp) for vp in vps]


def test_tile_lifts_onto_the_registered_walls_and_records_the_offset():
    res, mapped_walls, _ = grid_build(register=True)
    reg = res.tile.attrs["map_registration"]
    assert reg["applied"] and reg["runs"] == 12 and reg["panos"] == 36
    np.testing.assert_allclose(reg["shift_m"], -MAP_SHIFT * 6.0 / 7.0, atol=5e-3)
    xyz = res.tile.kp_xyz.astype(np.float64) + np.array([*res.tile.origin, 0.0])
    assert len(xyz) > 200
    on_registered = mapped_walls.shifted(np.array(reg["shift_m"])).distance_to(xyz[:, :2])
    assert np.max(on_registered) < 0.01  # every stored landmark lies on a registered wall (float32 storage)
    assert np.median(mapped_walls.distance_to(xyz[:, :2])) > 0.5  # and not on the walls as mapped
    # the facade filter (τ 0.2 m here) measures against the same walls: the mapped ones are 0.51-0.69 m away
    assert res.counts["facade"] == res.counts["lifted"]


def test_tile_without_registration_lifts_onto_the_mapped_walls():
    res, mapped_walls, _ = grid_build(register=False)
    assert "map_registration" not in res.tile.attrs
    xyz = res.tile.kp_xyz.astype(np.float64) + np.array([*res.tile.origin, 0.0])
    assert len(xyz) > 200 and np.max(mapped_walls.distance_to(xyz[:, :2])) < 0.01


def test_register_crops_counts_each_pano_once():
    truth = grid_map()
    xy, dates = panos_on(truth)
    crops = []
    for k, (p, d) in enumerate(zip(xy, dates, strict=True)):
        for heading in (0.0, 90.0, 180.0, 270.0):
            cam = Camera(Intrinsics.from_fov(W, H, 90.0), Pose.from_heading([p[0], p[1], 2.5], heading))
            vp = Viewpoint(f"s{k}", p[0], p[1], heading, 0.0, 90.0, W, H, False)
            crops.append(Crop(vp, np.zeros((H, W, 3), np.uint8), cam, pano_id=f"p{k}", capture_date=d))
    off = register_crops(crops, grid_map(MAP_SHIFT), WIDE)
    assert off.panos == 36 and off.runs == 12
    np.testing.assert_allclose(off.shift, -MAP_SHIFT, atol=1e-6)
    no_ids = [replace(c, pano_id="") for c in crops]  # imagery without pano ids: deduplicated by position
    assert register_crops(no_ids, grid_map(MAP_SHIFT), WIDE).panos == 36


@pytest.mark.parametrize("layout", ["eixample", "oldtown"])
def test_on_the_simulator_the_estimate_uses_only_reported_poses_and_narrows_the_offset(layout):
    """Per tile of a `typical` city: the registration reads the reported pano positions and the mapped roads (it
    equals the estimate from those, not from the true positions), and over the tiles where it applies it brings
    the map closer to the true buildings near the panos than no correction does (measured, seeds 0 and 1: Eixample
    13 tiles, 0.89 m of offset left against 1.13 m; old town 7 tiles, 0.67 m against 1.35 m)."""
    errors, raw = [], []
    for seed in (0, 1):
        city = SimCity.build(layout, seed=seed, map_error="typical")
        sim = SimProvider(city, seed=seed).sim
        true_c = {b.id: np.asarray(b.footprint.centroid.coords[0]) for b in city.map.buildings}
        mapped_ids = [b.id for b in city.mapped.buildings]
        centres = np.array([true_c[i] for i in mapped_ids])
        moved = np.array([b.footprint.centroid.coords[0] for b in city.mapped.buildings]) - centres
        roads = RoadIndex.from_map(city.mapped)
        for vps in plan_region(city.mapped, SpotterConfig()).values():
            panos = {p.pano_id: p for v in vps if (p := sim.nearest(v.easting, v.northing)) is not None}
            crops = [
                Crop(
                    Viewpoint(p.pano_id, p.easting, p.northing, 0.0, 0.0, 90.0, W, H, False),
                    np.zeros((1, 1, 3), np.uint8),
                    sim.camera(p.pano_id, 0.0, 0.0, 90.0, W, H),  # what the service reports
                    p.pano_id,
                    p.date,
                )
                for p in panos.values()
            ]
            off = register_crops(crops, city.mapped, DEFAULT)
            reported = np.array([[p.reported_easting, p.reported_northing] for p in panos.values()])
            truexy = np.array([[p.easting, p.northing] for p in panos.values()])
            dates = [p.date for p in panos.values()]
            np.testing.assert_array_equal(off.shift, estimate_offset(reported, dates, roads, DEFAULT).shift)
            if not off.applied:
                continue
            assert not np.array_equal(off.shift, estimate_offset(truexy, dates, roads, DEFAULT).shift)
            near = np.min(np.linalg.norm(centres[:, None] - truexy[None], axis=2), axis=1) < 40.0
            target = -moved[near].mean(axis=0)  # what would move the mapped buildings near the panos onto the truth
            errors.append(np.linalg.norm(off.shift - target))
            raw.append(np.linalg.norm(target))
    assert len(errors) >= 6
    assert np.mean(errors) < 0.85 * np.mean(raw)
