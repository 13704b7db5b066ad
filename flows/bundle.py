"""`ship_bundle`: the tiles of a bbox or a radius (optionally only those changed since a version) into one bundle,
signed by the catalog's TUF repository (`spotter keys init` first)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from prefect import flow

from spotter.catalog.bundle import select_around, select_bbox, write_bundle
from spotter.catalog.folder import Catalog
from spotter.errors import InputError
from spotter.geo import parse_bbox, parse_latlon


def pack_bundle(
    catalog_dir: str,
    out: str,
    bbox: str | None = None,
    around: str | None = None,
    radius_m: float | None = None,
    since: int | None = None,
) -> dict[str, Any]:
    """Select and write; returns {out, snapshot_version, catalog_version, since_version, tiles, codebooks, bytes}."""
    if (bbox is None) == (around is None):
        raise InputError("give exactly one of --bbox or --around (with --radius)")
    if around is not None and radius_m is None:
        raise InputError("--around needs --radius")
    cat = Catalog.open(catalog_dir)
    if bbox is not None:
        records = select_bbox(cat.records(), parse_bbox(bbox))
    else:
        lat, lon = parse_latlon(around)
        records = select_around(cat.records(), lat, lon, radius_m)
    written = write_bundle(cat, records, Path(out), since=since)
    return {"out": str(out), **written, "bytes": Path(out).stat().st_size}


ship_bundle = flow(pack_bundle, name="ship-bundle", log_prints=False, persist_result=False)
