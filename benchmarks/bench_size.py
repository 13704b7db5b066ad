"""Database size against accuracy: bytes per viewpoint and SpotterGPS APE / R@5 m for re-encoded databases.

Not a test. Takes the xfeat databases that `spotter bench --suite SUITE` built (OUT/worlds/WORLD/db/CITY-xfeat)
and the suite's rendered native sequences (OUT/sequences/SET/seq_*), or with --catalog catalogs that `spotter build`
wrote with the default settings and sequence folders that `spotter sim sequences` wrote; re-writes every tile in
each variant (K keypoints of each viewpoint, descriptors stored as int8 or product-quantised pqM / opqM, geometry
float32, compact fixed point or ray ranges), and localizes every sequence with SpotterGPS against its city's
re-written tiles. The same landmarks in every variant, so the rows differ only in what is stored. Writes the rows
(pooled and per sequence set, with the compressed bytes of each array: kp_desc, kp_xyz, ...) with the machine and
load to --out (docs/bench/size.json).
Which K keypoints (--select): conf, the K of highest lifting confidence (kp_conf); rank, the K the extractor
scored highest (a viewpoint's rows are stored best first); grid, the same ranking spread over a grid of image cells
(each cell's best, then each cell's second best, ...); covis, the keypoints that most of the viewpoint's neighbours
(nearby viewpoints of the tile looking the same way) match to the same 3D point, ties by rank.
Run: .venv/bin/python benchmarks/bench_size.py (--bench OUT [--suite quick|paper] [--world typical]
     [--sequences DIR] | --catalog NAME CATALOG SEQUENCES [--catalog ...]) [--keypoints 0 512 256]
     [--dtypes int8 pq32 pq16] [--geometry float32 compact] [--select conf]
     [--variant K:DTYPE:GEOMETRY:SELECT ...] [--out docs/bench/size.json]
(K = 0 keeps every keypoint; the rows are every combination of the lists, or the --variant rows when given)
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import zipfile
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from spotter.bench.machine import write_raw_report
from spotter.bench.scoring import pooled_scores
from spotter.config import SpotterConfig
from spotter.localize.output import write_all
from spotter.localize.run import build_localizer, frame_inputs
from spotter.localize.sequence import read_sequence
from spotter.localize.tilestore import TileStore, open_source
from spotter.tiles.geometry import GEOMETRIES
from spotter.tiles.schema import TileData
from spotter.tiles.source import TileSource
from spotter.tiles.store import DESCRIPTOR_DTYPES, read_tile, write_tile
from spotter.vision.matching import mutual_nearest

SELECTIONS = ("conf", "rank", "grid", "covis")
GRID_CELL_PX = 80  # grid selection: 8 x 8 cells on a 640 x 640 crop
# covis selection: a viewpoint's neighbours are the COVIS_NEIGHBOURS nearest others of its tile within
# COVIS_RADIUS_M whose heading is within COVIS_HEADING_DEG; a keypoint is confirmed by a neighbour when the two are
# mutual nearest neighbours above the matcher's cosine and their 3D points lie within COVIS_DEVIATION_M
COVIS_NEIGHBOURS, COVIS_RADIUS_M, COVIS_HEADING_DEG, COVIS_DEVIATION_M = 4, 40.0, 45.0, 1.0


def grid_order(xy: np.ndarray, cell_px: float = GRID_CELL_PX) -> np.ndarray:
    """Indices of keypoints xy [N,2] (listed best first) visiting the cells round robin: every cell's best, then
    every cell's second best, ...; ties within a round keep the ranking."""
    cell = np.floor(np.asarray(xy, np.float64) / cell_px).astype(np.int64)
    cell_id = cell[:, 0] * 1_000_003 + cell[:, 1]
    _, inverse = np.unique(cell_id, return_inverse=True)
    round_ = np.zeros(len(xy), np.int64)
    seen: dict[int, int] = {}
    for i, c in enumerate(inverse.tolist()):
        round_[i] = seen.get(c, 0)
        seen[c] = round_[i] + 1
    return np.lexsort((np.arange(len(xy)), round_))


