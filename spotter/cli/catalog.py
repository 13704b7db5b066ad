"""`spotter catalog list|show|stale|stac`: read the tile catalog (a folder or an s3://, gs://, file:// URL)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

app = typer.Typer(help="Inspect the tile catalog.", no_args_is_help=True)

LIST_COLUMNS = ("tile_id", "region", "version", "n_viewpoints", "n_keypoints", "n_failures", "bytes", "built_at")


def _print_table(rows: list[dict], columns: tuple[str, ...], title: str) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title)
    for col in columns:
        table.add_column(col)
    for row in rows:
        table.add_row(*(str(row[c]) for c in columns))
    Console().print(table)


@app.command("list")
def list_tiles(
    catalog: str = typer.Option(..., help="Catalog folder or URL (s3://bucket/prefix)."),
    json_out: bool = typer.Option(False, "--json", help="Print JSON."),
) -> None:
    """List the published tiles (with --json, each with its lon/lat bbox W,S,E,N)."""
    from spotter.catalog.folder import Catalog

    cat = Catalog.open(catalog)
    rows = [{**r.summary(), "bbox": _bbox(r.geometry)} for r in cat.records()]
    if json_out:
        print(json.dumps({"version": cat.version, "tiles": rows}, indent=1))
    else:
        _print_table(rows, LIST_COLUMNS, f"{cat.location} (version {cat.version}, {len(rows)} tiles)")


def _bbox(geometry: bytes) -> list[float]:
    """A tile polygon's lon/lat bounds [W, S, E, N]."""
    import shapely

    return [round(float(v), 7) for v in shapely.from_wkb(geometry).bounds]


@app.command("stale")
def stale(
    catalog: str = typer.Option(..., help="Catalog folder or URL."),
    max_age: float = typer.Option(None, help="Tiles older than this many days are stale."),
    config: Path = typer.Option(None, help="YAML configuration the tiles should match."),
    json_out: bool = typer.Option(False, "--json", help="Print JSON."),
) -> None:
    """List the tiles a refresh would rebuild, with the reason."""
    from spotter.catalog.stale import find_stale_tiles

    found = find_stale_tiles(catalog, max_age_days=max_age, config_path=str(config) if config else None)
    rows = [{"tile_id": s.tile_id, "region": s.region, "reasons": s.reasons} for s in found]
    if json_out:
        print(json.dumps({"stale": rows}, indent=1))
    else:
        table_rows = [{**r, "reasons": "; ".join(r["reasons"])} for r in rows]
        _print_table(table_rows, ("tile_id", "region", "reasons"), f"{len(rows)} stale tiles")


@app.command("show")
def show(
    tile: str = typer.Argument(..., help="Tile id."),
    catalog: str = typer.Option(..., help="Catalog folder or URL."),
    json_out: bool = typer.Option(False, "--json", help="Print JSON."),
) -> None:
    """Show one tile's catalog record, with its lon/lat bbox (W,S,E,N) and polygon."""
    import shapely

    from spotter.catalog.folder import Catalog

    rec = Catalog.open(catalog).record(tile)
    data = {
        **rec.summary(),
        "bbox": _bbox(rec.geometry),
        "geometry": shapely.to_wkt(shapely.from_wkb(rec.geometry), rounding_precision=7),
    }
    if json_out:
        print(json.dumps(data, indent=1))
    else:
        width = max(len(k) for k in data)
        for key, value in data.items():
            print(f"{key:<{width}}  {value}")


@app.command("stac")
def stac(
    catalog: str = typer.Option(..., help="Catalog folder or URL."),
    out: Path = typer.Option(..., help="Folder to write the static STAC catalog to."),
) -> None:
    """Export the catalog as static STAC (pystac; file:checksum, file:size, proj:epsg), validated offline."""
    from spotter.catalog.folder import Catalog
    from spotter.catalog.stac import validate_stac

    root = Catalog.open(catalog).stac(out)
    print(json.dumps({"stac": str(root), "validated": validate_stac(root)}, indent=1))
