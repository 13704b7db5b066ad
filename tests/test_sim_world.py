"""The honest world: map and pose error statistics against their parameters; the pipeline never sees the truth."""

from __future__ import annotations

import json
import math

import networkx as nx
import numpy as np
import pytest
from scipy.linalg import orthogonal_procrustes
from shapely.geometry import LineString, Point, Polygon

from spotter.config import SpotterConfig
from spotter.errors import InputError
from spotter.imagery.base import Viewpoint
from spotter.imagery.sim import SimProvider
from spotter.mapdata import Building, MapData, MapSource
from spotter.osm import DEFAULT_HEIGHT_M
from spotter.region import RegionSpec, load_map, make_region_provider
from spotter.sim.capture import StreetViewSim
from spotter.sim.city import SimCity
from spotter.sim.maperror import MAP_ERROR_LEVELS, MapErrorModel, perturb_map, smooth_field
from spotter.sim.poseerror import POSE_ERROR_LEVELS, PoseErrorModel, gauss_markov

SIDE, PITCH, GRID = 2000.0, 50.0, 40  # the synthetic truth: 40 x 40 squares of 12 m on a 50 m grid, 2 km across
KINK_EVERY = 10  # every 10th building has a 0.3 m kink in one wall, which a 0.5 m simplification removes


