"""Named benchmark suites as plain configuration dicts (like hloc's confs): cities, sequences, backends, σ levels.

A suite dict has
- `cities`: name -> {layout, seed, bbox (W,S,E,N or None), build (SpotterConfig overrides for the database)};
- `sequences`: name -> {city, count, seconds, seed, width, height, gps: {sigma, bias, multipath, hz}};
- `backends`: local-feature backends a database is built with (the first is Spotter's; the others are the
  feature-backend ablation of SpotterGPS);
- `sigmas`: the GPS-noise ablation levels in metres: zero-mean Gaussian noise added to each sequence's own recorded
  GPS (the paper's protocol; σ = 0 is the recorded GPS);
- `regenerated_sigmas` (default: `sigmas`): the levels of the second table, GPS regenerated from the ground truth
  with white noise (not the paper's protocol: it drops the recorded bias and multipath);
- `profiles`: per named configuration other than `default` (`spotter.profiles`; `spotter bench` runs `paper` beside
  `default`), `build` overrides of its databases on top of the cities' and its own `sigmas` / `regenerated_sigmas`
  (LightGlue against up to 10 000 database keypoints costs seconds per frame on two cores, so the small suites
  run the paper profile on fewer variants), and optionally `backends`, `methods` (names of `suite_methods`) and
  `seconds` (run every sequence's first seconds only, without σ variants) in place of the suite's;
- `workers`: Dask worker processes of each database build;
- `worlds`: map and street-view pose error levels (`spotter.sim` map-error levels) the databases are built in;
  the first is the main world (every method, backend and σ), the others run SpotterGPS and Spotter on the
  first backend's database only, beside it (the paper suite: `none` and `poor` beside `typical`).
GPS quality differs per layout as in the paper's Table I: open streets with good fixes, a medium grid, and
narrow canyons with multipath.
"""

from __future__ import annotations

import copy
from typing import Any

from spotter.errors import InputError

# a lighter database than the default settings so the small suites finish in minutes on two cores
FAST_BUILD: dict[str, Any] = {
    "sampling": {"spacing_m": 30.0, "views_segment": 4, "views_intersection": 8},
    "imagery": {"width": 480, "height": 360},
    "features": {"db_max_keypoints": 1024},
    "global_desc": {"clusters": 16, "pca_dim": 0, "codebook_samples": 12000, "codebook_images": 16},
}
TINY_BUILD: dict[str, Any] = {
    "sampling": {"spacing_m": 30.0, "views_segment": 4, "views_intersection": 4},
    "imagery": {"width": 320, "height": 240},
    "features": {"db_max_keypoints": 512},
    "global_desc": {"clusters": 8, "pca_dim": 0, "codebook_samples": 4000, "codebook_images": 8},
}
GPS_GOOD = {"sigma": 2.5, "bias": 1.0, "multipath": False, "hz": 1.0}
GPS_MEDIUM = {"sigma": 4.0, "bias": 2.0, "multipath": True, "hz": 1.0}
GPS_POOR = {"sigma": 7.0, "bias": 3.0, "multipath": True, "hz": 1.0}
SIGMAS = [0.0, 5.0, 10.0, 20.0, 30.0]
HELSINKI_SMALL = [24.9400, 60.1650, 24.9460, 60.1685]  # a few central Helsinki blocks
HELSINKI_TINY = [24.9420, 60.1660, 24.9445, 60.1675]

