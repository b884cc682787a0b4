"""Synthetic camera: geometry against the map, determinism, degradations."""

from __future__ import annotations

import math

import cv2
import numpy as np

from companion.sim.camera import Photometric, render_view
from companion.vision.camera import CameraModel


def test_nadir_render_matches_the_map(naip2020):
    """At nadir, yaw 0 and 5 m camera pixels, the frame is the map window, north up."""
    lat, lon = naip2020.pixel_to_latlon(400.0, 300.0)
    cam = CameraModel(81, 61, 1000.0, 1000.0, 40.0, 30.0)  # 5 m/px at 5000 m
    img = render_view(naip2020, cam, lat, lon, 5000.0, 0.0, 0.0, 0.0)
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(float)
    ref = naip2020.read(360, 270, 81, 61).image.astype(float)
    assert np.abs(gray - ref)[2:-2, 2:-2].mean() < 2.0


def test_yaw_rotates_the_view(naip2020):
    lat, lon = naip2020.pixel_to_latlon(400.0, 300.0)
    cam = CameraModel(81, 81, 1000.0, 1000.0, 40.0, 40.0)
    north = render_view(naip2020, cam, lat, lon, 5000.0, 0.0, 0.0, 0.0)
    east = render_view(naip2020, cam, lat, lon, 5000.0, 0.0, 0.0, math.pi / 2)
    # Heading east: the image top shows what is east, i.e. the north-up view turned clockwise.
    expect = cv2.rotate(north, cv2.ROTATE_90_COUNTERCLOCKWISE)
    assert np.abs(east.astype(float) - expect)[3:-3, 3:-3].mean() < 3.0


def test_render_is_seeded_and_degrades(naip2017, sim_camera):
    lat, lon = naip2017.pixel_to_latlon(450.0, 350.0)
    args = (naip2017, sim_camera, lat, lon, 800.0, 0.05, 0.02, 1.0)
    a = render_view(*args, Photometric(), np.random.default_rng(9))
    b = render_view(*args, Photometric(), np.random.default_rng(9))
    c = render_view(*args, Photometric(), np.random.default_rng(10))
    clean = render_view(*args)
    assert a.shape == (480, 640, 3) and a.dtype == np.uint8
    np.testing.assert_array_equal(a, b)
    assert np.abs(a.astype(int) - c).mean() > 1.0
    assert np.abs(a.astype(int) - clean).mean() > 1.0


def test_off_map_is_black(naip2017, sim_camera):
    lat, lon = naip2017.pixel_to_latlon(-400.0, 350.0)
    img = render_view(naip2017, sim_camera, lat, lon, 800.0, 0.0, 0.0, 0.0)
    assert img.max() == 0
