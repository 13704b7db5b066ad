"""The map of a folder build with no OSM file: no buildings, and a street graph from the photos' camera positions.

A folder of posed photos (`spotter build --imagery folder:PATH` with neither --region nor --osm) has no map:
nothing to mask with, ray-cast against or filter by, so such a build lifts by `multiview` triangulation and its
masks default to `none` (`no_map_config`). The localizer still wants a street graph per tile (the GPS-free search
follows it), so the photos' camera centres stand in for the streets: they are merged within `MERGE_M`, every
position is linked to its `LINK_NEIGHBOURS` nearest within `LINK_M` and a minimum spanning tree keeps the whole
set connected (a walk along a street becomes that street; a cluster of photos becomes a small mesh the
search crosses in every direction). The viewpoints are the photos themselves (`FolderProvider.viewpoints`), so
tiles come from the photos' extent.

The map's source checksum is that of the pose file(s), so a refresh rebuilds the tiles when the poses change.
"""

from __future__ import annotations

from typing import Any

import networkx as nx
import numpy as np
from scipy.spatial import cKDTree
from shapely.geometry import LineString

from spotter.config import SpotterConfig
from spotter.errors import InputError
from spotter.fileio import sha256_bytes
from spotter.mapdata import MapData, MapSource

MERGE_M = 1.0  # camera centres closer than this become one graph node
LINK_M = 30.0  # ... linked to their nearest neighbours within this (the sampling's 30 m spacing)
LINK_NEIGHBOURS = 4

# what a folder build with no map uses instead of the map-only backends (DESIGN.md: "with no map, masks default
# to none and lifting to multiview"); a setting the user gave explicitly is checked instead (`no_map_config`)
NO_MAP_DEFAULTS = {"mask": ("map", "none"), "depth": ("raycast", "multiview")}


def camera_graph(xy: np.ndarray, epsg: int) -> nx.Graph:
    """The stand-in street graph of camera positions [N,2] (UTM metres); node ids are stable (from positions)."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    xy = xy[np.lexsort((xy[:, 1], xy[:, 0]))]
    absorbed = np.zeros(len(xy), dtype=bool)
    keep = []
    tree = cKDTree(xy) if len(xy) else None
    for i in range(len(xy)):  # in sorted order, each kept position absorbs the later ones within MERGE_M
        if not absorbed[i]:
            keep.append(i)
            absorbed[tree.query_ball_point(xy[i], MERGE_M - 1e-9)] = True
    pts = xy[keep].reshape(-1, 2)
    ids = [_node_id(epsg, p) for p in pts]
    g = nx.Graph()
    for nid, p in zip(ids, pts, strict=True):
        g.add_node(nid, x=float(p[0]), y=float(p[1]))
    if len(pts) < 2:
        return g
    pairs = _spanning_pairs(pts)
    dist, near = cKDTree(pts).query(pts, k=min(len(pts), LINK_NEIGHBOURS + 1))
    for i in range(len(pts)):
        links = zip(dist[i, 1:], near[i, 1:], strict=True)
        pairs |= {(min(i, int(j)), max(i, int(j))) for d, j in links if d <= LINK_M}
    for i, j in sorted(pairs):
        line = LineString([pts[i], pts[j]])
        g.add_edge(ids[i], ids[j], geometry=line, length=float(line.length), highway="photos")
    return g


def _spanning_pairs(pts: np.ndarray) -> set[tuple[int, int]]:
    """Edges (i < j) of a spanning tree close to the Euclidean minimum one: the minimum spanning forest of the
    10-nearest-neighbour graph, its pieces joined by their closest pairs (linear in memory, unlike all pairs)."""
    tree = cKDTree(pts)
    dist, near = tree.query(pts, k=min(len(pts), 11))
    knn = nx.Graph()
    knn.add_nodes_from(range(len(pts)))
    for i in range(len(pts)):
        for d, j in zip(dist[i, 1:], near[i, 1:], strict=True):
            knn.add_edge(i, int(j), weight=float(d))
    forest = nx.minimum_spanning_tree(knn)
    parts = [sorted(c) for c in nx.connected_components(forest)]
    while len(parts) > 1:
        inside = parts[0]
        outside = np.setdiff1d(np.arange(len(pts)), inside)
        d, j = cKDTree(pts[outside]).query(pts[inside])
        k = int(np.argmin(d))
        forest.add_edge(inside[k], int(outside[j[k]]))
        parts = [sorted(c) for c in nx.connected_components(forest)]
    return {(min(a, b), max(a, b)) for a, b in forest.edges()}


def _node_id(epsg: int, p: np.ndarray) -> str:
    return "c" + sha256_bytes(f"{epsg}:{p[0]:.1f}:{p[1]:.1f}".encode())[:15]


def photo_map(path: str, name: str) -> MapData:
    """The MapData of a folder with no OSM file: its EPSG, no buildings, the camera graph, the poses' checksum."""
    from spotter.imagery.folder import FolderProvider

    provider = FolderProvider(path)
    xy = np.array([p.pose.C[:2] for p in provider.photos()])
    source = MapSource(f"folder:{name}", provider.poses_sha256())
    return MapData(provider.epsg, [], camera_graph(xy, provider.epsg), source)


def no_map_config(cfg: SpotterConfig, given: dict[str, Any]) -> SpotterConfig:
    """The configuration of a build with no map: `lift.mask` map -> none and `lift.depth` raycast -> multiview
    where the user left them at their defaults; where `given` (the settings the user wrote: YAML and flags) asks
    for a backend that needs a map, one InputError line says so."""
    lift = given.get("lift") if isinstance(given, dict) else None
    lift = lift if isinstance(lift, dict) else {}
    changes = {}
    for key, (needs_map, instead) in NO_MAP_DEFAULTS.items():
        value = getattr(cfg.lift, key)
        if value != needs_map:
            continue
        if key in lift:
            what = "masks" if key == "mask" else "lifting"
            raise InputError(
                f"lift.{key} '{value}' needs a map (OSM buildings), and a folder build with no --osm or --region has "
                f"none: give --osm FILE, or leave lift.{key} out ({what} '{instead}' then)"
            )
        changes[key] = instead
    return cfg.override({"lift": changes}) if changes else cfg


def given_settings(config_path: str | None, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """The sections the user wrote: the YAML file's (already checked by SpotterConfig.load) merged with flags."""
    import yaml

    data: dict[str, Any] = {}
    if config_path:
        from pathlib import Path

        loaded = yaml.safe_load(Path(config_path).read_text()) or {}
        data = {k: dict(v) if isinstance(v, dict) else v for k, v in loaded.items()}
    for section, values in (overrides or {}).items():
        if isinstance(values, dict) and isinstance(data.get(section), dict):
            data[section] = {**data[section], **values}
        else:
            data[section] = values
    return data