def confirmations(tile: TileData, min_cosine: float) -> np.ndarray:
    """[N] how many of its viewpoint's neighbours confirm each keypoint (see COVIS_* above)."""
    vp = tile.viewpoints
    xy = np.stack([vp["easting"], vp["northing"]], axis=1).astype(np.float64)
    heading = np.asarray(vp["heading"], np.float64)
    desc = tile.kp_desc.astype(np.float32)
    count = np.zeros(len(desc), np.int64)
    for v in range(tile.n_viewpoints):
        dist = np.linalg.norm(xy - xy[v], axis=1)
        turn = np.abs((heading - heading[v] + 180.0) % 360.0 - 180.0)
        near = np.flatnonzero((dist <= COVIS_RADIUS_M) & (turn <= COVIS_HEADING_DEG))
        near = near[near != v][np.argsort(dist[near[near != v]], kind="stable")][:COVIS_NEIGHBOURS]
        sv = tile.keypoint_slice(v)
        for w in near.tolist():
            sw = tile.keypoint_slice(w)
            if sv.stop == sv.start or sw.stop == sw.start:
                continue
            i, j, _ = mutual_nearest(desc[sv] @ desc[sw].T, min_cosine)
            ok = np.linalg.norm(tile.kp_xyz[sv][i] - tile.kp_xyz[sw][j], axis=1) <= COVIS_DEVIATION_M
            count[sv.start + i[ok]] += 1
    return count


def top_keypoints(tile: TileData, k: int, select: str = "conf", min_cosine: float = 0.82) -> TileData:
    """The tile with only k keypoints of each viewpoint, chosen by `select` (see the module text; k = 0 keeps all)."""
    if k <= 0:
        return tile
    covis = confirmations(tile, min_cosine) if select == "covis" else None
    keep, offsets = [], [0]
    for v in range(tile.n_viewpoints):
        sl = tile.keypoint_slice(v)
        idx = np.arange(sl.start, sl.stop)
        if select == "conf":
            order = np.argsort(-tile.kp_conf[sl], kind="stable")
        elif select == "grid":
            order = grid_order(tile.kp_xy[sl])
        elif covis is not None:
            order = np.argsort(-covis[sl], kind="stable")  # the most confirmed first, ties by rank
        else:
            order = np.arange(len(idx))
        best = idx[order[:k]]
        keep.append(np.sort(best))
        offsets.append(offsets[-1] + len(best))
    rows = np.concatenate(keep) if keep else np.zeros(0, np.int64)
    tile.kp_offsets = np.asarray(offsets, np.int64)
    for name in ("kp_xy", "kp_desc", "kp_xyz", "kp_conf"):
        setattr(tile, name, getattr(tile, name)[rows])
    return tile


@dataclass
class VariantSource:
    """A tile source that re-writes each tile of `base` in one storage variant and counts the bytes written."""

    base: TileSource
    keypoints: int
    dtype: str
    geometry: str
    select: str
    folder: Path
    min_cosine: float
    bytes: dict[str, int] = field(default_factory=dict)
    viewpoints: dict[str, int] = field(default_factory=dict)
    array_bytes: Counter = field(default_factory=Counter)

    def tile_ids(self) -> list[str]:
        return self.base.tile_ids()

    def tile_header(self, tile_id: str) -> dict[str, Any]:
        return self.base.tile_header(tile_id)

    def codebook_bytes(self, codebook_id: str) -> bytes:
        return self.base.codebook_bytes(codebook_id)

    def read_tile(self, tile_id: str) -> TileData:
        path = self.folder / f"{tile_id}.zarr.zip"
        if not path.is_file():
            tile = top_keypoints(self.base.read_tile(tile_id), self.keypoints, self.select, self.min_cosine)
            write_tile(tile, path, descriptor_dtype=self.dtype, keypoint_geometry=self.geometry)
            self.bytes[tile_id] = path.stat().st_size
            self.viewpoints[tile_id] = tile.n_viewpoints
            with zipfile.ZipFile(path) as zf:  # compressed bytes per array: 'kp_desc/c/0/0' -> kp_desc
                for info in zf.infolist():
                    self.array_bytes[info.filename.split("/")[0]] += info.compress_size
        return read_tile(path)


