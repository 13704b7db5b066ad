"""Per-tile build on simulator crops: raycast accuracy, occluder removal, PnP from a tile, fetch failures."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from spotter.camera import Camera, Intrinsics, Pose
from spotter.config import SpotterConfig
from spotter.geo import tile_id
from spotter.imagery.base import Crop, FetchError, Viewpoint
from spotter.imagery.folder import FolderProvider
from spotter.pipeline import build_tile, train_codebook
from spotter.sim.city import SimCity
from spotter.sim.occluders import Occluder
from spotter.sim.render import Renderer
from spotter.tiles.schema import TileGraph
from spotter.tiles.store import read_tile, write_tile
from spotter.vision.facade_filter import multiview_consistency
from spotter.vision.features import get_extractor
from spotter.vision.features.base import Features
from spotter.vision.lift import LiftView, WallIndex, get_lifter
from spotter.vision.masks import get_masker
from spotter.vision.matching import MutualNearestNeighbour

W, H = 320, 240


class RenderProvider:
    """Simulator crops straight from the renderer (ground-truth depth and instance ids), with optional failures."""

    name = "sim-test"

    def __init__(self, city: SimCity, occluders=(), fail: frozenset[str] = frozenset(), up: float = 2.5) -> None:
        self.renderer = Renderer(city)
        self.occluders = tuple(occluders)
        self.fail = fail
        self.up = up

    def camera(self, vp: Viewpoint) -> Camera:
        K = Intrinsics.from_fov(vp.width, vp.height, vp.fov_deg)
        return Camera(K, Pose.from_heading([vp.easting, vp.northing, self.up], vp.heading_deg, vp.pitch_deg))

    def fetch(self, vp: Viewpoint) -> Crop:
        if vp.id in self.fail:
            raise FetchError("not_found", "no imagery here")
        cam = self.camera(vp)
        r = self.renderer.render(cam, occluders=self.occluders)
        return Crop(vp, r.rgb, cam, pano_id=f"p-{vp.sample_id}", depth=r.depth, instance=r.instance)


@pytest.fixture(scope="module")
def scene():
    """An Eixample street: a point mid-block, the along-street direction and the heading of the nearer facade."""
    city = SimCity.build("eixample", 0, map_error="none")  # an exact world: lifting is checked against the truth
    walls = WallIndex.from_map(city.map)
    best = None
    for _, _, d in city.map.roads.edges(data=True):
        g = d["geometry"]
        if g.length < 80:
            continue
        p, q = g.interpolate(0.45, normalized=True), g.interpolate(0.55, normalized=True)
        along = math.degrees(math.atan2(q.x - p.x, q.y - p.y)) % 360
        for side in (along + 90, along - 90):
            h = math.radians(side)
            hit = walls.cast(np.array([p.x, p.y, 2.5]), np.array([[math.sin(h), math.cos(h), 0.0]]), 80.0)
            if hit.hit[0] and (best is None or hit.range_m[0] < best[3]):
                best = (np.array([p.x, p.y]), along, side % 360, hit.range_m[0])
    centre, along, side, dist = best
    return city, walls, centre, along, side, dist


def viewpoints_along(centre, along, heading, offsets, prefix="s"):
    a = math.radians(along)
    out = []
    for k, off in enumerate(offsets):
        e, n = centre[0] + off * math.sin(a), centre[1] + off * math.cos(a)
        out.append(Viewpoint(f"{prefix}{k}", e, n, heading, 5.0, 90.0, W, H, False))
    return out


def gt_points(crop: Crop, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth world points from the simulator's depth at keypoints and their instance ids."""
    x = np.clip(np.round(uv[:, 0]).astype(int), 0, W - 1)
    y = np.clip(np.round(uv[:, 1]).astype(int), 0, H - 1)
    z = crop.depth[y, x].astype(np.float64)
    return crop.camera.unproject(uv, z), crop.instance[y, x]


