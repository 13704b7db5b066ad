"""`raycast` lifting: keypoint rays intersected with the extruded OSM walls (default when a map exists)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from spotter.vision.lift.base import Lifted, LiftView
from spotter.vision.lift.raycast import WallIndex, hit_confidence


class RaycastLifter:
    """Each keypoint's 3D point is where its ray first meets a wall within `max_depth_m`."""

    name = "raycast"

    def __init__(self, walls: WallIndex, max_depth_m: float) -> None:
        self.walls = walls
        self.max_depth_m = max_depth_m

    def lift(self, view: LiftView, neighbours: Sequence[LiftView] = ()) -> Lifted:
        cam = view.crop.camera
        uv = view.features.keypoints
        hits = self.walls.cast_pixels(cam, uv, self.max_depth_m)
        xyz = np.full((len(uv), 3), np.nan)
        if hits.hit.any():
            xyz[hits.hit] = cam.unproject(uv[hits.hit], hits.depth[hits.hit])
        return Lifted(xyz, hit_confidence(hits, self.max_depth_m), hits.hit.copy())
