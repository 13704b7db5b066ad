"""Procedural city layouts (Barcelona Eixample grid, irregular old town) as MapData in real UTM placement.

Each layout returns footprints and a street graph; the city module then assigns heights and facade
styles. Coordinates are built in a local frame around an anchor (lat, lon) and shifted into UTM.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import networkx as nx
import numpy as np
import shapely
from shapely.geometry import LineString, Polygon, box

from spotter.geo import Projector, utm_epsg_for
from spotter.mapdata import Building, MapData, MapSource


@dataclass(frozen=True)
class LayoutPlan:
    """Footprints and streets in a local metric frame, plus where the frame sits on Earth."""

    anchor_lat: float
    anchor_lon: float
    footprints: list[Polygon]
    streets: list[LineString]
    street_class: list[str]


def to_mapdata(plan: LayoutPlan, name: str, seed: int) -> MapData:
    """Shift a local plan to the anchor's UTM zone and build the MapData street graph (string node ids)."""
    epsg = utm_epsg_for(plan.anchor_lat, plan.anchor_lon)
    e0, n0 = Projector(epsg).to_utm(plan.anchor_lat, plan.anchor_lon)
    e0, n0 = float(e0), float(n0)
    buildings = [
        Building(f"{name}-{i:04d}", shapely.affinity.translate(fp, e0, n0), 0.0, 0, "procedural")
        for i, fp in enumerate(plan.footprints)
    ]
    g = nx.Graph()
    key_to_id: dict[tuple[int, int], str] = {}

    def node(x: float, y: float) -> str:
        """The graph node at a (deduplicated, 10 cm) position, created on first use."""
        key = (round(x * 10), round(y * 10))
        if key not in key_to_id:
            key_to_id[key] = f"n{len(key_to_id)}"
            g.add_node(key_to_id[key], x=x + e0, y=y + n0)
        return key_to_id[key]

    for line, cls in zip(plan.streets, plan.street_class, strict=True):
        xy = np.asarray(line.coords)
        u, v = node(*xy[0]), node(*xy[-1])
        if u == v or g.has_edge(u, v):
            continue
        geom = shapely.affinity.translate(line, e0, n0)
        g.add_edge(u, v, geometry=geom, highway=cls, length=float(geom.length))
    return MapData(epsg, buildings, g, MapSource(f"sim:{name}", f"procedural-seed-{seed}", ""))


def _rotate(geom, angle_deg: float):
    return shapely.affinity.rotate(geom, angle_deg, origin=(0.0, 0.0))


def subdivide_block(
    block: Polygon, depth: float, plot_range: tuple[float, float], rng: np.random.Generator, corner_margin: float
) -> list[Polygon]:
    """Split a block into perimeter plots of `depth` metres (courtyard left open), cut perpendicular to each side."""
    inner = block.buffer(-depth, join_style="mitre")
    ring = block.difference(inner) if not inner.is_empty else block
    coords = np.asarray(shapely.orient_polygons(block).exterior.coords)
    cuts = []
    for p0, p1 in zip(coords[:-1], coords[1:], strict=True):
        side = p1 - p0
        length = float(np.linalg.norm(side))
        if length < 2 * corner_margin + plot_range[0]:
            continue
        tangent = side / length
        inward = np.array([-tangent[1], tangent[0]])  # exterior is CCW, so the interior is on the left
        pos = corner_margin + rng.uniform(*plot_range) * 0.5
        while pos < length - corner_margin:
            a = p0 + tangent * pos - inward * 1.0
            cuts.append(LineString([a, a + inward * (depth * 1.6 + 2.0)]))
            pos += rng.uniform(*plot_range)
    noded = shapely.unary_union([ring.boundary, *cuts])  # polygonize needs lines split at crossings
    pieces = shapely.polygonize(shapely.get_parts(noded)).geoms if cuts else [ring]
    plots = []
    for piece in pieces:
        if piece.area > 25.0 and ring.contains(piece.representative_point()):
            plots.append(shapely.orient_polygons(piece.simplify(0.05)))
    return plots


