"""GPS-free candidate region along the street graph (paper III-B4): the tiles' graphs merged, halo de-duplicated.

On a straight segment the region is the current street extended forward and backward (continuing through
nodes where the street goes on straight); near an intersection a Dijkstra traversal reaches every edge
within the radius. Viewpoints are candidates when they lie on a reached edge and inside the radius.
"""

from __future__ import annotations

import math

import networkx as nx
import numpy as np
import shapely

from spotter.tiles.schema import TileData

# how straight a street must continue through a node to count as "the same street" (degrees)
STRAIGHT_DEG = 30.0


class StreetGraph:
    """Undirected street graph in UTM metres with per-edge geometry for nearest-edge queries."""

    def __init__(self, graph: nx.Graph) -> None:
        self.graph = graph
        self.edges = [tuple(sorted((u, v))) for u, v in graph.edges()]
        self.edge_pos = {e: k for k, e in enumerate(self.edges)}
        lines = [shapely.linestrings([self.xy(u), self.xy(v)]) for u, v in self.edges]
        self.tree = shapely.STRtree(lines) if lines else None

    @classmethod
    def from_tiles(cls, tiles: list[TileData]) -> StreetGraph:
        """Merge the tiles' graphs by node id (halo nodes and edges appear in several tiles)."""
        g = nx.Graph()
        for tile in tiles:
            tg = tile.graph
            ids = [str(n) for n in tg.node_id]
            for nid, (x, y) in zip(ids, tg.node_xy, strict=True):
                g.add_node(nid, x=float(x), y=float(y))
            for (a, b), length in zip(tg.edges, tg.edge_length, strict=True):
                if ids[a] != ids[b]:
                    g.add_edge(ids[a], ids[b], length=float(length))
        return cls(g)

    def __len__(self) -> int:
        return len(self.edges)

    def xy(self, node) -> np.ndarray:
        d = self.graph.nodes[node]
        return np.array([d["x"], d["y"]])

    def nearest_edges(self, xy: np.ndarray) -> np.ndarray:
        """Index of the nearest edge for each point [N,2] (-1 when the graph is empty)."""
        if self.tree is None:
            return np.full(len(xy), -1)
        return np.asarray(self.tree.query_nearest(shapely.points(xy), all_matches=False)[1])

    def reachable_edges(self, xy: np.ndarray, radius_m: float) -> set[int]:
        """Edges reachable from the point: the street continued straight, or Dijkstra at an intersection."""
        if self.tree is None:
            return set()
        e0 = int(self.nearest_edges(np.asarray(xy, float)[None])[0])
        u, v = self.edges[e0]
        pu, pv = self.xy(u), self.xy(v)
        du, dv = float(np.linalg.norm(pu - xy)), float(np.linalg.norm(pv - xy))
        at_junction = any(self.graph.degree(n) >= 3 and d <= radius_m for n, d in ((u, du), (v, dv)))
        if at_junction:
            return self._dijkstra(e0, du, dv, radius_m)
        return self._straight(e0, du, dv, radius_m)

    def _dijkstra(self, e0: int, du: float, dv: float, radius_m: float) -> set[int]:
        u, v = self.edges[e0]
        dist: dict = {}
        for src, d0 in ((u, du), (v, dv)):
            if d0 > radius_m:
                continue
            for n, d in nx.single_source_dijkstra_path_length(
                self.graph, src, cutoff=radius_m - d0, weight="length"
            ).items():
                dist[n] = min(dist.get(n, math.inf), d + d0)
        reached = {e0}
        for n in dist:
            for m in self.graph.neighbors(n):
                reached.add(self.edge_pos[tuple(sorted((n, m)))])
        return reached

    def _straight(self, e0: int, du: float, dv: float, radius_m: float) -> set[int]:
        u, v = self.edges[e0]
        reached = {e0}
        for start, prev, d0 in ((u, v, du), (v, u, dv)):
            node, came_from, travelled = start, prev, d0
            while travelled <= radius_m:
                nxt = self._straight_on(came_from, node)
                if nxt is None:
                    break
                reached.add(self.edge_pos[tuple(sorted((node, nxt)))])
                travelled += float(np.linalg.norm(self.xy(nxt) - self.xy(node)))
                came_from, node = node, nxt
        return reached

    def _straight_on(self, came_from, node):
        """The neighbour that continues the direction came_from -> node within STRAIGHT_DEG, if any."""
        d_in = self.xy(node) - self.xy(came_from)
        best, best_dev = None, STRAIGHT_DEG
        for m in self.graph.neighbors(node):
            if m == came_from:
                continue
            d_out = self.xy(m) - self.xy(node)
            cos = float(d_in @ d_out) / max(float(np.linalg.norm(d_in) * np.linalg.norm(d_out)), 1e-9)
            dev = math.degrees(math.acos(max(-1.0, min(1.0, cos))))
            if dev <= best_dev:
                best, best_dev = m, dev
        return best