@pytest.fixture(scope="module")
def xfeat():
    return get_extractor("xfeat")


def test_raycast_matches_simulator_depth_on_facade_keypoints(scene, xfeat):
    city, walls, centre, along, side, _ = scene
    provider = RenderProvider(city)
    cfg = SpotterConfig()
    masker = get_masker("map", walls, cfg.lift.max_depth_m)
    lifter = get_lifter("raycast", cfg, walls)
    within, total = 0, 0
    for vp in viewpoints_along(centre, along, side, [0.0]) + viewpoints_along(centre, along, side + 40, [5.0], "o"):
        crop = provider.fetch(vp)
        feats = xfeat.extract(crop.image, 1024, masker.mask(crop))
        lifted = lifter.lift(LiftView(crop, feats), [])
        gt, inst = gt_points(crop, feats.keypoints)
        facade = inst >= 0
        err = np.linalg.norm(lifted.xyz[facade] - gt[facade], axis=1)
        within += int(np.sum(lifted.valid[facade] & (err < 0.5)))
        total += int(facade.sum())
    assert total > 300
    assert within / total >= 0.9


def _cars_in_front(walls, centre, along, side, dist, n=3):
    """Parked cars 3 m in front of the facade, spread along the street around the centre."""
    a, s = math.radians(along), math.radians(side)
    cars = []
    for k, off in enumerate(np.linspace(-6, 6, n)):
        e = centre[0] + off * math.sin(a) + (dist - 3.0) * math.sin(s)
        nn = centre[1] + off * math.cos(a) + (dist - 3.0) * math.cos(s)
        cars.append(Occluder("car", e, nn, along, 4.2, 1.8, 1.5, seed=k))
    return cars


def _three_views_with_cars(scene, xfeat, cfg: SpotterConfig) -> tuple[list, list]:
    """Three crops 4 m apart along the street with cars in front of the facade: their views and raycast lifts."""
    city, walls, centre, along, side, dist = scene
    provider = RenderProvider(city, occluders=_cars_in_front(walls, centre, along, side, dist))
    masker = get_masker("map", walls, cfg.lift.max_depth_m)
    lifter = get_lifter("raycast", cfg, walls)
    views, lifted = [], []
    for vp in viewpoints_along(centre, along, side, [-4.0, 0.0, 4.0]):
        crop = provider.fetch(vp)
        views.append(LiftView(crop, xfeat.extract(crop.image, 2048, masker.mask(crop))))
        lifted.append(lifter.lift(views[-1], []))
    return views, lifted


def test_multiview_check_removes_points_on_occluders(scene, xfeat):
    walls = scene[1]
    cfg = SpotterConfig()
    views, lifted = _three_views_with_cars(scene, xfeat, cfg)
    matcher = MutualNearestNeighbour(cfg.features.mnn_min_cosine)
    res = multiview_consistency(
        views[1], lifted[1], [(views[0], lifted[0]), (views[2], lifted[2])], matcher, 1.0, 1, walls
    )
    _, inst = gt_points(views[1].crop, views[1].features.keypoints)
    occl = (inst <= -3) & lifted[1].valid
    facade = (inst >= 0) & lifted[1].valid
    assert occl.sum() >= 20  # the cars are in view and their keypoints were lifted onto the wall behind
    removed = 1.0 - res.keep[occl].mean()
    # measured 0.84-0.95 across simulator texture versions: the survivors are confirmed by a wrong match
    # that happens to lift within max_deviation of them in a neighbour
    assert removed >= 0.8
    assert res.keep[facade].mean() > 0.4


