"""The engine on a synthetic database: a street canyon with textured (random-descriptor) facade points.

DB viewpoints and the query cameras see the same 3D points; descriptors carry noise, pixels carry noise and the
query has outlier features. The real MNN matcher, MAGSAC and SQPnP run; features/global descriptors are given.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from spotter.camera import Camera, Intrinsics, Pose
from spotter.config import LocalizerConfig
from spotter.geo import TileKey, tile_id
from spotter.localize import retrieval
from spotter.localize.engine import FrameInput, Localizer
from spotter.localize.policies import FreePolicy, GpsPolicy
from spotter.localize.priors import AcquisitionPrior
from spotter.localize.streetgraph import StreetGraph
from spotter.localize.tilestore import TileStore, ViewIndex
from spotter.tiles.schema import TileData, TileGraph
from spotter.vision.features.base import Features
from spotter.vision.matching import MutualNearestNeighbour

EPSG = 32631
E0, N0 = 431_020.0, 4_581_030.0  # street start, inside tile 1724_18324 (250 m)
K = Intrinsics.from_fov(640, 360, 90.0)
DIM = 64


def _unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


class World:
    """Two facades along an east-west street (y = ±10 m) from E0 - 20 to E0 + `x_end` m (`n` facade points), and
    the views that see them."""

    def __init__(self, seed: int = 0, n: int = 6000, x_end: float = 320.0) -> None:
        rng = np.random.default_rng(seed)
        x = rng.uniform(-20, x_end, n)
        side = np.where(rng.random(n) < 0.5, 10.0, -10.0)
        self.X = np.stack([E0 + x, N0 + side, rng.uniform(0.5, 14, n)], axis=1)
        self.desc = _unit(rng.normal(size=(n, DIM)))
        self.rng = rng

    def view(self, C, heading: float, noise_desc: float, noise_px: float, cap: int) -> tuple[Features, np.ndarray]:
        cam = Camera(K, Pose.from_heading(np.asarray(C, float), heading, 0.0))
        uv, z = cam.project(self.X)
        vis = (z > 1) & (z < 60) & (uv[:, 0] >= 0) & (uv[:, 0] < K.width) & (uv[:, 1] >= 0) & (uv[:, 1] < K.height)
        idx = np.flatnonzero(vis)[:cap]
        xy = uv[idx] + self.rng.normal(0, noise_px, (len(idx), 2))
        d = _unit(self.desc[idx] + self.rng.normal(0, noise_desc, (len(idx), DIM)))
        return Features(xy.astype(np.float32), d, np.ones(len(idx), np.float32)), idx


def global_of(f: Features, world: World, idx: np.ndarray) -> np.ndarray:
    """Test double of a global descriptor: which 20 m stretches of facade the view sees (L2-normalised)."""
    bins = np.clip(((world.X[idx, 0] - E0 + 20) // 20).astype(int), 0, 16) + 17 * (world.X[idx, 1] > N0)
    h = np.bincount(bins, minlength=34).astype(np.float32)
    return h / max(float(np.linalg.norm(h)), 1e-9)


def build_tile(world: World) -> TileData:
    tid = tile_id(EPSG, E0, N0, 250.0)
    key = TileKey.parse(tid)
    ox, oy = key.origin
    vps = {k: [] for k in ("easting", "northing", "heading")}
    kp_xy, kp_desc, kp_xyz, glob, offsets = [], [], [], [], [0]
    for s in np.arange(0, 301, 15.0):
        for h in (0.0, 90.0, 180.0, 270.0):
            C = (E0 + s, N0, 2.5)
            f, idx = world.view(C, h, 0.02, 0.3, 2048)
            vps["easting"].append(C[0])
            vps["northing"].append(C[1])
            vps["heading"].append(h)
            kp_xy.append(f.keypoints)
            kp_desc.append(f.descriptors.astype(np.float16))
            kp_xyz.append((world.X[idx] - [ox, oy, 0]).astype(np.float32))
            glob.append(global_of(f, world, idx) if len(idx) else np.zeros(34, np.float32))
            offsets.append(offsets[-1] + len(idx))
    v = len(vps["easting"])
    viewpoints = {
        "id": np.array([f"v{i}" for i in range(v)]),
        "sample_id": np.array([f"s{i // 4}" for i in range(v)]),
        "easting": np.array(vps["easting"]),
        "northing": np.array(vps["northing"]),
        "up": np.full(v, 2.5, np.float32),
        "heading": np.array(vps["heading"], np.float32),
        "pitch": np.zeros(v, np.float32),
        "fov": np.full(v, 90.0, np.float32),
        "width": np.full(v, K.width, np.int32),
        "height": np.full(v, K.height, np.int32),
        "pano_id": np.array([""] * v),
        "capture_date": np.array([""] * v),
        "is_intersection": np.zeros(v, bool),
    }
    nodes = np.array([[E0 - 20, N0], [E0 + 100, N0], [E0 + 320, N0]])
    graph = TileGraph(np.array(["a", "b", "c"]), nodes, np.array([[0, 1], [1, 2]], np.int32), np.array([120, 220.0]))
    return TileData(
        tid,
        EPSG,
        (ox, oy),
        250.0,
        viewpoints,
        np.stack(glob).astype(np.float16),
        np.array(offsets, np.int64),
        np.concatenate(kp_xy),
        np.concatenate(kp_desc),
        np.concatenate(kp_xyz),
        np.ones(offsets[-1], np.float32),
        graph,
        {"codebook_id": "test", "feature_backend": "synthetic"},
    )


class MemorySource:
    """An in-memory TileSource (the protocol the catalog folder and bundle readers implement)."""

    def __init__(self, tiles: list[TileData]) -> None:
        self.tiles = {t.tile_id: t for t in tiles}
        self.reads = 0

    def tile_ids(self):
        return sorted(self.tiles)

    def tile_header(self, tid):
        return dict(self.tiles[tid].attrs, tile_id=tid)

    def read_tile(self, tid):
        self.reads += 1
        return self.tiles[tid]

    def codebook_bytes(self, cid):
        return b""


class Replay:
    """Extractor and describer test doubles: return the precomputed features of the frame whose image is passed."""

    name = "synthetic"
    dim = DIM

    def __init__(self) -> None:
        self.by_key: dict[int, tuple[Features, np.ndarray]] = {}

    def add(self, key: int, f: Features, g: np.ndarray) -> np.ndarray:
        self.by_key[key] = (f, g)
        img = np.zeros((4, 4, 3), np.uint8)
        img[0, 0, 0] = key % 256
        img[0, 1, 0] = key // 256
        img[3, 3, 2] = 1  # never uniform
        return img

    def extract(self, image, max_keypoints, mask=None):
        return self.by_key[int(image[0, 0, 0]) + 256 * int(image[0, 1, 0])][0]

    def describe(self, image, features):
        return self.by_key[int(image[0, 0, 0]) + 256 * int(image[0, 1, 0])][1]


@pytest.fixture(scope="module")
def world():
    return World()


@pytest.fixture(scope="module")
def tile(world):
    return build_tile(world)


def walk(world: World, replay: Replay, n: int, heading: float = 20.0):
    """Pedestrian at 1.4 m/s along y = +3 m, looking 20° left of north-east... at the north facade."""
    frames, truth = [], []
    for k in range(n):
        t = 0.2 * k
        C = (E0 + 30 + 1.4 * t, N0 + 3.0, 1.6)
        f, idx = world.view(C, heading, 0.04, 0.7, 900)
        # 124 outlier features with random descriptors
        junk = Features(
            world.rng.uniform(0, [K.width, K.height], (124, 2)).astype(np.float32),
            _unit(world.rng.normal(size=(124, DIM))),
            np.ones(124, np.float32),
        )
        f = Features(
            np.concatenate([f.keypoints, junk.keypoints]),
            np.concatenate([f.descriptors, junk.descriptors]),
            np.concatenate([f.scores, junk.scores]),
        )
        img = replay.add(k, f, global_of(f, world, idx))
        frames.append((k, t, img))
        truth.append(C)
    return frames, np.array(truth)


def make_localizer(tile, replay, mode, start=None, cfg=None):
    store = TileStore(MemorySource([tile]), cache_size=2)
    return Localizer(store, replay, MutualNearestNeighbour(0.8), replay, K, cfg or LocalizerConfig(), mode, 1024, start)


def test_gps_mode_localizes_a_walk(world, tile):
    replay = Replay()
    frames, truth = walk(world, replay, 12)
    loc = make_localizer(tile, replay, "gps")
    rng = np.random.default_rng(5)
    errs = []
    for (k, t, img), C in zip(frames, truth, strict=True):
        gps = (C[0] + rng.normal(0, 4), C[1] + rng.normal(0, 4), 5.0)
        res = loc.process(FrameInput(str(k), t, img, gps))
        assert math.hypot(res.pnp_easting - C[0], res.pnp_northing - C[1]) < 0.5
        if k == 0:  # acquisition: the first PnP position waits for a second one that agrees with it
            assert res.status == "unconfirmed" and (res.easting, res.northing) == gps[:2], res  # the fix meanwhile
            continue
        assert res.status == "localized", res
        errs.append(math.hypot(res.easting - C[0], res.northing - C[1]))
        assert 1 <= res.candidates <= LocalizerConfig().top_k
        assert res.inliers >= 40
        assert res.sigma_r_m == pytest.approx(2.0)  # sub-pixel RMSE over 40+ inliers clips to the floor
        assert res.heading_deg == pytest.approx(20.0, abs=1.0)
    assert max(errs) < 1.0
    assert loc.track.radius.scale == 0.5  # 11 successes: λ at its floor


def test_gps_mode_statuses_for_frames_that_cannot_localize(world, tile):
    replay = Replay()
    frames, truth = walk(world, replay, 4)
    # the current fix as the prior (not the smoothed fixes, which would outvote the far one)
    loc = make_localizer(tile, replay, "gps", cfg=LocalizerConfig(gps_prior_smoothing=False))
    k, t, img = frames[0]
    assert loc.process(FrameInput("0", t, img, None)).status == "no_prior"  # no GPS, no state yet
    black = np.zeros((360, 640, 3), np.uint8)
    r = loc.process(FrameInput("1", 0.2, black, (truth[1][0], truth[1][1], 5.0)))
    assert r.status == "predicted_only"
    assert r.easting == r.gps_easting == truth[1][0]  # no filter yet: the fix is the estimate
    far = loc.process(FrameInput("2", 0.4, frames[2][2], (E0 + 5000, N0, 5.0)))
    assert far.status == "no_candidates"
    pending = loc.process(FrameInput("3", 0.6, frames[2][2], (truth[2][0], truth[2][1], 5.0)))
    assert pending.status == "unconfirmed" and pending.easting == truth[2][0]
    ok = loc.process(FrameInput("4", 0.8, frames[3][2], (truth[3][0], truth[3][1], 5.0)))
    assert ok.status == "localized"
    back = loc.process(FrameInput("5", 0.1, frames[1][2], (truth[1][0], truth[1][1], 5.0)))
    assert back.status == "time_backwards"
    assert (back.easting, back.northing) == (ok.easting, ok.northing)


def test_gate_rejects_a_gross_jump(world, tile):
    replay = Replay()
    frames, truth = walk(world, replay, 4)
    # the raw GPS fix as the search centre, so the jumped fix reaches the far candidates and only the gate is left
    loc = make_localizer(tile, replay, "gps", cfg=LocalizerConfig(fuse_gps_prior=False))
    statuses = [
        loc.process(FrameInput(str(k), t, img, (C[0], C[1], 2.0))).status
        for (k, t, img), C in zip(frames[:3], truth[:3], strict=True)
    ]
    assert statuses == ["unconfirmed", "localized", "localized"]
    # the query that sees the facade 60 m further east, with GPS pointing there: PnP lands ~60 m away
    f, idx = world.view((E0 + 150, N0 + 3, 1.6), 20.0, 0.04, 0.7, 900)
    img = replay.add(99, f, global_of(f, world, idx))
    res = loc.process(FrameInput("x", 0.8, img, (E0 + 150, N0 + 3, 2.0)))
    assert res.status == "rejected_by_gate"
    assert res.pnp_easting == pytest.approx(E0 + 150, abs=0.5)
    assert res.easting == pytest.approx(truth[2][0] + 1.4 * 0.2, abs=1.0)  # state kept (GPS-directed predict)


def test_free_mode_from_a_start_follows_the_street(world, tile):
    replay = Replay()
    frames, truth = walk(world, replay, 10)
    start = AcquisitionPrior(truth[0][0] + 8.0, truth[0][1] - 5.0, 10.0)
    loc = make_localizer(tile, replay, "free", start=start)
    for (k, t, img), C in zip(frames, truth, strict=True):
        res = loc.process(FrameInput(str(k), t, img, None, (1.4 * 0.2, 0.0)))
        assert math.hypot(res.pnp_easting - C[0], res.pnp_northing - C[1]) < 0.5
        if k == 0:  # the start is a prior, not a position: the first PnP one waits for confirmation
            assert res.status == "unconfirmed" and (res.easting, res.northing) == (start.easting, start.northing)
            continue
        assert res.status == "localized"
    assert math.hypot(res.easting - truth[-1][0], res.northing - truth[-1][1]) < 1.5


@pytest.mark.parametrize("offset", [(35.0, 0.0), (-30.0, 5.0), (45.0, -6.0)])
def test_free_mode_locks_on_from_a_coarse_start(world, tile, offset):
    """A start 30-45 m off with σ 30 m: the window 38·λ + 3σ reaches the true place (the paper's 38 m did not
    with the old start-as-filter-state, whose jump gate of 22 m then rejected the true position)."""
    replay = Replay()
    frames, truth = walk(world, replay, 6)
    loc = make_localizer(
        tile, replay, "free", start=AcquisitionPrior(truth[0][0] + offset[0], truth[0][1] + offset[1], 30.0)
    )
    out = [loc.process(FrameInput(str(k), t, img, None)) for k, t, img in frames]
    statuses, res = [r.status for r in out], out[-1]
    assert statuses[:2] == ["unconfirmed", "localized"] and set(statuses[2:]) == {"localized"}
    assert math.hypot(res.easting - truth[-1][0], res.northing - truth[-1][1]) < 1.0


def test_free_mode_start_window_gates_then_widens(world, tile):
    """A confident start (σ 2 m) 35 m ahead of the camera: a PnP position farther than 3σ + v_max·Δt + 22 m from
    the start is rejected while the start is held as the estimate; the gate widens at v_max (2.5 m/s) while the
    walker (1.4 m/s) nears the start, until the true place is inside it (Δt > 1.8 s, frame 9) and it locks on."""
    replay = Replay()
    frames, truth = walk(world, replay, 20)
    start = AcquisitionPrior(truth[0][0] + 35.0, truth[0][1], 2.0)
    loc = make_localizer(tile, replay, "free", cfg=LocalizerConfig(start_sigma_k=3.0), start=start)
    out = [loc.process(FrameInput(str(k), t, img, None)) for k, t, img in frames]
    first = next(k for k, r in enumerate(out) if r.status != "rejected_by_gate")
    assert 8 <= first <= 10 and out[first].status == "unconfirmed"
    assert all((r.easting, r.northing) == (start.easting, start.northing) for r in out[: first + 1])
    assert {r.status for r in out[first + 1 :]} == {"localized"}
    assert math.hypot(out[-1].easting - truth[-1][0], out[-1].northing - truth[-1][1]) < 1.0


def test_coverage_floor_reaches_the_nearest_viewpoints():
    """Viewpoints every 30 m, a query 15 m from each neighbour: a 7.5 m radius (15·λ at λ = 0.5, σ 0) widens to
    reach the two nearest positions; a wide radius is kept; unusable viewpoints do not count."""
    east = np.repeat(np.arange(0.0, 151.0, 30.0), 4)  # 6 positions x 4 headings
    n = len(east)
    index = ViewIndex(
        [],
        np.zeros(n, int),
        np.arange(n),
        east,
        np.zeros(n),
        np.tile([0, 90, 180, 270.0], 6),
        np.zeros((n, 4), np.float32),
        np.full(n, 100),
        np.zeros(n, int),
        [""],
    )
    usable = np.ones(n, bool)
    centre = np.array([75.0, 0.0])
    r = retrieval.covering_radius(index, usable, centre, 7.5, 2)
    assert r == pytest.approx(15.0)
    assert set(east[retrieval.spatial_mask(index, centre, r)]) == {60.0, 90.0}
    assert retrieval.covering_radius(index, usable, centre, 50.0, 2) == 50.0
    usable[east == 90.0] = False
    assert retrieval.covering_radius(index, usable, centre, 7.5, 2) == pytest.approx(45.0)  # 60 and 120 m
    assert retrieval.covering_radius(index, usable, centre, 7.5, 0) == 7.5


@pytest.mark.parametrize("places, status", [(0, "no_candidates"), (2, "unconfirmed")])
def test_gps_mode_at_the_smallest_radius_still_has_candidates(world, tile, places, status):
    """σ = 0 GPS and a radius of 4·λ m shorter than the 15 m viewpoint spacing: without the floor the frame has no
    candidate at all."""
    replay = Replay()
    frames, truth = walk(world, replay, 1)
    cfg = LocalizerConfig(radius_gps_m=4.0, lambda_init=0.5, coverage_places=places)
    loc = make_localizer(tile, replay, "gps", cfg=cfg)
    C = truth[0] + (7.0, 0.0, 0.0)  # 30 + 7 m: 7.6 m from the viewpoints at 30 m and 45 m
    res = loc.process(FrameInput("0", 0.0, frames[0][2], (C[0], C[1], 0.0)))
    assert res.status == status


def test_free_mode_cold_start_by_global_retrieval(world, tile):
    replay = Replay()
    frames, truth = walk(world, replay, 2)
    loc = make_localizer(tile, replay, "free")
    assert loc.process(FrameInput("0", 0.0, frames[0][2], None)).status == "unconfirmed"
    res = loc.process(FrameInput("1", 0.2, frames[1][2], None))
    assert res.status == "localized"
    assert math.hypot(res.easting - truth[1][0], res.northing - truth[1][1]) < 0.5


def test_street_graph_straight_and_junction():
    import networkx as nx

    g = nx.Graph()
    pts = {"w": (0, 0), "m": (100, 0), "e": (200, 0), "n": (100, 100), "far": (300, 5)}
    for k, (x, y) in pts.items():
        g.add_node(k, x=float(x), y=float(y))
    for u, v in (("w", "m"), ("m", "e"), ("m", "n"), ("e", "far")):
        g.add_edge(u, v, length=float(np.hypot(*np.subtract(pts[u], pts[v]))))
    sg = StreetGraph(g)
    edge = {frozenset(e): k for k, e in enumerate(sg.edges)}
    # mid-way on e-far, no junction within 30 m: the street continued straight only (e has degree 2)
    straight = sg.reachable_edges(np.array([250.0, 2.0]), 60.0)
    assert straight == {edge[frozenset(("e", "far"))], edge[frozenset(("m", "e"))]}
    # near the junction m: Dijkstra reaches every edge around it within the radius
    junction = sg.reachable_edges(np.array([90.0, 0.0]), 30.0)
    assert junction == {edge[frozenset(p)] for p in (("w", "m"), ("m", "e"), ("m", "n"))}


def test_tile_store_lazy_lru_and_index(tile):
    src = MemorySource([tile])
    store = TileStore(src, cache_size=1)
    assert store.epsg == EPSG and store.size_m == 250.0
    assert store.tile_ids_around(E0, N0, 10.0) == [tile.tile_id]
    assert store.tile_ids_around(E0 + 2000, N0, 10.0) == []
    assert src.reads == 0  # nothing loaded until asked
    idx = store.index_around(E0, N0, 50.0)
    assert len(idx) == tile.n_viewpoints and src.reads == 1
    assert idx.n_keypoints.sum() == len(tile.kp_xy) and idx.n_keypoints[5] == tile.kp_offsets[6] - tile.kp_offsets[5]
    store.index_around(E0 + 10, N0, 50.0)
    assert src.reads == 1  # cached
    f = store.features(tile, 3)
    assert f.descriptors.dtype == np.float32 and len(f) == tile.kp_offsets[4] - tile.kp_offsets[3]


def test_street_graph_merges_tile_graphs_and_drops_halo_duplicates(tile):
    import dataclasses

    # a neighbour tile whose halo repeats node "c" and edge b-c, and adds c-d
    halo = TileGraph(
        np.array(["b", "c", "d"]),
        np.array([[E0 + 100, N0], [E0 + 320, N0], [E0 + 420, N0]]),
        np.array([[0, 1], [1, 2]], np.int32),
        np.array([220.0, 100.0]),
    )
    other = dataclasses.replace(tile, tile_id="other", graph=halo)
    sg = StreetGraph.from_tiles([tile, other])
    assert sg.graph.number_of_nodes() == 4 and len(sg) == 3
    assert sg.graph.edges["c", "d"]["length"] == 100.0
    near = sg.nearest_edges(np.array([[E0 + 400, N0 + 5], [E0, N0 - 3]]))
    assert [set(sg.edges[k]) for k in near] == [{"c", "d"}, {"a", "b"}]


def test_gps_mode_between_fixes_uses_the_latest_fix_until_the_filter_exists(world, tile):
    replay = Replay()
    frames, truth = walk(world, replay, 3)
    loc = make_localizer(tile, replay, "gps")
    black = np.zeros((360, 640, 3), np.uint8)
    first = loc.process(FrameInput("0", 0.0, black, (truth[0][0], truth[0][1], 3.0)))
    assert first.status == "predicted_only"
    # 1 Hz GPS: frame 1 has no fix; the fix of frame 0 (sigma 3 + 2.5·0.2 m) centres the search
    assert loc.policy.aged_fix(loc.track, 0.2) == pytest.approx((truth[0][0], truth[0][1], 3.5))
    res = loc.process(FrameInput("1", 0.2, frames[1][2], None))
    assert res.status == "unconfirmed" and res.gps_easting is None
    assert math.hypot(res.pnp_easting - truth[1][0], res.pnp_northing - truth[1][1]) < 0.5
    res = loc.process(FrameInput("2", 0.4, frames[2][2], None))
    assert res.status == "localized"
    assert math.hypot(res.easting - truth[2][0], res.northing - truth[2][1]) < 0.5


def kidnap_walk(world: World, replay: Replay, n_before: int, n_after: int, jump_m: float):
    """The walk of `walk`, the camera carried `jump_m` further east after `n_before` frames (no odometry)."""
    frames, truth = [], []
    for k in range(n_before + n_after):
        t = 0.2 * k
        C = (E0 + 30 + 1.4 * t + (jump_m if k >= n_before else 0.0), N0 + 3.0, 1.6)
        f, idx = world.view(C, 20.0, 0.04, 0.7, 900)
        frames.append((k, t, replay.add(k, f, global_of(f, world, idx))))
        truth.append(C)
    return frames, np.array(truth)


@pytest.mark.parametrize(
    "jump_m, frames_after",
    [
        (60.0, 30),  # the true place is seen and gated: four rejections in a row at one place
        (100.0, 30),
        (110.0, 60),  # a window that reaches it only after it widens
    ],
)
def test_free_mode_loses_and_reacquires_the_track(world, tile, jump_m, frames_after):
    """A GPS-free track whose filter is left behind: with lost-track detection the localizer re-acquires the
    camera's true place; with that rule off (the paper's engine) it never does."""
    for cfg, recovers in ((LocalizerConfig(), True), (LocalizerConfig(lost_rejections=0, lost_after_s=0.0), False)):
        replay = Replay()
        frames, truth = kidnap_walk(world, replay, 5, frames_after, jump_m)
        loc = make_localizer(tile, replay, "free", start=AcquisitionPrior(truth[0][0], truth[0][1], 3.0), cfg=cfg)
        out = [loc.process(FrameInput(str(k), t, img, None)) for k, t, img in frames]
        err = math.hypot(out[-1].easting - truth[-1][0], out[-1].northing - truth[-1][1])
        assert [r.status for r in out[:5]] == ["unconfirmed"] + ["localized"] * 4
        if recovers:
            assert err < 1.5 and out[-1].status == "localized"
        else:
            assert err > 50.0


def test_free_mode_carries_a_lost_track_along_the_odometry(world, tile):
    """15 s of blank frames with odometry: the track is lost after 8 s without a success, and the re-acquisition
    prior (the reported estimate) keeps following the aligned odometry instead of freezing where the loss was."""
    replay = Replay()
    frames, truth = walk(world, replay, 110)
    black = np.zeros((360, 640, 3), np.uint8)
    loc = make_localizer(tile, replay, "free", start=AcquisitionPrior(truth[0][0], truth[0][1], 3.0))
    out, tracking = [], []
    for k, t, img in frames:
        out.append(loc.process(FrameInput(str(k), t, black if 25 <= k < 100 else img, None, (1.4 * 0.2, 0.0))))
        tracking.append(loc.track.tracking)
    assert loc.track.aligner.rotation is not None and out[24].status == "localized"
    assert {r.status for r in out[25:100]} == {"predicted_only"}
    # lost once 8 s have passed since the success at frame 24 (t = 4.8 s), i.e. from t > 12.8 s = frame 65
    assert tracking[:65] == [False] + [True] * 64 and not any(tracking[65:100])
    err = [math.hypot(r.easting - C[0], r.northing - C[1]) for r, C in zip(out, truth, strict=True)]
    assert max(err[25:100]) < 1.5  # frozen at the loss, frame 99 would be 0.28 m x 33 frames = 9 m off
    assert out[-1].status == "localized" and err[-1] < 1.0


def test_the_localizer_exposes_its_policy_and_track_state(world, tile):
    """`policy` is the mode's, `track` the state over the sequence; `kf`, `radius` and `aligner` are views of it."""
    replay = Replay()
    frames, truth = walk(world, replay, 2)
    for mode, policy in (("gps", GpsPolicy), ("free", FreePolicy)):
        loc = make_localizer(tile, replay, mode, start=AcquisitionPrior(truth[0][0], truth[0][1], 3.0))
        assert isinstance(loc.policy, policy) and loc.policy.name == mode
        assert (loc.track.acquire is not None) == (mode == "free")
        for k, t, img in frames:
            loc.process(FrameInput(str(k), t, img, (truth[k][0], truth[k][1], 3.0)))
        assert loc.track.tracking and loc.kf is loc.track.kf and loc.track.t_prev == frames[-1][1]
        assert loc.radius is loc.track.radius and loc.aligner is loc.track.aligner


