"""Issue 13's landmark-error target for the default lifter in the `typical` world (map and pose error).

One whole tile per layout (Eixample's busiest, the old town's and Helsinki's 132-viewpoint tiles, as
`benchmarks/bench_lifting.py` measures them) is built from the map as mapped and the crops' reported poses (what a
user has), the map registered onto those poses (`lift.register_map` with its local field, the default), and every
stored landmark is scored against the true walls. The target is at most 0.5 m median and 1.5 m p90, pooled over the
layouts.
"""

from __future__ import annotations

import numpy as np
import pytest

from spotter.config import SpotterConfig
from spotter.eval.landmarks import summarise, tile_landmark_errors
from spotter.geo import TileKey
from spotter.imagery.sim import SimProvider
from spotter.pipeline import build_tile, train_codebook
from spotter.sim.city import SimCity
from spotter.tiling import plan_region, tile_graph

TILES = (("eixample", 0), ("oldtown", 2), ("helsinki", 3))  # layout, rank by viewpoint count (bench_lifting.py's)


@pytest.mark.slow
@pytest.mark.xfail(
    strict=True,
    reason=(
        "issue 13: raycast lands on the mapped walls, so its error is each building's map offset; registering the "
        "map onto the tile's pano positions with a local field (lift.register_local_sigma_m) gives 0.62 / 1.49 m "
        "pooled here (re-measured at 69e8753; Eixample 0.65 / 1.69, old town 0.50 / 1.35, Helsinki 0.78 / 1.37 m: "
        "docs/bench/lifting-register-local.json): the p90 is met, the median is not. On 45 tiles (seeds 0-2, "
        "docs/bench/lifting-register-sweep.json) the registration leaves 0.67 / 1.61 m (seed 2 alone 0.83 / 1.81) "
        "and no local field of σ 0.5-2 m and length 40-90 m does better than 0.67 / 1.59; with exact street-view "
        "poses it still leaves 0.55 / 1.35 m (these tiles 0.83, 0.57, 0.44 m median: "
        "docs/bench/lifting-register-exact-poses.json): the mapped roads do not show each building's own offset, so "
        "re-posing the crops cannot meet the median; it needs per-building evidence from the facades"
    ),
)
def test_default_lifter_meets_the_typical_target():
    # the tiles as docs/bench/lifting-register.json measured them: every street sampled every 30 m (canyon sampling
    # came later and changes which tile ranks where, not the lifter; with it the old town's tiles are 2.5x larger)
    cfg = SpotterConfig().override({"sampling": {"canyon_spacing_m": 0.0}})
    errors, viewpoints = [], 0
    for layout, rank in TILES:
        city = SimCity.build(layout, seed=0, map_error="typical")
        provider = SimProvider(city)
        groups = plan_region(city.mapped, cfg)
        tile_id = sorted(groups, key=lambda t: (-len(groups[t]), t))[rank]
        vps = groups[tile_id]
        codebook = train_codebook([provider.fetch(v) for v in vps[:: max(1, len(vps) // 8)]], cfg)
        graph = tile_graph(city.mapped, TileKey.parse(tile_id), cfg.tiles.halo_m)
        result = build_tile(tile_id, vps, provider, city.mapped, cfg, codebook, graph, {"imagery": "sim"})
        assert result.tile.attrs["map_registration"]["applied"]
        errors.append(tile_landmark_errors(result.tile, city.map.walls()))
        viewpoints += len(vps)
    err = summarise(np.concatenate(errors))
    print(f"default lifter '{cfg.lift.depth}', typical, pooled over {len(TILES)} tiles: {err}")
    assert err.points > 500 * viewpoints  # the landmarks localization needs are there
    assert err.median <= 0.5 and err.p90 <= 1.5
