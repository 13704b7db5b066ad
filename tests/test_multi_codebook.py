"""A database of two regions with codebooks of their own: each tile is ranked with its own region's codebook, the
query is described once per codebook a frame needs, and catalogs, bundles and device syncs carry every codebook.

The world is a 640 m street of textured facade points (random descriptors) over two 250 m tiles; each tile's
viewpoint descriptors are VLADs of a codebook trained on that tile's own keypoints. The real VLAD, MNN matcher,
MAGSAC and SQPnP run; query features are given (tests.test_localize_engine.Replay).
"""

from __future__ import annotations

import math
from datetime import UTC, datetime

import numpy as np
import pytest

from spotter.catalog import tuf_repo
from spotter.catalog.bundle import write_bundle
from spotter.catalog.folder import Catalog, StagedTile
from spotter.catalog.records import record_for_tile
from spotter.config import LocalizerConfig
from spotter.errors import InputError
from spotter.geo import Projector, TileKey, tile_id
from spotter.localize import retrieval
from spotter.localize.codebooks import PerTileVlad
from spotter.localize.engine import FrameInput, Localizer
from spotter.localize.globalindex import GlobalIndex
from spotter.localize.tilestore import TileStore, ViewIndex
from spotter.tiles.bundle import BundleSource, BundleTrust
from spotter.tiles.devicestore import DeviceStoreSource
from spotter.tiles.schema import TileData, TileGraph
from spotter.tiles.store import write_tile
from spotter.tiles.sync import sync_around
from spotter.vision.globaldesc.vlad import VladCodebook
from spotter.vision.matching import MutualNearestNeighbour
from tests.test_localize_engine import DIM, EPSG, K, Replay, World

E0, N0 = 431_020.0, 4_581_030.0  # street start in tile 1724 (250 m); tile 1725 starts at E0 + 230
WEST, EAST = tile_id(EPSG, E0, N0, 250.0), tile_id(EPSG, E0 + 300, N0, 250.0)
STATIONS = {WEST: np.arange(0.0, 226.0, 15.0), EAST: np.arange(240.0, 466.0, 15.0)}


class Street(World):
    """Facades at y = ±10 m along x in [-20, 620] m from E0 (both regions), and the views that see them."""

    def __init__(self, seed: int = 0) -> None:
        super().__init__(seed, n=12000, x_end=620.0)


def region_tile(street: Street, tid: str, clusters: int, seed: int) -> tuple[TileData, VladCodebook]:
    """The tile's viewpoints every 15 m x 4 headings, described with a codebook trained on its own keypoints."""
    ox, oy = TileKey.parse(tid).origin
    views, cams = [], []
    for s in STATIONS[tid]:
        for h in (0.0, 90.0, 180.0, 270.0):
            C = (E0 + s, N0, 2.5)
            views.append(street.view(C, h, 0.02, 0.3, 2048))
            cams.append((C, h))
    book = VladCodebook.train(np.concatenate([f.descriptors for f, _ in views]), clusters, seed=seed)
    v = len(views)
    offsets = np.concatenate([[0], np.cumsum([len(f) for f, _ in views])]).astype(np.int64)
    viewpoints = {
        "id": np.array([f"{tid}-{i}" for i in range(v)]),
        "sample_id": np.array([f"s{i}" for i in range(v)]),
        "easting": np.array([c[0][0] for c in cams]),
        "northing": np.array([c[0][1] for c in cams]),
        "up": np.full(v, 2.5, np.float32),
        "heading": np.array([c[1] for c in cams], np.float32),
        "pitch": np.zeros(v, np.float32),
        "fov": np.full(v, 90.0, np.float32),
        "width": np.full(v, K.width, np.int32),
        "height": np.full(v, K.height, np.int32),
        "pano_id": np.array([""] * v),
        "capture_date": np.array(["2024-05-01"] * v),
        "is_intersection": np.zeros(v, bool),
    }
    nodes = np.array([[E0 - 20, N0], [E0 + 300, N0], [E0 + 620, N0]])
    graph = TileGraph(np.array(["a", "b", "c"]), nodes, np.array([[0, 1], [1, 2]], np.int32), np.array([320, 320.0]))
    tile = TileData(
        tid,
        EPSG,
        (ox, oy),
        250.0,
        viewpoints,
        np.stack([book.describe(f.descriptors) for f, _ in views]).astype(np.float16),
        offsets,
        np.concatenate([f.keypoints for f, _ in views]),
        np.concatenate([f.descriptors for f, _ in views]).astype(np.float16),
        np.concatenate([(street.X[idx] - [ox, oy, 0]).astype(np.float32) for _, idx in views]),
        np.ones(offsets[-1], np.float32),
        graph,
        {
            "config_hash": "cfg",
            "codebook_id": book.id,
            "global_backend": "vlad",
            "feature_backend": "synthetic",
            "built_at": datetime.now(UTC).isoformat(),
        },
    )
    return tile, book


