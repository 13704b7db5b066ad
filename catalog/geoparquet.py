"""Read and write tile records as GeoParquet 1.1 (WKB geometry + 'geo' metadata) with pyarrow.

The 'geo' key in the Parquet schema metadata is what lets geopandas, QGIS and DuckDB open the file as a
layer; no CRS entry means OGC:CRS84 (lon/lat), which is what the tile polygons are in. A `bbox` struct column
(xmin, ymin, xmax, ymax) is declared as the geometry's bbox covering (GeoParquet 1.1), so a reader filters
rows by area from Parquet statistics without decoding any WKB.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import BinaryIO

import pyarrow as pa
import pyarrow.parquet as pq
import shapely

from spotter.catalog.records import ARROW_SCHEMA, TileRecord

GEOPARQUET_VERSION = "1.1.0"


BBOX_COLUMN = "bbox"
BBOX_FIELDS = ("xmin", "ymin", "xmax", "ymax")
BBOX_TYPE = pa.struct([(name, pa.float64()) for name in BBOX_FIELDS])


def _geo_metadata(records: list[TileRecord]) -> bytes:
    column: dict = {
        "encoding": "WKB",
        "geometry_types": ["Polygon"],
        "covering": {"bbox": {name: [BBOX_COLUMN, name] for name in BBOX_FIELDS}},
    }
    if records:
        geoms = shapely.from_wkb([r.geometry for r in records])
        column["bbox"] = [float(v) for v in shapely.total_bounds(geoms)]
    meta = {"version": GEOPARQUET_VERSION, "primary_column": "geometry", "columns": {"geometry": column}}
    return json.dumps(meta).encode()


def records_to_table(records: list[TileRecord]) -> pa.Table:
    """Records -> Arrow table carrying the GeoParquet metadata."""
    rows = sorted(records, key=lambda r: r.tile_id)
    table = pa.Table.from_pylist([r.to_dict() for r in rows], schema=ARROW_SCHEMA)
    bounds = shapely.bounds(shapely.from_wkb([r.geometry for r in rows])) if rows else []
    boxes = pa.array([dict(zip(BBOX_FIELDS, map(float, b), strict=True)) for b in bounds], type=BBOX_TYPE)
    table = table.append_column(pa.field(BBOX_COLUMN, BBOX_TYPE), boxes)
    return table.replace_schema_metadata({b"geo": _geo_metadata(rows)})


def write_records(records: list[TileRecord], where: Path | BinaryIO) -> None:
    """Write a GeoParquet file or stream (the caller makes a file atomic: temp path, then replace)."""
    pq.write_table(records_to_table(records), where)


def read_records(where: Path | BinaryIO) -> list[TileRecord]:
    """Read the records of a GeoParquet file or stream written by `write_records`."""
    present = set(pq.read_schema(where).names)
    if not isinstance(where, Path):
        where.seek(0)
    table = pq.read_table(where, columns=[n for n in ARROW_SCHEMA.names if n in present])
    return [TileRecord(**row) for row in table.to_pylist()]  # a column added later (weights_sha256) takes its default
