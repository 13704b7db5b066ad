"""Renderer geometry against ground truth: depth = ray/wall intersection, ids, sky/ground, texture consistency."""

from __future__ import annotations

import cv2
import networkx as nx
import numpy as np
import pytest
from shapely.geometry import LineString, Polygon

from spotter.camera import Camera, Intrinsics, Pose
from spotter.mapdata import Building, MapData, MapSource
from spotter.sim.city import SimCity
from spotter.sim.occluders import Occluder
from spotter.sim.render import Renderer
from spotter.sim.styles import assign_facades

E0, N0 = 430000.0, 4581000.0  # UTM 31N, Barcelona


def box_city() -> SimCity:
    """One 20 x 20 m building, 15 m tall, whose south wall is y = N0 from x = E0-10 to E0+10; a street at y = N0-10."""
    fp = Polygon([(E0 - 10, N0), (E0 + 10, N0), (E0 + 10, N0 + 20), (E0 - 10, N0 + 20)])
    g = nx.Graph()
    g.add_node("a", x=E0 - 60, y=N0 - 10)
    g.add_node("b", x=E0 + 60, y=N0 - 10)
    line = LineString([(E0 - 60, N0 - 10), (E0 + 60, N0 - 10)])
    g.add_edge("a", "b", geometry=line, highway="residential", length=line.length)
    m = MapData(32631, [Building("b0", fp, 15.0, 0, "test")], g, MapSource("test", "0"))
    return SimCity(m, "test", 0, assign_facades(m, "eixample", 0))


@pytest.fixture(scope="module")
def renderer() -> Renderer:
    return Renderer(box_city())


def _camera(x, y, z, heading, pitch=0.0, roll=0.0, w=320, h=240, fov=90.0) -> Camera:
    return Camera(Intrinsics.from_fov(w, h, fov), Pose.from_heading([E0 + x, N0 + y, z], heading, pitch, roll))


def test_depth_equals_ray_wall_intersection(renderer):
    cam = _camera(-3.0, -10.0, 2.5, 15.0, 6.0, 3.0)
    out = renderer.render(cam)
    vv, uu = np.mgrid[0:240:7, 0:320:7]
    uv = np.stack([uu.ravel(), vv.ravel()], 1).astype(float)
    rays = cam.rays(uv)  # scaled so that camera z = 1: the ray parameter is the z-depth
    s = (N0 - cam.pose.C[1]) / rays[:, 1]  # intersection with the wall plane y = N0
    hit = cam.pose.C + rays * s[:, None]
    on_wall = (s > 0) & (np.abs(hit[:, 0] - E0) < 9.9) & (hit[:, 2] > 0.1) & (hit[:, 2] < 14.9)
    assert on_wall.sum() > 300
    d = out.depth[uv[on_wall, 1].astype(int), uv[on_wall, 0].astype(int)]
    np.testing.assert_allclose(d, s[on_wall], rtol=1e-4)
    inst = out.instance[uv[on_wall, 1].astype(int), uv[on_wall, 0].astype(int)]
    assert (inst == 0).all()
    assert out.mask[uv[on_wall, 1].astype(int), uv[on_wall, 0].astype(int)].all()


def test_sky_and_ground(renderer):
    cam = _camera(-3.0, -10.0, 2.5, 200.0, 0.0)  # facing away from the building: ground and sky only
    out = renderer.render(cam)
    assert out.rgb.shape == (240, 320, 3) and out.rgb.dtype == np.uint8
    assert out.depth.dtype == np.float32 and out.instance.dtype == np.int32
    assert (out.instance[:100] == -1).all() and np.isinf(out.depth[:100]).all()
    vv, uu = np.mgrid[140:240:9, 0:320:9]
    uv = np.stack([uu.ravel(), vv.ravel()], 1).astype(float)
    rays = cam.rays(uv)
    expected = cam.pose.C[2] / -rays[:, 2]  # the ray meets z = 0 at this z-depth
    got = out.depth[uv[:, 1].astype(int), uv[:, 0].astype(int)]
    assert (out.instance[uv[:, 1].astype(int), uv[:, 0].astype(int)] == -2).all()
    np.testing.assert_allclose(got, expected, rtol=1e-4)
    assert not out.mask.any()


