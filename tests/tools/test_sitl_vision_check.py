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