@pytest.fixture(scope="module")
def street():
    return Street()


@pytest.fixture(scope="module")
def regions(street):
    """{tile id: (tile, codebook)}: two regions, codebooks of the same size trained on each one's own keypoints."""
    return {WEST: region_tile(street, WEST, 8, seed=0), EAST: region_tile(street, EAST, 8, seed=1)}


@pytest.fixture(scope="module")
def signed(regions, tmp_path_factory) -> tuple[Catalog, object]:
    """The two regions published through the tile writer, each codebook stored under its id, signed with TUF."""
    tmp = tmp_path_factory.mktemp("multi")
    cat = Catalog.create(tmp / "cat")
    staged = []
    for name, (tile, book) in zip(("west", "east"), regions.values(), strict=True):
        cat.add_codebook(book.id, book.save(tmp / f"{book.id}.npz"))
        path = cat.staging_path(tile.tile_id, "t")
        sha = write_tile(tile, path)
        staged.append(StagedTile(path, record_for_tile(tile, sha, path.stat().st_size, name, "sim")))
    cat.publish(staged)
    return cat, tuf_repo.init_repository(cat.root, tmp / "offline" / "root.pem")


@pytest.fixture(scope="module")
def catalog(signed) -> Catalog:
    return signed[0]


def query(street: Street, replay: Replay, key: int, x: float) -> tuple[np.ndarray, tuple[float, float]]:
    """A query image (a Replay key) seen from (E0 + x, N0 + 3) looking 20° east of north."""
    f, _ = street.view((E0 + x, N0 + 3.0, 1.6), 20.0, 0.04, 0.7, 900)
    return replay.add(key, f, np.zeros(0, np.float32)), (E0 + x, N0 + 3.0)


def walk(loc: Localizer, street: Street, replay: Replay, x0: float, n: int, key0: int, mode: str = "gps"):
    out = []
    for k in range(n):
        img, C = query(street, replay, key0 + k, x0 + 1.4 * 0.2 * k)
        gps = (C[0], C[1], 3.0) if mode == "gps" else None
        out.append((loc.process(FrameInput(str(key0 + k), 0.2 * k, img, gps)), C))
    return out


def localizer(store: TileStore, replay: Replay, mode: str = "gps") -> tuple[Localizer, PerTileVlad]:
    store.require({}, "vlad")
    describer = PerTileVlad(store)
    return Localizer(store, replay, MutualNearestNeighbour(0.8), describer, K, LocalizerConfig(), mode), describer


@pytest.mark.parametrize(("x0", "tile"), [(50.0, WEST), (400.0, EAST)])
def test_frames_of_each_region_are_ranked_with_its_own_codebook(street, regions, catalog, x0, tile):
    replay = Replay()
    store = TileStore.open(catalog.root, cache_size=4)
    loc, describer = localizer(store, replay)
    out = walk(loc, street, replay, x0, 4, 0)
    assert [r.status for r, _ in out] == ["unconfirmed", "localized", "localized", "localized"]
    assert all(math.hypot(r.pnp_easting - C[0], r.pnp_northing - C[1]) < 0.5 for r, C in out)
    # far from the border only this region's tile is a candidate: only its codebook describes, once per frame
    assert describer.described == {regions[tile][1].id: 4} and store.cached_ids == [tile]


def test_a_frame_at_the_border_is_described_once_per_codebook(street, regions, catalog):
    replay = Replay()
    store = TileStore.open(catalog.root, cache_size=4)
    loc, describer = localizer(store, replay)
    out = walk(loc, street, replay, 226.0, 3, 0)  # both tiles within reach of each frame
    assert [r.status for r, _ in out] == ["unconfirmed", "localized", "localized"]
    assert describer.described == {regions[WEST][1].id: 3, regions[EAST][1].id: 3}
    assert store.cached_ids == sorted([WEST, EAST])