def test_multiview_check_at_the_default_settings_removes_half_the_occluder_points(scene, xfeat):
    """The build's own settings: min_support 0 (drop only points that are contradicted and never confirmed),
    max_neighbours (4) neighbours within neighbour_radius_m, the default deviation and depth limits."""
    city, walls, centre, along, side, dist = scene
    provider = RenderProvider(city, occluders=_cars_in_front(walls, centre, along, side, dist))
    cfg = SpotterConfig()
    lc = cfg.lift
    assert lc.multiview_min_support == 0 and lc.max_neighbours == 4
    masker = get_masker(lc.mask, walls, lc.max_depth_m)
    lifter = get_lifter(lc.depth, cfg, walls)
    views, lifted = [], []
    for vp in viewpoints_along(centre, along, side, [-8.0, -4.0, 0.0, 4.0, 8.0]):  # all within neighbour_radius_m
        crop = provider.fetch(vp)
        feats = xfeat.extract(crop.image, 2048, masker.mask(crop))
        views.append(LiftView(crop, feats))
        lifted.append(lifter.lift(views[-1], []))
    res = multiview_consistency(
        views[2],
        lifted[2],
        [(views[k], lifted[k]) for k in (0, 1, 3, 4)],
        MutualNearestNeighbour(cfg.features.mnn_min_cosine),
        lc.multiview_max_deviation_m,
        lc.multiview_min_support,
        walls,
        lc.max_depth_m,
    )
    _, inst = gt_points(views[2].crop, views[2].features.keypoints)
    occl = (inst <= -3) & lifted[2].valid
    facade = (inst >= 0) & lifted[2].valid
    assert occl.sum() >= 20
    removed = 1.0 - res.keep[occl].mean()
    # measured: 40 of 77 occluder points removed (0.52; 0.26 with only the two nearest neighbours), 88 % of the
    # facade points kept; min_support 1 (the test above) removes 0.83 here but keeps only 78 % of the facade
    assert removed >= 0.4
    assert res.keep[facade].mean() > 0.8


def _pnp(tile, crop_q, feats_q, cfg):
    matcher = MutualNearestNeighbour(cfg.features.mnn_min_cosine)
    obj, img = [], []
    for v in range(tile.n_viewpoints):
        sl = tile.keypoint_slice(v)
        fdb = Features(tile.kp_xy[sl], tile.kp_desc[sl].astype(np.float32), tile.kp_conf[sl])
        m = matcher.match(feats_q, fdb, (W, H), (W, H))
        obj.append(tile.world_xyz(v)[m.idx1])
        img.append(feats_q.keypoints[m.idx0])
    obj, img = np.concatenate(obj), np.concatenate(img)
    local = obj - obj.mean(axis=0)  # solve in a local frame: UTM magnitudes cost float precision
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        local,
        img.astype(np.float64),
        crop_q.camera.K.K,
        None,
        reprojectionError=3.0,
        iterationsCount=2000,
        flags=cv2.SOLVEPNP_SQPNP,
    )
    assert ok and len(inl) >= 12
    R, _ = cv2.Rodrigues(rvec)
    return (-R.T @ tvec).ravel() + obj.mean(axis=0)


