"""Measurement models: lever arms and H matrices against finite differences."""

import math

import numpy as np
import pytest

from companion.nav import earth
from companion.nav.aiding import Nominal, Rejected, baro, gnss, optical
from companion.nav.params import NavParams
from companion.nav.rotations import euler_to_quat, quat_mult, rotvec_to_quat
from companion.nav.strapdown import Strapdown
from companion.types import GnssFix, VisionFix

LAT, LON, H = math.radians(50.45), math.radians(30.52), 300.0
Q = euler_to_quat(0.2, -0.15, 2.0)
LEVER = (0.4, -0.2, -0.3)


def _ins(q=Q) -> Strapdown:
    ins = Strapdown(LAT, LON, H, [10.0, -3.0, 1.0], q)
    ins.w_body = (0.1, -0.2, 0.3)
    return ins


def _geodetic(ned: np.ndarray) -> tuple[float, float, float]:
    r_n, r_e = earth.radii_m(LAT)
    return (math.degrees(LAT + ned[0] / (r_n + H)),
            math.degrees(LON + ned[1] / ((r_e + H) * math.cos(LAT))), H - ned[2])


def test_gnss_lever_arm_predicts_antenna_position_and_velocity() -> None:
    params = NavParams(lever_arm_gnss_body_m=LEVER)
    ins = _ins()
    c = ins.c_nb()
    l_ned = c @ np.array(LEVER)
    v_ant = ins.vel_ned() + c @ np.cross(ins.w_body, LEVER)
    fix = GnssFix(0.0, *_geodetic(l_ned), vel_ned_mps=v_ant)
    assert np.abs(gnss.position_model(Nominal(ins), fix, params).innovation).max() < 1e-6
    assert np.abs(gnss.velocity_model(Nominal(ins), fix, params).innovation).max() < 1e-12


def test_attitude_columns_of_h_match_finite_differences() -> None:
    """Rotate the INS by a small phi: the predicted measurement moves by H_att phi."""
    params = NavParams(lever_arm_gnss_body_m=LEVER, lever_arm_camera_body_m=LEVER)
    ins0 = _ins()
    fix = GnssFix(0.0, *_geodetic(np.array([3.0, -2.0, 1.0])), vel_ned_mps=np.ones(3))
    vis = VisionFix(0.0, True, *_geodetic(np.array([3.0, -2.0, 0.0]))[:2], heading_rad=2.1,
                    cov_neh=np.eye(3))
    models = [lambda i: gnss.position_model(Nominal(i), fix, params),
              lambda i: gnss.velocity_model(Nominal(i), fix, params),
              lambda i: optical.vision_model(Nominal(i), vis, params)]
    eps = 1e-6
    for model in models:
        m0 = model(ins0)
        for j in range(3):
            phi = np.zeros(3)
            phi[j] = eps
            m1 = model(_ins(quat_mult(rotvec_to_quat(phi), Q)))
            # nu = z - h(x_est); a true attitude change of +phi lowers nu by H phi
            numeric = (m0.innovation - m1.innovation) / eps
            assert np.allclose(numeric, m0.h[:, 6 + j], atol=1e-5), (m0.kind, j)


def test_heading_model_wraps_and_rejects() -> None:
    x, params = Nominal(_ins()), NavParams()
    yaw = float(np.arctan2(x.ins.c_nb()[1, 0], x.ins.c_nb()[0, 0]))
    m = optical.heading_model(x, optical.HeadingSample(0.0, yaw + 2 * math.pi - 0.01, 1e-4),
                              params)
    assert abs(m.innovation[0] + 0.01) < 1e-12
    with pytest.raises(Rejected, match="heading_bad_variance"):
        optical.heading_model(x, optical.HeadingSample(0.0, 0.1, 0.0), params)
    with pytest.raises(Rejected, match="baro_not_finite"):
        baro.height_model(x, baro.HeightSample(0.0, 1e6, 1.0), params)
    assert baro.height_model(x, baro.HeightSample(0.0, 310.0, 1.0), params).innovation[0] == 10.0


