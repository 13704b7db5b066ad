"""Benchmark: bytes a device downloads with `spotter sync` on the first sync, after one tile is rebuilt, and when
nothing changed.

Builds a small catalog of synthetic tiles (random keypoints and descriptors of a real tile's shape, no Prefect
build), makes it a TUF repository, serves it on loopback, syncs a device store around the tiles, rebuilds and
publishes one tile (the catalog re-signs the repository), and re-syncs twice. Writes the raw numbers as JSON.
Usage: python benchmarks/bench_sync.py [--tiles 4] [--viewpoints 40] [--keypoints 1024] [--out docs/bench/sync.json]
"""

from __future__ import annotations

import argparse
import tempfile
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from spotter.bench.machine import write_raw_report
from spotter.catalog import tuf_repo
from spotter.catalog.folder import Catalog, StagedTile
from spotter.catalog.records import record_for_tile
from spotter.geo import Projector, TileKey
from spotter.tiles.schema import VIEWPOINT_FIELDS, TileData, TileGraph
from spotter.tiles.store import write_tile
from spotter.tiles.sync import SyncReport, sync_around

EPSG, SIZE_M, DESC_DIM = 32631, 250, 64


def synthetic_tile(tile_id: str, viewpoints: int, keypoints: int, seed: int) -> TileData:
    """A valid tile with `viewpoints` x `keypoints` random landmarks (what a rebuild with new imagery changes)."""
    rng = np.random.default_rng(seed)
    key = TileKey.parse(tile_id)
    names = np.array([f"v{i}" for i in range(viewpoints)])
    vps = {n: names if k == "U" else np.zeros(viewpoints, k) for n, k in VIEWPOINT_FIELDS.items()}
    vps["capture_date"] = np.array(["2024-05-01"] * viewpoints)
    n = viewpoints * keypoints
    return TileData(
        tile_id=tile_id,
        epsg=EPSG,
        origin=key.origin,
        size_m=key.size_m,
        viewpoints=vps,
        global_desc=rng.normal(size=(viewpoints, 256)).astype(np.float16),
        kp_offsets=np.arange(0, n + 1, keypoints),
        kp_xy=rng.uniform(0, 640, (n, 2)).astype(np.float32),
        kp_desc=rng.normal(size=(n, DESC_DIM)).astype(np.float16),
        kp_xyz=rng.uniform(0, SIZE_M, (n, 3)).astype(np.float32),
        kp_conf=rng.uniform(0, 1, n).astype(np.float32),
        graph=TileGraph(np.array(["a"]), np.zeros((1, 2)), np.zeros((0, 2), np.int32), np.zeros(0, np.float32)),
        attrs={"config_hash": "bench", "codebook_id": "cb", "built_at": datetime.now(UTC).isoformat()},
    )


def publish(cat: Catalog, tile_ids: list[str], viewpoints: int, keypoints: int, seed: int) -> None:
    """Write and publish tiles through the catalog (which re-signs its TUF repository)."""
    staged = []
    for i, tid in enumerate(tile_ids):
        tile = synthetic_tile(tid, viewpoints, keypoints, seed + i)
        path = cat.staging_path(tid, "bench")
        sha = write_tile(tile, path)
        staged.append(StagedTile(path, record_for_tile(tile, sha, path.stat().st_size, "bench", "sim")))
    cat.publish(staged)


def report_dict(rep: SyncReport) -> dict:
    """The numbers of one sync."""
    return {
        "snapshot_version": rep.snapshot_version,
        "tiles_in_range": len(rep.tiles_in_range),
        "tiles_downloaded": rep.downloaded,
        "codebooks_downloaded": rep.codebooks_downloaded,
        "target_bytes": rep.target_bytes,
        "total_bytes": rep.total_bytes,
    }


def run(tiles: int, viewpoints: int, keypoints: int, work: Path) -> dict:
    side = int(np.ceil(np.sqrt(tiles)))
    ids = [f"{EPSG}_{1700 + i % side}_{18300 + i // side}_{SIZE_M}" for i in range(tiles)]
    cat = Catalog.create(work / "catalog")
    np.savez(cat.codebooks_dir / "cb.npz", centers=np.eye(DESC_DIM, dtype=np.float32))
    publish(cat, ids, viewpoints, keypoints, seed=0)
    root_json = tuf_repo.init_repository(cat.root, work / "offline" / "root.pem")
    e0, n0 = TileKey.parse(ids[0]).origin
    lat, lon = (float(v) for v in Projector(EPSG).to_latlon(e0 + side * SIZE_M / 2, n0 + side * SIZE_M / 2))
    radius = side * SIZE_M  # every tile in range
    device = work / "device"
    with tuf_repo.serve_repository(cat.root) as url:
        first = sync_around(url, lat, lon, radius, device, root=root_json)
        publish(cat, ids[:1], viewpoints, keypoints, seed=1000)  # a refresh rebuilds one tile
        changed = sync_around(url, lat, lon, radius, device)
        unchanged = sync_around(url, lat, lon, radius, device)
    tile_bytes = {r.tile_id: r.bytes for r in cat.records()}
    return {
        "tiles": tiles,
        "viewpoints_per_tile": viewpoints,
        "keypoints_per_viewpoint": keypoints,
        "catalog_tile_bytes": sum(tile_bytes.values()),
        "tiles_changed": [ids[0]],
        "changed_tile_bytes": tile_bytes[ids[0]],
        "first_sync": report_dict(first),
        "resync_after_refresh": report_dict(changed),
        "resync_no_change": report_dict(unchanged),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tiles", type=int, default=4)
    ap.add_argument("--viewpoints", type=int, default=40)
    ap.add_argument("--keypoints", type=int, default=1024)
    ap.add_argument("--out", type=Path, default=Path("docs/bench/sync.json"))
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="spotter-bench-sync-") as tmp:
        result = run(args.tiles, args.viewpoints, args.keypoints, Path(tmp))
    for name in ("first_sync", "resync_after_refresh", "resync_no_change"):
        r = result[name]
        print(f"{name}: {len(r['tiles_downloaded'])} tiles, {r['target_bytes']} tile bytes, {r['total_bytes']} in all")
    command = "python benchmarks/bench_sync.py " + " ".join(f"--{k} {v}" for k, v in vars(args).items() if k != "out")
    write_raw_report(args.out, command, result)


if __name__ == "__main__":
    main()
