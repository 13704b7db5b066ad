"""Which tiles need a rebuild, and why: age, other config or codebook, OSM changed, newer imagery."""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from spotter.catalog.folder import Catalog
from spotter.catalog.records import TileRecord
from spotter.config import SpotterConfig
from spotter.errors import InputError
from spotter.imagery.base import ImageryProvider, Viewpoint
from spotter.profiles import PROFILE_DEFAULT, check_imagery
from spotter.region import RegionSpec, load_map, make_region_provider, region_viewpoints, resolve_config


@dataclass(frozen=True)
class RegionExpectation:
    """What a current tile of a region is built with: config hash, codebook, OSM source checksum."""

    config_hash: str
    codebook_id: str | None  # None: not judged (a new codebook will be trained anyway)
    osm_sha256: str


@dataclass
class StaleTile:
    """A tile a refresh would rebuild, with every reason that applies."""

    tile_id: str
    region: str
    reasons: list[str] = field(default_factory=list)


def find_stale(
    records: list[TileRecord],
    expected: dict[str, RegionExpectation],
    now: datetime,
    max_age_days: float | None = None,
    newer_imagery: dict[str, str] | None = None,
) -> list[StaleTile]:
    """Stale tiles among `records`.

    `expected` maps region -> what its tiles should be built with (a region missing there is not judged on
    config/codebook/OSM); `newer_imagery` maps tile id -> the latest capture date the provider has for that
    tile's viewpoints (ISO dates compare as strings).
    """
    newer_imagery = newer_imagery or {}
    out = []
    for rec in records:
        reasons = []
        if max_age_days is not None:
            age = now - datetime.fromisoformat(rec.built_at)
            if age > timedelta(days=max_age_days):
                reasons.append(f"older than {max_age_days:g} days ({age.days} days)")
        want = expected.get(rec.region)
        if want is not None:
            if rec.config_hash != want.config_hash:
                reasons.append(f"config {rec.config_hash} != {want.config_hash}")
            if want.codebook_id is not None and rec.codebook_id != want.codebook_id:
                reasons.append(f"codebook {rec.codebook_id} != {want.codebook_id}")
            if rec.osm_sha256 != want.osm_sha256:
                reasons.append("OSM source changed")
        latest = newer_imagery.get(rec.tile_id)
        if latest and latest > (rec.capture_date_max or ""):
            reasons.append(f"newer imagery ({latest} > {rec.capture_date_max or 'none'})")
        if reasons:
            out.append(StaleTile(rec.tile_id, rec.region, reasons))
    return out


def stale_by_region(stale: list[StaleTile], regions: dict[str, Any]) -> dict[str, list[str]]:
    """Region name -> its stale tile ids, sorted; a stale tile of a region the catalog has no entry for is an
    input error, since there is no spec or config to rebuild it from."""
    out: dict[str, list[str]] = {}
    for s in stale:
        if s.region not in regions:
            raise InputError(
                f"tile {s.tile_id} is stale but its region {s.region!r} has no entry in the catalog "
                "(nothing to rebuild it from): build the region again with `spotter build`"
            )
        out.setdefault(s.region, []).append(s.tile_id)
    return {name: sorted(ids) for name, ids in sorted(out.items())}


def region_config(entry: dict[str, Any], config_path: str | None, profile: str | None = None) -> SpotterConfig:
    """The config a region should be built with: its stored snapshot; with `config_path` or `profile`, the named
    profile (default: `default`) and then the YAML file, on the region's grid (as `spotter build` would)."""
    stored = SpotterConfig.from_dict(entry["config"])
    if not config_path and profile is None:
        return stored
    grid = {"tiles": {"size_m": stored.tiles.size_m}}
    cfg = SpotterConfig.load(config_path, grid, profile or PROFILE_DEFAULT)
    spec = RegionSpec.from_dict(entry["spec"])
    check_imagery(cfg, spec.imagery, profile or PROFILE_DEFAULT)
    if spec.has_map:
        return cfg
    from spotter.photomap import given_settings  # a photo folder alone: its no-map backends, as `spotter build`

    return resolve_config(spec, cfg, given_settings(config_path, grid))


def find_stale_tiles(
    catalog_dir: str,
    max_age_days: float | None = None,
    config_path: str | None = None,
    newer_imagery: dict[str, str] | None = None,
    profile: str | None = None,
) -> list[StaleTile]:
    """Stale tiles of every region in the catalog, with their reasons (the expected settings: `region_config`)."""
    cat = Catalog.open(catalog_dir)
    expected = {}
    for name, entry in cat.info()["regions"].items():
        cfg = region_config(entry, config_path, profile)
        osm_sha = load_map(RegionSpec.from_dict(entry["spec"]), cfg).source.sha256
        same = cfg.hash() == entry["config_hash"] and osm_sha == entry["osm"]["sha256"]
        expected[name] = RegionExpectation(cfg.hash(), entry["codebook_id"] if same else None, osm_sha)
    return find_stale(cat.records(), expected, datetime.now(UTC), max_age_days, newer_imagery)


def ask_provider(
    provider: ImageryProvider, records: list[TileRecord], viewpoints: dict[str, list[Viewpoint]]
) -> dict[str, str]:
    """Tile id -> a capture date newer than the tile's newest (`capture_date_max`), for the tiles where the
    provider has one; a provider that cannot be asked (sim, folder) answers nothing."""
    ask = getattr(provider, "newer_capture", None)
    if ask is None:
        return {}
    out = {}
    for rec in records:
        newer = ask(rec.tile_id, viewpoints.get(rec.tile_id, []), rec.capture_date_max or "")
        if newer:
            out[rec.tile_id] = newer
    return out


def provider_newer_imagery(
    catalog_dir: str, config_path: str | None = None, profile: str | None = None
) -> dict[str, str]:
    """Ask each region's imagery provider, tile by tile, whether it has newer imagery (see `ask_provider`).

    Cheap and rate-limited: Mapillary answers with one capture-time-filtered search per tile, Street View with
    one free metadata call per sample location, through the provider's (shared) request limiter."""
    cat = Catalog.open(catalog_dir)
    cache = Path(cat.root) / "cache" / "imagery"  # where builds keep the imagery cache and shared rate limit
    records = cat.records()
    out: dict[str, str] = {}
    for name, entry in cat.info()["regions"].items():
        spec = RegionSpec.from_dict(entry["spec"])
        cfg = region_config(entry, config_path, profile)
        mine = [r for r in records if r.region == name]
        if not mine:
            continue
        provider = make_region_provider(spec, cfg, cache)
        if not hasattr(provider, "newer_capture"):
            continue
        out.update(ask_provider(provider, mine, region_viewpoints(spec, cfg, cache)))
    return out
