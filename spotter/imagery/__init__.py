"""Imagery providers behind one interface, chosen by a spec string: 'sim', 'gsv' or 'folder:PATH'.

`make_provider` looks the name up in `PROVIDERS` (name -> factory); each factory imports its provider
lazily, so asking for `folder` never imports the simulator or requests.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from spotter.config import SpotterConfig
from spotter.errors import InputError
from spotter.imagery.base import Crop, FetchError, ImageryProvider, Viewpoint

__all__ = ["PROVIDERS", "Crop", "FetchError", "ImageryProvider", "Viewpoint", "make_provider"]

GSV_URL_ENV = "SPOTTER_GSV_BASE_URL"  # points the gsv client at another endpoint (e.g. the simulator's server)


def _sim(arg: str, region: Any, epsg: int | None, cache_dir: Path | None, cfg: SpotterConfig) -> ImageryProvider:
    from spotter.imagery.sim import SimProvider

    if region is None:
        raise InputError("imagery 'sim' needs a simulated city (use --region, not --osm)")
    return SimProvider(region, epsg=epsg, seed=0)


def _gsv(arg: str, region: Any, epsg: int | None, cache_dir: Path | None, cfg: SpotterConfig) -> ImageryProvider:
    from spotter.imagery.gsv import GsvProvider

    if epsg is None:
        raise InputError("imagery 'gsv' needs the region's EPSG code")
    base = os.environ.get(GSV_URL_ENV) or "https://maps.googleapis.com"
    im = cfg.imagery
    return GsvProvider(epsg, base_url=base, cache_dir=cache_dir, rate_per_s=im.rate_per_s, retries=im.retries)


def _folder(arg: str, region: Any, epsg: int | None, cache_dir: Path | None, cfg: SpotterConfig) -> ImageryProvider:
    from spotter.imagery.folder import FolderProvider

    if not arg:
        raise InputError("imagery 'folder' needs a path: folder:PATH")
    provider = FolderProvider(arg, tile_size_m=cfg.tiles.size_m)
    if epsg is not None and provider.epsg != epsg:
        raise InputError(f"imagery folder {arg} is in EPSG:{provider.epsg} but the region is in EPSG:{epsg}")
    return provider


PROVIDERS: dict[str, Callable[..., ImageryProvider]] = {"sim": _sim, "gsv": _gsv, "folder": _folder}
_TAKES_ARG = {"folder"}


def make_provider(
    spec: str,
    *,
    region: Any = None,
    epsg: int | None = None,
    cache_dir: str | Path | None = None,
    cfg: SpotterConfig | None = None,
) -> ImageryProvider:
    """The provider for `spec` ('sim' | 'gsv' | 'folder:PATH'); `region` is the SimCity for 'sim'."""
    name, sep, arg = spec.partition(":")
    factory = PROVIDERS.get(name)
    if factory is None or (sep and name not in _TAKES_ARG):
        raise InputError(f"unknown imagery '{spec}' (choose from sim, gsv, folder:PATH)")
    return factory(arg, region, epsg, Path(cache_dir) if cache_dir is not None else None, cfg or SpotterConfig())
