"""tools/sitl_vision_check.py: a fix's camera error carries the prior's tilt, its ground point
does not."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.nav.earth import offset_geodetic
from companion.types import VisionFix
from tests.support.tools import load_tool


@pytest.fixture(scope="module")
def tool():
    return load_tool("sitl_vision_check")


def test_a_tilted_prior_moves_the_camera_fix_and_not_its_ground_point(tool):
    """Truth: level at 300 m above flat ground. The matcher, given a prior rolled 2 deg, put
    the frame's centre on the right ground point but the camera 300 tan(2 deg) = 10.5 m off."""
    lat0, lon0, ground_m = 47.0, -99.0, 520.0
    truth = tool.Truth({"truth_t_s": [9.0, 11.0], "truth_latlon_deg": [[lat0, lon0]] * 2,
                        "poses": [[10.0, lat0, lon0, ground_m + 300.0, 0.0, 0.0, 0.0]]})
    roll_rad = math.radians(2.0)
    los_ned_m = np.array([0.0, -300.0 * math.tan(roll_rad), 300.0])  # the rolled prior's axis
    lat, lon, _ = offset_geodetic(math.radians(lat0), math.radians(lon0), 0.0,
                                  (0.0, -los_ned_m[1], 0.0))
    fix = VisionFix(10.0, True, math.degrees(lat), math.degrees(lon),
                    los_ned_m=los_ned_m, los_body=np.array([0.0, 0.0, 1.0]),
                    ground_height_m=ground_m)
    camera_m, ground_point_m = tool.fix_errors_m(truth, fix)
    assert camera_m == pytest.approx(300.0 * math.tan(roll_rad), rel=1e-3)
    assert ground_point_m < 0.05
    assert tool.fix_errors_m(truth, VisionFix(12.0, True, lat0, lon0)) is None  # no truth there


def test_an_accelerometer_error_shows_against_the_true_track(tool):
    """Truth: level and still for 8 s; an IMU reading 0.3 m/s^2 forward (north, heading 0)
    that the track does not show is a 0.3 m/s^2 horizontal error in both 4 s windows."""
    lat0, lon0 = 47.0, -99.0
    t_s = np.arange(0.0, 8.0, 0.04)
    truth = tool.Truth({"truth_t_s": list(t_s), "truth_latlon_deg": [[lat0, lon0]] * len(t_s),
                        "poses": [[t, lat0, lon0, 800.0, 0.0, 0.0, 0.0] for t in t_s]})
    imu = np.array([(t, 0.3, 0.0, -9.81, 0.0, 0.0, 0.0) for t in np.arange(0.0, 8.01, 0.004)])
    errors = tool.accel_error_mps2(truth, imu)
    assert len(errors) == 2 and errors == pytest.approx([0.3, 0.3], abs=1e-6)
