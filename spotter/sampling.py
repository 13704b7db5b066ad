"""Viewpoint sampling on the street graph (paper III-A1): a sample every `spacing_m` along each edge,
one at every intersection, duplicates merged, and 4 (segments) or 8 (intersections) view headings.

Street canyons (not in the paper): an edge whose centreline lies a median under `canyon_facade_m` from the nearest
mapped building footprint is sampled every `canyon_spacing_m` instead, because in narrow streets a query 15 m from
the nearest viewpoint rarely reaches the 20 homography inliers a PnP needs (README, issue 15).

Sample ids hash the EPSG code and the rounded position only, so a re-run or a refresh of the same map
yields the same ids and a changed road yields new ones; that is what lets a refresh diff old and new.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import networkx as nx
import numpy as np
import shapely
from shapely.geometry import LineString

from spotter.config import SamplingConfig, SpotterConfig
from spotter.errors import InputError
from spotter.fileio import sha256_bytes
from spotter.geo import tile_id
from spotter.imagery.base import Viewpoint
from spotter.mapdata import MapData

TANGENT_HALF_M = 2.0  # half-length of the chord that measures the road direction at a sample
MIN_DEDUP_RADIUS_M = 1.5  # kept samples farther apart than sqrt(2) m never round to the same metre cell
CANYON_PROBE_M = 5.0  # step of the centreline points whose median facade distance classifies an edge


@dataclass(frozen=True)
class Sample:
    """One sample position on the street graph and the local road direction there."""

    sample_id: str
    easting: float
    northing: float
    road_heading_deg: float  # direction of the road (clockwise from north, in [0, 360))
    is_intersection: bool
    edge: tuple[str, str]  # the edge it lies on (sorted node ids); (node, node) for an intersection
    offset_m: float = 0.0  # distance along the edge from its first node; 0 for an intersection


def sample_id_for(epsg: int, easting: float, northing: float) -> str:
    """Stable sample id from the EPSG code and the position rounded to the metre."""
    key = f"{epsg}:{round(easting):d}:{round(northing):d}"
    return "s" + sha256_bytes(key.encode())[:15]


def sample_road_graph(map: MapData, cfg: SamplingConfig) -> list[Sample]:
    """Samples along all edges and at all intersections (degree >= 3), de-duplicated within `dedup_radius_m`."""
    if cfg.spacing_m <= 0:
        raise InputError(f"sampling.spacing_m must be positive, got {cfg.spacing_m}")
    if cfg.dedup_radius_m < MIN_DEDUP_RADIUS_M:
        raise InputError(
            f"sampling.dedup_radius_m must be >= {MIN_DEDUP_RADIUS_M} m (sample ids round positions to 1 m), "
            f"got {cfg.dedup_radius_m}"
        )
    if cfg.canyon_spacing_m < 0:
        raise InputError(f"sampling.canyon_spacing_m must be positive or 0 (off), got {cfg.canyon_spacing_m}")
    if cfg.canyon_spacing_m > 0 and cfg.canyon_facade_m <= 0:
        raise InputError(f"sampling.canyon_facade_m must be positive, got {cfg.canyon_facade_m}")
    g = map.roads
    canyons = canyon_edges(map, cfg.canyon_facade_m) if cfg.canyon_spacing_m > 0 else set()
    edges = _edge_samples(g, map.epsg, cfg.spacing_m, canyons, cfg.canyon_spacing_m)
    radii = [
        min(cfg.dedup_radius_m, cfg.canyon_spacing_m / 2.0) if s.edge in canyons else cfg.dedup_radius_m for s in edges
    ]
    nodes = _intersection_samples(g, map.epsg)
    return _deduplicate(nodes + edges, np.array([cfg.dedup_radius_m] * len(nodes) + radii))


def _ordered_edges(g: nx.Graph) -> list[tuple]:
    """The graph's edges as (first, second) node pairs in string order, sorted: the same for either direction."""
    return sorted(((a, b) if str(a) <= str(b) else (b, a) for a, b in g.edges), key=lambda e: (str(e[0]), str(e[1])))


def _probe_offsets(length: float, step: float) -> np.ndarray:
    """Offsets every `step` metres centred on an edge of `length`, so that both directions give the same points."""
    count = int(math.floor(length / step))
    return (length - count * step) / 2.0 + step * np.arange(count + 1)


def canyon_edges(map: MapData, facade_m: float) -> set[tuple[str, str]]:
    """Edges (sorted node ids) whose centreline points lie a median under `facade_m` from the nearest footprint."""
    if not map.buildings:
        return set()
    tree = shapely.STRtree([b.footprint for b in map.buildings])
    out = set()
    for nu, nv in _ordered_edges(map.roads):
        line = edge_line(map.roads, nu, nv)
        if line.length <= 0:
            continue
        probes = shapely.line_interpolate_point(line, _probe_offsets(line.length, CANYON_PROBE_M))
        (index, _), dist = tree.query_nearest(probes, return_distance=True, all_matches=False)
        nearest = np.full(len(probes), np.inf)
        nearest[index] = dist
        if float(np.median(nearest)) < facade_m:
            out.add((str(nu), str(nv)))
    return out