def eixample(blocks: int = 3, seed: int = 0) -> LayoutPlan:
    """Cerdà's grid: 113 m blocks with 45° chamfers (20 m cut), 20 m streets, rotated like Barcelona's (~44°)."""
    rng = np.random.default_rng(seed)
    block_m, street_m, chamfer_m = 113.0, 20.0, 20.0 / math.sqrt(2.0)
    pitch = block_m + street_m
    rotation = 44.0
    half = block_m / 2.0
    octagon = Polygon(
        [
            (-half + chamfer_m, -half),
            (half - chamfer_m, -half),
            (half, -half + chamfer_m),
            (half, half - chamfer_m),
            (half - chamfer_m, half),
            (-half + chamfer_m, half),
            (-half, half - chamfer_m),
            (-half, -half + chamfer_m),
        ]
    )
    footprints = []
    centre = (blocks - 1) / 2.0
    streets, classes = [], []
    lines = [(k - centre - 0.5) * pitch for k in range(blocks + 1)]
    for k, c in enumerate(lines):
        cls = "primary" if k == len(lines) // 2 else "residential"
        for a, b in zip(lines[:-1], lines[1:], strict=True):
            streets.append(LineString([(c, a), (c, b)]))
            streets.append(LineString([(a, c), (b, c)]))
            classes += [cls, cls]
    network = shapely.unary_union(streets)
    # blocks x blocks inside the street grid, plus the street-facing plots of the ring of blocks around it,
    # so that the outer streets are lined on both sides like every other street
    for i in range(-1, blocks + 1):
        for j in range(-1, blocks + 1):
            cx, cy = (i - centre) * pitch, (j - centre) * pitch
            block = shapely.affinity.translate(octagon, cx, cy)
            ring = not (0 <= i < blocks and 0 <= j < blocks)
            for plot in subdivide_block(block, rng.uniform(20.0, 26.0), (12.0, 22.0), rng, corner_margin=12.0):
                if ring and plot.distance(network) > street_m / 2 + 1.0:
                    continue
                footprints.append(_rotate(plot, rotation))
    streets = [_rotate(s, rotation) for s in streets]
    return LayoutPlan(41.3915, 2.1610, footprints, streets, classes)


def oldtown(size_m: float = 320.0, seed: int = 0) -> LayoutPlan:
    """Irregular medieval fabric: Voronoi blocks from jittered seeds, narrow crooked streets (Barcelona's Gòtic)."""
    rng = np.random.default_rng(seed + 7919)
    spacing = 48.0
    n = int(size_m // spacing) + 1
    pts = []
    for i in range(n):
        for j in range(n):
            pts.append(
                (
                    (i + 0.5) * spacing - size_m / 2 + rng.normal(0, 13),
                    (j + 0.5) * spacing - size_m / 2 + rng.normal(0, 13),
                )
            )
    extent = box(-size_m / 2, -size_m / 2, size_m / 2, size_m / 2)
    cells = shapely.voronoi_polygons(shapely.multipoints(pts), extend_to=extent)
    segments: dict[tuple, LineString] = {}
    footprints = []
    for cell in cells.geoms:
        cell = cell.intersection(extent)
        if cell.is_empty or cell.area < 200:
            continue
        xy = np.asarray(cell.exterior.coords)
        for a, b in zip(xy[:-1], xy[1:], strict=True):
            if np.linalg.norm(b - a) < 1.0:
                continue
            key = tuple(sorted([(round(a[0], 1), round(a[1], 1)), (round(b[0], 1), round(b[1], 1))]))
            segments[key] = LineString([a, b])
        street_w = rng.uniform(6.0, 10.0)
        block = cell.buffer(-street_w / 2, join_style="mitre")
        if block.is_empty or block.geom_type != "Polygon" or block.area < 150:
            continue
        footprints += subdivide_block(block, rng.uniform(10.0, 15.0), (7.0, 13.0), rng, corner_margin=9.0)
    streets = list(segments.values())
    classes = ["residential" if rng.random() < 0.7 else "living_street" for _ in streets]
    return LayoutPlan(41.3833, 2.1770, footprints, streets, classes)