def test_each_tile_is_scored_with_its_codebook_and_the_other_would_rank_otherwise(street, regions, catalog):
    replay = Replay()
    store = TileStore.open(catalog.root, cache_size=4)
    store.require({}, "vlad")
    img, _ = query(street, replay, 0, 420.0)
    feats = replay.extract(img, 1024)
    q = PerTileVlad(store).describe(img, feats)
    index = store.index([WEST, EAST])
    assert index.codebook_ids == sorted(b.id for _, b in regions.values())
    rows, sims = retrieval.top_k(index, np.ones(len(index), bool), q, len(index))
    for tid, (tile, book) in regions.items():
        mine = rows[[index.tiles[index.tile[r]].tile_id == tid for r in rows]]
        right = tile.global_desc.astype(np.float32) @ book.describe(feats.descriptors)
        np.testing.assert_allclose(sims[np.isin(rows, mine)], right[index.local[mine]], rtol=1e-5, atol=1e-6)
        assert list(index.local[mine]) == list(np.argsort(-right, kind="stable"))  # ranked by its own codebook
    east_tile, east_book = regions[EAST]
    wrong = east_tile.global_desc.astype(np.float32) @ regions[WEST][1].describe(feats.descriptors)
    right = east_tile.global_desc.astype(np.float32) @ east_book.describe(feats.descriptors)
    assert list(np.argsort(-wrong)[:5]) != list(np.argsort(-right)[:5])
    # a north-looking viewpoint at the query's station (x = 420 m, viewpoint 4 * 12) or the next (4 * 13) tops it
    assert int(np.argmax(right)) in (4 * 12, 4 * 13)


def test_cosines_of_other_codebooks_are_on_other_scales(regions):
    """Why codebooks merge by rank: one query, the same viewpoints, a plain and a PCA-whitened codebook (16 dims) of 8
    clusters: whitening lifts every cosine, the views 60 m and more away (unrelated) score more than ten times
    higher, so a raw-cosine merge would fill the top-k with the whitened region's unrelated views."""
    tile, _ = regions[WEST]
    street = Street()  # the same facades, with noise drawn independently of the other tests' order
    descs = [
        tile.kp_desc[tile.kp_offsets[i] : tile.kp_offsets[i + 1]].astype(np.float32) for i in range(tile.n_viewpoints)
    ]
    offsets = np.concatenate([[0], np.cumsum([len(d) for d in descs])])
    replay = Replay()
    img, C = query(street, replay, 0, 50.0)
    q = replay.extract(img, 1024).descriptors
    unrelated = np.abs(tile.viewpoints["easting"] - C[0]) > 60
    stats = {}
    for pca in (None, 16):
        book = VladCodebook.train(np.concatenate(descs), 8, pca_dim=pca, seed=0, offsets=offsets if pca else None)
        sim = np.stack([book.describe(d) for d in descs]) @ book.describe(q)
        stats[pca] = (float(sim.max()), float(np.percentile(sim[unrelated], 95)))
    assert stats[16][1] > 10 * stats[None][1] > 0 and stats[16][0] > stats[None][0] + 0.3, stats


def test_codebooks_merge_by_rank_not_by_raw_cosine():
    """Two codebooks on two scales: each one's best row comes before any codebook's second best."""
    sim = np.array([0.9, 0.8, 0.7, 0.3, 0.2, 0.85])
    groups = np.array([0, 0, 0, 1, 1, 0])
    assert list(retrieval.rank_order(sim, groups)) == [0, 3, 5, 4, 1, 2]
    assert list(retrieval.rank_order(sim, np.zeros(6, int))) == [0, 5, 1, 2, 3, 4]  # one codebook: by cosine


def test_codebooks_of_other_sizes_share_one_index(street, regions):
    """Codebooks of 8 and 16 clusters: the index pads the narrower descriptors and scores each with its own."""
    west, _ = regions[WEST]
    east, _ = region_tile(street, EAST, 16, seed=1)
    index = ViewIndex.stack([west, east])
    assert index.global_desc.shape[1] == 16 * DIM and west.global_desc.shape[1] == 8 * DIM
    with pytest.raises(InputError, match="^these tiles record several codebooks: rank them with a per-codebook"):
        retrieval.top_k(index, np.ones(len(index), bool), np.zeros(8 * DIM, np.float32), 3)


def test_gps_free_kidnapped_start_ranks_every_region(street, regions, catalog):
    replay = Replay()
    store = TileStore.open(catalog.root, cache_size=4)
    loc, describer = localizer(store, replay, mode="free")
    out = walk(loc, street, replay, 400.0, 2, 0, mode="free")
    assert [r.status for r, _ in out] == ["unconfirmed", "localized"]
    r, C = out[-1]
    assert math.hypot(r.easting - C[0], r.northing - C[1]) < 0.5
    assert describer.described == {regions[WEST][1].id: 2, regions[EAST][1].id: 2}  # global retrieval: all tiles


