"""Database size against accuracy: bytes per viewpoint and SpotterGPS APE / R@5 m for re-encoded databases.

Not a test. Takes the xfeat databases that `spotter bench --suite SUITE` built (OUT/worlds/WORLD/db/CITY-xfeat)
and the suite's rendered native sequences (OUT/sequences/SET/seq_*), re-writes every tile in each variant (the K
highest-scoring keypoints of each viewpoint, descriptors stored as int8 or product-quantised pqM), and localizes
every native sequence with SpotterGPS against its city's re-written tiles. The same landmarks in every variant, so
the rows differ only in what is stored. Writes the rows (pooled and per sequence set) with the machine and load to
--out (docs/bench/size.json).
Run: .venv/bin/python benchmarks/bench_size.py --bench OUT [--suite quick|paper] [--world typical]
     [--keypoints 0 512 256] [--dtypes int8 pq32 pq16] [--out docs/bench/size.json]   (K = 0 keeps every keypoint)
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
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
from spotter.tiles.schema import TileData
from spotter.tiles.source import TileSource
from spotter.tiles.store import read_tile, write_tile


def top_keypoints(tile: TileData, k: int) -> TileData:
    """The tile with only the k highest-scoring keypoints of each viewpoint (k = 0 keeps all)."""
    if k <= 0:
        return tile
    keep, offsets = [], [0]
    for v in range(tile.n_viewpoints):
        sl = tile.keypoint_slice(v)
        idx = np.arange(sl.start, sl.stop)
        best = idx[np.argsort(-tile.kp_conf[sl], kind="stable")[:k]]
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
    folder: Path
    bytes: dict[str, int] = field(default_factory=dict)
    viewpoints: dict[str, int] = field(default_factory=dict)

    def tile_ids(self) -> list[str]:
        return self.base.tile_ids()

    def tile_header(self, tile_id: str) -> dict[str, Any]:
        return self.base.tile_header(tile_id)

    def codebook_bytes(self, codebook_id: str) -> bytes:
        return self.base.codebook_bytes(codebook_id)

    def read_tile(self, tile_id: str) -> TileData:
        path = self.folder / f"{tile_id}.zarr.zip"
        if not path.is_file():
            tile = top_keypoints(self.base.read_tile(tile_id), self.keypoints)
            write_tile(tile, path, descriptor_dtype=self.dtype)
            self.bytes[tile_id] = path.stat().st_size
            self.viewpoints[tile_id] = tile.n_viewpoints
        return read_tile(path)


@dataclass
class City:
    """One city of the suite: its database, its native sequences and its build settings."""

    db: Path
    sequences: list[Path]
    cfg: SpotterConfig


def measure(cities: dict[str, City], keypoints: int, dtype: str, out: Path) -> dict:
    """One variant: every tile of every city re-written, every sequence localized with GPS against its city's tiles,
    the scores pooled over all of them and per sequence set."""
    total_bytes, viewpoints, runs = 0, 0, {}
    for city in cities.values():
        with tempfile.TemporaryDirectory(prefix="spotter-size-") as tmp:
            source = VariantSource(open_source(city.db), keypoints, dtype, Path(tmp))
            for tid in source.tile_ids():
                source.read_tile(tid)
            for seq in city.sequences:
                store = TileStore(source, city.cfg.localizer.tile_cache_size)
                sequence = read_sequence(seq)
                loc = build_localizer(store, sequence, "gps", city.cfg)
                results = [loc.process(f) for f in frame_inputs(sequence, store.epsg, loc.K)]
                csv = out / f"k{keypoints}-{dtype}" / f"{seq.parent.name}-{seq.name}.csv"
                write_all(csv, results, store.epsg)
                runs.setdefault(seq.parent.name, []).append((csv, seq / "gt.csv"))
            total_bytes += sum(source.bytes.values())
            viewpoints += sum(source.viewpoints.values())
    keys = ("ape_mean", "ape_median", "r3", "r5", "r10", "with_estimate", "frames")
    row = {
        "keypoints_per_viewpoint": keypoints or "all",
        "descriptor_dtype": dtype,
        "bytes": total_bytes,
        "viewpoints": viewpoints,
        "bytes_per_viewpoint": total_bytes / max(viewpoints, 1),
        **{k: v for k, v in pooled_scores([r for rs in runs.values() for r in rs]).items() if k in keys},
        "per_set": {s: {k: v for k, v in pooled_scores(rs).items() if k in keys} for s, rs in runs.items()},
    }
    print(json.dumps(row), flush=True)
    return row


def main() -> None:
    from spotter.bench.suites import get_suite

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bench", type=Path, required=True, help="a `spotter bench` output folder")
    ap.add_argument("--suite", default="quick", help="the suite that folder holds (its cities and sequence sets)")
    ap.add_argument("--world", default="typical")
    ap.add_argument("--keypoints", type=int, nargs="+", default=[0, 512, 256])
    ap.add_argument("--dtypes", nargs="+", default=["int8", "pq32", "pq16"])
    ap.add_argument("--out", type=Path, default=Path("docs/bench/size.json"))
    args = ap.parse_args()
    suite = get_suite(args.suite)
    cities: dict[str, City] = {}
    for set_name, spec in suite["sequences"].items():
        city = spec["city"]
        db = args.bench / "worlds" / args.world / "db" / f"{city}-xfeat"
        sequences = sorted(p for p in (args.bench / "sequences" / set_name).glob("seq_*") if (p / "gt.csv").is_file())
        if not (db / "catalog.json").is_file() or not sequences:
            raise SystemExit(f"bench_size: no database at {db} or no sequences under {args.bench / 'sequences'}")
        if city not in cities:
            cities[city] = City(db, [], SpotterConfig().override(suite["cities"][city]["build"] or {}))
        cities[city].sequences += sequences
    with tempfile.TemporaryDirectory(prefix="spotter-size-runs-") as runs:
        rows = [measure(cities, k, d, Path(runs)) for k in args.keypoints for d in args.dtypes]
    command = "python benchmarks/bench_size.py " + " ".join(sys.argv[1:])
    report = {
        "suite": args.suite,
        "world": args.world,
        "databases": {c: str(city.db.relative_to(args.bench)) for c, city in cities.items()},
        "sequences": sum(len(city.sequences) for city in cities.values()),
        "rows": rows,
    }
    write_raw_report(args.out, command, report)


if __name__ == "__main__":
    main()
