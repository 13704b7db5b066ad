"""Building footprints for the trajectory plot, found from the ground-truth file's surroundings.

First a map folder (map.json) beside gt.csv or up to three folders above it; else the simulator city named in a
`gt.json` beside it (layout + seed, rebuilt deterministically). Nothing found means a plot without buildings.
"""

from __future__ import annotations

import json
from pathlib import Path

MAX_PARENTS = 3


def _from_map_folder(gt_path: Path, epsg: int) -> list | None:
    from spotter.mapdata import MapData

    folder = gt_path.resolve().parent
    for cand in [folder, *list(folder.parents)[:MAX_PARENTS]]:
        if (cand / "map.json").is_file():
            m = MapData.load(cand)
            return [b.footprint for b in m.buildings] if m.epsg == epsg else None
    return None


def _from_sim_city(gt_path: Path, epsg: int) -> list | None:
    meta = gt_path.resolve().parent / "gt.json"
    try:
        city = json.loads(meta.read_text()).get("city")
    except (OSError, json.JSONDecodeError, AttributeError):
        return None
    if not isinstance(city, dict) or city.get("epsg") != epsg or not isinstance(city.get("layout"), str):
        return None
    from spotter.sim.city import SimCity

    sim = SimCity.build(city["layout"], int(city.get("seed", 0)))
    return [b.footprint for b in sim.map.buildings]


def find_footprints(gt_path: str | Path, epsg: int) -> list | None:
    """Footprint polygons (UTM, in `epsg`) for the plot, or None when no map can be found."""
    gt_path = Path(gt_path)
    found = _from_map_folder(gt_path, epsg)
    return found if found is not None else _from_sim_city(gt_path, epsg)