@pytest.mark.slow
def test_tile_from_sim_localizes_a_fresh_query_within_a_metre(scene, xfeat, tmp_path):
    city, walls, centre, along, side, _ = scene
    provider = RenderProvider(city)
    vps = viewpoints_along(centre, along, side, [-8.0, -4.0, 0.0, 4.0, 8.0])
    vps.append(Viewpoint("gone", vps[0].easting, vps[0].northing, 0.0, 5.0, 90.0, W, H, False))
    provider.fail = frozenset({vps[-1].id})
    cfg = SpotterConfig()
    crops = [provider.fetch(v) for v in vps[:3]]
    codebook = train_codebook(crops, cfg.override({"global_desc": {"clusters": 8, "pca_dim": 0}}), extractor=xfeat)
    tid = tile_id(city.map.epsg, centre[0], centre[1], 250.0)
    graph = TileGraph(np.array(["a"]), np.array([centre]), np.zeros((0, 2), np.int32), np.zeros(0, np.float32))
    source = {"osm_sha256": city.map.source.sha256, "osm_date": "", "imagery": "sim"}
    res = build_tile(tid, vps, provider, city.map, cfg, codebook, graph, source, extractor=xfeat)
    assert [(f.viewpoint_id, f.reason) for f in res.failures] == [("gone_h000", "not_found")]
    assert res.counts["requested"] == 6 and res.counts["fetched"] == 5 and res.counts["failed"] == 1
    assert res.counts["extracted"] >= res.counts["lifted"] >= res.counts["facade"] >= res.counts["consistent"] > 200
    assert set(res.timings) >= {"fetch", "mask", "extract", "lift", "filter", "global"}
    assert set(res.cpu) == set(res.timings) and res.cpu["fetch"] > 0 and res.cpu["extract"] > 0
    tile = res.tile
    assert tile.attrs["failures"] == [{"viewpoint": "gone_h000", "reason": "not_found", "detail": "no imagery here"}]
    assert tile.attrs["codebook_id"] == codebook.id and tile.attrs["depth_backend"] == "raycast"
    np.testing.assert_allclose(np.linalg.norm(tile.global_desc.astype(np.float32), axis=1), 1.0, atol=2e-3)
    # stored 3D points sit on the simulator's surfaces (check viewpoint 2 against its depth)
    crop2 = provider.fetch(vps[2])
    gt, _ = gt_points(crop2, tile.kp_xy[tile.keypoint_slice(2)].astype(np.float64))
    assert np.median(np.linalg.norm(tile.world_xyz(2) - gt, axis=1)) < 0.2
    write_tile(tile, tmp_path)
    back = read_tile(next(tmp_path.glob("*.zarr.zip")))
    np.testing.assert_array_equal(back.kp_xyz, tile.kp_xyz)
    # a pedestrian query: lower camera, 2 m off the sampled line, turned 15 degrees, between samples
    a, s = math.radians(along), math.radians(side)
    qc = np.array(
        [centre[0] + 2.0 * math.sin(a) + 2.0 * math.sin(s), centre[1] + 2.0 * math.cos(a) + 2.0 * math.cos(s)]
    )
    qvp = Viewpoint("q", qc[0], qc[1], side + 15.0, 0.0, 80.0, W, H, False)
    q = RenderProvider(city, up=1.6).fetch(qvp)
    fq = xfeat.extract(q.image, cfg.features.query_max_keypoints)
    est = _pnp(back, q, fq, cfg)
    assert np.linalg.norm(est - q.camera.pose.C) < 1.0


def _write_posed_folder(folder, crops):
    """Simulator crops as a posed-photo folder: images/*.png and poses.csv (DESIGN.md's columns)."""
    (folder / "images").mkdir(parents=True)
    rotation = ",".join(f"r{i}{j}" for i in range(3) for j in range(3))
    rows = [f"image,width,height,fx,fy,cx,cy,epsg,easting,northing,up,{rotation}"]
    for crop, epsg in crops:
        name = f"{crop.viewpoint.sample_id}.png"
        cv2.imwrite(str(folder / "images" / name), cv2.cvtColor(crop.image, cv2.COLOR_RGB2BGR))
        K, C, R = crop.camera.K, crop.camera.pose.C, crop.camera.pose.R
        vals = [name, K.width, K.height, K.fx, K.fy, K.cx, K.cy, epsg, *C.tolist(), *R.ravel().tolist()]
        rows.append(",".join(repr(v) if isinstance(v, float) else str(v) for v in vals))
    (folder / "poses.csv").write_text("\n".join(rows) + "\n")