def viewpoints_for(
    samples: list[Sample], cfg: SpotterConfig, epsg: int, tile_size_m: float | None = None
) -> list[Viewpoint]:
    """Views per sample: `views_segment` (4) or `views_intersection` (8) evenly spaced from the road heading."""
    size = cfg.tiles.size_m if tile_size_m is None else tile_size_m
    im = cfg.imagery
    out = []
    for s in samples:
        n = cfg.sampling.views_intersection if s.is_intersection else cfg.sampling.views_segment
        tid = tile_id(epsg, s.easting, s.northing, size)
        for k in range(n):
            heading = (s.road_heading_deg + k * 360.0 / n) % 360.0
            out.append(
                Viewpoint(
                    sample_id=s.sample_id,
                    easting=s.easting,
                    northing=s.northing,
                    heading_deg=heading,
                    pitch_deg=im.pitch_deg,
                    fov_deg=im.fov_deg,
                    width=im.width,
                    height=im.height,
                    is_intersection=s.is_intersection,
                    tile_id=tid,
                )
            )
    return out


def heading_deg(dx: float, dy: float) -> float:
    """Compass heading of the direction (dx east, dy north), clockwise from north in [0, 360)."""
    return math.degrees(math.atan2(dx, dy)) % 360.0


def edge_line(g: nx.Graph, u, v) -> LineString:
    """The edge geometry oriented from node u to node v (a straight line where no geometry is stored)."""
    pu = (g.nodes[u]["x"], g.nodes[u]["y"])
    pv = (g.nodes[v]["x"], g.nodes[v]["y"])
    line = g.edges[u, v].get("geometry")
    if line is None:
        return LineString([pu, pv])
    first = np.asarray(line.coords[0])
    if math.dist(first, pu) > math.dist(first, pv):
        line = line.reverse()
    return line


def _road_heading(line: LineString, at_m: float) -> float:
    a = line.interpolate(max(at_m - TANGENT_HALF_M, 0.0))
    b = line.interpolate(min(at_m + TANGENT_HALF_M, line.length))
    return heading_deg(b.x - a.x, b.y - a.y)


def _intersection_samples(g: nx.Graph, epsg: int) -> list[Sample]:
    """One sample per node of degree >= 3, its heading along the longest incident street."""
    out = []
    for node in sorted((k for k in g.nodes if g.degree(k) >= 3), key=lambda k: (-g.degree(k), str(k))):
        lines = [edge_line(g, node, nb) for nb in sorted(g.neighbors(node), key=str) if nb != node]
        main = max(lines, key=lambda ln: ln.length) if lines else None
        heading = _road_heading(main, 0.0) if main is not None and main.length > 0 else 0.0
        e, n = float(g.nodes[node]["x"]), float(g.nodes[node]["y"])
        out.append(Sample(sample_id_for(epsg, e, n), e, n, heading, True, (str(node), str(node))))
    return out


def _edge_samples(
    g: nx.Graph, epsg: int, spacing: float, canyons: set[tuple[str, str]], canyon_spacing: float
) -> list[Sample]:
    """Samples every `spacing` metres (`canyon_spacing` on `canyons` edges), centred on the edge so that both
    directions give the same points."""
    out = []
    for nu, nv in _ordered_edges(g):
        u, v = str(nu), str(nv)
        line = edge_line(g, nu, nv)
        length = line.length
        if length <= 0:
            continue
        for at in _probe_offsets(length, canyon_spacing if (u, v) in canyons else spacing).tolist():
            p = line.interpolate(at)
            out.append(Sample(sample_id_for(epsg, p.x, p.y), p.x, p.y, _road_heading(line, at), False, (u, v), at))
    return out


def _deduplicate(candidates: list[Sample], radius: np.ndarray) -> list[Sample]:
    """Greedy suppression in priority order: intersections (busiest first), then edge samples in edge order; two
    samples merge when closer than the smaller of their radii."""
    if not candidates:
        return candidates
    pts = shapely.points([(s.easting, s.northing) for s in candidates])
    left, right = shapely.STRtree(pts).query(pts, predicate="dwithin", distance=float(radius.max()))
    close = shapely.distance(pts[left], pts[right]) <= np.minimum(radius[left], radius[right])
    neighbours: dict[int, list[int]] = {}
    for a, b in zip(left[close].tolist(), right[close].tolist(), strict=True):
        if a != b:
            neighbours.setdefault(a, []).append(b)
    removed = np.zeros(len(candidates), bool)
    kept = []
    for i, s in enumerate(candidates):
        if removed[i]:
            continue
        kept.append(s)
        removed[neighbours.get(i, [])] = True
    return kept
