"""`spotter localize|evaluate`: the device-side commands (no Prefect, Dask or osmnx imported)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import TYPE_CHECKING

import typer

from spotter.errors import InputError
from spotter.profiles import PROFILE_DEFAULT, PROFILE_HELP

if TYPE_CHECKING:
    from spotter.config import SpotterConfig
    from spotter.eval.metrics import Scores
    from spotter.localize.start import Start
    from spotter.tiles.bundle import BundleTrust


def localize_to_files(
    db: str | Path,
    sequence: Path,
    mode: str,
    out: Path,
    cfg: SpotterConfig,
    start: str | Start = "default",
    trust: BundleTrust | None = None,
) -> None:
    """Localize a sequence with a live progress bar, write the trajectory files and print what was written
    (`localize` and the demo); GPS-free, print which start it used first."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from spotter.localize.output import write_all
    from spotter.localize.run import localize_sequence
    from spotter.localize.sequence import read_sequence
    from spotter.localize.start import resolve_start

    seq = read_sequence(sequence)
    n_frames = len(seq.frames)
    if mode == "free":
        start = resolve_start(start, seq)
        print(f"GPS-free {start.describe()}")
    t0 = time.perf_counter()
    with Progress(
        TextColumn("localize {task.fields[mode]}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[fps]:.1f} FPS"),
        TextColumn("{task.fields[status]}"),
        TimeElapsedColumn(),
        transient=True,
    ) as progress:
        task = progress.add_task("frames", total=n_frames, mode=mode, fps=0.0, status="")
        done = [0]

        def on_frame(res) -> None:
            done[0] += 1
            fps = done[0] / max(time.perf_counter() - t0, 1e-9)
            progress.update(task, advance=1, fps=fps, status=res.status)

        results, epsg = localize_sequence(db, sequence, mode, cfg, start, on_frame, trust)
    paths = write_all(out, results, epsg)
    ok = sum(r.status == "localized" for r in results)
    wall = time.perf_counter() - t0
    print(
        f"localized {ok}/{len(results)} frames ({len(results) / max(wall, 1e-9):.1f} FPS end to end); "
        f"wrote {paths['csv']}, {paths['geojson'].name}, {paths['tum'].name}"
    )


def localize(
    db: str = typer.Option(
        ..., help="Catalog folder or URL (s3://bucket/prefix), bundle file, or device store (`spotter sync`)."
    ),
    sequence: Path = typer.Option(..., help="Sequence folder (camera.json, frames.csv, frames/)."),
    mode: str = typer.Option("gps", help="gps (SpotterGPS) | free (Spotter, GPS-free)."),
    out: Path = typer.Option(..., help="Trajectory CSV to write (GeoJSON and TUM files beside it)."),
    start: str = typer.Option(
        None,
        help="GPS-free start: LAT,LON[,SIGMA_M] of the first frame (σ in metres, 20 if left out), or 'none' for a "
        "kidnapped start with no prior; default: the sequence's first GPS fix with its σ (none without GPS).",
    ),
    config: Path = typer.Option(None, help="YAML configuration file."),
    profile: str = typer.Option(PROFILE_DEFAULT, help=PROFILE_HELP),
    root: Path = typer.Option(
        None, help="With a bundle: the repository's root.json (given out of band) it is verified against."
    ),
    trusted: Path = typer.Option(
        None,
        help="With a bundle: the folder of TUF metadata this device trusts (initialised from --root); a bundle "
        "older than what it has seen is refused, a newer one is remembered there.",
    ),
) -> None:
    """Localize every frame of a sequence against a database."""
    from spotter.config import SpotterConfig
    from spotter.localize.engine import MODES
    from spotter.localize.start import parse_start
    from spotter.tiles.bundle import BundleTrust

    if mode not in MODES:
        raise InputError(f"--mode must be one of {', '.join(MODES)}, got '{mode}'")
    if start is not None and mode != "free":
        raise InputError("--start applies to --mode free (GPS mode starts from each frame's GPS fix)")
    if out.suffix.lower() != ".csv":
        raise InputError(f"--out must be a .csv file, got {out}")
    cfg = SpotterConfig.load(config, None, profile)
    trust = BundleTrust(root, trusted) if root is not None or trusted is not None else None
    localize_to_files(db, sequence, mode, out, cfg, parse_start(start), trust)


def score_files(pred: Path, gt: Path, plot: Path | None = None) -> Scores:
    """Score a trajectory CSV against gt.csv, drawing the trajectories to `plot` when given (`evaluate`, the demo)."""
    from spotter.eval.footprints import find_footprints
    from spotter.eval.metrics import frame_errors, score
    from spotter.eval.trajectory import read_trajectory
    from spotter.localize.sequence import read_ground_truth

    rows = read_trajectory(pred)
    truth = read_ground_truth(gt)
    scores = score(rows, truth)
    if plot is not None:
        from spotter.eval.plot import plot_trajectories

        plot_trajectories(plot, rows, frame_errors(rows, truth), find_footprints(gt, rows[0].epsg))
    return scores


def evaluate(
    pred: Path = typer.Option(..., help="Trajectory CSV from `spotter localize`."),
    gt: Path = typer.Option(..., help="Ground truth gt.csv."),
    plot: Path = typer.Option(None, help="PNG of the trajectories to write."),
    json_out: bool = typer.Option(False, "--json", help="Print JSON."),
) -> None:
    """Score a trajectory: APE per frame, mean/median APE, recall at 3/5/10 m, FPS."""
    scores = score_files(pred, gt, plot)
    if json_out:
        print(json.dumps(scores.to_dict()))
        return

    def fmt(v, unit=""):
        return "n/a" if v is None else f"{v:.3f}{unit}"

    print(
        f"frames {scores.frames} (with estimate {scores.frames_with_estimate})  "
        f"APE mean {fmt(scores.ape_mean, ' m')}  median {fmt(scores.ape_median, ' m')}  "
        f"R@3 {scores.r3:.3f}  R@5 {scores.r5:.3f}  R@10 {scores.r10:.3f}  FPS {fmt(scores.fps)}"
    )