def test_facade_point_lands_on_matching_texture_in_two_views(renderer):
    rng = np.random.default_rng(0)
    pts = np.stack([E0 + rng.uniform(-6, 6, 300), np.full(300, N0), rng.uniform(1.0, 13.0, 300)], 1)
    views = [_camera(-7.0, -11.0, 2.5, 25.0, 12.0), _camera(6.0, -9.0, 2.5, -20.0, 15.0)]
    colours, shifted = [], []
    for cam in views:
        out = renderer.render(cam)
        uv, z = cam.project(pts)
        ij = np.round(uv).astype(int)
        inside = (ij[:, 0] >= 0) & (ij[:, 0] < 320) & (ij[:, 1] >= 0) & (ij[:, 1] < 240)
        assert inside.all()
        np.testing.assert_allclose(out.depth[ij[:, 1], ij[:, 0]], z, rtol=0.02)  # the point is visible
        colours.append(out.rgb[ij[:, 1], ij[:, 0]].astype(float))
        uv2, _ = cam.project(pts + np.array([0.5, 0.0, 0.3]))
        ij2 = np.clip(np.round(uv2).astype(int), 0, [319, 239])
        shifted.append(out.rgb[ij2[:, 1], ij2[:, 0]].astype(float))
    same = np.median(np.abs(colours[0] - colours[1]).mean(1))
    other = np.median(np.abs(colours[0] - shifted[1]).mean(1))
    assert same < 12.0
    assert other > 2.0 * same


def test_camera_next_to_wall_is_clipped_at_the_near_plane(renderer):
    cam = _camera(0.0, -0.5, 2.0, 30.0, 0.0)  # 0.5 m from the wall, looking obliquely along it
    out = renderer.render(cam)
    c = (160, 120)
    ray = cam.rays(np.array([c], float))[0]
    s = (N0 - cam.pose.C[1]) / ray[1]
    assert out.depth[c[1], c[0]] == pytest.approx(s, rel=1e-4)
    assert np.isfinite(out.depth).mean() > 0.5


def test_occluders_get_their_own_ids_in_front_of_the_wall(renderer):
    cam = _camera(0.0, -10.0, 1.6, 0.0, 0.0)
    car = Occluder("car", E0, N0 - 4.0, 90.0, 4.4, 1.8, 1.5, 7)
    person = Occluder("person", E0 + 3.0, N0 - 6.0, 0.0, 0.0, 0.6, 1.75, 8)
    out = renderer.render(cam, occluders=[car, person])
    assert (out.instance == -3).sum() > 500 and (out.instance == -4).sum() > 50
    assert np.all(out.depth[out.instance == -3] < 10.0 - 4.0 + 1.0)
    assert not out.mask[out.instance <= -3].any()


def test_render_is_deterministic(renderer):
    cam = _camera(-3.0, -10.0, 2.5, 10.0, 5.0)
    a, b = renderer.render(cam), Renderer(box_city()).render(cam)
    assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.instance, b.instance)


def test_ground_texture_is_made_once_per_map_and_seed_and_is_read_only(renderer):
    again = Renderer(box_city())  # the same map and seed, loaded anew (as each tile of a build does)
    assert again.ground_levels[0] is renderer.ground_levels[0]
    with pytest.raises(ValueError, match="read-only"):
        again.ground_levels[0][0, 0, 0] = 0
    other = box_city()
    other.seed += 1
    assert Renderer(other).ground_levels[0] is not renderer.ground_levels[0]


