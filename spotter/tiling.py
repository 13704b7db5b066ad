"""Sharding a region into square UTM tiles: viewpoints per tile and each tile's street graph plus a halo.

Each viewpoint belongs to exactly one tile (the grid cell holding its position, `spotter.geo.tile_id`).
A tile's graph holds the streets within its bounds grown by the halo, so the GPS-free road-graph
filter can follow a street a little past the tile edge without loading the neighbour.
"""

from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry import LineString, box

from spotter.config import SpotterConfig
from spotter.errors import InputError
from spotter.geo import TileKey
from spotter.imagery.base import Viewpoint
from spotter.mapdata import MapData
from spotter.sampling import sample_road_graph, viewpoints_for
from spotter.tiles.schema import TileGraph


def group_by_tile(viewpoints: list[Viewpoint]) -> dict[str, list[Viewpoint]]:
    """Viewpoints keyed by their tile id (sorted ids; input order kept inside a tile)."""
    groups: dict[str, list[Viewpoint]] = {}
    for vp in viewpoints:
        if not vp.tile_id:
            raise InputError(f"viewpoint {vp.id} has no tile id")
        groups.setdefault(vp.tile_id, []).append(vp)
    return dict(sorted(groups.items()))


def plan_region(map: MapData, cfg: SpotterConfig) -> dict[str, list[Viewpoint]]:
    """Sample the street graph and group the viewpoints into tiles of `cfg.tiles.size_m`."""
    samples = sample_road_graph(map, cfg.sampling)
    return group_by_tile(viewpoints_for(samples, cfg, map.epsg, cfg.tiles.size_m))


def tiles_for_region(map: MapData, cfg: SpotterConfig) -> list[TileKey]:
    """The tiles of the region that hold at least one viewpoint, in id order."""
    return [TileKey.parse(tid) for tid in plan_region(map, cfg)]


def tile_graph(map: MapData, tile_key: TileKey, halo_m: float) -> TileGraph:
    """Street nodes and edges inside the tile grown by `halo_m`; an edge crossing that border keeps both ends."""
    if halo_m < 0:
        raise InputError(f"tiles.halo_m must be >= 0, got {halo_m}")
    g = map.roads
    e0, n0, e1, n1 = tile_key.bounds
    area = box(e0 - halo_m, n0 - halo_m, e1 + halo_m, n1 + halo_m)
    edge_list = list(g.edges)
    lines = [g.edges[u, v].get("geometry") or _straight(g, u, v) for u, v in edge_list]
    hits = sorted(shapely.STRtree(lines).query(area, predicate="intersects").tolist()) if lines else []
    ids = list(g.nodes)
    xy = np.array([(g.nodes[k]["x"], g.nodes[k]["y"]) for k in ids], dtype=np.float64).reshape(-1, 2)
    x0, y0, x1, y1 = area.bounds
    mask = (xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1)
    inside = {ids[i] for i in np.flatnonzero(mask)}
    chosen = {edge_list[i]: float(g.edges[edge_list[i]].get("length", lines[i].length)) for i in hits}
    nodes = sorted(inside | {k for e in chosen for k in e}, key=str)
    index = {k: i for i, k in enumerate(nodes)}
    rows = sorted((min(index[u], index[v]), max(index[u], index[v]), length) for (u, v), length in chosen.items())
    pairs = [(a, b) for a, b, _ in rows]
    lengths = [length for *_, length in rows]
    return TileGraph(
        node_id=np.array([str(k) for k in nodes], dtype=str),
        node_xy=np.array([(g.nodes[k]["x"], g.nodes[k]["y"]) for k in nodes], dtype=np.float64).reshape(-1, 2),
        edges=np.array(pairs, dtype=np.int32).reshape(-1, 2),
        edge_length=np.array(lengths, dtype=np.float32),
    )


def _straight(g, u, v) -> LineString:
    return LineString([(g.nodes[u]["x"], g.nodes[u]["y"]), (g.nodes[v]["x"], g.nodes[v]["y"])])
