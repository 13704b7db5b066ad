"""The localizer's refusal of tiles built with other weights than its own.

A tile records the sha256 of every weights file its build used (attrs["weights_sha256"], role -> sha256) and the
id of its VLAD codebook (a content hash). Descriptors from other networks are not comparable, so a tile that
disagrees with the weights the localizer runs is refused in one line instead of giving wrong poses quietly; the
codebook is the tile's own, loaded and checked against its id by spotter.localize.tilestore.TileStore.codebook.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from spotter.errors import InputError


def check_tile_identity(attrs: Mapping[str, Any], weights: Mapping[str, str]) -> None:
    """Raise InputError when the tile was built with other weights for a role the localizer loads (`weights`,
    role -> sha256). Roles the tile does not record are not judged.
    """
    tile = attrs.get("tile_id", "?")
    built = attrs.get("weights_sha256") or {}
    for role in sorted(weights):
        if role in built and built[role] != weights[role]:
            raise InputError(
                f"tile {tile} was built with other {role} weights (sha256 {str(built[role])[:12]}) than this "
                f"localizer's ({weights[role][:12]}); use the weights the database was built with"
            )
