"""The tile contract between the pipeline (writer) and the localizer (reader), held in memory.

On disk a tile is a Zarr v3 group (see `spotter.tiles.store`); this dataclass is what both sides see.
Keypoints are ragged per viewpoint and packed in CSR form: viewpoint v owns rows
kp_offsets[v]:kp_offsets[v+1] of kp_xy / kp_desc / kp_xyz / kp_conf. kp_xyz is relative to `origin`
(easting - origin_e, northing - origin_n, height above ground), float32 keeps centimetres.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

# 2: descriptors may be product-quantised ('pqM' dtypes, `spotter.tiles.pq`); 3: keypoint geometry may be fixed
# point (attribute keypoint_geometry 'compact', `spotter.tiles.geometry`; absent in 1 and 2: float32); 4: descriptors
# may be 'opqM' (a rotation before PQ, array pq_rotation) and keypoint geometry 'ray' (one range per keypoint)
SCHEMA_VERSION = 4
READABLE_SCHEMA_VERSIONS = (1, 2, 3, 4)


def readable_schema(version: object) -> bool:
    """Whether this reader can read tiles of `version`."""
    return version in READABLE_SCHEMA_VERSIONS


def readable_schemas_text() -> str:
    """The readable versions as an error message names them: '1, 2'."""
    return ", ".join(str(v) for v in READABLE_SCHEMA_VERSIONS)


VIEWPOINT_FIELDS = {
    "id": "U",
    "sample_id": "U",
    "easting": np.float64,
    "northing": np.float64,
    "up": np.float32,
    "heading": np.float32,
    "pitch": np.float32,
    "fov": np.float32,
    "width": np.int32,
    "height": np.int32,
    "pano_id": "U",
    "capture_date": "U",
    "is_intersection": np.bool_,
}


@dataclass
class TileGraph:
    """Street graph inside the tile plus a halo: node positions and undirected edges."""

    node_id: np.ndarray  # [M] str
    node_xy: np.ndarray  # [M,2] float64 easting, northing
    edges: np.ndarray  # [E,2] int32 indices into node arrays
    edge_length: np.ndarray  # [E] float32 metres


@dataclass
class TileData:
    tile_id: str
    epsg: int
    origin: tuple[float, float]
    size_m: float
    viewpoints: dict[str, np.ndarray]  # VIEWPOINT_FIELDS -> [V] arrays
    global_desc: np.ndarray  # [V,D] float16, L2-normalised
    kp_offsets: np.ndarray  # [V+1] int64
    kp_xy: np.ndarray  # [N,2] float32
    kp_desc: np.ndarray  # [N,Dl] float16 (raw int8 or pq codes when read without dequantising)
    kp_xyz: np.ndarray  # [N,3] float32, relative to origin
    kp_conf: np.ndarray  # [N] float32
    graph: TileGraph
    attrs: dict[str, Any] = field(default_factory=dict)

    @property
    def n_viewpoints(self) -> int:
        return len(self.kp_offsets) - 1

    def keypoint_slice(self, v: int) -> slice:
        return slice(int(self.kp_offsets[v]), int(self.kp_offsets[v + 1]))

    def world_xyz(self, v: int) -> np.ndarray:
        """3D points of viewpoint v in absolute UTM metres (float64)."""
        xyz = self.kp_xyz[self.keypoint_slice(v)].astype(np.float64)
        xyz[:, 0] += self.origin[0]
        xyz[:, 1] += self.origin[1]
        return xyz
