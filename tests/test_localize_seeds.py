"""Issue 15's localizer targets over 2 layouts x 4 sequences in the honest world, end to end through the CLI.

For each layout (Eixample grid, old town) this runs, as a user would: `spotter sim city` (the default `typical`
world: OSM-like map error and street-view pose error), one small database for the layout (`spotter build`, one
worker, SMALL_BUILD below), `spotter sim sequences` (4 sequences of 12 s at 5 FPS, 480x270, each its own random
draw [SEQ_SEED, i]; GPS as the paper suite's sequences of that layout: medium for the grid, poor with canyon
multipath for the old town), then per sequence

- SpotterGPS on the recorded GPS (σ 0 of the ablation),
- SpotterGPS on its σ = 30 m variant (the paper's protocol, `spotter.bench.gps_noise.with_recorded_gps_noise`:
  zero-mean Gaussian noise of 30 m per axis added to each recorded fix, the reported σ grown to match),
- Spotter GPS-free on that σ = 30 m variant from its default start: the first GPS fix with its σ (about 30 m),

each scored with `spotter evaluate --json`. Targets are pooled over frames (a pooled mean is the sum of all frames'
APE over the frames with an estimate, a pooled recall the frames within the distance over all frames; never a mean
of per-sequence means):

- SpotterGPS mean APE at σ = 30 m <= 1.3 x its value at σ = 0, pooled over both layouts (issue 15);
- GPS-free R@10 m >= 90 % from the coarse start, pooled per layout (issue 15);
- no lost GPS-free track: a sequence has lost it when, after its first frame within 10 m of the truth, 15 frames
  (3 s) in a row are farther than 10 m, or when no frame is ever within 10 m;
- an estimate on >= 98 % of the frames in every run kind, pooled per layout (issue 15);
- SpotterGPS R@5 m >= 85 % at σ = 0 on every layout (issue 15; issue 7's ideal-world check asked 80 %);
- SpotterGPS is nearer the truth than the GPS it is given: pooled mean APE below the pooled mean error of the GPS
  fixes, at σ 0 and at σ 30.

A target not met today is a strict xfail whose reason gives the measured pooled values, so it fails loudly the
day it is met. The database is smaller than the default settings (4 views at intersections, 480x360 crops, 1024
keypoints) and the queries are 480x270, so that the module fits the suite's time budget; the paper suite
(`spotter bench --suite paper`) measures the default settings.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from spotter.bench.gps_noise import with_recorded_gps_noise
from spotter.bench.suites import GPS_MEDIUM, GPS_POOR
from spotter.eval.metrics import frame_errors, track_lost
from spotter.eval.trajectory import read_trajectory
from spotter.geo import Projector, utm_epsg_for
from spotter.localize.sequence import read_ground_truth

# one layout's chain (city, database, 4 sequences, 12 localizations) runs in its first test; on 2 cores shared
# with other work that took over 10 minutes, so the limit is above the suite's 1200 s for slow tests
pytestmark = [pytest.mark.slow, pytest.mark.timeout(2400)]

LAYOUTS = {"eixample": GPS_MEDIUM, "oldtown": GPS_POOR}  # the paper suite's GPS quality per layout
SEQUENCES = 4
SECONDS = 12.0
SEQ_SEED = 7
WIDTH, HEIGHT = 480, 270
SIGMA = 30.0
# the bench's FAST_BUILD (480x360 crops, 1024 keypoints, VLAD-16) with 4 views at intersections too and 15 m
# de-duplication (the old town's close intersections): 352 Eixample and 939 old-town viewpoints (its canyon streets
# every 15 m, sampling.canyon_spacing_m). The query frames
# are 480x270 so that their focal length in pixels is 1.43x the crops', as 640-wide queries against the default
# 640x640 crops (XFeat is not scale invariant beyond about an octave; 320x240 crops against 640x360 queries, 2.9x,
# localized 2 of 60 frames by PnP)
SMALL_BUILD = {
    "sampling": {"spacing_m": 30.0, "views_segment": 4, "views_intersection": 4, "dedup_radius_m": 15.0},
    "imagery": {"width": 480, "height": 360},
    "features": {"db_max_keypoints": 1024},
    "global_desc": {"clusters": 16, "pca_dim": 0, "codebook_samples": 12000, "codebook_images": 16},
}
RUNS = ("gps0", "gps30", "free30")
LOST_FRAMES = 15  # 3 s at 5 FPS
LOST_M = 10.0


def _cli():
    from spotter.cli import main

    def run(*args) -> None:
        try:
            main([str(a) for a in args])
        except SystemExit as exc:
            assert exc.code in (0, None), f"spotter {' '.join(map(str, args))} exited {exc.code}"

    return run


def _gps_errors(seq: Path) -> np.ndarray:
    """Distance (m) of each recorded GPS fix of a sequence folder from the ground truth of its frame."""
    with open(seq / "frames.csv", newline="") as fh:
        fixes = {r["frame"]: (float(r["gps_lat"]), float(r["gps_lon"])) for r in csv.DictReader(fh) if r["gps_lat"]}
    gt = {g.frame: g for g in read_ground_truth(seq / "gt.csv")}
    first = next(iter(gt.values()))
    proj = Projector(utm_epsg_for(first.lat, first.lon))
    out = []
    for frame, (lat, lon) in fixes.items():
        e, n = proj.to_utm(lat, lon)
        ge, gn = proj.to_utm(gt[frame].lat, gt[frame].lon)
        out.append(math.hypot(float(e) - float(ge), float(n) - float(gn)))
    return np.asarray(out)


class Layout:
    """One layout's city, database, sequences and runs (built on first use, shared by the module's tests)."""

    def __init__(self, root: Path, name: str, capsys) -> None:
        self.name = name
        self.root = root / name
        self.scores: dict[str, list[dict]] = {k: [] for k in RUNS}
        self.ape: dict[str, list[np.ndarray]] = {k: [] for k in RUNS}
        self.gps_err: dict[str, list[np.ndarray]] = {"gps0": [], "gps30": []}
        self.starts: list[str] = []
        self._build(capsys)

    def _build(self, capsys) -> None:
        run, gps = _cli(), LAYOUTS[self.name]
        city, seqs, cat, conf = (self.root / p for p in ("city", "seqs", "catalog", "small.yaml"))
        self.root.mkdir(parents=True)
        conf.write_text(json.dumps(SMALL_BUILD))  # JSON is YAML
        run("sim", "city", "--layout", self.name, "--seed", 0, "--out", city)
        run(
            "sim", "sequences", "--city", city, "--count", SEQUENCES, "--seconds", SECONDS, "--seed", SEQ_SEED,
            "--width", WIDTH, "--height", HEIGHT, "--gps-sigma", gps["sigma"], "--gps-bias", gps["bias"],
            "--multipath" if gps["multipath"] else "--no-multipath", "--gps-hz", gps["hz"], "--out", seqs,
        )  # fmt: skip
        run("build", "--region", city, "--imagery", "sim", "--catalog", cat, "--workers", 2, "--config", conf)
        folders = sorted(p.parent for p in seqs.glob("*/frames.csv"))
        assert len(folders) == SEQUENCES, folders
        capsys.readouterr()
        for i, seq in enumerate(folders):
            noisy = with_recorded_gps_noise(seq, self.root / f"{seq.name}-sigma30", SIGMA, seed=1000 * SEQ_SEED + i)
            self.gps_err["gps0"].append(_gps_errors(seq))
            self.gps_err["gps30"].append(_gps_errors(noisy))
            gt = read_ground_truth(seq / "gt.csv")
            for kind, folder, mode in (("gps0", seq, "gps"), ("gps30", noisy, "gps"), ("free30", noisy, "free")):
                out = self.root / f"{seq.name}-{kind}.csv"
                run("localize", "--db", cat, "--sequence", folder, "--mode", mode, "--out", out)
                printed = capsys.readouterr().out
                if mode == "free":
                    self.starts.append(next(ln for ln in printed.splitlines() if ln.startswith("GPS-free ")))
                run("evaluate", "--pred", out, "--gt", seq / "gt.csv", "--json")
                self.scores[kind].append(json.loads(capsys.readouterr().out.strip().splitlines()[-1]))
                self.ape[kind].append(frame_errors(read_trajectory(out), gt).ape)
        with capsys.disabled():
            print(f"\n{self.name}: {json.dumps(self.summary())}")

    # pooled over the layout's frames
    def frames(self, kind: str) -> int:
        return sum(s["frames"] for s in self.scores[kind])

    def with_estimate(self, kind: str) -> int:
        return sum(s["frames_with_estimate"] for s in self.scores[kind])

    def ape_sum(self, kind: str) -> float:
        return sum(s["ape_mean"] * s["frames_with_estimate"] for s in self.scores[kind] if s["ape_mean"] is not None)

    def recall(self, kind: str, key: str) -> float:
        return sum(s[key] * s["frames"] for s in self.scores[kind]) / self.frames(kind)

    def mean_ape(self, kind: str) -> float:
        return self.ape_sum(kind) / self.with_estimate(kind)

    def lost(self) -> list[bool]:
        return [track_lost(a, LOST_M, LOST_FRAMES) for a in self.ape["free30"]]

    def summary(self) -> dict:
        out = {
            k: {
                "frames": self.frames(k),
                "with_estimate": self.with_estimate(k),
                "ape_mean": round(self.mean_ape(k), 3),
                "r5": round(self.recall(k, "r5"), 3),
                "r10": round(self.recall(k, "r10"), 3),
                "per_sequence_ape_mean": [s["ape_mean"] for s in self.scores[k]],
                "per_sequence_r10": [s["r10"] for s in self.scores[k]],
            }
            for k in RUNS
        }
        out["gps_fix_error_mean"] = {k: round(float(np.concatenate(v).mean()), 3) for k, v in self.gps_err.items()}
        out["free30_lost"] = self.lost()
        out["free30_starts"] = self.starts
        return out


@pytest.fixture(scope="module")
def layouts(tmp_path_factory):
    """name -> Layout, each built when a test first asks for it."""
    root = tmp_path_factory.mktemp("seeds")
    built: dict[str, Layout] = {}

    def get(name: str, capsys) -> Layout:
        if name not in built:
            built[name] = Layout(root, name, capsys)
        return built[name]

    return get


# measured values of the targets not met today, per (test, layout); a strict xfail fails the day its target is met
# (measured 2026-12-25 at c981e04 + the pending PnP position carried along the odometry (localizer.confirm_odometry_s)
# on an AMD EPYC: each over its layout's 4 sequences, 240 frames; the module printed each layout's summary,
# docs/bench/localize-seeds.txt)
NOT_MET: dict[tuple[str, str], str] = {
    ("free_r10", "eixample"): "issue 15: GPS-free R@10 m 0.800 pooled over 240 frames from the σ-30 first fix "
    "(target 0.90; per sequence 0.87 / 0.53 / 0.82 / 0.98; mean APE 8.58 m; seq_001 reports the 25-29 m first fix "
    "until its first PnP positions on frame 28, where at σ 0 no frame before localizes either)",
    ("free_r10", "oldtown"): "issue 15: GPS-free R@10 m 0.679 pooled over 240 frames from the σ-30 first fix "
    "(target 0.90; per sequence 0.00 / 0.98 / 0.75 / 0.98; mean APE 18.89 m)",
    ("free_kept", "oldtown"): "issue 15: the GPS-free track from the σ-30 first fix was lost on 1 of 4 sequences "
    "(seq_000 never within 10 m, mean APE 60.6 m: a look-alike 52 m off, up to 52 inliers with the camera heading 100° "
    "from the truth, confirmed on frames 3 and 5; the true place gave one PnP position in 60 frames)",
    ("gps_r5", "eixample"): "issue 15: SpotterGPS R@5 m 0.613 at σ 0 pooled over 240 frames (target 0.85; mean APE "
    "4.74 m against 6.43 m of the recorded GPS fixes)",
}


def per_layout(test: str) -> list:
    """The layouts as parameters of `test`, those in NOT_MET as strict xfails stating the measured values."""
    marks = {
        n: [pytest.mark.xfail(strict=True, reason=NOT_MET[test, n])] if (test, n) in NOT_MET else [] for n in LAYOUTS
    }
    return [pytest.param(n, marks=marks[n], id=n) for n in LAYOUTS]


@pytest.fixture
def layout(request, layouts, capsys) -> Layout:
    return layouts(request.param, capsys)


@pytest.fixture
def both(layouts, capsys) -> list[Layout]:
    return [layouts(name, capsys) for name in LAYOUTS]


@pytest.mark.parametrize("layout", per_layout("start"), indirect=True)
def test_the_gps_free_runs_start_from_the_first_fix_of_the_sigma30_variant(layout):
    # a coarse start a user has: the σ-30 variant's first fix with its reported σ (never the ground truth)
    assert len(layout.starts) == SEQUENCES
    for line in layout.starts:
        assert line.startswith("GPS-free from the first GPS fix "), line
        sigma = float(line.rsplit("(σ ", 1)[1].split(" m)")[0])
        assert SIGMA <= sigma <= SIGMA + 5.0, line


@pytest.mark.xfail(
    strict=True,
    reason="issue 15: SpotterGPS mean APE 12.77 m at σ 30 against 4.13 m at σ 0 pooled over 960 frames of both layouts "
    "(3.09x, target 1.3x; Eixample 15.89 vs 4.74 m, old town 9.66 vs 3.53 m; c981e04 on an AMD EPYC): Eixample seq_000 "
    "locks on a look-alike 40 m off (R@10 m 0.00 at σ 30), the frames before a first PnP position report the smoothed "
    "σ-30 fixes",
)
def test_spotter_gps_mean_ape_at_sigma30_at_most_1_3_times_sigma0_pooled(both):
    s0 = sum(lay.ape_sum("gps0") for lay in both) / sum(lay.with_estimate("gps0") for lay in both)
    s30 = sum(lay.ape_sum("gps30") for lay in both) / sum(lay.with_estimate("gps30") for lay in both)
    assert s30 <= 1.3 * s0, (s0, s30, {lay.name: (lay.mean_ape("gps0"), lay.mean_ape("gps30")) for lay in both})


@pytest.mark.parametrize("layout", per_layout("free_r10"), indirect=True)
def test_gps_free_recall_at_10m_from_a_coarse_start_pooled(layout):
    assert layout.recall("free30", "r10") >= 0.90, layout.summary()["free30"]


@pytest.mark.parametrize("layout", per_layout("free_kept"), indirect=True)
def test_gps_free_keeps_the_track(layout):
    assert not any(layout.lost()), layout.lost()


@pytest.mark.parametrize("kind", RUNS)
@pytest.mark.parametrize("layout", per_layout("estimate"), indirect=True)
def test_an_estimate_on_98_percent_of_frames(layout, kind):
    assert layout.with_estimate(kind) >= 0.98 * layout.frames(kind), (layout.with_estimate(kind), layout.frames(kind))


@pytest.mark.parametrize("layout", per_layout("gps_r5"), indirect=True)
def test_spotter_gps_recall_at_5m_at_sigma0(layout):
    assert layout.recall("gps0", "r5") >= 0.85, layout.summary()["gps0"]


@pytest.mark.parametrize("kind", ["gps0", "gps30"])
@pytest.mark.parametrize("layout", per_layout("beats_gps"), indirect=True)
def test_spotter_gps_is_nearer_the_truth_than_its_gps(layout, kind):
    gps = float(np.concatenate(layout.gps_err[kind]).mean())
    assert layout.mean_ape(kind) < gps, (layout.mean_ape(kind), gps)
