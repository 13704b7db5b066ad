"""Identity of weights: checksums of files and model folders in the config hash, tile attributes and catalog
records; the localizer's one-line refusal of tiles built with other weights or another codebook."""

from __future__ import annotations

import io
import json

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from spotter.catalog.geoparquet import read_records, records_to_table
from spotter.catalog.records import record_for_tile
from spotter.config import SpotterConfig
from spotter.errors import InputError
from spotter.fileio import sha256_file
from spotter.tiles.identity import check_tile_identity
from spotter.vision.matching import LightGlueMatcher, matcher_from_config
from spotter.weights import localizer_weights, path_sha256, weights_identity
from tests.checkpoints import lightglue_checkpoint, netvlad_checkpoint
from tests.test_catalog import make_tile


def test_path_sha256_of_files_and_folders(tmp_path):
    f = tmp_path / "w.pt"
    f.write_bytes(b"abc")
    assert path_sha256(f) == sha256_file(f) == "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
    folder = tmp_path / "model"
    (folder / "sub").mkdir(parents=True)
    (folder / "config.json").write_text("{}")
    (folder / "sub" / "model.safetensors").write_bytes(b"x")
    before = path_sha256(folder)
    (folder / "sub" / "model.safetensors").write_bytes(b"y")
    assert path_sha256(folder) != before and len(before) == 64
    with pytest.raises(InputError, match="^weights not found: .*nope$"):
        path_sha256(tmp_path / "nope")


def test_config_hash_follows_the_weights_content(tmp_path):
    a, b = netvlad_checkpoint(tmp_path / "a.pth", seed=0), netvlad_checkpoint(tmp_path / "b.pth", seed=1)
    cfg_a = SpotterConfig().override({"global_desc": {"backend": "netvlad", "weights_path": str(a)}})
    cfg_b = SpotterConfig().override({"global_desc": {"backend": "netvlad", "weights_path": str(b)}})
    ids = weights_identity(cfg_a)
    assert ids["global"] == sha256_file(a) and set(ids) == {"features", "global"}  # xfeat's wheel file counts too
    assert cfg_a.hash() != cfg_b.hash()
    b.write_bytes(a.read_bytes())  # the same bytes under another name: the same database
    assert weights_identity(cfg_b) == ids
    sift = SpotterConfig().override({"features": {"backend": "sift"}})
    assert weights_identity(sift) == {}
    roles = weights_identity(
        SpotterConfig().override(
            {"lift": {"mask": "langsam", "langsam_detector": str(tmp_path), "depth": "depthmap", "depth_model": str(a)}}
        )
    )
    assert roles["mask_detector"] == path_sha256(tmp_path) and roles["depth_model"] == sha256_file(a)


def test_lightglue_weights_come_from_the_config(tmp_path):
    lg = lightglue_checkpoint(tmp_path / "sp_lightglue.pth")
    fcfg = (
        SpotterConfig()
        .override({"features": {"backend": "superpoint", "matcher": "lightglue", "matcher_weights_path": str(lg)}})
        .features
    )
    assert isinstance(matcher_from_config(fcfg), LightGlueMatcher)
    assert localizer_weights(fcfg, SpotterConfig().global_desc) == {"matcher": sha256_file(lg)}


def test_tiles_built_with_other_weights_are_refused():
    attrs = {
        "tile_id": "32631_1_2_250",
        "weights_sha256": {"features": "a" * 64, "global": "b" * 64},
        "codebook_id": "",
    }
    check_tile_identity(attrs, {"features": "a" * 64, "matcher": "c" * 64})  # a role the tile lacks is not judged
    with pytest.raises(
        InputError,
        match=r"^tile 32631_1_2_250 was built with other global weights \(sha256 bbbbbbbbbbbb\) than this "
        r"localizer's \(dddddddddddd\); use the weights the database was built with$",
    ):
        check_tile_identity(attrs, {"features": "a" * 64, "global": "d" * 64})


def test_records_carry_the_weights_and_old_catalogs_still_read():
    tile = make_tile("32631_1_2_250")
    tile.attrs["weights_sha256"] = {"global": "b" * 64, "features": "a" * 64}
    rec = record_for_tile(tile, "0" * 64, 10, "r", "sim")
    assert json.loads(rec.weights_sha256) == {"features": "a" * 64, "global": "b" * 64}
    table = records_to_table([rec])
    buf = io.BytesIO()
    pq.write_table(table.drop_columns(["weights_sha256"]), buf)  # a catalog written before the column existed
    buf.seek(0)
    (old,) = read_records(buf)
    assert old.weights_sha256 == "" and old.tile_id == rec.tile_id
    assert table.schema.field("weights_sha256").type == pa.string()