@pytest.mark.slow
def test_folder_of_posed_photos_builds_by_multiview_and_localizes_a_held_back_photo(scene, xfeat, tmp_path):
    city, walls, centre, along, side, _ = scene
    render = RenderProvider(city)
    offsets = [-6.0, -4.0, -2.0, 0.0, 2.0, 4.0, 6.0]
    crops = [render.fetch(v) for v in viewpoints_along(centre, along, side, offsets, "p")]
    held = render.fetch(viewpoints_along(centre, along, side + 10, [1.0], "held")[0])  # between photos, turned 10°
    _write_posed_folder(tmp_path / "photos", [(c, city.map.epsg) for c in crops])
    provider = FolderProvider(tmp_path / "photos")
    vps = provider.viewpoints()
    cfg = SpotterConfig().override({"global_desc": {"clusters": 8, "pca_dim": 0}})
    codebook = train_codebook([provider.fetch(v) for v in vps[:3]], cfg, extractor=xfeat)
    tid = vps[0].tile_id
    graph = TileGraph(np.zeros(0, str), np.zeros((0, 2)), np.zeros((0, 2), np.int32), np.zeros(0, np.float32))
    res = build_tile(tid, vps, provider, None, cfg, codebook, graph, {"imagery": "folder"}, extractor=xfeat)
    tile = res.tile
    assert tile.attrs["depth_backend"] == "multiview" and tile.attrs["mask_backend"] == "none"
    assert res.counts["consistent"] > 300
    # triangulated points against the simulator's depth (10-40 m facades): median error under 0.5 m
    errs = []
    for v, crop in enumerate(crops):
        gt, inst = gt_points(crop, tile.kp_xy[tile.keypoint_slice(v)].astype(np.float64))
        errs.append(np.linalg.norm(tile.world_xyz(v) - gt, axis=1)[inst >= 0])
    assert np.median(np.concatenate(errs)) < 0.5
    fq = xfeat.extract(held.image, cfg.features.query_max_keypoints)
    est = _pnp(tile, held, fq, cfg)
    assert np.linalg.norm(est - held.camera.pose.C) < 0.5


def _clip_near_loop(cam, near):
    """The renderer's and the map mask's near-plane clip as they were before their all-in-front shortcut."""
    out = []
    n = len(cam)
    for i in range(n):
        a, b = cam[i], cam[(i + 1) % n]
        ina, inb = a[2] >= near, b[2] >= near
        if ina:
            out.append(a)
        if ina != inb:
            out.append(a + (b - a) * (near - a[2]) / (b[2] - a[2]))
    return np.asarray(out, float).reshape(-1, 3)


def _multiview_all_points(view, lifted, neighbours, matcher, max_deviation_m, min_support, walls=None, max_depth_m=80):
    """multiview_consistency as it was before it cast only the valid points' rays: visibility of every point."""
    from spotter.vision.facade_filter import ConsistencyResult, visible_from

    n = len(lifted)
    confirmed, contradicted, visible = np.zeros(n, int), np.zeros(n, int), np.zeros(n, int)
    size0 = (view.crop.image.shape[1], view.crop.image.shape[0])
    for nb_view, nb_lift in neighbours:
        visible += visible_from(nb_view, lifted.xyz, walls, max_depth_m) & lifted.valid
        size1 = (nb_view.crop.image.shape[1], nb_view.crop.image.shape[0])
        m = matcher.match(view.features, nb_view.features, size0, size1)
        if len(m) == 0:
            continue
        both = lifted.valid[m.idx0] & nb_lift.valid[m.idx1]
        i0, i1 = m.idx0[both], m.idx1[both]
        dev = np.linalg.norm(lifted.xyz[i0] - nb_lift.xyz[i1], axis=1)
        np.add.at(confirmed, i0[dev <= max_deviation_m], 1)
        np.add.at(contradicted, i0[dev > max_deviation_m], 1)
    keep = lifted.valid.copy()
    keep &= ~((contradicted > 0) & (confirmed == 0))
    keep &= ~((visible > 0) & (confirmed < min_support))
    return ConsistencyResult(keep, confirmed, contradicted, visible)


