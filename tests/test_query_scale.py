"""The query's working width follows the database's pixel scale (tile attribute `focal_px`), within bounds."""

from __future__ import annotations

import math

import numpy as np
import pytest

from spotter.camera import Camera, Intrinsics, Pose
from spotter.config import LocalizerConfig, SpotterConfig
from spotter.errors import InputError
from spotter.imagery.base import Crop, Viewpoint
from spotter.localize.run import database_focal_px, query_camera, query_working_width
from spotter.pipeline import focal_attrs
from spotter.vision.features.base import Features
from spotter.vision.lift import LiftView

MATCHED = LocalizerConfig(query_scale="database")  # the default: matched, never below 640 px
BOTH_WAYS = LocalizerConfig(query_scale="database", query_width_min=320)  # matched down to 320 px too
FIXED = LocalizerConfig(query_scale="fixed")


def _intr(width: int, height: int, fx: float) -> Intrinsics:
    return Intrinsics(width, height, fx, fx, width / 2, height / 2)


@pytest.mark.parametrize(
    ("width", "fx", "db_fx", "expected"),
    [
        (1600, 1200.0, 450.0, 600),  # 1600 * 450 / 1200 = 600: the query's fx becomes the database's 450
        (1280, 914.0, 914.0, 1280),  # already at the database's scale
        (4000, 3200.0, 1440.0, 1800),  # a phone photo to a finer database: 4000 * 1440 / 3200 = 1800
        (1920, 1662.8, 457.0, 528),  # 1920 * 457 / 1662.8 = 527.7 -> 528
        (640, 457.0, 914.0, 640),  # the database is finer than the frame: never upscaled
        (1280, 914.0, 100.0, 320),  # 1280 * 100 / 914 = 140 -> query_width_min 320
        (8000, 4000.0, 2000.0, 1920),  # 8000 * 2000 / 4000 = 4000 -> query_width_max 1920
        (200, 150.0, 50.0, 200),  # a frame narrower than query_width_min stays as it is
    ],
)
def test_width_matches_the_database_focal_length(width, fx, db_fx, expected):
    assert query_working_width(_intr(width, width * 3 // 4, fx), db_fx, BOTH_WAYS) == expected


@pytest.mark.parametrize(
    ("width", "fx", "db_fx", "expected"),
    [
        (1920, 1371.0, 1371.0, 1920),  # a 1920-px database: the query at its own 1920 px, not 640
        (2560, 1828.0, 914.0, 1280),  # 2560 * 914 / 1828 = 1280
        (1280, 914.0, 457.0, 640),  # matched exactly at the floor
        (1600, 1200.0, 450.0, 640),  # a coarser database (600 px matched): kept at the 640-px floor
        (1280, 914.0, 240.0, 640),  # the simulator's 480x360 street-view crops: 336 matched, 640 kept
        (480, 400.0, 240.0, 480),  # a frame narrower than the floor stays as it is
    ],
)
def test_default_never_goes_below_the_fixed_width(width, fx, db_fx, expected):
    assert LocalizerConfig().query_scale == "database" and LocalizerConfig().query_width_min == 640
    assert query_working_width(_intr(width, width * 3 // 4, fx), db_fx, MATCHED) == expected


def test_fixed_scale_and_old_tiles_keep_the_fixed_width():
    intr = _intr(1280, 960, 914.0)
    assert query_working_width(intr, 914.0, FIXED) == 640  # localizer.query_width
    assert query_working_width(intr, None, MATCHED) == 640  # a tile without focal_px: the old behaviour
    assert query_working_width(_intr(480, 360, 400.0), None, MATCHED) == 480  # narrower frames are left alone
    assert query_working_width(intr, 914.0, LocalizerConfig(query_scale="fixed", query_width=800)) == 800


def test_database_focal_px_reads_the_header_tile():
    assert database_focal_px({"focal_px": 457.25}) == 457.25
    assert database_focal_px({"focal_px": 500}) == 500.0
    for bad in (None, True, -3.0, 0, math.nan, "1"):
        assert database_focal_px({"focal_px": bad}) is None
    assert database_focal_px({}) is None


def test_query_camera_scales_the_intrinsics():
    intr = Intrinsics(3200, 2400, 2400.0, 2380.0, 1602.0, 1196.0)
    cam = query_camera(intr, {"focal_px": 900.0}, SpotterConfig())  # 3200 * 900 / 2400 = 1200
    assert (cam.width, cam.height) == (1200, 900)
    assert cam.fx == pytest.approx(900.0) and cam.fy == pytest.approx(2380.0 * 1200 / 3200)
    assert cam.cx == pytest.approx(1602.0 * 1200 / 3200) and cam.cy == pytest.approx(1196.0 * 900 / 2400)
    old = query_camera(intr, {"tile_id": "a tile built before focal_px"}, SpotterConfig())
    assert (old.width, old.height) == (640, 480)
    fixed = query_camera(intr, {"focal_px": 900.0}, SpotterConfig().override({"localizer": {"query_scale": "fixed"}}))
    assert (fixed.width, fixed.height) == (640, 480)


def test_bad_settings_are_one_line_errors():
    intr = _intr(1280, 960, 914.0)
    with pytest.raises(InputError, match=r"^localizer.query_scale must be one of database, fixed, got 'auto'$"):
        query_working_width(intr, 457.0, LocalizerConfig(query_scale="auto"))
    with pytest.raises(InputError, match="query_width_min and query_width_max must satisfy 0 < min <= max"):
        query_working_width(intr, 457.0, LocalizerConfig(query_width_min=800, query_width_max=400))
    with pytest.raises(InputError, match="got 0 and 1920"):
        query_working_width(intr, 457.0, LocalizerConfig(query_width_min=0))


def test_tiles_record_the_median_focal_length_of_their_crops():
    def view(fx: float) -> LiftView:
        vp = Viewpoint("s", 0.0, 0.0, 0.0, 0.0, 90.0, 640, 480, False)
        cam = Camera(Intrinsics(640, 480, fx, fx, 320, 240), Pose.from_heading([0, 0, 2], 0.0))
        empty = Features(np.zeros((0, 2), np.float32), np.zeros((0, 64), np.float32), np.zeros(0, np.float32))
        return LiftView(Crop(vp, np.zeros((480, 640, 3), np.uint8), cam), empty)

    assert focal_attrs([view(400.0), view(600.0), view(500.0)]) == {"focal_px": 500.0}
    assert focal_attrs([]) == {}
