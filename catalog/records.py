"""One catalog record per published tile, and its Arrow schema (the GeoParquet columns)."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa

from spotter.tiles.schema import SCHEMA_VERSION, TileData

STATUS_PUBLISHED = "published"


@dataclass
class TileRecord:
    """What the catalog knows about one tile: where it is, how it was built, and its checksum."""

    tile_id: str
    geometry: bytes  # tile polygon in WGS84 (lon/lat), WKB
    region: str
    epsg: int
    schema_version: int
    config_hash: str
    codebook_id: str
    n_viewpoints: int
    n_keypoints: int
    n_failures: int
    bytes: int
    sha256: str
    capture_date_min: str
    capture_date_max: str
    osm_sha256: str
    osm_date: str
    built_at: str  # ISO 8601 UTC
    imagery: str  # provider name
    status: str = STATUS_PUBLISHED
    version: int = 0  # catalog version at which this tile was published
    weights_sha256: str = ""  # JSON {role: sha256} of the weights files / model folders the tile was built with

    def to_dict(self) -> dict[str, Any]:
        """The record as a plain dict (the Arrow row)."""
        return dataclasses.asdict(self)

    def summary(self) -> dict[str, Any]:
        """The record as JSON-friendly values (geometry left out)."""
        d = self.to_dict()
        d.pop("geometry")
        return d


ARROW_SCHEMA = pa.schema(
    [
        ("tile_id", pa.string()),
        ("geometry", pa.binary()),
        ("region", pa.string()),
        ("epsg", pa.int32()),
        ("schema_version", pa.int32()),
        ("config_hash", pa.string()),
        ("codebook_id", pa.string()),
        ("n_viewpoints", pa.int64()),
        ("n_keypoints", pa.int64()),
        ("n_failures", pa.int64()),
        ("bytes", pa.int64()),
        ("sha256", pa.string()),
        ("capture_date_min", pa.string()),
        ("capture_date_max", pa.string()),
        ("osm_sha256", pa.string()),
        ("osm_date", pa.string()),
        ("built_at", pa.string()),
        ("imagery", pa.string()),
        ("status", pa.string()),
        ("version", pa.int64()),
        ("weights_sha256", pa.string()),
    ]
)

assert [f.name for f in dataclasses.fields(TileRecord)] == ARROW_SCHEMA.names


def record_for_tile(
    tile: TileData,
    sha256: str,
    nbytes: int,
    region: str,
    imagery: str,
    n_failures: int = 0,
    osm_sha256: str = "",
    osm_date: str = "",
) -> TileRecord:
    """The catalog record of a written tile: geometry from its id, build facts from its attributes."""
    from spotter.catalog.geometry import tile_polygon_wkb

    dates = sorted(d for d in np.asarray(tile.viewpoints["capture_date"]).astype(str) if d)
    return TileRecord(
        tile_id=tile.tile_id,
        geometry=tile_polygon_wkb(tile.tile_id),
        region=region,
        epsg=int(tile.epsg),
        schema_version=int(tile.attrs.get("schema_version", SCHEMA_VERSION)),
        config_hash=str(tile.attrs.get("config_hash", "")),
        codebook_id=str(tile.attrs.get("codebook_id", "")),
        n_viewpoints=tile.n_viewpoints,
        n_keypoints=int(len(tile.kp_xy)),
        n_failures=int(n_failures),
        bytes=int(nbytes),
        sha256=sha256,
        capture_date_min=dates[0] if dates else "",
        capture_date_max=dates[-1] if dates else "",
        osm_sha256=osm_sha256,
        osm_date=osm_date,
        built_at=str(tile.attrs.get("built_at", "")),
        imagery=imagery,
        weights_sha256=json.dumps(tile.attrs.get("weights_sha256", {}), sort_keys=True, separators=(",", ":")),
    )