SUITES: dict[str, dict[str, Any]] = {
    "smoke": {
        "cities": {"helsinki-tiny": {"layout": "helsinki", "seed": 0, "bbox": HELSINKI_TINY, "build": TINY_BUILD}},
        "sequences": {
            "helsinki-tiny": {
                "city": "helsinki-tiny",
                "count": 1,
                "seconds": 8.0,
                "seed": 1,
                "width": 320,
                "height": 180,
                "gps": GPS_MEDIUM,
            },
        },
        "backends": ["xfeat"],
        "sigmas": [0.0, 30.0],
        "regenerated_sigmas": [30.0],
        "workers": 1,
        "worlds": ["typical"],
        # the tiny database (TINY_BUILD: 512 keypoints, VLAD-8) for the paper profile too, 256 query keypoints
        # (LightGlue costs about N x M), the first 4 s of the native sequence, as the paper suite runs it: a test of
        # the paths, not of the paper's numbers; not Odometry, whose alignment to the truth uses the whole sequence
        "profiles": {
            "paper": {
                "build": {"features": {"query_max_keypoints": 256}},
                "sigmas": [],
                "regenerated_sigmas": [],
                "methods": ["SpotterGPS", "Spotter", "Spotter (kidnapped)", "GPS only", "AnyLocGPS", "AnyLoc"],
                "seconds": 4.0,
            }
        },
    },
    "quick": {
        "cities": {"helsinki-small": {"layout": "helsinki", "seed": 0, "bbox": HELSINKI_SMALL, "build": FAST_BUILD}},
        "sequences": {
            "helsinki-small": {
                "city": "helsinki-small",
                "count": 2,
                "seconds": 20.0,
                "seed": 1,
                "width": 640,
                "height": 360,
                "gps": GPS_MEDIUM,
            },
        },
        "backends": ["xfeat", "sift"],
        "sigmas": SIGMAS,
        "workers": 2,
        "worlds": ["typical"],
        # the paper profile on the same lighter database settings (FAST_BUILD) as the default's, native sequences only
        "profiles": {"paper": {"sigmas": [], "regenerated_sigmas": []}},
    },
    "paper": {
        "cities": {
            "helsinki": {"layout": "helsinki", "seed": 0, "bbox": None, "build": {}},
            "eixample": {"layout": "eixample", "seed": 0, "bbox": None, "build": {}},
            "oldtown": {"layout": "oldtown", "seed": 0, "bbox": None, "build": {}},
        },
        "sequences": {
            "helsinki": {
                "city": "helsinki",
                "count": 2,
                "seconds": 120.0,
                "seed": 11,
                "width": 640,
                "height": 360,
                "gps": GPS_GOOD,
            },
            "eixample": {
                "city": "eixample",
                "count": 2,
                "seconds": 120.0,
                "seed": 12,
                "width": 640,
                "height": 360,
                "gps": GPS_MEDIUM,
            },
            "oldtown": {
                "city": "oldtown",
                "count": 2,
                "seconds": 120.0,
                "seed": 13,
                "width": 640,
                "height": 360,
                "gps": GPS_POOR,
            },
        },
        # not aliked: its extraction alone took 509 ms per 640x360 frame on two cores (docs/bench/profiles.json), about
        # 30 min for the 3600 native frames before LightGlue matching, more than the rest of the suite together
        "backends": ["xfeat", "sift"],
        "sigmas": SIGMAS,
        "workers": 2,
        "worlds": ["typical", "none", "poor"],
        # LighterGlue against up to 10 000 database keypoints costs about 1.3 s per frame on two cores (README
        # "Profiles: default vs paper"): the whole native sequences would be about 11 000 such frames (4 h), its σ
        # tables 18 000 more per GPS method. So the paper profile runs the paper's own methods (no kidnapped start,
        # whose cold start matches ten candidates a frame) and the retrieval baselines on the first 30 s of every
        # sequence, on its xfeat database only; results.json sets the default's scores on the same frames beside it
        "profiles": {
            "paper": {
                "sigmas": [],
                "regenerated_sigmas": [],
                "backends": ["xfeat"],
                "methods": ["SpotterGPS", "Spotter", "AnyLocGPS", "AnyLoc"],
                "seconds": 30.0,
            }
        },
    },
}


WORLDS = ("none", "typical", "poor")


def get_suite(name: str, world: str | None = None, backend: str | None = None) -> dict[str, Any]:
    """A deep copy of the named suite (callers may edit it), in the given worlds only when `world` names them (one,
    or several separated by commas, the first being the main one), with only the feature backends `backend` names
    (comma-separated, of the suite's own; the first is Spotter's); unknown names are InputErrors listing the
    choices."""
    if name not in SUITES:
        raise InputError(f"unknown suite '{name}' (choose from {', '.join(SUITES)})")
    worlds = [w.strip() for w in world.split(",")] if world is not None else None
    for w in worlds or []:
        if w not in WORLDS:
            raise InputError(f"unknown world '{w}' (choose from {', '.join(WORLDS)})")
    if worlds is not None and len(set(worlds)) != len(worlds):
        raise InputError(f"a world is named twice in '{world}'")
    suite = copy.deepcopy(SUITES[name])
    if worlds is not None:
        suite["worlds"] = worlds
    if backend is not None:
        _keep_backends(suite, name, [b.strip() for b in backend.split(",")])
    for seq_name, seq in suite["sequences"].items():
        if seq["city"] not in suite["cities"]:
            raise InputError(f"suite '{name}': sequence set '{seq_name}' names unknown city '{seq['city']}'")
    return suite


def _keep_backends(suite: dict[str, Any], name: str, chosen: list[str]) -> None:
    """Narrow the suite and its profile entries to the `chosen` backends, in the order given."""
    for b in chosen:
        if b not in suite["backends"]:
            raise InputError(f"suite '{name}' has no backend '{b}' (choose from {', '.join(suite['backends'])})")
    if len(set(chosen)) != len(chosen):
        raise InputError(f"a backend is named twice in '{','.join(chosen)}'")
    suite["backends"] = chosen
    for profile, entry in (suite.get("profiles") or {}).items():
        if entry.get("backends"):
            entry["backends"] = [b for b in chosen if b in entry["backends"]]
            if not entry["backends"]:
                raise InputError(f"suite '{name}': profile '{profile}' runs none of the backends {', '.join(chosen)}")


def side_world(suite: dict[str, Any]) -> dict[str, Any]:
    """The suite as run in a side world: the first backend's database, no GPS-σ variants."""
    return {**copy.deepcopy(suite), "backends": suite["backends"][:1], "sigmas": [], "regenerated_sigmas": []}
