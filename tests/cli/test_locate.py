"""``companion locate`` end to end on a rendered frame and the shipped map."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
from support.maps import ROOT

from companion.cli import main
from companion.sim.camera import Photometric, render_view

MAP = str(ROOT / "maps" / "naip2020")
CALIB = str(ROOT / "maps" / "sim_camera_640x480.yaml")


@pytest.fixture
def scene(tmp_path, naip2020, naip2017, sim_camera):
    """A frame rendered over map pixel (500, 380): its image path and true lat/lon."""
    lat, lon = naip2020.pixel_to_latlon(500.0, 380.0)
    img = render_view(naip2017, sim_camera, lat, lon, 900.0, 0.0, math.radians(2.0),
                      math.radians(-120.0), Photometric(), np.random.default_rng(4))
    path = tmp_path / "frame.png"
    cv2.imwrite(str(path), img)
    return str(path), lat, lon


def _locate(image: str, attitude: str, prior: str, *extra: str) -> int:
    return main(["locate", image, "--map", MAP, "--camera", CALIB, "--height-agl", "900",
                 f"--attitude={attitude}", f"--prior={prior}", *extra])


def test_locate_json(capsys, scene):
    image, lat, lon = scene
    rc = _locate(image, "0,2,-119", f"{lat + 0.0003},{lon - 0.0004},40", "--json")
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["ok"], out["reason"]
    assert set(out) == {"ok", "lat_deg", "lon_deg", "heading_deg", "sigma_n_m", "sigma_e_m",
                        "sigma_heading_deg", "quality", "inliers", "ms", "reason"}
    assert abs(out["lat_deg"] - lat) * 111e3 < 10 and abs(out["heading_deg"] - 240.0) < 1.0


def test_locate_no_fix_and_bad_args(tmp_path, capsys, scene):
    image, lat, lon = scene
    rc = _locate(image, "0,2,-119", f"{lat + 1.0},{lon},40", "--json")
    out = json.loads(capsys.readouterr().out)
    assert rc == 1 and not out["ok"] and out["reason"].startswith("no map coverage")
    assert out["lat_deg"] is None
    rc = _locate(str(tmp_path / "missing.png"), "0,0,0", f"{lat},{lon},40")
    assert rc == 2 and "cannot read image" in capsys.readouterr().err
    rc = _locate(image, "0,0", f"{lat},{lon},40")
    assert rc == 2


def _damaged_map(tmp_path, how: str) -> str:
    """The shipped map copied with its first tile truncated or bit-flipped (every 5 kB)."""
    import shutil

    folder = tmp_path / how
    shutil.copytree(MAP, folder)
    tile = sorted(folder.glob("*.tif"))[0]
    raw = bytearray(tile.read_bytes())
    if how == "truncated":
        raw = raw[: len(raw) // 3]
    else:
        for i in range(20_000, len(raw), 5_000):
            raw[i] ^= 0xFF
    tile.write_bytes(bytes(raw))
    return str(folder)


@pytest.mark.parametrize("how", ["truncated", "flipped"])
def test_locate_damaged_tile_is_one_clean_error(tmp_path, capfd, scene, how):
    image, lat, lon = scene
    rc = main(["locate", image, "--map", _damaged_map(tmp_path, how), "--camera", CALIB,
               "--height-agl", "900", "--attitude=0,2,-119", f"--prior={lat},{lon},40"])
    err = capfd.readouterr().err
    assert rc == 2 and "Traceback" not in err
    assert err.count("\n") == 1 and "tile_r0000_c0000.tif is unreadable" in err


@pytest.mark.parametrize("text", [b"%YAML:1.0\ncamera_matrix: [1, 2\n",
                                  bytes(range(256)) * 4,
                                  b"%YAML:1.0\n---\nimage_width: 0\nimage_height: 480\n"
                                  b"camera_matrix: !!opencv-matrix\n  rows: 3\n  cols: 3\n"
                                  b"  dt: d\n  data: [500, 0, 320, 0, 500, 240, 0, 0, 1]\n"],
                         ids=["unclosed", "binary", "zero_width"])
def test_locate_malformed_calibration_is_one_clean_error(tmp_path, capfd, scene, text):
    image, lat, lon = scene
    calib = tmp_path / "camera.yaml"
    calib.write_bytes(text)
    rc = main(["locate", image, "--map", MAP, "--camera", str(calib), "--height-agl", "900",
               "--attitude=0,2,-119", f"--prior={lat},{lon},40"])
    err = capfd.readouterr().err
    assert rc == 2 and "Traceback" not in err and err.count("\n") == 1
    assert err.startswith("companion locate: ") and "camera.yaml" in err
