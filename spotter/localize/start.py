"""Where a GPS-free run starts: a position a user has, never the ground truth.

`--start LAT,LON[,SIGMA_M]` gives the position of the first frame and its 1-σ uncertainty in metres
(`DEFAULT_SIGMA_M` when left out); `--start none` starts kidnapped, with no prior at all (the localizer searches
the whole database); by default a run starts from the sequence's first GPS fix with that fix's σ, and
kidnapped when the sequence has no GPS. The engine turns the start into a search window whose radius grows with
the σ (spotter.localize.priors.AcquisitionPrior), so a coarse start can still lock on.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from spotter.errors import InputError
from spotter.geo import Projector, parse_latlon
from spotter.localize.priors import AcquisitionPrior
from spotter.localize.sequence import Sequence

GIVEN, FIRST_GPS_FIX, KIDNAPPED = "given", "first_gps_fix", "none"
DEFAULT = "default"  # what `--start` left out means: the first GPS fix, else kidnapped
DEFAULT_SIGMA_M = 20.0  # a position given without a σ: the paper's initial filter uncertainty σ_p0


@dataclass(frozen=True)
class Start:
    """The start a run used: its kind, and for a position its latitude, longitude, σ (m) and the time it held
    (the first GPS fix's frame time; None: the first frame's)."""

    kind: str
    lat: float | None = None
    lon: float | None = None
    sigma_m: float | None = None
    t: float | None = None

    def to_dict(self) -> dict[str, float | str | None]:
        """The record `spotter bench` writes to results.json (`methods.Spotter.start`)."""
        return asdict(self)

    def describe(self) -> str:
        """One line for a user: which start, where, how uncertain."""
        if self.kind == KIDNAPPED:
            return "kidnapped start (no prior: the whole database is searched)"
        what = "the first GPS fix" if self.kind == FIRST_GPS_FIX else "the given start"
        return f"from {what} {self.lat:.6f},{self.lon:.6f} (σ {self.sigma_m:g} m)"

    def prior(self, epsg: int) -> AcquisitionPrior | None:
        """The engine's start in the database's UTM zone; None for a kidnapped start."""
        if self.kind == KIDNAPPED:
            return None
        e, n = Projector(epsg).to_utm(self.lat, self.lon)
        return AcquisitionPrior(float(e), float(n), float(self.sigma_m), self.t)


def parse_start(text: str | None) -> str | Start:
    """`--start`: None -> DEFAULT, 'none' -> kidnapped, 'LAT,LON[,SIGMA_M]' -> a given start (InputError else)."""
    if text is None:
        return DEFAULT
    if text.strip().lower() == KIDNAPPED:
        return Start(KIDNAPPED)
    parts = text.split(",")
    if len(parts) not in (2, 3):
        raise InputError(f"--start expects LAT,LON[,SIGMA_M] or 'none', got '{text}'")
    lat, lon = parse_latlon(",".join(parts[:2]))
    sigma = DEFAULT_SIGMA_M
    if len(parts) == 3:
        try:
            sigma = float(parts[2])
        except ValueError:
            raise InputError(f"--start SIGMA_M must be a number of metres, got '{parts[2]}'") from None
        if not sigma >= 0:
            raise InputError(f"--start SIGMA_M must be >= 0, got {parts[2]}")
    return Start(GIVEN, lat, lon, sigma)


def resolve_start(choice: str | Start, seq: Sequence) -> Start:
    """A concrete start: a given or kidnapped one as it is; the default from the sequence's first GPS fix."""
    if isinstance(choice, Start):
        return choice
    if choice != DEFAULT:
        raise InputError(f"unknown start '{choice}'")
    for frame in seq.frames:
        if frame.gps is not None:
            return Start(FIRST_GPS_FIX, frame.gps.lat, frame.gps.lon, frame.gps.sigma_m, frame.t)
    return Start(KIDNAPPED)
