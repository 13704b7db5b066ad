"""Building footprints for the trajectory plot: the map folder (map.json) nearest the ground-truth file.

Looked up beside gt.csv and up to three folders above it, and in a `city` folder named by a JSON file beside
gt.csv (the simulator records which city a sequence walks); no map found means a plot without buildings.
"""

from __future__ import annotations

import json
from pathlib import Path

MAX_PARENTS = 3


def _candidates(gt_path: Path) -> list[Path]:
    folder = gt_path.resolve().parent
    out = []
    for meta in sorted(folder.glob("*.json")):
        try:
            data = json.loads(meta.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        if isinstance(data, dict) and isinstance(data.get("city"), str):
            city = Path(data["city"])
            out.append(city if city.is_absolute() else folder / city)
    out.extend([folder, *list(folder.parents)[:MAX_PARENTS]])
    return out


def find_footprints(gt_path: str | Path, epsg: int) -> list | None:
    """Footprint polygons (UTM, in `epsg`) of the first map folder found, or None."""
    from spotter.mapdata import MapData

    for folder in _candidates(Path(gt_path)):
        if (folder / "map.json").is_file():
            m = MapData.load(folder)
            return [b.footprint for b in m.buildings] if m.epsg == epsg else None
    return None
