"""tools/plane_landing.py: its parameter overrides and where a point lies from the planned
landing point (the SITL landing itself is measured by hand: docs/sitl.md)."""

from __future__ import annotations

import argparse
import math

import pytest

from companion.loopback.sitl_plane import PLANE_MISSION
from companion.nav.earth import offset_geodetic
from tests.support.tools import load_tool


@pytest.fixture(scope="module")
def tool():
    return load_tool("plane_landing")


def test_a_parameter_is_name_equals_value(tool):
    assert tool.parse_param("land_flare_sec = 1.5") == ("LAND_FLARE_SEC", 1.5)
    with pytest.raises(argparse.ArgumentTypeError, match="NAME=VALUE"):
        tool.parse_param("LAND_FLARE_SEC")


def test_a_point_is_north_and_east_of_the_planned_landing_point(tool):
    lat, lon = PLANE_MISSION.point(PLANE_MISSION.legs_ne_m[-1])
    short_lat, short_lon, _ = offset_geodetic(math.radians(lat), math.radians(lon), 0.0,
                                              (-12.0, 3.0, 0.0))
    assert tool.from_point_ne_m((math.degrees(short_lat), math.degrees(short_lon))) == [
        -12.0, 3.0]
    assert tool.from_point_ne_m(None) is None
