"""Scene matcher on the shipped maps: a rendered frame of known pose, and every kind of no-fix."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.sim.camera import Photometric, render_view
from companion.types import Frame
from companion.vision.config import MatcherConfig
from companion.vision.matcher import SceneMatcher

ATT = (math.radians(3.0), math.radians(-2.0), math.radians(40.0))
H_M = 900.0


@pytest.fixture(scope="module")
def matcher(naip2020, sim_camera):
    return SceneMatcher(naip2020, sim_camera)


@pytest.fixture(scope="module")
def truth(naip2020):
    return naip2020.pixel_to_latlon(430.0, 330.0)


@pytest.fixture(scope="module")
def frame_2017(naip2017, sim_camera, truth):
    """A 2017 view (another year than the 2020 map) with photometric change; seeded."""
    img = render_view(naip2017, sim_camera, *truth, H_M, *ATT, Photometric(),
                      np.random.default_rng(5))
    return Frame(12.5, img)


def _prior(store, lat, lon, north_m, east_m):
    col, row = store.latlon_to_pixel(lat, lon)
    d = store.jacobian_px_per_ne(lat, lon) @ [north_m, east_m]
    return store.pixel_to_latlon(col + d[0], row + d[1])


def _err_ne(store, fix, lat, lon):
    c, r = store.latlon_to_pixel(fix.lat_deg, fix.lon_deg)
    ct, rt = store.latlon_to_pixel(lat, lon)
    return np.linalg.solve(store.jacobian_px_per_ne(lat, lon), [c - ct, r - rt])


def test_cross_year_frame_is_located(matcher, naip2020, frame_2017, truth):
    plat, plon = _prior(naip2020, *truth, 60.0, -45.0)
    att_ins = (ATT[0], ATT[1], ATT[2] + math.radians(1.5))  # INS yaw 1.5 deg off
    fix = matcher.match(frame_2017, att_ins, H_M, plat, plon, np.eye(2) * 40.0**2)
    assert fix.ok, fix.reason
    assert fix.t_s == 12.5
    err = _err_ne(naip2020, fix, *truth)
    assert np.hypot(*err) < 10.0
    assert abs(math.degrees(math.remainder(fix.heading_rad - ATT[2], math.tau))) < 1.0
    # north_m/east_m: the fix minus the prior, so prior + offset = truth (within the error).
    np.testing.assert_allclose([fix.north_m, fix.east_m], [-60.0, 45.0], atol=10.0)
    cov = fix.cov_neh
    assert cov.shape == (3, 3) and np.all(np.linalg.eigvalsh(cov) > 0)
    assert 0.5 < math.sqrt(cov[0, 0]) < 20.0
    assert 0.0 < fix.quality <= 1.0 and fix.inliers > 0 and fix.ms > 0


def test_blank_frame(matcher, truth, sim_camera):
    blank = Frame(0.0, np.full((480, 640, 3), 128, np.uint8))
    fix = matcher.match(blank, ATT, H_M, *truth, np.eye(2) * 1600.0)
    assert not fix.ok and fix.reason.startswith("low texture")
    assert np.isnan(fix.lat_deg) and matcher.rejections["low texture"] >= 1


def test_noise_frame_gives_no_fix(matcher, truth):
    rng = np.random.default_rng(2)
    noise = Frame(0.0, rng.integers(0, 255, (480, 640), dtype=np.uint8))
    fix = matcher.match(noise, ATT, H_M, *truth, np.eye(2) * 1600.0)
    assert not fix.ok and fix.reason


@pytest.mark.parametrize(
    ("image", "reason"),
    [
        (np.zeros((100, 100, 3), np.uint8), "bad image"),
        (np.full((480, 640), np.nan, np.float32), "bad image"),
        (np.zeros((480, 640, 7), np.uint8), "bad image"),
        ("not an image", "bad image"),
    ],
)
def test_corrupted_frames(matcher, truth, image, reason):
    fix = matcher.match(Frame(0.0, image), ATT, H_M, *truth, np.eye(2) * 1600.0)
    assert not fix.ok and fix.reason.startswith(reason)


@pytest.mark.parametrize(
    ("att", "h", "cov", "reason"),
    [
        ((0.0, 0.0, math.nan), H_M, np.eye(2), "bad input"),
        ((0.0, 0.0), H_M, np.eye(2), "bad input"),
        (ATT, -5.0, np.eye(2), "bad input"),
        (ATT, H_M, -np.eye(2), "bad input"),
        (ATT, H_M, np.eye(3), "bad input"),
        ((math.radians(60.0), 0.0, 0.0), H_M, np.eye(2), "tilt"),
    ],
)
def test_bad_inputs(matcher, frame_2017, truth, att, h, cov, reason):
    fix = matcher.match(frame_2017, att, h, *truth, cov)
    assert not fix.ok and fix.reason.startswith(reason), fix.reason


def test_non_overlapping_frame(matcher, naip2020, frame_2017, truth):
    """The frame shows one place, the prior claims another 1.4 km away: no false fix."""
    plat, plon = _prior(naip2020, *truth, -1000.0, -1000.0)
    fix = matcher.match(frame_2017, ATT, H_M, plat, plon, np.eye(2) * 30.0**2)
    assert not fix.ok, "accepted a fix for a place the frame does not show"


def test_prior_outside_map(matcher, frame_2017, truth):
    fix = matcher.match(frame_2017, ATT, H_M, truth[0] + 0.5, truth[1], np.eye(2) * 1600.0)
    assert not fix.ok and fix.reason.startswith("no map coverage")


def test_config_validation():
    cfg = MatcherConfig.from_dict({"min_peak": 0.2, "coarse_template_px": 128})
    assert cfg.min_peak == 0.2 and isinstance(cfg.coarse_template_px, int)
    assert MatcherConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown"):
        MatcherConfig.from_dict({"min_peek": 0.2})
    with pytest.raises(ValueError):
        MatcherConfig.from_dict({"min_peak": 1.5})
    with pytest.raises(ValueError):
        MatcherConfig.from_dict({"min_peak": "high"})
    with pytest.raises(ValueError):
        MatcherConfig(coarse_template_px=400, fine_template_px=200)
    with pytest.raises(ValueError, match="min_verified_peak"):
        MatcherConfig(min_peak=0.1, min_verified_peak=0.12)
    with pytest.raises(ValueError, match="max_verified_rivals"):
        MatcherConfig.from_dict({"max_verified_rivals": -1})
    assert isinstance(MatcherConfig.from_dict({"max_verified_rivals": 3}).max_verified_rivals, int)


def test_fine_verification_of_rivals(naip2020, sim_camera, frame_2017, truth):
    """Every coarse rival sent to the fine level: the true place still wins there, and a fine
    test nobody can pass turns the same frame into an 'ambiguous' no-fix."""
    plat, plon = _prior(naip2020, *truth, 30.0, 20.0)
    verify_all = {"max_peak_ratio": 0.0, "max_verified_rivals": 10}
    m = SceneMatcher(naip2020, sim_camera, MatcherConfig.from_dict(verify_all))
    fix = m.match(frame_2017, ATT, H_M, plat, plon, np.eye(2) * 40.0**2)
    assert fix.ok, fix.reason
    assert np.hypot(*_err_ne(naip2020, fix, *truth)) < 10.0
    assert 0.0 < fix.quality < 1.0
    strict = SceneMatcher(naip2020, sim_camera,
                          MatcherConfig.from_dict({**verify_all, "max_fine_peak_ratio": 0.0}))
    fix = strict.match(frame_2017, ATT, H_M, plat, plon, np.eye(2) * 40.0**2)
    assert not fix.ok and fix.reason.startswith("ambiguous") and "fine level" in fix.reason
    few = SceneMatcher(naip2020, sim_camera, MatcherConfig(max_peak_ratio=0.0,
                                                           max_verified_rivals=0))
    fix = few.match(frame_2017, ATT, H_M, plat, plon, np.eye(2) * 40.0**2)
    assert not fix.ok and fix.reason.startswith("ambiguous") and "rival peaks" in fix.reason


def test_prior_too_uncertain(matcher, frame_2017, truth):
    fix = matcher.match(frame_2017, ATT, H_M, *truth, np.eye(2) * 5000.0**2)
    assert not fix.ok and fix.reason.startswith("prior")


def test_height_sweep_recovers_a_wrong_height(naip2020, sim_camera, frame_2017, truth):
    """Told 15 % too high, with the height sweep on the frame is still located."""
    m = SceneMatcher(naip2020, sim_camera, MatcherConfig(height_search_frac=0.25))
    fix = m.match(frame_2017, ATT, H_M * 1.15, *truth, np.eye(2) * 30.0**2)
    assert fix.ok, fix.reason
    assert np.hypot(*_err_ne(naip2020, fix, *truth)) < 10.0


def test_line_of_sight_makes_the_ground_point_independent_of_a_tilt_error(
        matcher, naip2020, sim_camera, frame_2017, truth):
    """A prior roll/pitch error moves the reported camera position by about height x tilt; the
    fix's line of sight moves the other way, so fix + line of sight (the ground point on the
    optical axis, what the filter fuses) stays where the true axis meets the ground."""
    from companion.nav.rotations import euler_to_dcm

    axis_ned = euler_to_dcm(*ATT) @ sim_camera.c_bc[:, 2]
    ground_true = axis_ned[:2] * H_M / axis_ned[2]  # from the true camera position
    moved, ground_err = [], []
    for d_roll, d_pitch in ((0.0, 0.0), (0.6, 0.0), (0.0, -0.6)):
        att = (ATT[0] + math.radians(d_roll), ATT[1] + math.radians(d_pitch), ATT[2])
        fix = matcher.match(frame_2017, att, H_M, *truth, np.eye(2) * 30.0**2)
        assert fix.ok, fix.reason
        np.testing.assert_allclose(fix.los_body, sim_camera.c_bc[:, 2])
        assert fix.los_ned_m[2] == pytest.approx(H_M)
        cam_err = _err_ne(naip2020, fix, *truth)
        moved.append(float(np.hypot(*cam_err)))
        ground_err.append(float(np.hypot(*(cam_err + fix.los_ned_m[:2] - ground_true))))
    # 0.6 deg at 900 m is 9.4 m: the camera fix follows the tilt error...
    assert min(moved[1:]) > 6.0
    # ...the ground point does not
    assert max(ground_err) < 4.0
