"""`spotter demo`: the whole chain on the simulator with the default backends, through the commands' functions.

Each step calls the library functions its `spotter` command calls and prints what that command prints,
headed by the command line a user would type: simulated city -> database build (Prefect flow on Dask) ->
query sequence -> the catalog's TUF repository (key ceremony, served on loopback) -> a device store synced
around the sequence's first GPS fix, and a verified offline bundle -> localization with GPS (from the bundle) and
without (from the device store, starting from that first fix with its σ) -> evaluation.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import typer

from spotter.errors import InputError

if TYPE_CHECKING:
    from spotter.tiles.bundle import BundleTrust

CITY_LAYOUT, CITY_SEED, SEQUENCE_SEED = "eixample", 0, 1
BUNDLE_RADIUS_M = 400.0
NAMES = {"gps": "SpotterGPS", "free": "Spotter"}


def _step(step: str, args: list[str]) -> None:
    """Head a step with the `spotter` command line that does the same thing."""
    typer.secho(f"\n== {step}: spotter {' '.join(args)}", bold=True, err=True)


def _first_fix(seq: Path) -> str:
    """LAT,LON of the sequence's first GPS fix: where the device is told it starts (never the ground truth)."""
    from spotter.localize.sequence import read_sequence
    from spotter.localize.start import KIDNAPPED, resolve_start

    start = resolve_start("default", read_sequence(seq))
    if start.kind == KIDNAPPED:
        raise InputError(f"{seq}: the demo's sequence has no GPS fix to sync the device around")
    return f"{start.lat:.8f},{start.lon:.8f}"


def _simulate_city(city: Path) -> None:
    from spotter.cli.sim import report_city
    from spotter.sim.city import SimCity

    _step("simulate a city", ["sim", "city", "--layout", CITY_LAYOUT, "--seed", str(CITY_SEED), "--out", str(city)])
    sim_city = SimCity.build(CITY_LAYOUT, seed=CITY_SEED, bbox=None, map_error="typical")
    report_city(sim_city, CITY_LAYOUT, CITY_SEED, "typical", sim_city.save(city))


def _build(city: Path, cat: Path) -> None:
    from spotter.cli.build import build_region
    from spotter.config import SpotterConfig
    from spotter.region import RegionSpec

    step = "build the database"
    _step(step, ["build", "--region", str(city), "--imagery", "sim", "--catalog", str(cat)])
    spec = RegionSpec.make(str(city), None, None, "sim")
    if build_region(spec, cat, SpotterConfig.load(None, {}), workers=2, dask_address=None)["failed"]:
        typer.secho(f"demo step '{step}' failed with exit code 1", fg="red", err=True)
        raise typer.Exit(1)


def _render_sequence(city: Path, seqs: Path, seconds: float) -> Path:
    from spotter.cli.sim import report_sequences
    from spotter.sim.city import load_region
    from spotter.sim.sequences import QueryCamera, write_sequences

    args = ["--city", str(city), "--count", "1", "--seconds", str(seconds), "--gps-sigma", "5"]
    args += ["--seed", str(SEQUENCE_SEED), "--width", "640", "--height", "360", "--out", str(seqs)]
    _step("render a query sequence", ["sim", "sequences", *args])
    sim_city = load_region(str(city))
    cam = QueryCamera(width=640, height=360)
    folders = write_sequences(sim_city, seqs, count=1, seconds=seconds, gps_sigma=5.0, seed=SEQUENCE_SEED, camera=cam)
    report_sequences(folders, seconds, cam, sim_city.layout)
    return sorted(p for p in seqs.iterdir() if p.is_dir())[0]


def _init_repository(cat: Path, root_key: Path) -> Path:
    """The key ceremony: the root key goes to the demo workdir, outside the catalog (docs/devices.md)."""
    from spotter.catalog.tuf_repo import init_repository, is_initialised, tuf_dir

    _step("make the catalog a TUF repository", ["keys", "init", "--catalog", str(cat), "--root-key-out", str(root_key)])
    if is_initialised(cat):
        print(f"{cat} is already a TUF repository (root key {root_key})")
        return tuf_dir(cat) / "root.json"
    root_key.parent.mkdir(parents=True, exist_ok=True)
    root_json = init_repository(cat, root_key)
    print(f"root key written to {root_key} (keep it offline); provision devices with {root_json}")
    return root_json


