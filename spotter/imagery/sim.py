"""The `sim` imagery provider: crops from the built-in street-view simulator, with depth and instance truth.

Like the `gsv` provider it snaps each viewpoint to the nearest simulated panorama first and returns the
camera the service reports for it (the pano's reported position and the requested heading, off the true
camera by the city's pose error), so the pipeline sees what it would see from Street View. The image and depth
come from the true camera; the truth stays in the simulator (`self.sim.true_camera`, for scoring only).
"""

from __future__ import annotations

from spotter.errors import InputError
from spotter.imagery.base import Crop, FetchError, Viewpoint
from spotter.sim.capture import StreetViewSim
from spotter.sim.city import SimCity


class SimProvider:
    """ImageryProvider over a SimCity; `epsg` (if given) must be the city's UTM zone; `pose_error` (none | typical |
    poor) is the reported-pose error level, by default the city's `map_error` level."""

    name = "sim"

    def __init__(
        self,
        city: SimCity,
        epsg: int | None = None,
        seed: int = 0,
        radius_m: float = 50.0,
        pose_error: str | None = None,
    ) -> None:
        if epsg is not None and epsg != city.map.epsg:
            raise InputError(f"sim city is in EPSG:{city.map.epsg}, viewpoints were given in EPSG:{epsg}")
        self.city = city
        self.sim = StreetViewSim(city, seed=seed, pose_error=pose_error)
        self.radius_m = radius_m

    def fetch(self, viewpoint: Viewpoint) -> Crop:
        """Snap to the nearest pano within the radius and render the crop (FetchError 'zero_results' if none)."""
        pano = self.sim.nearest(viewpoint.easting, viewpoint.northing, self.radius_m)
        if pano is None:
            raise FetchError("zero_results", f"no simulated pano within {self.radius_m:g} m of {viewpoint.id}")
        render, camera = self.sim.render_crop(
            pano.pano_id,
            viewpoint.heading_deg,
            viewpoint.pitch_deg,
            viewpoint.fov_deg,
            viewpoint.width,
            viewpoint.height,
        )
        return Crop(viewpoint, render.rgb, camera, pano.pano_id, pano.date, render.depth, render.instance)
