"""Region specs (what to build) and per-process loading of a region's map, viewpoints and imagery provider.

A spec is a small JSON-able record, so it travels as a task parameter and is stored in catalog.json for
refreshes; the map and provider are rebuilt from it inside each worker process (cached there), so neither
heavy objects nor secrets (the GSV key comes from the environment) pass through Prefect or Dask.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

from spotter.config import SpotterConfig
from spotter.errors import InputError
from spotter.geo import parse_bbox
from spotter.imagery.base import Viewpoint
from spotter.mapdata import MapData

if TYPE_CHECKING:
    from spotter.imagery.base import ImageryProvider
    from spotter.sim.city import SimCity


@dataclass(frozen=True)
class RegionSpec:
    """Where a region's map and imagery come from: a built-in/sim-city `region` or an `osm` file, and a bbox."""

    name: str
    region: str | None = None
    osm: str | None = None
    bbox: tuple[float, float, float, float] | None = None
    imagery: str = "sim"

    @classmethod
    def make(cls, region: str | None, osm: str | None, bbox: str | None, imagery: str) -> RegionSpec:
        """Validate CLI-style inputs into a spec (one of region / osm, or neither with a photo folder; bbox as
        W,S,E,N). A folder of posed photos with neither is built with no map (`spotter.photomap`)."""
        if region is None and osm is None and imagery.startswith("folder:"):
            return cls.photo_folder(imagery, bbox)
        if (region is None) == (osm is None):
            raise InputError("give exactly one of --region or --osm (or neither, with --imagery folder:PATH)")
        box = parse_bbox(bbox) if bbox else None
        if osm is not None:
            path = Path(osm).resolve()
            if not path.is_file():
                raise InputError(f"OSM file not found: {osm}")
            return cls(name=path.name.split(".")[0], osm=str(path), bbox=box, imagery=imagery)
        from spotter.sim.city import BUILTIN_LAYOUTS

        if region in BUILTIN_LAYOUTS:
            return cls(name=region, region=region, bbox=box, imagery=imagery)
        folder = Path(region)
        if not (folder / "city.json").is_file():
            raise InputError(f"region '{region}' is neither {', '.join(BUILTIN_LAYOUTS)} nor a sim city folder")
        if box is not None:
            raise InputError("--bbox applies to --osm and the built-in OSM regions, not a sim city folder")
        return cls(name=folder.resolve().name, region=str(folder.resolve()), bbox=box, imagery=imagery)

    @classmethod
    def photo_folder(cls, imagery: str, bbox: str | None = None) -> RegionSpec:
        """The spec of a folder of posed photos built with no map: named after the folder, its path made absolute."""
        path = imagery.partition(":")[2]
        if not path:
            raise InputError("imagery 'folder' needs a path: folder:PATH")
        if bbox:
            raise InputError("--bbox applies to --osm and the built-in regions; a photo folder alone takes every photo")
        folder = Path(path).resolve()
        if not folder.is_dir():
            raise InputError(f"imagery folder not found: {path}")
        return cls(name=folder.name, imagery=f"folder:{folder}")

    @property
    def has_map(self) -> bool:
        """Whether the region has a map (an OSM file or a simulated city); a photo folder alone has none."""
        return self.region is not None or self.osm is not None

    def to_dict(self) -> dict[str, Any]:
        """The spec as JSON-able values (bbox as a list)."""
        d = asdict(self)
        d["bbox"] = list(self.bbox) if self.bbox else None
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RegionSpec:
        """The inverse of `to_dict`."""
        return cls(**{**d, "bbox": tuple(d["bbox"]) if d.get("bbox") else None})

    def key(self) -> str:
        """A canonical JSON string of the spec (the per-process cache key)."""
        return json.dumps(self.to_dict(), sort_keys=True)


@lru_cache(maxsize=4)
def _city(spec_key: str):
    from spotter.sim.city import BUILTIN_LAYOUTS, SimCity, load_region

    spec = RegionSpec.from_dict(json.loads(spec_key))
    if spec.region is None:
        return None
    if spec.region in BUILTIN_LAYOUTS:
        return SimCity.build(spec.region, seed=0, bbox=spec.bbox, map_error="typical")
    return load_region(spec.region)


def load_city(spec: RegionSpec) -> SimCity | None:
    """The simulated city of a `region` spec (None for an OSM-file spec); cached per process."""
    return _city(spec.key())


@lru_cache(maxsize=4)
def _map(spec_key: str, network: str) -> MapData:
    spec = RegionSpec.from_dict(json.loads(spec_key))
    if spec.osm is not None:
        from spotter.osm import load_osm

        return load_osm(spec.osm, network=network, bbox=spec.bbox)
    if spec.region is None:
        from spotter.photomap import photo_map

        return photo_map(spec.imagery.partition(":")[2], spec.name)
    return _city(spec_key).mapped


def load_map(spec: RegionSpec, cfg: SpotterConfig) -> MapData:
    """The region's MapData (UTM) as mapped: a sim city's `mapped`, never its truth; cached per process.

    A photo folder alone has no map: its MapData has no buildings and a street graph from the camera positions
    (`spotter.photomap`); build it with `map_for_build`, which hands the pipeline None instead."""
    mapdata = _map(spec.key(), cfg.sampling.network)
    if spec.has_map and mapdata.roads.number_of_edges() == 0:
        raise InputError(f"region '{spec.name}' has no streets (empty region)")
    return mapdata


def map_for_build(spec: RegionSpec, mapdata: MapData) -> MapData | None:
    """What the tile build masks, ray-casts and filters against: the map, or None for a photo folder alone."""
    return mapdata if spec.has_map else None


def resolve_config(spec: RegionSpec, cfg: SpotterConfig, given: dict[str, Any] | None) -> SpotterConfig:
    """The configuration a region is built with: `cfg`, or for a photo folder alone its no-map backends
    (`spotter.photomap.no_map_config`: defaults swapped, explicit map-only settings refused in one line)."""
    if spec.has_map:
        return cfg
    from spotter.photomap import no_map_config

    return no_map_config(cfg, given or {})


def make_region_provider(spec: RegionSpec, cfg: SpotterConfig, cache_dir: Path) -> ImageryProvider:
    """The imagery provider for a region (sim renders the region's city; gsv reads its key from the env)."""
    from spotter.imagery import make_provider

    mapdata = load_map(spec, cfg)
    return make_provider(spec.imagery, region=load_city(spec), epsg=mapdata.epsg, cache_dir=cache_dir, cfg=cfg)


def region_viewpoints(spec: RegionSpec, cfg: SpotterConfig, cache_dir: Path) -> dict[str, list[Viewpoint]]:
    """All viewpoints of the region grouped by tile id (road sampling, or the posed photos of a folder)."""
    from spotter.tiling import group_by_tile, plan_region

    mapdata = load_map(spec, cfg)
    if spec.imagery.startswith("folder:"):
        groups = group_by_tile(make_region_provider(spec, cfg, cache_dir).viewpoints())
    else:
        groups = plan_region(mapdata, cfg)
    if not groups:
        raise InputError(f"region '{spec.name}' has no viewpoints (empty region)")
    return groups
