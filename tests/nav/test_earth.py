"""WGS-84 model against published values (NIMA TR8350.2) and PROJ."""

import math

import numpy as np
import pyproj
import pytest

from companion.nav import earth

GAMMA_E, GAMMA_P = 9.7803253359, 9.8321849378  # TR8350.2 Table 3.4 (equator, pole)
B_M = 6356752.3142  # TR8350.2 Table 3.3


@pytest.mark.parametrize("lat_deg", [0.0, 45.0, 90.0, -27.3])
def test_normal_gravity_on_ellipsoid(lat_deg: float) -> None:
    """Against Somigliana's closed form (TR8350.2 eq. 4-1), not the k-constant form used."""
    s2 = math.sin(math.radians(lat_deg)) ** 2
    c2 = 1.0 - s2
    a = earth.A_M
    ref = (a * GAMMA_E * c2 + B_M * GAMMA_P * s2) / math.sqrt(a * a * c2 + B_M * B_M * s2)
    assert earth.gravity_mps2(math.radians(lat_deg), 0.0) == pytest.approx(ref, abs=1e-9)
    if lat_deg == 45.0:
        assert ref == pytest.approx(9.8061977694, abs=1e-9)


def test_gravity_free_air_gradient() -> None:
    """About -3.086e-6 s^-2 near the surface (TR8350.2 eq. 4-3 linear term)."""
    g0 = earth.gravity_mps2(math.radians(45.0), 0.0)
    g1 = earth.gravity_mps2(math.radians(45.0), 1000.0)
    assert (g1 - g0) / 1000.0 == pytest.approx(-3.086e-6, rel=2e-3)


def test_radii_of_curvature() -> None:
    r_n, r_e = earth.radii_m(0.0)
    assert r_e == pytest.approx(6378137.0, abs=1e-6)
    assert r_n == pytest.approx(6335439.327, abs=1e-3)
    r_n, r_e = earth.radii_m(math.pi / 2)
    assert r_n == pytest.approx(6399593.626, abs=1e-3)
    assert r_e == pytest.approx(6399593.626, abs=1e-3)


def test_ecef_against_pyproj() -> None:
    to_ecef = pyproj.Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)
    for lat, lon, h in [(50.45, 30.52, 180.0), (-33.9, 151.2, 2500.0), (89.0, -120.0, -30.0)]:
        ref = np.array(to_ecef.transform(lon, lat, h))
        xyz = earth.geodetic_to_ecef(math.radians(lat), math.radians(lon), h)
        assert np.abs(xyz - ref).max() < 1e-6
        back = earth.ecef_to_geodetic(xyz)
        assert back[0] == pytest.approx(math.radians(lat), abs=1e-12)
        assert back[2] == pytest.approx(h, abs=1e-6)