def test_ground_texture_is_kept_on_disk_and_mapped_by_the_next_process(tmp_path, monkeypatch):
    import collections

    import spotter.sim.render as render

    monkeypatch.setenv("SPOTTER_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(render, "_ground", collections.OrderedDict())  # a fresh process: nothing in memory
    cam = _camera(-3.0, -10.0, 2.5, 10.0, 5.0)
    made = Renderer(box_city())
    files = sorted(p.name for p in (tmp_path / "sim-ground").iterdir() if p.suffix != ".lock")
    assert [f.rsplit(".", 1)[1] for f in files] == ["npy", "npy", "npy", "json"]  # three levels, extent and scale
    monkeypatch.setattr(render, "_ground", collections.OrderedDict())
    loaded = Renderer(box_city())
    assert isinstance(loaded.ground_levels[0], np.memmap) and not loaded.ground_levels[0].flags.writeable
    fresh, ext, ppm = render._make_levels(box_city().map, made.origin, 0)
    assert loaded.ground_extent == pytest.approx(ext) and loaded.ground_ppm == ppm
    assert all(np.array_equal(a, b) for a, b in zip(loaded.ground_levels, fresh, strict=True))
    assert np.array_equal(loaded.render(cam).rgb, made.render(cam).rgb)


def test_the_disk_keeps_the_four_most_recently_used_grounds(tmp_path, monkeypatch):
    import os

    import spotter.sim.render as render

    monkeypatch.setenv("SPOTTER_CACHE_DIR", str(tmp_path))
    cities = []
    for seed in range(6):
        city = box_city()
        city.seed = seed
        cities.append(city)
        Renderer(city)
        for k, meta in enumerate(sorted((tmp_path / "sim-ground").glob("*.json"), key=lambda p: p.stat().st_mtime)):
            os.utime(meta, (1000.0 + k, 1000.0 + k))  # distinct use times, oldest first
    kept = {p.stem for p in (tmp_path / "sim-ground").glob("*.json")}
    keys = [render._roads_key(c.map, Renderer(c).origin, c.seed) for c in cities[2:]]
    assert len(kept) == 4 and set(keys) == kept
    assert len(list((tmp_path / "sim-ground").glob("*.npy"))) == 12


def test_finish_jpeg_round_trip_is_the_reversed_view_round_trip():
    """The camera pipeline's JPEG stage swaps channels with cvtColor: the same bytes as encoding the reversed RGB view
    and copying the reversed decoded one (what it did before), on a mapping-capture appearance."""
    import dataclasses

    from spotter.sim.appearance import Appearance

    rgb = np.random.default_rng(3).integers(0, 256, (96, 128, 3), dtype=np.uint8)
    app = Appearance.mapping(np.random.default_rng(5))
    assert app.jpeg_quality == 90
    before_jpeg = dataclasses.replace(app, jpeg_quality=0).finish(rgb)
    ok, buf = cv2.imencode(".jpg", before_jpeg[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
    want = cv2.imdecode(buf, cv2.IMREAD_COLOR)[:, :, ::-1]
    got = app.finish(rgb)
    assert ok and got.flags.c_contiguous and not np.array_equal(got, before_jpeg)
    np.testing.assert_array_equal(got, want)


def test_cast_shadows_darken_exactly_the_lower_band_of_a_lit_wall(renderer):
    from dataclasses import replace

    from spotter.sim.appearance import Appearance

    cam = _camera(0.0, -10.0, 2.5, 0.0, 10.0)  # the whole south wall, 10 m ahead
    lit = Appearance(sun_azimuth_deg=180.0, sun_elevation_deg=30.0)  # the sun in the south lights the south wall
    a = renderer.render(cam, lit)
    b = renderer.render(cam, replace(lit, shadow_strength=0.5))
    vv, uu = np.mgrid[0:240, 0:320]
    rays = cam.rays(np.stack([uu.ravel(), vv.ravel()], 1).astype(float))  # camera z = 1: scaled by the z-depth
    height = (cam.pose.C[2] + rays[:, 2] * a.depth.ravel()).reshape(240, 320)
    bright = (a.instance == 0) & (a.rgb.min(axis=2) > 60)  # wall pixels whose darkening cannot round away
    darker = bright & (b.rgb.astype(int).sum(2) < a.rgb.astype(int).sum(2))
    assert 1000 < darker.sum() < bright.sum() - 1000
    south = int(np.flatnonzero(np.isclose(renderer.wall_normal[:, 1], -1.0))[0])
    # the renderer's band: a share in [0, 0.7) of each wall's height, drawn from the appearance's seed
    band = np.random.default_rng(lit.seed).uniform(0.0, 0.7, len(renderer.wall_height))[south]
    band *= renderer.wall_height[south]
    assert 1.0 < band and height[darker].max() < band + 0.02 and height[bright & ~darker].min() > band - 0.02
    assert (b.rgb[~darker & (a.instance != 0)] == a.rgb[~darker & (a.instance != 0)]).all()  # ground, sky: unlit
    lam = float(np.clip(np.array([0.0, -1.0, 0.0]) @ lit.sun, 0, None))
    full, shaded = lit.ambient + lit.diffuse * lam, lit.ambient + lit.diffuse * lam * 0.5
    ratio = b.rgb[darker].astype(float) / a.rgb[darker].astype(float)
    np.testing.assert_allclose(np.median(ratio), shaded / full, atol=0.01)
