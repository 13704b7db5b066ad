"""Tile polygons in WGS84 for the catalog: the UTM grid square, densified, projected to lon/lat."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import shapely

from spotter.geo import Projector, TileKey


def tile_polygon(tile_id: str) -> shapely.Polygon:
    """The tile's square in lon/lat; edges densified every 10 m so the projected outline stays exact."""
    key = TileKey.parse(tile_id)
    e0, n0, e1, n1 = key.bounds
    square = shapely.segmentize(shapely.box(e0, n0, e1, n1), 10.0)
    xy = np.asarray(square.exterior.coords)
    lat, lon = Projector(key.epsg).to_latlon(xy[:, 0], xy[:, 1])
    return shapely.Polygon(np.column_stack([lon, lat]))


@lru_cache(maxsize=1 << 16)
def tile_polygon_wkb(tile_id: str) -> bytes:
    """WKB of `tile_polygon`, the form stored in GeoParquet (cached: a tile id always has the same polygon,
    and every read of the manifest derives each record's geometry from its id)."""
    return shapely.to_wkb(tile_polygon(tile_id))