def _serve_and_sync(cat: Path, around: str, device: Path, root_json: Path) -> None:
    from spotter.catalog.tuf_repo import serve_repository
    from spotter.geo import parse_latlon
    from spotter.tiles.sync import sync_around

    with serve_repository(cat) as url:
        port = url.rstrip("/").rsplit(":", 1)[1]
        _step("serve the repository (in the background)", ["serve", "--catalog", str(cat), "--port", port])
        args = ["--repo", url, "--around", around, "--radius", f"{BUNDLE_RADIUS_M:g}", "--dir", str(device)]
        _step("sync the device store around the start", ["sync", *args, "--root", str(root_json)])
        lat, lon = parse_latlon(around)
        print(sync_around(url, lat, lon, BUNDLE_RADIUS_M, device, root=root_json).summary())


def _bundle(cat: Path, around: str, out: Path) -> None:
    from spotter.cli.build import print_summary
    from spotter.flows.bundle import pack_bundle

    args = ["--catalog", str(cat), "--around", around, "--radius", f"{BUNDLE_RADIUS_M:g}"]
    _step("export an offline bundle (signed by the repository)", ["bundle", *args, "--out", str(out)])
    print_summary(pack_bundle(str(cat), str(out), None, around, BUNDLE_RADIUS_M, None))


def _localize_and_score(db: Path, seq: Path, mode: str, res: Path, trust: BundleTrust | None) -> dict:
    """Localize the sequence against `db` (GPS-free from the default start, the first GPS fix; a bundle verified
    against `trust`) and score it."""
    from spotter.cli.localize import localize_to_files, score_files
    from spotter.config import SpotterConfig

    pred, gt, plot = res / f"{mode}.csv", seq / "gt.csv", res / f"{mode}.png"
    args = ["--db", str(db), "--sequence", str(seq), "--mode", mode, "--out", str(pred)]
    args += ["--root", str(trust.root), "--trusted", str(trust.trusted_dir)] if trust is not None else []
    _step(f"localize ({mode})", ["localize", *args])
    localize_to_files(db, seq, mode, pred, SpotterConfig.load(None), "default", trust)
    _step(f"evaluate ({mode})", ["evaluate", "--pred", str(pred), "--gt", str(gt), "--plot", str(plot), "--json"])
    return score_files(pred, gt, plot).to_dict()


def demo(
    workdir: Path = typer.Option(Path("demo-out"), help="Folder for the demo's city, database and results."),
    seconds: float = typer.Option(40.0, help="Length of the query sequence in seconds (5 FPS)."),
) -> None:
    """Simulate a city, build its database, ship it to a device over TUF, localize a query sequence, score it."""
    from spotter.tiles.bundle import BundleTrust

    if seconds <= 0:
        raise InputError(f"--seconds must be positive, got {seconds}")
    w = workdir
    city, cat, seqs, res, device = w / "city", w / "catalog", w / "sequences", w / "results", w / "device"
    res.mkdir(parents=True, exist_ok=True)
    _simulate_city(city)
    _build(city, cat)
    seq = _render_sequence(city, seqs, seconds)
    start = _first_fix(seq)
    root_json = _init_repository(cat, w / "keys" / "root.pem")
    _serve_and_sync(cat, start, device, root_json)
    _bundle(cat, start, w / "area.bundle")
    scores = {
        "gps": _localize_and_score(w / "area.bundle", seq, "gps", res, BundleTrust(root_json, w / "trusted")),
        "free": _localize_and_score(device, seq, "free", res, None),
    }
    (res / "scores.json").write_text(json.dumps(scores, indent=1))
    typer.secho("\n== results", bold=True)
    cols = ("frames", "APE mean", "APE med", "R@3m", "R@5m", "R@10m", "FPS")
    print(f"{'method':<10} " + " ".join(f"{c:>8}" for c in cols))
    for mode, s in scores.items():
        print(
            f"{NAMES[mode]:<10} {s['frames']:>8} {s['ape_mean']:>8.2f} {s['ape_median']:>8.2f} {s['r3']:>8.2f} "
            f"{s['r5']:>8.2f} {s['r10']:>8.2f} {s['fps']:>8.1f}"
        )
    print(
        f"\noutputs in {w}: city/, catalog/ (a TUF repository), keys/ (its offline root key), device/ (the synced "
        "store), area.bundle, trusted/ (the bundle's verified TUF metadata), sequences/, results/ (CSV, GeoJSON, "
        "TUM, PNG, scores.json)"
    )