@dataclass
class City:
    """One city of the suite: its database, its native sequences and its build settings."""

    db: Path
    sequences: list[Path]
    cfg: SpotterConfig
    label: str = ""  # the name its runs are scored under (default: each sequence's folder, the suite's set name)


@dataclass(frozen=True)
class Variant:
    """One row: how many keypoints per viewpoint (0: all), chosen how, and how descriptors and geometry are stored."""

    keypoints: int
    dtype: str
    geometry: str = "float32"
    select: str = "conf"

    @property
    def name(self) -> str:
        return f"k{self.keypoints}-{self.select}-{self.dtype}-{self.geometry}"


def parse_variant(text: str) -> Variant:
    """'K:DTYPE:GEOMETRY:SELECT' (the last two optional) as a Variant; SystemExit on a malformed one."""
    parts = text.split(":")
    if not 2 <= len(parts) <= 4 or not parts[0].isdigit():
        raise SystemExit(f"bench_size: --variant must be K:DTYPE[:GEOMETRY[:SELECT]], got '{text}'")
    return Variant(int(parts[0]), *parts[1:])


def measure(cities: dict[str, City], variant: Variant, out: Path) -> dict:
    """One variant: every tile of every city re-written, every sequence localized with GPS against its city's tiles,
    the scores pooled over all of them and per sequence set."""
    start = time.perf_counter()
    total_bytes, viewpoints, runs, arrays = 0, 0, {}, Counter()
    for city in cities.values():
        with tempfile.TemporaryDirectory(prefix="spotter-size-") as tmp:
            source = VariantSource(
                open_source(city.db),
                variant.keypoints,
                variant.dtype,
                variant.geometry,
                variant.select,
                Path(tmp),
                city.cfg.features.mnn_min_cosine,
            )
            for tid in source.tile_ids():
                source.read_tile(tid)
            for seq in city.sequences:
                store = TileStore(source, city.cfg.localizer.tile_cache_size)
                sequence = read_sequence(seq)
                loc = build_localizer(store, sequence, "gps", city.cfg)
                results = [loc.process(f) for f in frame_inputs(sequence, store.epsg, loc.K)]
                set_name = city.label or seq.parent.name
                csv = out / variant.name / f"{set_name}-{seq.name}.csv"
                write_all(csv, results, store.epsg)
                runs.setdefault(set_name, []).append((csv, seq / "gt.csv"))
            total_bytes += sum(source.bytes.values())
            viewpoints += sum(source.viewpoints.values())
            arrays += source.array_bytes
    keys = ("ape_mean", "ape_median", "r3", "r5", "r10", "with_estimate", "frames")
    row = {
        "keypoints_per_viewpoint": variant.keypoints or "all",
        "selection": variant.select if variant.keypoints else "all",
        "descriptor_dtype": variant.dtype,
        "keypoint_geometry": variant.geometry,
        "bytes": total_bytes,
        "viewpoints": viewpoints,
        "bytes_per_viewpoint": total_bytes / max(viewpoints, 1),
        "array_bytes_per_viewpoint": {k: round(v / max(viewpoints, 1), 1) for k, v in sorted(arrays.items())},
        **{k: v for k, v in pooled_scores([r for rs in runs.values() for r in rs]).items() if k in keys},
        "per_set": {s: {k: v for k, v in pooled_scores(rs).items() if k in keys} for s, rs in runs.items()},
        "seconds": round(time.perf_counter() - start, 1),
    }
    print(json.dumps(row), flush=True)
    return row


def _sequences(folder: Path) -> list[Path]:
    return sorted(p for p in folder.glob("seq_*") if (p / "gt.csv").is_file())


