"""The GSV-like capture model and the `sim` imagery provider: snapping, ids, dates, crops with ground truth."""

from __future__ import annotations

import re

import numpy as np
import pytest
from shapely.geometry import Point

from spotter.errors import InputError
from spotter.imagery.base import FetchError, Viewpoint
from spotter.imagery.sim import SimProvider
from spotter.sim.capture import StreetViewSim
from spotter.sim.city import SimCity


@pytest.fixture(scope="module")
def city() -> SimCity:
    # an exact world: these tests check crop cameras and depth against the rendered walls
    return SimCity.build("eixample", seed=0, map_error="none")


@pytest.fixture(scope="module")
def sim(city) -> StreetViewSim:
    return StreetViewSim(city, seed=0)


@pytest.fixture(scope="module")
def renderer(sim):
    return sim.renderer


def test_panos_along_roads_with_dates_and_stable_ids(city, sim, renderer):
    assert len(sim.panos) > 200
    assert len({p.pano_id for p in sim.panos}) == len(sim.panos)
    assert all(re.fullmatch(r"20(19|2[0-4])-(0[1-9]|1[0-2])", p.date) for p in sim.panos)
    assert len({p.date[:4] for p in sim.panos}) >= 4  # capture runs span several years
    assert all(2.3 < p.height < 2.7 for p in sim.panos)
    again = StreetViewSim(city, seed=0, renderer=renderer)
    assert [p.pano_id for p in again.panos] == [p.pano_id for p in sim.panos]
    other = StreetViewSim(city, seed=1, renderer=renderer)
    assert [(p.easting, p.northing) for p in other.panos] != [(p.easting, p.northing) for p in sim.panos]


def test_metadata_snaps_to_nearest_pano_like_the_api(sim):
    p = sim.panos[50]
    lat, lon = sim.projector.to_latlon(p.easting + 3.0, p.northing - 2.0)
    meta = sim.metadata(float(lat), float(lon))
    assert set(meta) == {"copyright", "date", "location", "pano_id", "status"}
    assert meta["status"] == "OK"
    e, n = sim.projector.to_utm(meta["location"]["lat"], meta["location"]["lng"])
    assert np.hypot(e - (p.easting + 3.0), n - (p.northing - 2.0)) <= np.hypot(3.0, 2.0) + 1e-6
    assert sim.metadata_by_pano(meta["pano_id"]) == meta
    assert sim.metadata(41.5, 2.3) == {"status": "ZERO_RESULTS"}
    assert sim.metadata_by_pano("nope") == {"status": "ZERO_RESULTS"}


def test_render_crop_camera_at_the_pano(sim):
    p = sim.panos[10]
    render, cam = sim.render_crop(p.pano_id, 90.0, 10.0, 90.0, 320, 240)
    assert render.rgb.shape == (240, 320, 3)
    assert np.allclose(cam.pose.C, [p.easting, p.northing, p.height])
    assert cam.pose.heading_deg == pytest.approx(90.0)
    assert cam.K.fx == pytest.approx(160.0)
    with pytest.raises(InputError, match="unknown pano id"):
        sim.render_crop("SIMdoesnotexist", 0, 0, 90, 64, 64)


def test_sim_provider_fetch_returns_snapped_crop_with_truth(city):
    prov = SimProvider(city, epsg=32631)
    pano = prov.sim.panos[30]
    vp = Viewpoint("s1", pano.easting + 2.0, pano.northing + 1.0, 45.0, 10.0, 90.0, 320, 320, False)
    crop = prov.fetch(vp)
    assert prov.name == "sim"
    assert crop.pano_id == prov.sim.nearest(vp.easting, vp.northing).pano_id
    assert crop.capture_date == prov.sim.pano(crop.pano_id).date
    snapped = prov.sim.pano(crop.pano_id)
    assert np.allclose(crop.camera.pose.C[:2], [snapped.easting, snapped.northing])
    assert crop.image.shape == (320, 320, 3) and crop.depth.shape == (320, 320) and crop.instance.shape == (320, 320)
    # depth and instance are consistent: unprojected facade pixels lie on their building's walls
    ys, xs = np.nonzero(crop.instance >= 0)
    pick = np.random.default_rng(0).choice(len(xs), 50, replace=False)
    uv = np.stack([xs[pick], ys[pick]], 1).astype(float)
    X = crop.camera.unproject(uv, crop.depth[ys[pick], xs[pick]])
    for (x, y, _), b in zip(X, crop.instance[ys[pick], xs[pick]], strict=True):
        assert city.map.buildings[int(b)].footprint.exterior.distance(Point(x, y)) < 0.05
    far = Viewpoint("s2", pano.easting + 5000.0, pano.northing, 0.0, 0.0, 90.0, 64, 64, False)
    with pytest.raises(FetchError) as err:
        prov.fetch(far)
    assert err.value.reason == "zero_results"
    with pytest.raises(InputError, match="EPSG:32631"):
        SimProvider(city, epsg=32635)


def test_the_sim_provider_is_reused_for_its_city_and_renders_as_a_fresh_one(city):
    from spotter.imagery import make_provider

    first = make_provider("sim", region=city, epsg=32631)
    assert make_provider("sim", region=city, epsg=32631) is first  # one renderer per city and process
    panos = first.sim.panos[10:13]
    vps = [Viewpoint(f"s{k}", p.easting, p.northing, 30.0 * k, 10.0, 90.0, 96, 64, False) for k, p in enumerate(panos)]
    reused = [first.fetch(vp).image for vp in reversed(vps)][::-1]  # a used provider, asked in another order
    fresh = SimProvider(city, epsg=32631)
    for vp, image in zip(vps, reused, strict=True):
        assert np.array_equal(fresh.fetch(vp).image, image)


def test_a_saved_city_captures_like_the_built_one(city, sim, tmp_path):
    city.save(tmp_path / "c")
    loaded = StreetViewSim(SimCity.load(tmp_path / "c"), seed=0)
    assert [p.pano_id for p in loaded.panos] == [p.pano_id for p in sim.panos]
    assert (
        max(
            abs(p.easting - q.easting) + abs(p.northing - q.northing)
            for p, q in zip(loaded.panos, sim.panos, strict=True)
        )
        < 1e-6
    )
    pano = sim.panos[77].pano_id
    a, _ = sim.render_crop(pano, 45.0, 10.0, 90.0, 160, 160)
    b, _ = loaded.render_crop(pano, 45.0, 10.0, 90.0, 160, 160)
    assert np.array_equal(a.instance, b.instance)
    assert np.abs(a.rgb.astype(int) - b.rgb).mean() < 0.5
