"""The mapillary client end to end against the simulator's Mapillary emulator: honest poses, true-north compass,
undistortion, pagination, faults, token hygiene, provider-asked staleness, and one request rate across workers."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import traceback
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from spotter.camera import Intrinsics
from spotter.catalog.stale import ask_provider
from spotter.config import SpotterConfig
from spotter.errors import InputError
from spotter.geo import TileKey
from spotter.imagery import make_provider
from spotter.imagery.base import FetchError
from spotter.imagery.mapillary import MapillaryProvider, capture_day, resolve_token
from spotter.imagery.ratelimit import SharedTokenBucket
from spotter.sampling import sample_road_graph, viewpoints_for
from spotter.sim.capture import StreetViewSim
from spotter.sim.city import SimCity
from spotter.sim.mapillary import SEARCH_PATH, MapillaryWorld, serve_mapillary
from spotter.sim.server import Faults

TOKEN = "MLY|4242|never-to-be-seen-0123456789abcdef"
CFG = SpotterConfig().override({"imagery": {"width": 160, "height": 120}})


@pytest.fixture(scope="module")
def world():
    """The eixample city, its capture model, a Mapillary world of 160x120 images, one busy tile's viewpoints."""
    city = SimCity.build("eixample", seed=0)
    sim = StreetViewSim(city, seed=0)
    mly = MapillaryWorld(sim, width=160, height=120)
    vps = viewpoints_for(sample_road_graph(city.map, CFG.sampling), CFG, city.map.epsg, CFG.tiles.size_m)
    tiles: dict[str, list] = {}
    for v in vps:
        tiles.setdefault(v.tile_id, []).append(v)
    tid = max(tiles, key=lambda t: len(tiles[t]))
    return city, sim, mly, tid, tiles


class Sleeps(list):
    """Records the sleeps a provider asks for instead of sleeping."""

    def __call__(self, seconds: float) -> None:
        self.append(seconds)


def _provider(server, city, **kw) -> MapillaryProvider:
    kw.setdefault("sleep", Sleeps())
    kw.setdefault("rate_per_s", 1000.0)
    kw.setdefault("backoff_s", 0.05)
    kw.setdefault("width", 160)
    return MapillaryProvider(city.map.epsg, base_url=server.url, token=kw.pop("token", TOKEN), seed=1, **kw)


def _fetched(provider, vps, n):
    out = []
    for vp in vps:
        try:
            out.append((vp, provider.fetch(vp)))
        except FetchError:
            continue
        if len(out) == n:
            break
    return out


def test_listing_reports_the_erroneous_pose_and_true_north_compass(world):
    city, sim, mly, tid, tiles = world
    with serve_mapillary(mly) as server:
        provider = _provider(server, city)
        images = provider.images_in_tile(tid)
        query = {"bbox": ",".join(map(str, provider.tile_bbox(tid))), "fields": "id,captured_at,computed_compass_angle"}
        raw = provider._get_json(server.url + SEARCH_PATH, query)
    e0, n0, e1, n1 = TileKey.parse(tid).bounds
    truth = {i: mly.images[i] for i in (img.image_id for img in images)}
    r = provider.radius_m  # images just outside the tile may serve its viewpoints near the edge
    assert len(images) > 40 and all(e0 - r <= m.easting <= e1 + r and n0 - r <= m.northing <= n1 + r for m in images)
    errors = []
    for m in images:
        pano = sim.pano(truth[m.image_id].pano_id)
        # the client sees the reported centre and heading, never the true camera
        assert (m.easting, m.northing) == pytest.approx((pano.reported_easting, pano.reported_northing), abs=1e-3)
        assert m.grid_heading_deg == pytest.approx(truth[m.image_id].grid_heading_deg, abs=1e-6)
        errors.append(np.hypot(pano.error_e, pano.error_n))
    assert np.median(errors) > 0.3  # the `typical` world: metres of reported-pose error
    # compass angles are true-north bearings: grid heading + meridian convergence (about -0.56 deg in Barcelona)
    rec = next(r for r in raw["data"] if r["id"] == images[0].image_id)
    assert float(rec["computed_compass_angle"]) - images[0].grid_heading_deg == pytest.approx(-0.5637, abs=0.01)
    assert rec["captured_at"] > 1.5e12 and capture_day(rec["captured_at"]) == images[0].captured_at


