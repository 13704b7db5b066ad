"""Imagery providers behind one interface, chosen by a spec string: 'sim', 'gsv', 'mapillary' or 'folder:PATH'.

`make_provider` builds the name from the `PROVIDERS` registry; each factory imports its provider lazily,
so asking for `folder` never imports the simulator or requests. Only `folder` takes a path after the colon.
The HTTP providers share one request rate among every process that builds into the same catalog: with a
cache folder, their limiter is a token bucket in a file there (`spotter.imagery.ratelimit`).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from spotter.config import SpotterConfig
from spotter.errors import InputError
from spotter.imagery.base import Crop, FetchError, ImageryProvider, Viewpoint
from spotter.registry import Registry

__all__ = ["PROVIDERS", "Crop", "FetchError", "ImageryProvider", "Viewpoint", "make_provider"]

GSV_URL_ENV = "SPOTTER_GSV_BASE_URL"  # points the gsv client at another endpoint (e.g. the simulator's server)
MAPILLARY_URL_ENV = "SPOTTER_MAPILLARY_BASE_URL"  # likewise for the mapillary client (the simulator's emulator)


def shared_limiter(cache_dir: Path | None, name: str, rate_per_s: float):
    """The request-rate limiter all workers of a catalog share (a file in its imagery cache); None without one."""
    if cache_dir is None:
        return None
    from spotter.imagery.ratelimit import SharedTokenBucket

    return SharedTokenBucket(cache_dir / f"rate-{name}.bucket", rate_per_s)


# The last sim provider of this process, with the city object and EPSG it was made for.
_LAST_SIM: list[tuple[Any, int | None, ImageryProvider]] = []


def _sim(region: Any, epsg: int | None, cache_dir: Path | None, cfg: SpotterConfig) -> ImageryProvider:
    """The simulator over `region`; the same provider again for the same city object (the region's city is
    cached per process): a build asks for a provider in every tile task, and the reused renderer keeps the facade
    textures it has drawn (the ground texture is shared per process anyway, `spotter.sim.render.ground_levels`).
    Every crop is rendered from seeds of its own (pano, wall, edge), so reuse changes no image."""
    from spotter.imagery.sim import SimProvider

    if region is None:
        raise InputError("imagery 'sim' needs a simulated city (use --region, not --osm)")
    if _LAST_SIM and _LAST_SIM[0][0] is region and _LAST_SIM[0][1] == epsg:
        return _LAST_SIM[0][2]
    provider = SimProvider(region, epsg=epsg, seed=0)
    _LAST_SIM[:] = [(region, epsg, provider)]
    return provider


def _gsv(region: Any, epsg: int | None, cache_dir: Path | None, cfg: SpotterConfig) -> ImageryProvider:
    from spotter.imagery.gsv import GsvProvider

    if epsg is None:
        raise InputError("imagery 'gsv' needs the region's EPSG code")
    base = os.environ.get(GSV_URL_ENV) or "https://maps.googleapis.com"
    im = cfg.imagery
    return GsvProvider(
        epsg,
        base_url=base,
        cache_dir=cache_dir,
        rate_per_s=im.rate_per_s,
        retries=im.retries,
        limiter=shared_limiter(cache_dir, "gsv", im.rate_per_s),
    )


def _mapillary(region: Any, epsg: int | None, cache_dir: Path | None, cfg: SpotterConfig) -> ImageryProvider:
    from spotter.imagery.mapillary import MapillaryProvider

    if epsg is None:
        raise InputError("imagery 'mapillary' needs the region's EPSG code")
    im = cfg.imagery
    return MapillaryProvider(
        epsg,
        base_url=os.environ.get(MAPILLARY_URL_ENV) or "https://graph.mapillary.com",
        cache_dir=cache_dir,
        rate_per_s=im.rate_per_s,
        retries=im.retries,
        tile_size_m=cfg.tiles.size_m,
        width=max(im.width, im.height),
        limiter=shared_limiter(cache_dir, "mapillary", im.rate_per_s),
    )


def _folder(
    region: Any, epsg: int | None, cache_dir: Path | None, cfg: SpotterConfig, path: str = ""
) -> ImageryProvider:
    from spotter.imagery.folder import FolderProvider

    if not path:
        raise InputError("imagery 'folder' needs a path: folder:PATH")
    provider = FolderProvider(path, tile_size_m=cfg.tiles.size_m)
    if epsg is not None and provider.epsg != epsg:
        raise InputError(f"imagery folder {path} is in EPSG:{provider.epsg} but the region is in EPSG:{epsg}")
    return provider


# each factory takes (region, epsg, cache_dir, cfg); `path` is what follows the colon of the spec
PROVIDERS: Registry[ImageryProvider] = Registry("imagery")
PROVIDERS.add("sim", _sim)
PROVIDERS.add("gsv", _gsv)
PROVIDERS.add("mapillary", _mapillary)
PROVIDERS.add("folder", _folder)


def make_provider(
    spec: str,
    *,
    region: Any = None,
    epsg: int | None = None,
    cache_dir: str | Path | None = None,
    cfg: SpotterConfig | None = None,
) -> ImageryProvider:
    """The provider for `spec` ('sim' | 'gsv' | 'mapillary' | 'folder:PATH'); `region` is the SimCity for 'sim'."""
    name, sep, arg = spec.partition(":")
    options = {"path": arg} if sep else {}
    cache = Path(cache_dir) if cache_dir is not None else None
    return PROVIDERS.get(name, region, epsg, cache, cfg or SpotterConfig(), **options)