def test_the_cold_start_index_reads_each_tile_once_and_ranks_as_a_scan_of_every_tile(street, regions, catalog):
    store = TileStore.open(catalog.root, cache_size=1)
    store.require({}, "vlad")
    describer = PerTileVlad(store)
    replay = Replay()
    first = GlobalIndex.from_tiles(store.scan())
    assert store.loads == 2 and store.cached_ids == []  # both tiles read once, neither pushed into the cache
    whole = ViewIndex.stack([store.source.read_tile(t) for t in sorted(store.keys)])
    for x in (40.0, 400.0):
        q, _ = query(street, replay, 0, x)
        g = describer.describe(q, replay.extract(q, 0))
        rows, sims = retrieval.top_k(whole, np.ones(len(whole), bool), g, 7)
        scan = [
            (float(s), whole.tiles[whole.tile[r]].tile_id, int(whole.local[r])) for r, s in zip(rows, sims, strict=True)
        ]
        got = first.top_k(g, 7)
        assert [b[1:] for b in got] == [b[1:] for b in scan]  # the same viewpoints in the same order
        assert [b[0] for b in got] == pytest.approx([b[0] for b in scan], abs=1e-6)


def test_a_tile_whose_codebook_is_missing_is_refused_in_one_line(regions, catalog, tmp_path):
    import shutil

    root = tmp_path / "cat"
    shutil.copytree(catalog.root, root)
    east_id = regions[EAST][1].id
    (root / "codebooks" / f"{east_id}.npz").unlink()
    store = TileStore.open(root)
    store.require({}, "vlad")  # the header tile (west) has its codebook
    with pytest.raises(InputError) as err:
        store.tile(EAST)
    assert (
        str(err.value)
        == f"tile {EAST} was built with codebook {east_id}: codebook {east_id} is not in the catalog {root}"
    )
    # a codebook file whose content is another codebook is refused too
    (root / "codebooks" / f"{east_id}.npz").write_bytes(regions[WEST][1].to_bytes())
    store = TileStore.open(root)
    store.require({}, "vlad")
    with pytest.raises(InputError) as err:
        store.tile(EAST)
    assert str(err.value) == f"codebook {east_id} of tile {EAST} holds another codebook (id {regions[WEST][1].id})"


def test_bundles_and_device_syncs_carry_every_codebook(street, regions, signed, tmp_path):
    catalog, root_json = signed
    ids = sorted(b.id for _, b in regions.values())
    out = tmp_path / "two.bundle"
    written = write_bundle(catalog, catalog.records(), out)
    assert written["codebooks"] == ids and written["tiles"] == sorted([WEST, EAST])
    lat, lon = Projector(EPSG).to_latlon(E0 + 230, N0)
    with tuf_repo.serve_repository(catalog.root) as url:
        report = sync_around(url, float(lat), float(lon), 500.0, tmp_path / "device", root=root_json)
    assert sorted(report.codebooks_downloaded) == ids
    for source in (BundleSource(out, BundleTrust(root=root_json)), DeviceStoreSource(tmp_path / "device")):
        for _, book in regions.values():
            assert source.codebook_bytes(book.id) == book.to_bytes()
        for x0, tid in ((50.0, WEST), (400.0, EAST)):
            replay = Replay()
            loc, describer = localizer(TileStore(source, cache_size=4), replay)
            assert [r.status for r, _ in walk(loc, street, replay, x0, 2, 0)] == ["unconfirmed", "localized"]
            assert describer.described == {regions[tid][1].id: 2}


class OneRegion:
    """An in-memory TileSource of one tile and its codebook."""

    def __init__(self, tile: TileData, book: VladCodebook) -> None:
        self.tile, self.book = tile, book

    def tile_ids(self):
        return [self.tile.tile_id]

    def tile_header(self, tid):
        return dict(self.tile.attrs, tile_id=tid)

    def read_tile(self, tid):
        return self.tile

    def codebook_bytes(self, cid):
        return self.book.to_bytes()


def test_a_single_codebook_database_gives_one_plain_query_vector(street, regions, catalog):
    """What a caller that stores a frame's descriptor gets (the retrieval baselines): the vector of the database's
    one codebook; with several, a one-line refusal."""
    replay = Replay()
    img, _ = query(street, replay, 0, 50.0)
    feats = replay.extract(img, 1024)
    tile, book = regions[WEST]
    one = np.asarray(PerTileVlad(TileStore(OneRegion(tile, book))).describe(img, feats))
    np.testing.assert_array_equal(one, book.describe(feats.descriptors))
    with pytest.raises(InputError) as err:
        np.asarray(PerTileVlad(TileStore.open(catalog.root)).describe(img, feats))
    assert str(err.value) == "the database's tiles record several codebooks: a frame has one descriptor per codebook"
