"""Cross-year matching with the NAIP 2009 and 2014 images of ../shared (skipped when absent)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from support.maps import SHARED

from companion.sim.camera import Photometric, render_view
from companion.types import Frame
from companion.vision.mapstore import MapStore
from companion.vision.matcher import SceneMatcher

NAIP = SHARED / "naip"
pytestmark = pytest.mark.skipif(not NAIP.is_dir(), reason=f"{NAIP} absent (project-internal data)")


@pytest.mark.parametrize("year", ["20090818", "20140720"])
def test_other_years_locate(year, naip2020, sim_camera):
    source = MapStore.open(NAIP / f"m_4709963_se_14_1_{year}.tif")
    matcher = SceneMatcher(naip2020, sim_camera)
    rng = np.random.default_rng(int(year))
    errors, n = [], 8
    for k in range(n):
        col, row = 300.0 + 45.0 * k, 260.0 + 40.0 * (k % 4)
        lat, lon = naip2020.pixel_to_latlon(col, row)
        yaw = rng.uniform(-math.pi, math.pi)
        img = render_view(source, sim_camera, lat, lon, 700.0, 0.03, -0.04, yaw, Photometric(),
                          rng)
        fix = matcher.match(Frame(float(k), img), (0.03, -0.04, yaw), 700.0, lat + 3e-4,
                            lon - 3e-4, np.eye(2) * 40.0**2)
        if fix.ok:
            c, r = naip2020.latlon_to_pixel(fix.lat_deg, fix.lon_deg)
            errors.append(5.0 * math.hypot(c - col, r - row))
    # The bench measures 90-100 % success per year; 6 of 8 leaves room for chance, not for a
    # broken matcher. Every accepted fix must be right (no false fix).
    assert len(errors) >= 6, matcher.rejections
    assert max(errors) < 15.0 and float(np.median(errors)) < 6.0