def test_tile_equals_the_tile_of_the_build_before_its_speed_ups(scene, xfeat, monkeypatch):
    """Issue 19's build speed-ups change no stored value: a tile built with the pre-speed-up code paths (nearest-wall
    distance for the facade filter, every point's visibility ray, the looping near-plane clips, the renderer's depth
    range tests on every pixel of every quad, kornia's resize to the same size) holds bitwise the same keypoints,
    descriptors, landmarks, confidences and global descriptors."""
    import kornia.feature

    import spotter.pipeline
    import spotter.sim.render
    import spotter.vision.masks

    city, walls, centre, along, side, dist = scene
    provider = RenderProvider(city, occluders=_cars_in_front(walls, centre, along, side, dist))
    vps = [  # 320 x 256: both sides multiples of 32, so XFeat's resize is the skipped identity
        Viewpoint(v.id, v.easting, v.northing, v.heading_deg, v.pitch_deg, v.fov_deg, 320, 256, False)
        for v in viewpoints_along(centre, along, side, [-6.0, -3.0, 0.0, 3.0, 6.0])
    ]
    cfg = SpotterConfig()
    small = cfg.override({"global_desc": {"clusters": 8, "pca_dim": 0}})
    codebook = train_codebook([provider.fetch(v) for v in vps[:3]], small, extractor=xfeat)
    tid = tile_id(city.map.epsg, centre[0], centre[1], 250.0)
    graph = TileGraph(np.array(["a"]), np.array([centre]), np.zeros((0, 2), np.int32), np.zeros(0, np.float32))
    source = {"osm_sha256": city.map.source.sha256, "osm_date": "", "imagery": "sim"}
    new = build_tile(tid, vps, provider, city.map, cfg, codebook, graph, source, extractor=xfeat).tile
    with monkeypatch.context() as m:
        m.setattr(WallIndex, "within", lambda self, xy, radius: self.distance_to(xy) <= radius)
        m.setattr(spotter.pipeline, "multiview_consistency", _multiview_all_points)
        m.setattr(spotter.sim.render, "_clip_near", _clip_near_loop)
        m.setattr(spotter.sim.render, "_plane_range", lambda *args: (-np.inf, np.inf))  # every depth test, each pixel
        m.setattr(spotter.vision.masks, "_clip_near", _clip_near_loop)
        m.setattr(type(xfeat._model), "_preprocess_tensor", kornia.feature.XFeat._preprocess_tensor)
        old = build_tile(tid, vps, provider, city.map, cfg, codebook, graph, source, extractor=xfeat).tile
    assert new.attrs["counts"] == old.attrs["counts"]
    assert new.attrs["counts"]["facade"] > new.attrs["counts"]["consistent"] > 500  # both filters removed points
    for name in ("kp_offsets", "kp_xy", "kp_desc", "kp_xyz", "kp_conf", "global_desc"):
        np.testing.assert_array_equal(getattr(new, name), getattr(old, name), err_msg=name)


def test_within_is_distance_to_at_most_the_radius():
    """The facade filter's bounded query against the nearest-wall distance, hand-computed for one 10 m wall and on
    points placed at the radius (plus or minus 1e-12 m) off every wall of a simulated city."""
    from spotter.mapdata import Walls

    one = WallIndex(Walls(np.array([[0.0, 0.0]]), np.array([[10.0, 0.0]]), np.array([5.0]), np.array([0])))
    xy = np.array([[5.0, 1.0], [5.0, 1.0 + 1e-9], [11.0, 0.0], [12.0, 0.0], [-0.5, 0.0], [5.0, -0.999]])
    assert one.within(xy, 1.0).tolist() == [True, False, True, False, True, True]
    assert one.within(xy, 2.0).tolist() == [True] * 6
    assert one.within(np.zeros((0, 2)), 1.0).tolist() == []
    empty = WallIndex(Walls(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), np.zeros(0, int)))
    assert empty.within(xy, 1.0).tolist() == [False] * 6
    walls = WallIndex.from_map(SimCity.build("eixample", 0).map)
    w = walls.walls
    e = w.p1 - w.p0
    n = np.stack([e[:, 1], -e[:, 0]], axis=1) / np.linalg.norm(e, axis=1)[:, None]
    pts = [w.p0 + e * s + n * k for s in (0.1, 0.5, 0.9) for k in (-1 - 1e-12, -1.0, 1 - 1e-12, 1.0, 1 + 1e-12, 2.5)]
    pts = np.concatenate(pts)
    keep = walls.within(pts, 1.0)
    np.testing.assert_array_equal(keep, walls.distance_to(pts) <= 1.0)
    assert 0.3 < keep.mean() < 0.9  # points on both sides of the radius


