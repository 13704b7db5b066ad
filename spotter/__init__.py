"""Spotter: facade-landmark databases from street-level imagery and OSM, and a visual localizer."""

import os

__version__ = "0.1.0"

# libgomp's default wait policy keeps torch's idle intra-op threads spinning after every parallel region, burning
# the time slices the working thread needs whenever the cores are shared (a phone's other apps, a build's Dask
# workers and Prefect server): at load 9 on 2 cores the localizer's feature stage took 1692 ms per frame with it
# and 107 ms with passive waiting (docs/bench/localize-omp-*.json). libgomp reads this when torch is first loaded,
# so it is set here, before any spotter module imports torch; subprocesses (Dask workers) inherit it. A user's
# own setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