@pytest.fixture(scope="module")
def truth() -> MapData:
    """A large flat city of identical squares (heights 20 m) and a street grid, in Barcelona's UTM zone."""
    e0, n0 = 430000.0, 4582000.0
    buildings = []
    for i in range(GRID * GRID):
        x, y = e0 + PITCH * (i % GRID) + 25.0, n0 + PITCH * (i // GRID) + 25.0
        ring = [(x - 6, y - 6), (x + 6, y - 6), (x + 6, y + 6), (x - 6, y + 6)]
        if i % KINK_EVERY == 0:
            ring.insert(1, (x, y - 6.3))
        buildings.append(Building(f"b{i:04d}", Polygon(ring), 20.0, 0, "sim"))
    g = nx.Graph()
    for k in range(GRID + 1):
        for j in range(GRID):
            for u, v in (((k, j), (k, j + 1)), ((j, k), (j + 1, k))):
                a = np.array([e0 + PITCH * u[0], n0 + PITCH * u[1]])
                b = np.array([e0 + PITCH * v[0], n0 + PITCH * v[1]])
                g.add_node(str(u), x=float(a[0]), y=float(a[1]))
                g.add_node(str(v), x=float(b[0]), y=float(b[1]))
                line = LineString([a, (a + b) / 2, b])
                g.add_edge(str(u), str(v), geometry=line, highway="residential", length=line.length)
    return MapData(32631, buildings, g, MapSource("test:grid", "grid"))


def _centroids(m: MapData) -> dict[str, np.ndarray]:
    return {b.id: np.array([b.footprint.centroid.x, b.footprint.centroid.y]) for b in m.buildings}


def _shifts(truth: MapData, mapped: MapData) -> tuple[np.ndarray, np.ndarray]:
    """True centroids [K,2] and centroid shifts [K,2] of the buildings present in both maps."""
    t, m = _centroids(truth), _centroids(mapped)
    ids = [i for i in t if i in m]
    return np.array([t[i] for i in ids]), np.array([m[i] - t[i] for i in ids])


def _pair_correlation(xy: np.ndarray, v: np.ndarray, lo: float, hi: float) -> float:
    """Pearson correlation of the (per-axis centred) vectors of all pairs of points lo..hi metres apart."""
    v = v - v.mean(axis=0)
    d = np.linalg.norm(xy[:, None] - xy[None], axis=2)
    i, j = np.nonzero(np.triu((d >= lo) & (d <= hi), 1))
    a = np.concatenate([v[i, 0], v[i, 1]])
    b = np.concatenate([v[j, 0], v[j, 1]])
    return float(np.corrcoef(a, b)[0, 1])


def test_levels_carry_the_documented_parameters():
    assert MapErrorModel.level("typical") == MapErrorModel(1.0, 1.0, 60.0, 1.0, 0.5, 0.05, 0.40, 0.15)
    assert MapErrorModel.level("poor") == MapErrorModel(2.5, 2.5, 60.0, 2.5, 1.5, 0.15, 0.70, 0.30)
    none = MapErrorModel.level("none")
    assert (none.offset_m, none.shift_sigma_m, none.rotation_sigma_deg, none.simplify_m) == (0, 0, 0, 0)
    assert (none.missing_share, none.height_missing_share, none.height_rel_sigma) == (0, 0, 0)
    assert POSE_ERROR_LEVELS == {
        "none": PoseErrorModel(0.0, 0.0, 100.0),
        "typical": PoseErrorModel(1.5, 1.5, 100.0),
        "poor": PoseErrorModel(3.0, 3.0, 100.0),
    }
    assert list(MAP_ERROR_LEVELS) == list(POSE_ERROR_LEVELS) == ["none", "typical", "poor"]
    with pytest.raises(InputError) as err:
        MapErrorModel.level("bad")
    assert str(err.value) == "unknown map error level 'bad' (use none, typical, poor)"


def test_none_is_exactly_the_identity_and_the_truth_is_never_modified(truth):
    before = [(b.id, b.footprint.wkb, b.height, b.height_source) for b in truth.buildings]
    nodes = dict(truth.roads.nodes(data=True))
    same = perturb_map(truth, "none", seed=5)
    assert same is not truth and same.buildings[0] is not truth.buildings[0]
    assert [(b.id, b.footprint.wkb, b.height, b.height_source) for b in same.buildings] == before
    assert dict(same.roads.nodes(data=True)) == nodes
    assert all(
        d["geometry"].equals_exact(truth.roads.edges[u, v]["geometry"], 0.0) for u, v, d in same.roads.edges(data=True)
    )
    perturb_map(truth, "poor", seed=5)
    assert [(b.id, b.footprint.wkb, b.height, b.height_source) for b in truth.buildings] == before
    assert dict(truth.roads.nodes(data=True)) == nodes


def test_smooth_field_has_the_configured_sigma_and_correlation_length():
    sigma, corr = 1.0, 60.0
    f = smooth_field((0.0, 0.0, 3000.0, 3000.0), sigma, corr, np.random.default_rng(1))
    xy = np.random.default_rng(2).uniform(200.0, 2800.0, (4000, 2))
    v = f(xy)
    # ~9e6 m² / (2π L²) ≈ 400 independent patches: a few percent of sampling error
    assert v.std(axis=0) == pytest.approx([sigma, sigma], abs=0.1)
    for lag in (10.0, 60.0, 300.0):
        w = f(xy + [lag, 0.0])
        r = np.corrcoef(np.concatenate([v[:, 0], v[:, 1]]), np.concatenate([w[:, 0], w[:, 1]]))[0, 1]
        assert r == pytest.approx(math.exp(-(lag**2) / (2 * corr**2)), abs=0.1), lag


@pytest.mark.parametrize("level", ["typical", "poor"])
def test_map_error_statistics_match_the_level(truth, level):
    p = MapErrorModel.level(level)
    mapped = perturb_map(truth, level, seed=0)
    n = len(truth.buildings)
    assert len(mapped.buildings) == n - round(p.missing_share * n)
    xy, shift = _shifts(truth, mapped)
    # the mean shift is the regional offset, up to the field's own mean over the 2 km square (3 standard errors)
    tol = 3 * p.shift_sigma_m * math.sqrt(2 * math.pi * p.shift_corr_m**2 / SIDE**2)
    assert np.linalg.norm(shift.mean(axis=0)) == pytest.approx(p.offset_m, abs=tol)
    assert shift.std(axis=0) == pytest.approx([p.shift_sigma_m] * 2, rel=0.12)
    near = _pair_correlation(xy, shift, 49.0, 51.0)  # grid neighbours
    far = _pair_correlation(xy[::4], shift[::4], 500.0, 700.0)
    assert near == pytest.approx(math.exp(-(PITCH**2) / (2 * p.shift_corr_m**2)), abs=0.1)
    assert abs(far) < 0.1
    # rotation about the centroid: orthogonal Procrustes on the unsimplified squares
    by_id = {b.id: b for b in truth.buildings}
    angles, kinks = [], 0
    for b in mapped.buildings:
        t = np.asarray(by_id[b.id].footprint.exterior.coords)[:-1]
        m = np.asarray(b.footprint.exterior.coords)[:-1]
        if len(t) != len(m):
            kinks += 1
            assert len(m) == len(t) - 1  # the 0.3 m kink is simplified away
            continue
        rot, _ = orthogonal_procrustes(t - t.mean(0), m - m.mean(0))
        angles.append(math.degrees(math.atan2(rot[0, 1], rot[0, 0])))
    assert kinks == sum(1 for b in mapped.buildings if int(b.id[1:]) % KINK_EVERY == 0)
    assert np.std(angles) == pytest.approx(p.rotation_sigma_deg, rel=0.1)
    assert abs(np.mean(angles)) < 0.1 * p.rotation_sigma_deg
    # heights: a share falls back to the OSM loader's default, the others carry a relative error
    default = [b for b in mapped.buildings if b.height_source == "default"]
    assert len(default) == round(p.height_missing_share * len(mapped.buildings))
    assert all(b.height == DEFAULT_HEIGHT_M for b in default)
    rel = np.array([b.height / 20.0 - 1.0 for b in mapped.buildings if b.height_source == "sim"])
    assert rel.std() == pytest.approx(p.height_rel_sigma, rel=0.1)
    assert abs(rel.mean()) < 3 * p.height_rel_sigma / math.sqrt(len(rel))  # unbiased, within 3 standard errors
    # roads carry the same offset and field, and stay a consistent graph
    node_shift = np.array(
        [
            [mapped.roads.nodes[k]["x"] - d["x"], mapped.roads.nodes[k]["y"] - d["y"]]
            for k, d in truth.roads.nodes(data=True)
        ]
    )
    assert node_shift.mean(axis=0) == pytest.approx(shift.mean(axis=0), abs=tol)
    for u, v, d in mapped.roads.edges(data=True):
        ends = np.asarray(d["geometry"].coords)[[0, -1]]
        uv = {tuple(ends[0]), tuple(ends[-1])}
        assert uv == {(mapped.roads.nodes[k]["x"], mapped.roads.nodes[k]["y"]) for k in (u, v)}
        assert d["length"] == pytest.approx(d["geometry"].length)


def test_map_error_is_deterministic_per_seed(truth):
    a, b, c = (perturb_map(truth, "typical", s) for s in (3, 3, 4))
    assert [x.footprint.wkb for x in a.buildings] == [x.footprint.wkb for x in b.buildings]
    assert [x.footprint.wkb for x in a.buildings] != [x.footprint.wkb for x in c.buildings]


def test_gauss_markov_has_sigma_and_exponential_correlation_along_the_run():
    s = np.arange(0.0, 200000.0, 10.0)
    e = gauss_markov(s, 1.5, 100.0, np.random.default_rng(0), 1)[:, 0]
    assert e.std() == pytest.approx(1.5, rel=0.06)
    for lag_m in (10, 100, 1000):
        k = lag_m // 10
        r = np.corrcoef(e[:-k], e[k:])[0, 1]
        assert r == pytest.approx(math.exp(-lag_m / 100.0), abs=0.07), lag_m
    assert gauss_markov(s[:5], 0.0, 100.0, np.random.default_rng(0), 2).tolist() == [[0.0, 0.0]] * 5


@pytest.fixture(scope="module")
def eixample() -> SimCity:
    return SimCity.build("eixample", seed=0, map_error="typical")


@pytest.fixture(scope="module")
def base_sim(eixample) -> StreetViewSim:
    return StreetViewSim(eixample, seed=0)


def _errors(sims: list[StreetViewSim]) -> np.ndarray:
    return np.array([[p.error_e, p.error_n, p.heading_error_deg] for sim in sims for p in sim.panos])


@pytest.mark.parametrize("level", ["typical", "poor"])
def test_pano_pose_errors_have_the_level_sigma_and_correlate_along_a_run(eixample, base_sim, level):
    model = PoseErrorModel.level(level)
    sims = [StreetViewSim(eixample, seed=s, renderer=base_sim.renderer, pose_error=level) for s in range(8)]
    e = _errors(sims)
    assert e[:, :2].std(axis=0) == pytest.approx([model.position_sigma_m] * 2, rel=0.12)
    assert e[:, 2].std() == pytest.approx(model.heading_sigma_deg, rel=0.12)
    # consecutive panos of one run (~10 m apart) nearly share their error; panos of different runs do not
    same, other = [], []
    for sim in sims:
        for p, q in zip(sim.panos[:-1], sim.panos[1:], strict=True):
            (same if p.edge == q.edge else other).append(
                ([p.error_e, p.heading_error_deg], [q.error_e, q.heading_error_deg])
            )
    for pairs, lo, hi in ((same, 0.75, 1.0), (other, -0.15, 0.15)):
        a, b = np.array(pairs).transpose(1, 0, 2)
        for k in range(2):
            assert lo < np.corrcoef(a[:, k], b[:, k])[0, 1] < hi


def test_pose_error_follows_the_city_level_unless_given(eixample, base_sim):
    assert base_sim.pose_error == "typical"
    assert np.abs(_errors([base_sim])).max() > 1.0
    exact = StreetViewSim(eixample, seed=0, renderer=base_sim.renderer, pose_error="none")
    assert np.abs(_errors([exact])).max() == 0.0
    # the error never moves the true pano: same placement at every level
    assert [(p.easting, p.northing) for p in exact.panos] == [(p.easting, p.northing) for p in base_sim.panos]
    with pytest.raises(InputError, match="unknown pose error level 'bad'"):
        StreetViewSim(eixample, pose_error="bad", renderer=base_sim.renderer)


def test_sim_provider_takes_a_pose_error_level_apart_from_the_map(eixample, base_sim):
    """bench_lifting_registration's --pose-error none: exact pano poses while the map stays as mapped."""
    assert SimProvider(eixample).sim.pose_error == "typical"
    exact = SimProvider(eixample, pose_error="none")
    assert exact.sim.pose_error == "none" and np.abs(_errors([exact.sim])).max() == 0.0
    pano = exact.sim.panos[40]
    assert exact.sim.nearest(pano.easting, pano.northing, 1.0) == pano  # reported where it truly is
    assert exact.city.mapped is eixample.mapped and eixample.map_error == "typical"


def _region(city: SimCity, folder):
    city.save(folder)
    spec = RegionSpec.make(str(folder), None, None, "sim")
    cfg = SpotterConfig()
    return load_map(spec, cfg), make_region_provider(spec, cfg, folder / "cache")


def _crop_at(provider, k: int):
    pano = provider.sim.panos[k]
    vp = Viewpoint(f"v{k}", pano.reported_easting, pano.reported_northing, 30.0, 5.0, 90.0, 256, 192, False)
    crop = provider.fetch(vp)
    return crop, provider.sim.pano(crop.pano_id), provider.sim.true_camera(crop.pano_id, 30.0, 5.0, 90.0, 256, 192)


def _on_true_walls(city: SimCity, crop, camera) -> float:
    """Median ground distance to the true wall of its building of facade pixels unprojected through `camera`."""
    ys, xs = np.nonzero(crop.instance >= 0)
    pick = np.random.default_rng(0).choice(len(xs), 60, replace=False)
    X = camera.unproject(np.stack([xs[pick], ys[pick]], 1).astype(float), crop.depth[ys[pick], xs[pick]])
    b = crop.instance[ys[pick], xs[pick]]
    return float(
        np.median(
            [
                city.map.buildings[int(i)].footprint.exterior.distance(Point(x, y))
                for (x, y, _), i in zip(X, b, strict=True)
            ]
        )
    )


def test_the_pipeline_never_receives_the_truth(eixample, tmp_path):
    mapdata, provider = _region(eixample, tmp_path / "typical")
    p = MapErrorModel.level("typical")
    n = len(eixample.map.buildings)
    assert len(mapdata.buildings) == n - round(p.missing_share * n)
    _, shift = _shifts(eixample.map, mapdata)
    assert 0.3 < np.median(np.linalg.norm(shift, axis=1)) < 4.0
    truth = {b.id: b for b in eixample.map.buildings}
    assert not any(b.footprint.equals_exact(truth[b.id].footprint, 0.01) for b in mapdata.buildings)
    assert sum(b.height_source == "default" for b in mapdata.buildings) == round(0.40 * len(mapdata.buildings))
    # the crop camera is the reported one: off the true camera by the pano's error, rotated about the vertical
    crop, pano, true = _crop_at(provider, 40)
    assert np.allclose(crop.camera.pose.C - true.pose.C, [pano.error_e, pano.error_n, 0.0], atol=1e-9)
    dh = (crop.camera.pose.heading_deg - true.pose.heading_deg + 180.0) % 360.0 - 180.0
    assert dh == pytest.approx(pano.heading_error_deg, abs=1e-9) and abs(dh) > 1e-3
    assert np.hypot(pano.error_e, pano.error_n) > 0.05
    # depth is the true camera's: it lands on the true walls through the true camera, not through the reported one
    assert _on_true_walls(eixample, crop, true) < 0.05
    assert _on_true_walls(eixample, crop, crop.camera) > 0.1


def test_under_none_the_pipeline_sees_the_truth(tmp_path):
    city = SimCity.build("oldtown", seed=0, map_error="none")
    mapdata, provider = _region(city, tmp_path / "none")
    assert [b.id for b in mapdata.buildings] == [b.id for b in city.map.buildings]
    assert all(
        a.footprint.equals_exact(b.footprint, 1e-4) for a, b in zip(mapdata.buildings, city.map.buildings, strict=True)
    )
    crop, _, true = _crop_at(provider, 40)
    assert np.allclose(crop.camera.pose.C, true.pose.C) and np.allclose(crop.camera.pose.R, true.pose.R)


def test_a_saved_city_round_trips_both_maps(eixample, tmp_path):
    files = eixample.save(tmp_path / "c")
    assert tmp_path / "c" / "truth" / "buildings.geojson" in files
    back = SimCity.load(tmp_path / "c")
    assert back.map_error == "typical"
    for mine, theirs in ((eixample.map, back.map), (eixample.mapped, back.mapped)):
        assert [b.id for b in mine.buildings] == [b.id for b in theirs.buildings]
        assert all(
            a.footprint.equals_exact(b.footprint, 1e-4) for a, b in zip(mine.buildings, theirs.buildings, strict=True)
        )
        assert [b.height for b in mine.buildings] == [b.height for b in theirs.buildings]
        assert mine.roads.number_of_edges() == theirs.roads.number_of_edges()
    assert len(back.mapped.buildings) < len(back.map.buildings) == len(back.facades)
    head = json.loads((tmp_path / "c" / "city.json").read_text())
    assert head["format"] == 2 and head["map_error"] == "typical"
    (tmp_path / "c" / "city.json").write_text(json.dumps({**head, "format": 1}))
    with pytest.raises(InputError) as err:
        SimCity.load(tmp_path / "c")
    assert str(err.value) == f"{tmp_path / 'c' / 'city.json'}: unknown sim city format 1"


def test_cli_sim_city_map_error(run_cli, tmp_path):
    bad = run_cli("sim", "city", "--layout", "oldtown", "--map-error", "bad", "--out", tmp_path / "x")
    assert bad.code == 2 and bad.err.strip().count("\n") == 0
    assert bad.err.strip() == "spotter: error: unknown map error level 'bad' (use none, typical, poor)"
    ok = run_cli("sim", "city", "--layout", "oldtown", "--map-error", "poor", "--out", tmp_path / "p")
    assert ok.code == 0, ok.err
    assert "map error poor" in ok.out
    assert json.loads((tmp_path / "p" / "city.json").read_text())["map_error"] == "poor"
    assert (tmp_path / "p" / "truth" / "map.json").is_file()