def test_gps_mode_drops_a_track_that_the_fixes_disown_and_reacquires(world, tile):
    """Fixes 100 m east of a locked filter (σ 5 m) from frame 3: the filter's offsets from the fixes (frames 2, 3, 4:
    0, 100, 100 m) average farther than 3·5/√3 + 15 m at the third, so the filter is dropped, the search restarts
    around the fix at λ_init and the fix is the estimate; once the fixes are right again the track is re-acquired
    by two agreeing PnP positions."""
    replay = Replay()
    frames, truth = walk(world, replay, 10)
    loc = make_localizer(tile, replay, "gps", cfg=LocalizerConfig(gps_prior_smoothing=False))
    out, tracking, scale = [], [], []
    for (k, t, img), C in zip(frames, truth, strict=True):
        off = 100.0 if 3 <= k < 6 else 0.0
        out.append(loc.process(FrameInput(str(k), t, img, (C[0] + off, C[1], 5.0))))
        tracking.append(loc.track.tracking)
        scale.append(loc.track.radius.scale)
    assert [r.status for r in out[:4]] == ["unconfirmed", "localized", "localized", "localized"]
    assert tracking == [False, True, True, True, False, False, False, True, True, True]
    assert out[4].status != "localized" and scale[4] == pytest.approx(LocalizerConfig().lambda_init * 1.3)
    assert all(r.easting == pytest.approx(C[0] + 100.0) for r, C in zip(out[4:6], truth[4:6], strict=True))
    assert [r.status for r in out[6:]] == ["unconfirmed"] + ["localized"] * 3
    assert math.hypot(out[-1].easting - truth[-1][0], out[-1].northing - truth[-1][1]) < 1.0


def test_gps_mode_prior_until_the_filter_starts_is_the_smoothed_fixes(world, tile):
    """With `gps_prior_smoothing` a frame before the filter starts reports the smoothed fixes: a fix 5 km off after
    one at the truth (σ 5 m) moves the prior by its Huber-weighted share only, so the search still finds the place."""
    replay = Replay()
    frames, truth = walk(world, replay, 4)
    loc = make_localizer(tile, replay, "gps")
    black = np.zeros((360, 640, 3), np.uint8)
    first = loc.process(FrameInput("0", 0.0, black, (truth[0][0], truth[0][1], 5.0)))
    assert (first.easting, first.northing) == (truth[0][0], truth[0][1])
    far = loc.process(FrameInput("1", 0.2, frames[1][2], (E0 + 5000, N0, 5.0)))
    assert far.gps_easting == E0 + 5000 and abs(far.easting - truth[0][0]) < 1.0
    assert far.status in ("unconfirmed", "localized")