def test_fetch_gives_the_reported_camera_and_the_true_pixels(world):
    city, sim, mly, tid, tiles = world
    with serve_mapillary(mly) as server:
        provider = _provider(server, city)
        vp, crop = _fetched(provider, tiles[tid], 1)[0]
        log = list(server.log)
    img = mly.images[crop.pano_id]
    pano = sim.pano(img.pano_id)
    assert crop.viewpoint.id == vp.id and crop.viewpoint.tile_id == tid and crop.viewpoint.pitch_deg == 0.0
    assert np.allclose(crop.camera.pose.C, [pano.reported_easting, pano.reported_northing, 2.5], atol=1e-3)
    assert crop.camera.pose.heading_deg == pytest.approx(img.grid_heading_deg, abs=1e-6)
    assert crop.camera.K == Intrinsics.from_fov(160, 120, 90.0)
    assert crop.capture_date == capture_day(img.captured_at_ms) and crop.image.shape == (120, 160, 3)
    truth = mly.render(img, "256").astype(float)
    assert np.abs(crop.image.astype(float) - truth).mean() < 4.0  # JPEG only
    # one search for the tile, then the thumbnail (the smallest >= 160 px); the token went to the API only
    assert [r.path for r in log] == [SEARCH_PATH, f"/thumbs/{img.image_id}/256.jpg"]
    assert log[0].key_valid and not log[1].key_valid


def test_lens_distortion_is_removed_with_the_camera_parameters(world):
    city, sim, _, tid, tiles = world
    pinhole = MapillaryWorld(sim, width=160, height=120)
    lens = MapillaryWorld(sim, width=160, height=120, k1=-0.25, k2=0.05)
    with serve_mapillary(lens) as server:
        vp, crop = _fetched(_provider(server, city), tiles[tid], 1)[0]
    img = lens.images[crop.pano_id]
    assert (img.k1, img.k2) == (-0.25, 0.05)
    want = pinhole.render(pinhole.images[img.image_id], "256").astype(float)
    inner = (slice(15, -15), slice(20, -20))  # barrel distortion leaves the corners without pixels
    recorded = np.abs(lens.render(img, "256").astype(float) - want)[inner].mean()
    undistorted = np.abs(crop.image.astype(float) - want)[inner].mean()
    assert undistorted < 0.5 * recorded