def test_multiview_check_equals_the_check_that_casts_every_points_ray(scene, xfeat):
    """Visibility rays only for valid points (and none with min_support 0, where visibility decides nothing): the
    same keep flags and counts as casting every point's ray, with 40 of the points made invalid."""
    walls = scene[1]
    cfg = SpotterConfig()
    views, lifted = _three_views_with_cars(scene, xfeat, cfg)
    lifted[1].valid[::7][:40] = False
    nbrs = [(views[0], lifted[0]), (views[2], lifted[2])]
    matcher = MutualNearestNeighbour(cfg.features.mnn_min_cosine)
    for support in (0, 1, 2):
        got = multiview_consistency(views[1], lifted[1], nbrs, matcher, 1.0, support, walls)
        want = _multiview_all_points(views[1], lifted[1], nbrs, matcher, 1.0, support, walls)
        np.testing.assert_array_equal(got.keep, want.keep)
        np.testing.assert_array_equal(got.confirmed, want.confirmed)
        np.testing.assert_array_equal(got.contradicted, want.contradicted)
        if support == 0:
            assert got.visible is None
        else:
            np.testing.assert_array_equal(got.visible, want.visible)
    assert 0 < want.visible.sum() and want.keep.sum() < got.keep.size - 40  # the support check dropped points


def test_a_tile_built_before_its_codebook_equals_the_tile_built_with_it(scene, xfeat):
    """`defer_global` then `describe_tile` (a build extracting while its codebook trains) gives the same tile."""
    from spotter.errors import InputError
    from spotter.pipeline import describe_tile

    city, _, centre, along, side, _ = scene
    provider = RenderProvider(city)
    vps = viewpoints_along(centre, along, side, [-4.0, 0.0, 4.0])
    cfg = SpotterConfig().override({"global_desc": {"clusters": 8, "pca_dim": 0}})
    codebook = train_codebook([provider.fetch(v) for v in vps[:2]], cfg, extractor=xfeat)
    tid = tile_id(city.map.epsg, centre[0], centre[1], 250.0)
    graph = TileGraph(np.array(["a"]), np.array([centre]), np.zeros((0, 2), np.int32), np.zeros(0, np.float32))
    source = {"osm_sha256": city.map.source.sha256, "osm_date": "", "imagery": "sim"}
    whole = build_tile(tid, vps, provider, city.map, cfg, codebook, graph, source, extractor=xfeat)
    early = build_tile(tid, vps, provider, city.map, cfg, None, graph, source, extractor=xfeat, defer_global=True)
    assert whole.pending_global is None and len(early.pending_global) == 3
    assert early.tile.global_desc.shape == (3, 0) and early.tile.attrs["codebook_id"] == ""
    late = describe_tile(early, codebook)
    assert late.pending_global is None and late.tile.attrs["codebook_id"] == codebook.id
    for name in ("global_desc", "kp_offsets", "kp_xy", "kp_desc", "kp_xyz", "kp_conf"):
        np.testing.assert_array_equal(getattr(late.tile, name), getattr(whole.tile, name), err_msg=name)
    assert set(late.cpu) == set(whole.cpu) and late.counts == whole.counts
    with pytest.raises(InputError, match="already"):
        describe_tile(late, codebook)
    with pytest.raises(InputError, match="defer_global"):
        build_tile(tid, vps, provider, city.map, cfg, codebook, graph, source, extractor=xfeat, defer_global=True)
