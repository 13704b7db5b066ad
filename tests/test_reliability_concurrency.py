"""Two `spotter build` processes publishing into one catalog at the same time lose no record and no region."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from spotter.catalog.folder import Catalog
from spotter.fileio import sha256_file

SMALL = {
    "sampling": {"spacing_m": 150.0, "views_segment": 1, "views_intersection": 1},
    "imagery": {"width": 160, "height": 120},
    "features": {"backend": "sift", "db_max_keypoints": 96},
    "global_desc": {"clusters": 4, "pca_dim": 0, "codebook_samples": 400, "codebook_images": 4},
    "tiles": {"size_m": 150.0},
}


@pytest.mark.slow
def test_two_builds_publishing_to_one_catalog_at_once(tmp_path):
    root = tmp_path / "cat"
    Catalog.create(root)
    (tmp_path / "small.json").write_text(json.dumps(SMALL))
    env = {**os.environ, "PREFECT_SERVER_ANALYTICS_ENABLED": "false", "TMPDIR": str(tmp_path)}
    env.pop("PREFECT_API_URL", None)
    spotter = str(Path(sys.executable).with_name("spotter"))
    procs = {}
    for region in ("eixample", "oldtown"):
        cmd = [
            spotter,
            "build",
            "--region",
            region,
            "--catalog",
            str(root),
            "--workers",
            "1",
            "--config",
            str(tmp_path / "small.json"),
        ]
        out = open(tmp_path / f"{region}.out", "wb")  # noqa: SIM115 - closed below, after the process ends
        err = open(tmp_path / f"{region}.err", "wb")  # noqa: SIM115
        procs[region] = (subprocess.Popen(cmd, env=env, stdout=out, stderr=err), out, err)
    summaries = {}
    for region, (proc, out, err) in procs.items():
        try:
            proc.wait(900)
        except subprocess.TimeoutExpired:
            for other, _, _ in procs.values():
                other.kill()
            raise AssertionError(f"the {region} build did not finish in 900 s: {err.name}") from None
        finally:
            out.close()
            err.close()
        stderr = (tmp_path / f"{region}.err").read_text()
        assert proc.returncode == 0, stderr[-2000:]
        # what the user sees of a successful build: progress and INFO lines, no traceback, no ERROR line (the
        # local cluster is closed workers first, so none of them outlives the scheduler and fails a heartbeat)
        assert "Traceback" not in stderr and "ERROR" not in stderr, stderr[-2000:]
        summaries[region] = json.loads((tmp_path / f"{region}.out").read_text())
    cat = Catalog.open(root)
    recs = cat.records()
    built = {r: sorted(b["tile_id"] for b in s["built"]) for r, s in summaries.items()}
    assert all(built.values()) and set(built["eixample"]).isdisjoint(built["oldtown"])
    # every tile either build published is in the catalog, under its own region
    assert sorted(r.tile_id for r in recs) == sorted(built["eixample"] + built["oldtown"])
    assert all(r.tile_id in built[r.region] for r in recs)
    # one version per publish, none lost or repeated, and the history lists each exactly once
    n = len(recs)
    info = cat.info()
    assert info["version"] == n and sorted(r.version for r in recs) == list(range(1, n + 1))
    assert sorted(t for h in info["history"] for t in h["tiles"]) == sorted(r.tile_id for r in recs)
    assert sorted(info["regions"]) == ["eixample", "oldtown"]  # neither set_region overwrote the other
    for name, entry in info["regions"].items():
        assert (root / "codebooks" / f"{entry['codebook_id']}.npz").is_file()
        assert {r.codebook_id for r in recs if r.region == name} == {entry["codebook_id"]}
    assert cat.verify() == []
    assert all(sha256_file(cat.tile_path(r.tile_id)) == r.sha256 for r in recs)