@pytest.mark.parametrize("paginate", [True, False])
def test_searches_follow_pages_or_split_truncated_answers(world, paginate):
    city, _, mly, tid, _ = world
    with serve_mapillary(mly, paginate=paginate) as server:
        everything = {m.image_id for m in _provider(server, city).images_in_tile(tid)}
        n = len(server.log)
        paged = {m.image_id for m in _provider(server, city, limit=40).images_in_tile(tid)}
        log = server.log[n:]
    assert n == 1 and paged == everything and len(everything) > 40
    if paginate:  # pages of 40 via paging.next
        assert len(log) == -(-len(everything) // 40) and all("after" in r.params for r in log[1:])
    else:  # no next page: a full answer is split into quadrants until each answer is short
        assert len(log) >= 5 and not any("after" in r.params for r in log)


def test_429_and_5xx_are_ridden_out_with_backoff(world):
    city, _, mly, tid, tiles = world
    with serve_mapillary(mly, faults=Faults(storm_first=2, error_every=3)) as server:
        provider = _provider(server, city)
        vp, crop = _fetched(provider, tiles[tid], 1)[0]
    assert provider.stats.retries["rate_limited"] == 2 and provider.stats.retries["server_error"] >= 1
    sleeps = provider._sleep
    assert sleeps[1] > sleeps[0] and all(0.025 <= s <= 0.2 for s in sleeps[:2])
    with serve_mapillary(mly, faults=Faults(storm_first=100)) as server:
        with pytest.raises(FetchError) as exc:
            _provider(server, city, retries=2).fetch(vp)
    assert exc.value.reason == "rate_limited" and str(exc.value).endswith("(after 3 attempts)")


def test_bad_token_fails_at_once_and_the_token_leaks_nowhere(world, tmp_path, caplog):
    city, _, mly, tid, tiles = world
    with serve_mapillary(mly, faults=Faults(valid_keys=frozenset({TOKEN}))) as server:
        with pytest.raises(FetchError) as exc:
            _provider(server, city, token="MLY|wrong").fetch(tiles[tid][0])
        assert exc.value.reason == "denied" and len(server.log) == 1
        provider = _provider(server, city, cache_dir=tmp_path)
        _fetched(provider, tiles[tid], 2)
        log = list(server.log)
    assert "wrong" not in str(exc.value) + repr(exc.value)
    text = "".join(traceback.format_exception(exc.value)) + repr(provider) + caplog.text
    text += json.dumps([r.params for r in log])
    text += "".join(p.read_bytes().decode("latin-1") for p in tmp_path.rglob("*.*"))
    assert TOKEN not in text and "***" in repr(provider)
    assert len(list(tmp_path.rglob("*.jpg"))) == 2  # thumbnails cached by image id: a rerun is free


def test_token_resolution_and_registry(world, monkeypatch):
    city, _, mly, tid, tiles = world
    monkeypatch.delenv("SPOTTER_MAPILLARY_TOKEN", raising=False)
    with pytest.raises(InputError) as exc:
        resolve_token(None, secret_block=None)
    assert str(exc.value) == "no Mapillary access token: set SPOTTER_MAPILLARY_TOKEN"
    monkeypatch.setenv("SPOTTER_MAPILLARY_TOKEN", TOKEN)
    assert resolve_token(None, secret_block=None).reveal() == TOKEN
    with serve_mapillary(mly) as server:
        monkeypatch.setenv("SPOTTER_MAPILLARY_BASE_URL", server.url)
        provider = make_provider("mapillary", epsg=city.map.epsg, cfg=CFG)
        assert isinstance(provider, MapillaryProvider) and provider.base_url == server.url
        assert _fetched(provider, tiles[tid], 1)
    with pytest.raises(InputError, match="^imagery 'mapillary' needs the region's EPSG code$"):
        make_provider("mapillary", cfg=CFG)


def test_newer_imagery_is_asked_per_tile_and_the_rebuild_takes_it(world):
    """Advancing one tile's capture dates makes exactly that tile stale, in one request per tile."""
    city, sim, _, tid, tiles = world
    mly = MapillaryWorld(sim, width=160, height=120)  # its own world: this test recaptures an area
    others = sorted(t for t in tiles if t != tid and len(tiles[t]) > 20)[:2]
    with serve_mapillary(mly) as server:
        provider = _provider(server, city)
        records = []  # what a build records: the newest capture date among the images its viewpoints take
        for t in [tid, *others]:
            taken = [provider.choose(vp, provider.images_in_tile(t)) for vp in tiles[t]]
            records.append(SimpleNamespace(tile_id=t, capture_date_max=max(m.captured_at for m in taken if m)))
        assert ask_provider(_provider(server, city), records, tiles) == {}
        mly.recapture(TileKey.parse(tid).bounds, "2026-11-03")
        n = len(server.log)
        newer = ask_provider(_provider(server, city), records, tiles)
        asks = server.log[n:]
        rebuilt = [c.capture_date for _, c in _fetched(_provider(server, city), tiles[tid], 4)]
    assert newer == {tid: "2026-11-03"}
    assert len(asks) == 3 and all(r.params["start_captured_at"].endswith("T00:00:00Z") for r in asks)
    assert rebuilt == ["2026-11-03"] * 4  # a rebuild takes the newest images, so the tile is then current


def test_shared_bucket_spaces_acquisitions_with_a_fake_clock(tmp_path):
    now = [100.0]
    sleeps = Sleeps()

    def sleep(s):
        sleeps.append(s)
        now[0] += s

    a = SharedTokenBucket(tmp_path / "b", 4.0, clock=lambda: now[0], sleep=sleep)
    b = SharedTokenBucket(tmp_path / "b", 4.0, clock=lambda: now[0], sleep=sleep)
    waits = [(a if k % 2 else b).acquire() for k in range(5)]
    assert waits == pytest.approx([0.0, 0.25, 0.25, 0.25, 0.25])
    with pytest.raises(InputError, match=r"^imagery.rate_per_s must be positive, got 0$"):
        SharedTokenBucket(tmp_path / "c", 0)


WORKER = textwrap.dedent(
    """
    import sys
    from spotter.imagery.mapillary import MapillaryProvider
    from spotter.imagery.ratelimit import SharedTokenBucket
    url, epsg, bbox, path, n = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4], int(sys.argv[5])
    limiter = SharedTokenBucket(path, 8.0) if path != "-" else None
    p = MapillaryProvider(epsg, base_url=url, token="MLY|w", rate_per_s=8.0, limiter=limiter)
    print("ready", flush=True)
    sys.stdin.readline()  # start together
    for _ in range(n):
        p.search(tuple(float(v) for v in bbox.split(",")), fields=("id",))
    """
)


def _two_workers(server, city, bbox, bucket: str, n: int) -> list[float]:
    args = [server.url, str(city.map.epsg), ",".join(map(str, bbox)), bucket, str(n)]
    pipes = {"stdin": subprocess.PIPE, "stdout": subprocess.PIPE, "text": True}
    procs = [subprocess.Popen([sys.executable, "-c", WORKER, *args], **pipes) for _ in range(2)]
    assert [p.stdout.readline() for p in procs] == ["ready\n"] * 2  # both imported and waiting
    for p in procs:
        p.stdin.write("go\n")
        p.stdin.flush()
    assert [p.wait(timeout=60) for p in procs] == [0, 0]
    return sorted(r.t for r in server.log if r.path == SEARCH_PATH)


def _busiest_second(times: list[float]) -> int:
    return max(sum(1 for u in times if t <= u < t + 1.0) for t in times)


def test_two_workers_stay_within_one_shared_rate(world, tmp_path):
    """Two processes at 8 requests/s each: with the shared bucket the emulator sees at most 8 (+1) in any
    second; with per-process buckets it sees about twice that (at least 12: on loaded cores the two processes'
    bursts overlap less than perfectly)."""
    city, _, mly, tid, _ = world
    with serve_mapillary(mly) as server:
        bbox = _provider(server, city).tile_bbox(tid)
        shared = _two_workers(server, city, bbox, str(tmp_path / "rate.bucket"), 10)
        server.log.clear()
        separate = _two_workers(server, city, bbox, "-", 10)
    assert len(shared) == len(separate) == 20
    assert _busiest_second(shared) <= 9 and shared[-1] - shared[0] >= 19 / 8.0 - 0.1
    assert _busiest_second(separate) >= 12


def test_the_factories_share_their_limiter_through_the_cache_folder(tmp_path, monkeypatch):
    monkeypatch.setenv("SPOTTER_MAPILLARY_TOKEN", TOKEN)
    a = make_provider("mapillary", epsg=32631, cache_dir=tmp_path, cfg=CFG)
    b = make_provider("mapillary", epsg=32631, cache_dir=tmp_path, cfg=CFG)
    assert isinstance(a._limiter, SharedTokenBucket) and a._limiter.path == b._limiter.path == tmp_path / (
        "rate-mapillary.bucket"
    )
    assert Path(a._limiter.path).parent == tmp_path
    monkeypatch.setenv("SPOTTER_GSV_KEY", "AIza-shared-rate")  # Street View's rate is shared the same way
    gsv = make_provider("gsv", epsg=32631, cache_dir=tmp_path, cfg=CFG)
    assert isinstance(gsv._bucket, SharedTokenBucket) and gsv._bucket.path == tmp_path / "rate-gsv.bucket"
    assert not isinstance(make_provider("gsv", epsg=32631, cfg=CFG)._bucket, SharedTokenBucket)  # no cache folder


def test_street_view_is_asked_with_fresh_metadata_per_sample_location(world, tmp_path):
    """The gsv provider answers the same question with one uncached (free) metadata call per sample location."""
    from spotter.imagery.gsv import METADATA_PATH, GsvProvider
    from spotter.sim.server import serve_streetview

    city, _, _, tid, tiles = world
    sim = StreetViewSim(city, seed=0, renderer=world[1].renderer)  # its own capture model: this test re-dates an area
    places = {v.sample_id: v for v in tiles[tid]}
    with serve_streetview(sim) as server:
        key = "AIza-stale-test"
        provider = GsvProvider(city.map.epsg, base_url=server.url, key=key, cache_dir=tmp_path, rate_per_s=1000.0)
        dates = [provider.metadata(v)["date"] for v in places.values()]
        record = SimpleNamespace(tile_id=tid, capture_date_max=max(dates))
        assert ask_provider(provider, [record], tiles) == {}
        sim.recapture(TileKey.parse(tid).bounds, "2026-10")
        n = len(server.log)
        assert ask_provider(provider, [record], tiles) == {tid: "2026-10"}
        asks = server.log[n:]
    assert len(asks) == len(places) and {r.path for r in asks} == {METADATA_PATH}
