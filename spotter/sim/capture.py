"""A Street-View-like capture model over a SimCity: discrete panoramas along the roads, with dates.

Panoramas sit every ~10 m along each street edge, jittered along and across the carriageway (a car
drives in a lane), at ~2.5 m camera height, each with a capture date from its edge's capture run
(2019-2024). Metadata snaps a requested point to the nearest pano like the real API; crops render the
city from that pano under the pano's own daylight, with parked cars of that capture day. Each pano is
reported with a position and heading error (`spotter.sim.poseerror`, correlated along its edge's capture run):
metadata and crop cameras carry the reported pose, the render comes from the true one (`true_camera`).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import cKDTree
from shapely.geometry import Point

from spotter.camera import Camera, Intrinsics, Pose
from spotter.errors import InputError
from spotter.geo import Projector
from spotter.sim.appearance import Appearance
from spotter.sim.city import SimCity
from spotter.sim.occluders import Occluder
from spotter.sim.poseerror import PoseErrorModel, gauss_markov
from spotter.sim.render import Render, Renderer
from spotter.sim.textures import road_half_width


@dataclass(frozen=True)
class Pano:
    """One simulated panorama: id, true camera centre (UTM metres, z above ground), date, its street edge, and
    the error it is reported with (reported minus true: east, north in metres, heading in degrees)."""

    pano_id: str
    easting: float
    northing: float
    height: float
    date: str
    edge: int
    error_e: float = 0.0
    error_n: float = 0.0
    heading_error_deg: float = 0.0

    @property
    def reported_easting(self) -> float:
        return self.easting + self.error_e

    @property
    def reported_northing(self) -> float:
        return self.northing + self.error_n


def _pano_id(layout: str, seed: int, edge: int, k: int) -> str:
    digest = hashlib.sha256(f"{layout}|{seed}|{edge}|{k}".encode()).digest()
    return "SIM" + digest[:14].hex()


class StreetViewSim:
    """GSV-like panoramas and crops over a city; deterministic from (city, seed).

    `pose_error` (none | typical | poor) sets the reported-pose error; by default the city's `map_error` level.
    """

    def __init__(
        self,
        city: SimCity,
        seed: int = 0,
        spacing_m: float = 10.0,
        camera_height_m: float = 2.5,
        renderer: Renderer | None = None,
        parked_cars: bool = True,
        pose_error: str | None = None,
    ) -> None:
        self.city, self.seed = city, seed
        self.pose_error = pose_error or city.map_error
        self.pose_model = PoseErrorModel.level(self.pose_error)
        self.renderer = renderer or Renderer(city)
        self.projector = Projector(city.map.epsg)
        self.parked_cars = parked_cars
        rng = np.random.default_rng([seed, 31337])
        panos: list[Pano] = []
        self.edges = sorted(city.map.roads.edges(data=True), key=lambda e: tuple(sorted((str(e[0]), str(e[1])))))
        self._edge_cars: dict[tuple[int, str], list[Occluder]] = {}
        for ei, (_, _, d) in enumerate(self.edges):
            line = d["geometry"]
            year = int(rng.integers(2019, 2025))
            month = int(rng.integers(3, 11))
            half = road_half_width(d.get("highway"))
            n = max(1, int(line.length // spacing_m))
            run: list[tuple[float, Pano]] = []
            for k in range(n):
                s = float(np.clip((k + 0.5) * line.length / n + rng.uniform(-2.0, 2.0), 0, line.length))
                p = np.asarray(line.interpolate(s).coords[0])
                q = np.asarray(line.interpolate(min(line.length, s + 0.5)).coords[0])
                r = np.asarray(line.interpolate(max(0.0, s - 0.5)).coords[0])
                t = (q - r) / max(np.linalg.norm(q - r), 1e-9)
                lateral = rng.uniform(-0.5, 0.5) * min(half, 3.0)
                xy = p + np.array([t[1], -t[0]]) * lateral
                date = f"{year:04d}-{month:02d}" if rng.random() > 0.15 else f"{int(rng.integers(2019, 2025)):04d}-06"
                pano = Pano(
                    _pano_id(city.layout, seed, ei, k),
                    float(xy[0]),
                    float(xy[1]),
                    float(camera_height_m + rng.normal(0, 0.03)),
                    date,
                    ei,
                )
                run.append((s, pano))
            panos += self._reported(run, ei)
        if not panos:
            raise InputError("city has no streets to place panoramas on")
        self.panos = panos
        self._by_id = {p.pano_id: p for p in panos}
        self._tree = cKDTree(np.array([[p.reported_easting, p.reported_northing] for p in panos]))

    def _reported(self, run: list[tuple[float, Pano]], edge: int) -> list[Pano]:
        """The panos of one capture run with their reported-pose errors (an AR(1) process along arc length)."""
        m = self.pose_model
        if m.position_sigma_m == 0 and m.heading_sigma_deg == 0:
            return [p for _, p in run]
        rng = np.random.default_rng([self.seed, 0x706F7365, edge])  # its own stream: pano placement is unchanged
        s = np.array([a for a, _ in run])
        pos = gauss_markov(s, m.position_sigma_m, m.corr_length_m, rng, 2)
        head = gauss_markov(s, m.heading_sigma_deg, m.corr_length_m, rng, 1)[:, 0]
        return [
            replace(p, error_e=float(e[0]), error_n=float(e[1]), heading_error_deg=float(h))
            for (_, p), e, h in zip(run, pos, head, strict=True)
        ]

    def recapture(self, bounds: tuple[float, float, float, float], date: str) -> list[Pano]:
        """Give the panos whose reported position lies in UTM `bounds` (e0, n0, e1, n1) a newer capture `date`
        (YYYY-MM), as a new capture run of that area would; returns the re-dated panos."""
        e0, n0, e1, n1 = bounds
        changed = []
        for i, p in enumerate(self.panos):
            if e0 <= p.reported_easting < e1 and n0 <= p.reported_northing < n1:
                self.panos[i] = self._by_id[p.pano_id] = replace(p, date=date)
                changed.append(self.panos[i])
        return changed

    def nearest(self, easting: float, northing: float, radius_m: float = 50.0) -> Pano | None:
        """The pano whose reported position is nearest to a UTM point (as the service snaps); None beyond radius_m."""
        dist, idx = self._tree.query([easting, northing])
        return self.panos[int(idx)] if dist <= radius_m else None

    def _meta(self, pano: Pano | None) -> dict:
        if pano is None:
            return {"status": "ZERO_RESULTS"}
        lat, lon = self.projector.to_latlon(pano.reported_easting, pano.reported_northing)
        return {
            "copyright": "© Spotter street-view simulator",
            "date": pano.date,
            "location": {"lat": float(lat), "lng": float(lon)},
            "pano_id": pano.pano_id,
            "status": "OK",
        }

    def metadata(self, lat: float, lon: float, radius_m: float = 50.0) -> dict:
        """Street View metadata JSON for a location: the nearest pano within `radius_m`, else ZERO_RESULTS."""
        e, n = self.projector.to_utm(lat, lon)
        return self._meta(self.nearest(float(e), float(n), radius_m))

    def metadata_by_pano(self, pano_id: str) -> dict:
        """Metadata JSON for a pano id (ZERO_RESULTS for an unknown id)."""
        return self._meta(self._by_id.get(pano_id))

    def pano(self, pano_id: str) -> Pano:
        """The Pano for an id; InputError if unknown."""
        try:
            return self._by_id[pano_id]
        except KeyError:
            raise InputError(f"unknown pano id '{pano_id}'") from None

    def appearance(self, pano: Pano) -> Appearance:
        """The pano's daylight and camera pipeline (every crop of one pano shares it)."""
        return Appearance.mapping(np.random.default_rng([self.seed, int(pano.pano_id[3:15], 16)]))

    def camera(self, pano_id: str, heading: float, pitch: float, fov: float, width: int, height: int) -> Camera:
        """The crop camera as reported: the pano's reported centre (UTM, z above ground) and the requested heading."""
        p = self.pano(pano_id)
        return Camera(
            Intrinsics.from_fov(width, height, fov),
            Pose.from_heading([p.reported_easting, p.reported_northing, p.height], heading, pitch),
        )

    def true_camera(self, pano_id: str, heading: float, pitch: float, fov: float, width: int, height: int) -> Camera:
        """The camera a crop is really rendered from: the true centre, and the requested heading minus the
        pano's heading error (for scoring only; the pipeline sees `camera`)."""
        p = self.pano(pano_id)
        return Camera(
            Intrinsics.from_fov(width, height, fov),
            Pose.from_heading([p.easting, p.northing, p.height], heading - p.heading_error_deg, pitch),
        )

    def parked(self, pano: Pano, radius_m: float = 70.0) -> list[Occluder]:
        """Cars parked along the curbs near a pano on its capture day."""
        out: list[Occluder] = []
        for ei, (_, _, d) in enumerate(self.edges):
            line = d["geometry"]
            if line.distance(Point(pano.easting, pano.northing)) > radius_m:
                continue
            out += self._cars_on_edge(ei, pano.date)
        return out

    def _cars_on_edge(self, ei: int, date: str) -> list[Occluder]:
        key = (ei, date)
        if key not in self._edge_cars:
            _, _, d = self.edges[ei]
            line = d["geometry"]
            rng = np.random.default_rng([self.seed, ei, int(date.replace("-", ""))])
            half = road_half_width(d.get("highway"))
            cars = []
            for side in (-1.0, 1.0):
                s = rng.uniform(8.0, 14.0)
                while s < line.length - 8.0:
                    if rng.random() < 0.45:
                        p = np.asarray(line.interpolate(s).coords[0])
                        q = np.asarray(line.interpolate(s + 1.0).coords[0])
                        t = (q - p) / max(np.linalg.norm(q - p), 1e-9)
                        xy = p + np.array([t[1], -t[0]]) * side * (half - 1.1)
                        heading = math.degrees(math.atan2(t[0], t[1])) + (0.0 if side > 0 else 180.0)
                        cars.append(
                            Occluder(
                                "car",
                                float(xy[0]),
                                float(xy[1]),
                                heading,
                                float(rng.uniform(3.8, 4.8)),
                                1.8,
                                float(rng.uniform(1.4, 1.6)),
                                int(rng.integers(2**31 - 1)),
                            )
                        )
                    s += rng.uniform(5.5, 9.0)
            self._edge_cars[key] = cars
        return self._edge_cars[key]

    def render_crop(
        self, pano_id: str, heading: float, pitch: float, fov: float, width: int, height: int
    ) -> tuple[Render, Camera]:
        """Render a crop from a pano like the Static API's image endpoint, from the true camera; returns the render
        and the reported camera (what a client of the service knows)."""
        if not (width > 0 and height > 0):
            raise InputError(f"crop size must be positive, got {width}x{height}")
        if not 1.0 <= fov <= 150.0:
            raise InputError(f"fov must be in [1, 150] degrees, got {fov}")
        p = self.pano(pano_id)
        true = self.true_camera(pano_id, heading, pitch, fov, width, height)
        occ = self.parked(p) if self.parked_cars else []
        return self.renderer.render(true, self.appearance(p), occ), self.camera(
            pano_id, heading, pitch, fov, width, height
        )