def test_gnss_fix_without_usable_velocity_is_rejected_by_the_velocity_model() -> None:
    x, params = Nominal(_ins()), NavParams()
    fix = GnssFix(0.0, *_geodetic(np.zeros(3)), vel_ned_mps=np.array([1.0, np.nan, 2.0]))
    with pytest.raises(Rejected, match="gnss_vel_unusable"):
        gnss.velocity_model(x, fix, params)
    with pytest.raises(Rejected, match="gnss_no_3d_fix"):
        gnss.check_fix(GnssFix(0.0, 50.0, 30.0, 100.0, fix_type=2))


def _ground_fix(ins: Strapdown, params: NavParams, ground_h_m: float, axis_body: np.ndarray,
                offset_ne_m: np.ndarray) -> VisionFix:
    """A fix as a matcher reports it: ground point on the optical axis of ``ins`` (moved by
    ``offset_ne_m``), minus the line of sight."""
    c = ins.c_nb()
    lever = c @ np.array(params.lever_arm_camera_body_m)
    d = c @ axis_body
    los = d * (ins.h - lever[2] - ground_h_m) / d[2]
    cam = np.array([lever[0] + offset_ne_m[0], lever[1] + offset_ne_m[1], 0.0])
    lat, lon, _ = _geodetic(cam)
    return VisionFix(0.0, True, lat, lon, heading_rad=2.1, cov_neh=np.eye(3), los_ned_m=los,
                     los_body=axis_body, ground_height_m=ground_h_m)


def test_ground_point_model_matches_finite_differences() -> None:
    """The ground point on the optical axis: zero innovation at the matcher's own state, and
    the position, height and attitude columns of H against finite differences."""
    params = NavParams(lever_arm_camera_body_m=LEVER)
    axis = np.array([0.1, -0.05, 1.0]) / np.linalg.norm([0.1, -0.05, 1.0])
    ins0 = _ins()
    fix = _ground_fix(ins0, params, H - 250.0, axis, np.array([2.0, -1.0]))
    m0 = optical.vision_model(Nominal(ins0), fix, params)
    assert np.allclose(m0.innovation[:2], [2.0, -1.0], atol=1e-6)
    eps = 1e-6
    for j in range(3):
        phi = np.zeros(3)
        phi[j] = eps
        m1 = optical.vision_model(Nominal(_ins(quat_mult(rotvec_to_quat(phi), Q))), fix, params)
        assert np.allclose((m0.innovation - m1.innovation) / eps, m0.h[:, 6 + j], atol=1e-4)
    # at 250 m above ground a tilt column is ~250 m/rad, far larger than a lever arm's
    assert np.abs(m0.h[:2, 6:8]).max() > 200.0
    up = _ins()
    up.h += 1e-3  # estimate higher: dp_D (true minus estimate, down) grows by the same
    m1 = optical.vision_model(Nominal(up), fix, params)
    assert np.allclose((m1.innovation - m0.innovation)[:2] / 1e-3, m0.h[:2, 2], atol=1e-4)
    north = _ins()
    north.lat += 1e-3 / (earth.radii_m(LAT)[0] + H)
    m1 = optical.vision_model(Nominal(north), fix, params)
    assert np.allclose((m0.innovation - m1.innovation)[:2] / 1e-3, m0.h[:2, 0], atol=1e-4)
    east = _ins()
    east.lon += 1e-3 / ((earth.radii_m(LAT)[1] + H) * math.cos(LAT))
    m1 = optical.vision_model(Nominal(east), fix, params)
    assert np.allclose((m0.innovation - m1.innovation)[:2] / 1e-3, m0.h[:2, 1], atol=1e-4)


def test_ground_point_model_rejects_impossible_geometry() -> None:
    params = NavParams()
    ins = _ins()
    axis = np.array([0.0, 0.0, 1.0])
    with pytest.raises(Rejected, match="vision_camera_below_ground"):
        optical.vision_model(Nominal(ins), _ground_fix(ins, params, H + 10.0, axis, np.zeros(2)),
                             params)
    bad = _ground_fix(ins, params, H - 100.0, axis, np.zeros(2))
    bad.los_body = np.array([0.0, 0.0, 2.0])
    with pytest.raises(Rejected, match="vision_bad_line_of_sight"):
        optical.vision_model(Nominal(ins), bad, params)
    bad.los_body = np.array([1.0, 0.0, 0.0])
    with pytest.raises(Rejected, match="vision_axis_near_horizontal"):
        optical.vision_model(Nominal(ins), bad, params)
