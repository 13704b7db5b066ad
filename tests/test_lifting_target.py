"""Issue 13's landmark-error target for the default lifter in the `typical` world (map and pose error).

A tile of simulated Eixample is built from the map as mapped and the crops' reported poses (what a user has), and
every stored landmark is scored against the true walls. The target is at most 0.5 m median and 1.5 m p90.
"""

from __future__ import annotations

import pytest

from spotter.config import SpotterConfig
from spotter.eval.landmarks import summarise, tile_landmark_errors
from spotter.geo import TileKey
from spotter.imagery.sim import SimProvider
from spotter.pipeline import build_tile, train_codebook
from spotter.sim.city import SimCity
from spotter.tiling import plan_region, tile_graph

VIEWPOINTS = 48  # bench_lifting.py's (the first 24 alone: 0.41 m / 1.45 m, docs/bench/lifting-floor.json)


@pytest.mark.slow
@pytest.mark.xfail(
    strict=True,
    reason=(
        "issue 13: the default lifter (raycast) lands on the mapped walls, so its error is the map's per-building "
        "offset: on these 48 viewpoints 0.60 m median / 1.62 m p90 (docs/bench/lifting.json); "
        "shifting the whole map by its best translation does not help (docs/lifting.md), and triangulation "
        "needs overlapping crops that 30 m street-view sampling does not give"
    ),
)
def test_default_lifter_meets_the_typical_target():
    cfg = SpotterConfig()
    city = SimCity.build("eixample", seed=0, map_error="typical")
    provider = SimProvider(city)
    groups = plan_region(city.mapped, cfg)
    tile_id = max(groups, key=lambda t: len(groups[t]))
    vps = groups[tile_id][:VIEWPOINTS]
    codebook = train_codebook([provider.fetch(v) for v in vps[::6]], cfg)
    graph = tile_graph(city.mapped, TileKey.parse(tile_id), cfg.tiles.halo_m)
    result = build_tile(tile_id, vps, provider, city.mapped, cfg, codebook, graph, {"imagery": "sim"})
    err = summarise(tile_landmark_errors(result.tile, city.map.walls()))
    print(f"default lifter '{cfg.lift.depth}', typical: {err}")
    assert err.points > 500 * VIEWPOINTS  # the landmarks localization needs are there
    assert err.median <= 0.5 and err.p90 <= 1.5