def suite_cities(args: argparse.Namespace) -> dict[str, City]:
    """The cities of a `spotter bench` folder: each city's database of the world and its native sequence sets."""
    from spotter.bench.suites import get_suite

    suite = get_suite(args.suite)
    seq_root = args.sequences or args.bench / "sequences"
    cities: dict[str, City] = {}
    for set_name, spec in suite["sequences"].items():
        city = spec["city"]
        db = args.bench / "worlds" / args.world / "db" / f"{city}-xfeat"
        sequences = _sequences(seq_root / set_name)
        if not (db / "catalog.json").is_file() or not sequences:
            raise SystemExit(f"bench_size: no database at {db} or no sequences under {seq_root / set_name}")
        if city not in cities:
            cities[city] = City(db, [], SpotterConfig().override(suite["cities"][city]["build"] or {}))
        cities[city].sequences += sequences
    return cities


def catalog_cities(specs: list[list[str]]) -> dict[str, City]:
    """Cities from --catalog NAME CATALOG SEQUENCES triples (databases built with the default settings)."""
    cities: dict[str, City] = {}
    for name, db, seqs in specs:
        sequences = _sequences(Path(seqs))
        if not (Path(db) / "catalog.json").is_file() or not sequences or name in cities:
            raise SystemExit(f"bench_size: no catalog at {db}, no sequences under {seqs}, or '{name}' twice")
        cities[name] = City(Path(db), sequences, SpotterConfig(), name)
    return cities


def main() -> None:

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bench", type=Path, help="a `spotter bench` output folder")
    ap.add_argument(
        "--catalog",
        nargs=3,
        action="append",
        default=[],
        metavar=("NAME", "CATALOG", "SEQUENCES"),
        help="in place of --bench: a catalog built with the default settings and a folder of its sequences",
    )
    ap.add_argument("--suite", default="quick", help="the suite that folder holds (its cities and sequence sets)")
    ap.add_argument("--world", default="typical")
    ap.add_argument("--sequences", type=Path, help="the rendered sequence sets (default: BENCH/sequences)")
    ap.add_argument("--keypoints", type=int, nargs="+", default=[0, 512, 256])
    ap.add_argument("--dtypes", nargs="+", default=["int8", "pq32", "pq16"])
    ap.add_argument("--geometry", nargs="+", default=["float32"], choices=GEOMETRIES)
    ap.add_argument("--select", default="conf", choices=SELECTIONS, help="which K keypoints a variant keeps")
    ap.add_argument("--variant", nargs="+", default=[], help="rows K:DTYPE:GEOMETRY:SELECT (replace the lists)")
    ap.add_argument("--out", type=Path, default=Path("docs/bench/size.json"))
    args = ap.parse_args()
    variants = [parse_variant(v) for v in args.variant] or [
        Variant(k, d, g, args.select) for k in args.keypoints for d in args.dtypes for g in args.geometry
    ]
    for v in variants:
        if v.geometry not in GEOMETRIES or v.select not in SELECTIONS or v.dtype not in DESCRIPTOR_DTYPES:
            raise SystemExit(f"bench_size: variant '{v.name}' names an unknown dtype, geometry or selection")
    if (args.bench is None) == (not args.catalog):
        raise SystemExit("bench_size: give either --bench or --catalog")
    cities = catalog_cities(args.catalog) if args.catalog else suite_cities(args)
    command = "python benchmarks/bench_size.py " + " ".join(sys.argv[1:])
    report = {
        "suite": None if args.catalog else args.suite,
        "world": args.world,
        "databases": {c: str(city.db) for c, city in cities.items()},
        "sequences": sum(len(city.sequences) for city in cities.values()),
        "sequence_folders": sorted({str(s.parent) for city in cities.values() for s in city.sequences}),
        "variants": [v.name for v in variants],
        "rows": [],
    }
    with tempfile.TemporaryDirectory(prefix="spotter-size-runs-") as runs:
        for v in variants:  # the report is re-written after every row, so a stopped run keeps the rows it finished
            report["rows"].append(measure(cities, v, Path(runs)))
            report["complete"] = len(report["rows"]) == len(variants)
            write_raw_report(args.out, command, report)


if __name__ == "__main__":
    main()
