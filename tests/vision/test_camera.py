"""Camera geometry: paper eqs. 1-3 round trips, footprint, homography, calibration files."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from companion.vision.camera import CameraModel, Undistorter, load_calibration, save_calibration

CAM = CameraModel(640, 480, 554.26, 554.26, 319.5, 239.5, np.array([-0.06, 0.015, 0.0, 0.0, 0.0]))


@pytest.mark.parametrize("att_deg", [(0, 0, 0), (5, -8, 37), (-10, 3, -170)])
def test_pixel_ground_round_trip(att_deg):
    roll, pitch, yaw = np.radians(att_deg)
    rng = np.random.default_rng(1)
    px = rng.uniform([0, 0], [640, 480], size=(50, 2))
    ne = CAM.pixel_to_ground_ne(px, roll, pitch, yaw, 800.0)
    ned = np.column_stack([ne, np.full(len(ne), 800.0)])
    back = CAM.project_ned(ned, roll, pitch, yaw)
    np.testing.assert_allclose(back, px, atol=1e-3)


def test_homography_matches_projection_without_distortion():
    cam = CameraModel(640, 480, 500.0, 510.0, 320.0, 240.0)
    roll, pitch, yaw = np.radians([4.0, -6.0, 120.0])
    ne = np.array([[10.0, -30.0], [-200.0, 50.0], [0.0, 0.0]])
    h = cam.homography_ground_to_image(roll, pitch, yaw, 600.0)
    hp = cv2.perspectiveTransform(ne.reshape(-1, 1, 2), h).reshape(-1, 2)
    ned = np.column_stack([ne, np.full(3, 600.0)])
    np.testing.assert_allclose(hp, cam.project_ned(ned, roll, pitch, yaw), atol=1e-9)


def test_nadir_footprint_size_and_orientation():
    cam = CameraModel(640, 480, 554.26, 554.26, 319.5, 239.5)
    fp = cam.footprint_ne(0.0, 0.0, 0.0, 1000.0)  # TL, TR, BR, BL
    half_w = 1000.0 * 320.0 / 554.26
    half_h = 1000.0 * 240.0 / 554.26
    # Image top toward body forward = north at yaw 0; image right = east.
    np.testing.assert_allclose(fp, [[half_h, -half_w], [half_h, half_w], [-half_h, half_w],
                                    [-half_h, -half_w]], atol=1e-6)
    fp90 = cam.footprint_ne(0.0, 0.0, math.pi / 2, 1000.0)
    np.testing.assert_allclose(fp90[0], [half_w, half_h], atol=1e-6)  # TL now north-east


def test_pitch_up_moves_footprint_forward_and_tilt():
    cam = CameraModel(640, 480, 554.26, 554.26, 319.5, 239.5)
    fp = cam.footprint_ne(0.0, math.radians(10.0), 0.0, 1000.0)
    centre = cam.pixel_to_ground_ne(np.array([[319.5, 239.5]]), 0.0, math.radians(10.0), 0.0,
                                    1000.0)[0]
    assert centre[0] == pytest.approx(1000.0 * math.tan(math.radians(10.0)), rel=1e-9)
    assert fp[0, 0] - centre[0] > centre[0] - fp[3, 0]  # far edge stretched
    assert cam.tilt_rad(0.0, math.radians(10.0), 1.0) == pytest.approx(math.radians(10.0))


def test_horizon_rays_are_nan():
    ne = CAM.pixel_to_ground_ne(np.array([[320.0, 0.0]]), 0.0, math.radians(70.0), 0.0, 100.0)
    assert np.all(np.isnan(ne))


def test_calibration_yaml_written_by_filestorage(tmp_path):
    path = tmp_path / "calib.yaml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 1000)
    fs.write("image_height", 562)
    fs.write("camera_matrix", np.array([[585.0, 0, 499.5], [0, 586.0, 280.5], [0, 0, 1]]))
    fs.write("distortion_coefficients", np.array([[0.1, -0.2, 0.001, 0.002, 0.05]]))
    fs.release()
    cam = load_calibration(path)
    assert (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy) == (
        1000, 562, 585.0, 586.0, 499.5, 280.5)
    np.testing.assert_allclose(cam.dist, [0.1, -0.2, 0.001, 0.002, 0.05])
    np.testing.assert_allclose(cam.c_bc @ [0, 0, 1], [0, 0, 1])  # looks down by default
    save_calibration(cam, tmp_path / "again.yaml")
    again = load_calibration(tmp_path / "again.yaml")
    np.testing.assert_allclose(again.k, cam.k)


def test_bad_calibrations(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_calibration(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    fs = cv2.FileStorage(str(bad), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.release()
    with pytest.raises(ValueError, match="camera_matrix"):
        load_calibration(bad)
    with pytest.raises(ValueError):
        CameraModel(640, 480, -1.0, 500.0, 320.0, 240.0)
    with pytest.raises(ValueError, match="rotation"):
        CameraModel(640, 480, 500.0, 500.0, 320.0, 240.0, c_bc=np.diag([1.0, 1.0, -1.0]))


def test_undistorter_keeps_straight_lines():
    # A distorted image of a straight line: after undistortion its pixels are collinear again.
    pts = np.column_stack([np.linspace(-0.5, 0.5, 9), np.full(9, 0.35)])
    px = CAM.distort_normalized(pts)
    ideal = CAM.undistort_pixels(px)
    assert np.ptp(ideal[:, 1]) < 1e-3 and np.ptp(px[:, 1]) > 1.0
    und = Undistorter(CAM)
    assert und.valid.shape == (480, 640) and und.valid[240, 320] == 255
