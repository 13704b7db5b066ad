"""The folder provider: posed photos written here, read back with exact intrinsics and poses; bad rows fail."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np
import pytest

from spotter.camera import Pose
from spotter.errors import InputError
from spotter.geo import tile_id
from spotter.imagery.base import FetchError, Viewpoint
from spotter.imagery.folder import COLUMNS, FolderProvider

EPSG = 32635
# name, (easting, northing, up), heading, pitch, roll, (fx, fy, cx, cy)
PHOTOS = [
    ("a.png", (385512.25, 6672101.5, 1.6), 30.0, 5.0, 0.0, (250.0, 250.0, 160.0, 120.0)),
    ("b.png", (385530.0, 6672120.125, 2.5), 275.5, -3.0, 2.0, (300.5, 299.5, 158.25, 121.75)),
    ("c.png", (385760.0, 6672300.0, 1.2), 180.0, 0.0, -1.5, (280.0, 280.0, 160.0, 120.0)),
]


def _write_folder(root: Path, rows: list[dict] | None = None) -> Path:
    (root / "images").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    if rows is None:
        rows = []
        for name, C, heading, pitch, roll, (fx, fy, cx, cy) in PHOTOS:
            R = Pose.from_heading(C, heading, pitch, roll).R
            row = {
                "image": name,
                "width": 320,
                "height": 240,
                "fx": fx,
                "fy": fy,
                "cx": cx,
                "cy": cy,
                "epsg": EPSG,
                "easting": C[0],
                "northing": C[1],
                "up": C[2],
            }
            row.update({f"r{i}{j}": repr(float(R[i, j])) for i in range(3) for j in range(3)})
            rows.append(row)
            cv2.imwrite(str(root / "images" / name), rng.integers(0, 255, (240, 320, 3), dtype=np.uint8))
    with open(root / "poses.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0].keys()))
        w.writeheader()
        w.writerows(rows)
    return root


def _rows(root: Path) -> list[dict]:
    with open(root / "poses.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def test_reads_posed_photos_exactly(tmp_path):
    root = _write_folder(tmp_path / "photos")
    prov = FolderProvider(root)
    assert prov.name == "folder" and prov.epsg == EPSG
    vps = prov.viewpoints()
    assert [v.sample_id for v in vps] == ["a", "b", "c"]
    for vp, (name, C, heading, pitch, roll, (fx, fy, cx, cy)) in zip(vps, PHOTOS, strict=True):
        assert vp.heading_deg == pytest.approx(heading, abs=1e-9)
        assert vp.pitch_deg == pytest.approx(pitch, abs=1e-9)
        assert (vp.easting, vp.northing) == (C[0], C[1])
        assert (vp.width, vp.height) == (320, 240) and not vp.is_intersection
        assert vp.fov_deg == pytest.approx(2 * np.degrees(np.arctan(160.0 / fx)))
        assert vp.tile_id == tile_id(EPSG, C[0], C[1], 250.0)
        crop = prov.fetch(vp)
        K = crop.camera.K
        assert (K.width, K.height, K.fx, K.fy, K.cx, K.cy) == (320, 240, fx, fy, cx, cy)
        expected = Pose.from_heading(C, heading, pitch, roll)
        assert np.array_equal(crop.camera.pose.R, expected.R)
        assert np.array_equal(crop.camera.pose.C, np.asarray(C))
        bgr = cv2.imread(str(root / "images" / name))
        assert crop.image.shape == (240, 320, 3) and np.array_equal(crop.image, bgr[..., ::-1])
        # the camera really is that camera: a point 10 m ahead projects to the principal point
        ahead = np.asarray(C) + 10.0 * expected.R[2]
        uv, z = crop.camera.project(ahead[None])
        assert uv[0] == pytest.approx([cx, cy]) and z[0] == pytest.approx(10.0)
    assert FolderProvider(root, tile_size_m=100.0).viewpoints()[2].tile_id == tile_id(EPSG, 385760.0, 6672300.0, 100)
    other = Viewpoint("zzz", 0.0, 0.0, 0.0, 0.0, 90.0, 320, 240, False)
    with pytest.raises(FetchError) as exc:
        prov.fetch(other)
    assert exc.value.reason == "unknown_viewpoint"


def _error(root: Path, mutate) -> str:
    rows = _rows(_write_folder(root))
    mutate(rows)
    _write_folder(root, rows)
    with pytest.raises(InputError) as exc:
        FolderProvider(root)
    return str(exc.value)


def test_bad_rows_name_file_and_line(tmp_path):
    csvp = tmp_path / "x" / "poses.csv"

    def setv(i, col, value):
        return lambda rows: rows[i].__setitem__(col, value)

    assert _error(tmp_path / "x", setv(1, "fx", "abc")) == f"{csvp}: line 3: column 'fx' is not a number: 'abc'"
    assert _error(tmp_path / "x", setv(0, "up", "nan")) == f"{csvp}: line 2: column 'up' is not finite: 'nan'"
    assert _error(tmp_path / "x", setv(0, "width", "32.5")) == (
        f"{csvp}: line 2: column 'width' must be a whole number >= 1, got '32.5'"
    )
    assert _error(tmp_path / "x", setv(2, "r00", "0.5")).startswith(
        f"{csvp}: line 4: rotation r00..r22 is not orthonormal (max |R R^T - I| = "
    )
    assert _error(tmp_path / "x", setv(0, "image", "missing.png")) == (
        f"{csvp}: line 2: image file not found: images/missing.png"
    )
    assert _error(tmp_path / "x", setv(1, "image", "a.png")) == f"{csvp}: line 3: image a.png is listed twice"
    assert _error(tmp_path / "x", setv(1, "epsg", "32634")) == (
        f"{csvp}: photos use several EPSG codes (32634, 32635); use one"
    )
    assert _error(tmp_path / "x", setv(0, "epsg", "999999")) == f"{csvp}: line 2: unknown EPSG code 999999"
    assert _error(tmp_path / "x", setv(0, "fy", "0")) == f"{csvp}: line 2: focal lengths fx, fy must be positive"

    def reflect(rows):
        for j in range(3):
            rows[0][f"r0{j}"] = repr(-float(rows[0][f"r0{j}"]))

    assert _error(tmp_path / "x", reflect) == f"{csvp}: line 2: rotation r00..r22 is a reflection (det < 0)"


def test_bad_folders(tmp_path):
    with pytest.raises(InputError, match=r"^imagery folder not found: .*nowhere$"):
        FolderProvider(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match=r"^.*empty: no poses.csv \(a posed-photo folder holds images/ and"):
        FolderProvider(tmp_path / "empty")
    (tmp_path / "cols").mkdir()
    (tmp_path / "cols" / "poses.csv").write_text("image,width,height\n")
    with pytest.raises(InputError) as exc:
        FolderProvider(tmp_path / "cols")
    assert str(exc.value) == f"{tmp_path / 'cols' / 'poses.csv'}: missing columns: " + ", ".join(COLUMNS[3:])
    (tmp_path / "none").mkdir()
    (tmp_path / "none" / "poses.csv").write_text(",".join(COLUMNS) + "\n")
    with pytest.raises(InputError, match=r"poses.csv: no photos listed$"):
        FolderProvider(tmp_path / "none")


def test_unreadable_or_resized_image_fails_at_fetch(tmp_path):
    root = _write_folder(tmp_path / "p")
    prov = FolderProvider(root)
    vps = prov.viewpoints()
    (root / "images" / "a.png").write_bytes(b"not a png")
    with pytest.raises(InputError, match=r"poses.csv: line 2: cannot read image .*a.png$"):
        prov.fetch(vps[0])
    cv2.imwrite(str(root / "images" / "b.png"), np.zeros((100, 200, 3), np.uint8))
    with pytest.raises(InputError, match=r"line 3: image b.png is 200x100 but poses.csv says 320x240$"):
        prov.fetch(vps[1])


def test_registry_builds_providers_by_spec(tmp_path):
    from spotter.config import SpotterConfig
    from spotter.imagery import PROVIDERS, make_provider

    assert PROVIDERS.names() == ("sim", "gsv", "mapillary", "folder")
    root = _write_folder(tmp_path / "p")
    cfg = SpotterConfig().override({"tiles": {"size_m": 100.0}})
    prov = make_provider(f"folder:{root}", cfg=cfg)
    assert isinstance(prov, FolderProvider) and prov.tile_size_m == 100.0
    assert make_provider(f"folder:{root}", epsg=EPSG).epsg == EPSG
    cases = {
        "street": "unknown imagery backend 'street' (choose from sim, gsv, mapillary, folder)",
        "gsv:x": "imagery backend 'gsv' takes no option 'path' (it takes: none)",
        "folder:": "imagery 'folder' needs a path: folder:PATH",
        "sim": "imagery 'sim' needs a simulated city (use --region, not --osm)",
        "gsv": "imagery 'gsv' needs the region's EPSG code",
    }
    for spec, msg in cases.items():
        with pytest.raises(InputError) as exc:
            make_provider(spec)
        assert str(exc.value) == msg
    with pytest.raises(InputError) as exc:
        make_provider(f"folder:{root}", epsg=32634)
    assert str(exc.value) == f"imagery folder {root} is in EPSG:32635 but the region is in EPSG:32634"


def _write_colmap(root: Path, georef_names: list[str], model: str = "PINHOLE", params: str = "250 250 160 120"):
    """A COLMAP text model of PHOTOS in a made-up frame: X_model = R_g^T (X - t_g) / s."""
    from scipy.spatial.transform import Rotation

    s_g = 0.25
    R_g = Rotation.from_euler("zyx", [40.0, 5.0, -3.0], degrees=True).as_matrix()
    t_g = np.array([385400.0, 6672000.0, 0.5])
    (root / "images").mkdir(parents=True, exist_ok=True)
    (root / "sparse" / "0").mkdir(parents=True)
    (root / "sparse" / "0" / "cameras.txt").write_text(f"# Camera list\n1 {model} 320 240 {params}\n")
    lines = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
    ]
    rng = np.random.default_rng(1)
    for k, (name, C, heading, pitch, roll, _) in enumerate(PHOTOS, start=1):
        pose = Pose.from_heading(C, heading, pitch, roll)
        R_m = pose.R @ R_g
        C_m = R_g.T @ (np.asarray(C) - t_g) / s_g
        q = Rotation.from_matrix(R_m).as_quat(scalar_first=True)
        t = -R_m @ C_m
        lines.append(f"{k} {' '.join(repr(float(v)) for v in [*q, *t])} 1 {name}")
        lines.append("" if k % 2 else "10.5 20.25 -1")
        cv2.imwrite(str(root / "images" / name), rng.integers(0, 255, (240, 320, 3), dtype=np.uint8))
    (root / "sparse" / "0" / "images.txt").write_text("\n".join(lines) + "\n")
    refs = {name: C for name, C, *_ in PHOTOS}
    geo = ["# EPSG:32635"] + [f"{n} {refs[n][0]!r} {refs[n][1]!r} {refs[n][2]!r}" for n in georef_names]
    (root / "georef.txt").write_text("\n".join(geo) + "\n")
    return root


def test_colmap_model_with_georegistration(tmp_path):
    root = _write_colmap(tmp_path / "m", ["a.png", "b.png", "c.png"])
    prov = FolderProvider(root)
    assert prov.epsg == EPSG
    vps = prov.viewpoints()
    assert [v.sample_id for v in vps] == ["a", "b", "c"]
    for vp, (name, C, heading, pitch, roll, _) in zip(vps, PHOTOS, strict=True):
        crop = prov.fetch(vp)
        expected = Pose.from_heading(C, heading, pitch, roll)
        assert np.allclose(crop.camera.pose.R, expected.R, atol=1e-9)
        assert np.allclose(crop.camera.pose.C, C, atol=1e-6)
        assert vp.heading_deg == pytest.approx(heading, abs=1e-6) and vp.pitch_deg == pytest.approx(pitch, abs=1e-6)
        K = crop.camera.K
        assert (K.width, K.height, K.fx, K.fy, K.cx, K.cy) == (320, 240, 250.0, 250.0, 160.0, 120.0)
        assert np.array_equal(crop.image, cv2.imread(str(root / "images" / name))[..., ::-1])


def test_colmap_distortion_is_removed_on_fetch(tmp_path):
    root = _write_colmap(tmp_path / "m", ["a.png", "b.png", "c.png"], "OPENCV", "250 251 160 120 -0.1 0.02 0.001 0")
    prov = FolderProvider(root)
    crop = prov.fetch(prov.viewpoints()[0])
    K = np.array([[250.0, 0, 160.0], [0, 251.0, 120.0], [0, 0, 1]])
    raw = cv2.imread(str(root / "images" / "a.png"))[..., ::-1]
    assert np.array_equal(crop.image, cv2.undistort(np.ascontiguousarray(raw), K, np.array([-0.1, 0.02, 0.001, 0])))
    assert not np.array_equal(crop.image, raw)


def test_colmap_errors(tmp_path):
    root = _write_colmap(tmp_path / "few", ["a.png", "b.png"])
    with pytest.raises(InputError, match=r"georef.txt: needs at least 3 reference images, got 2$"):
        FolderProvider(root)
    root = _write_colmap(tmp_path / "odd", ["a.png", "b.png", "c.png"], "FISHEYE", "1 2 3")
    with pytest.raises(InputError, match=r"cameras.txt: line 2: unsupported camera model FISHEYE \(use SIMPLE_PINHOLE"):
        FolderProvider(root)
    root = _write_colmap(tmp_path / "bad", ["a.png", "b.png", "c.png"])
    text = (root / "georef.txt").read_text().replace("6672120.125", "6672135.125")  # b 15 m off: wrong model
    (root / "georef.txt").write_text(text)
    with pytest.raises(InputError, match=r"georef.txt: the model does not fit the reference positions \(max residual"):
        FolderProvider(root)
    (root / "georef.txt").unlink()
    with pytest.raises(InputError, match=r"bad: a COLMAP model needs a geo-registration file georef.txt$"):
        FolderProvider(root)
