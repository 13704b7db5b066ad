"""Static STAC export of the catalog with pystac: one Catalog linking one Item per tile (asset = the tile object).

Each Item carries the tile's lon/lat polygon and bbox, `proj:epsg` with the tile's UTM bounds (projection
extension v1.1.0, the version that defines `proj:epsg`) and, on the tile asset, `file:checksum` (sha256 as a
multihash) and `file:size` (file extension v2.1.0). `validate_stac` checks every object against the JSON
schemas that pystac and its extension packages install, so validation needs no network.
"""

from __future__ import annotations

import socket
from contextlib import contextmanager
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import shapely

from spotter.catalog.records import TileRecord
from spotter.geo import TileKey
from spotter.tiles.layout import CatalogLayout, tile_object_relpath

if TYPE_CHECKING:
    from collections.abc import Iterator

PROJECTION_V1_1 = "https://stac-extensions.github.io/projection/v1.1.0/schema.json"
FILE_V2_1 = "https://stac-extensions.github.io/file/v2.1.0/schema.json"
SHA256_MULTIHASH = "1220"  # multihash prefix: sha2-256, 32 bytes
ITEM_PROPERTIES = ("region", "version", "n_viewpoints", "n_keypoints", "config_hash", "codebook_id", "imagery")


def _asset_href(cat: CatalogLayout, key: str) -> str:
    return f"{cat.location}/{key}" if cat.is_remote else str((cat.root / key).resolve())


def write_stac(records: list[TileRecord], cat: CatalogLayout, version: int, out_dir: Path) -> Path:
    """Write `out_dir/catalog.json` and one Item per record of catalog `cat` at `version`; returns the root
    JSON's path. Local tile assets get hrefs relative to their Item; an object-store catalog's keep their URL."""
    import pystac

    stac = pystac.Catalog(
        id=f"spotter-{Path(cat.location).name or 'catalog'}",
        description=f"Spotter facade-landmark tiles, catalog version {version}",
    )
    for rec in records:
        geom = shapely.from_wkb(rec.geometry)
        item = pystac.Item(
            id=rec.tile_id,
            geometry=shapely.geometry.mapping(geom),
            bbox=[float(v) for v in geom.bounds],
            datetime=datetime.fromisoformat(rec.built_at),
            properties={
                "start_datetime": _as_datetime(rec.capture_date_min, rec.built_at),
                "end_datetime": _as_datetime(rec.capture_date_max, rec.built_at),
                **{f"spotter:{k}": getattr(rec, k) for k in ITEM_PROPERTIES},
                "proj:epsg": rec.epsg,
                "proj:bbox": [float(v) for v in TileKey.parse(rec.tile_id).bounds],
            },
            stac_extensions=[PROJECTION_V1_1, FILE_V2_1],
        )
        item.add_asset(
            "tile",
            pystac.Asset(
                href=_asset_href(cat, tile_object_relpath(rec.tile_id, rec.sha256)),
                media_type="application/zip",
                roles=["data"],
                title="Zarr v3 tile",
                extra_fields={"file:checksum": SHA256_MULTIHASH + rec.sha256, "file:size": rec.bytes},
            ),
        )
        stac.add_item(item)
    out_dir.mkdir(parents=True, exist_ok=True)
    stac.normalize_hrefs(str(out_dir.resolve()))
    if not cat.is_remote:
        stac.make_all_asset_hrefs_relative()
    stac.save(catalog_type=pystac.CatalogType.SELF_CONTAINED)
    return out_dir / "catalog.json"


def _as_datetime(date: str, fallback: str) -> str:
    """A capture date (YYYY-MM-DD) as an RFC 3339 datetime; an empty one falls back to `fallback`."""
    return f"{date}T00:00:00Z" if date and len(date) == 10 else datetime.fromisoformat(fallback).isoformat()


@contextmanager
def _no_network() -> Iterator[None]:
    """Refuse every outbound connection for the block: a schema the packages do not install fails loudly."""
    real = socket.socket.connect

    def refuse(self: socket.socket, address: Any) -> None:
        raise OSError(f"STAC validation tried to reach {address}: it must use installed schemas only")

    socket.socket.connect = refuse  # type: ignore[method-assign]
    try:
        yield
    finally:
        socket.socket.connect = real  # type: ignore[method-assign]


def validate_stac(root: Path) -> int:
    """Validate the STAC catalog at `root` and every Item under it with pystac, offline; returns the number of
    objects checked. An invalid object raises pystac's STACValidationError."""
    import pystac

    with _no_network():
        catalog = pystac.Catalog.from_file(str(root))
        catalog.validate()
        return 1 + catalog.validate_all(recursive=True)
