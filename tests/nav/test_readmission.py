"""The vision re-admission rule on its own (``companion.nav.readmission``), seeded."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from companion.nav.consensus import median_inliers
from companion.nav.params import NavParams
from companion.nav.readmission import Refusal, VisionReadmission, drift_rate_ne_mps

R_NE_M2 = np.eye(2) * 9.0  # 3 m per axis


def _run(rule: VisionReadmission, innovations: np.ndarray, dt_s: float = 0.5):
    return [rule.refused(Refusal(k * dt_s, nu, R_NE_M2)) for k, nu in enumerate(innovations)]


def test_an_ins_drifting_off_is_judged_off_on_the_nth_refusal():
    """Innovations of an INS 20 m off and drifting 2 m/s north, 3 m fix noise: the
    ``vision_readmit_fixes``-th refusal gives the verdict, opened by the latest squared
    innovation and the fitted drift rate."""
    rng = np.random.default_rng(1)
    n = NavParams().vision_readmit_fixes
    t = np.arange(n) * 0.5
    nu = np.array([20.0, 5.0]) + np.outer(t, [2.0, 0.0]) + rng.normal(0.0, 3.0, (n, 2))
    verdicts = _run(VisionReadmission(NavParams()), nu)
    assert verdicts[:-1] == [None] * (n - 1)
    v = verdicts[-1]
    assert v is not None and v.agreeing == v.window == n
    assert v.pos_var_m2 == float(nu[-1] @ nu[-1])
    assert v.vel_var_m2ps2 == float(v.drift_ne_mps @ v.drift_ne_mps)
    assert np.linalg.norm(v.drift_ne_mps - [2.0, 0.0]) < 3.0


def test_scattered_false_matches_are_almost_never_taken_for_an_ins_error():
    """2000 runs of eight refusals, each 20-80 m off in a random direction (seeded): a verdict
    needs five on one drift within their own noise, which scattered matches do in about 1 of
    3000 runs (measured; four fixes: 1 in 120)."""
    rng = np.random.default_rng(2)
    admitted = 0
    for _ in range(2000):
        r, a = rng.uniform(20.0, 80.0, 8), rng.uniform(0.0, 2.0 * math.pi, 8)
        nu = np.column_stack([r * np.cos(a), r * np.sin(a)])
        admitted += any(v is not None for v in _run(VisionReadmission(NavParams()), nu))
    assert admitted <= 2, admitted


def test_a_gap_starts_a_new_run_and_zero_fixes_is_off():
    n = NavParams().vision_readmit_fixes
    rule = VisionReadmission(NavParams())
    for k in range(n - 1):
        assert rule.refused(Refusal(0.5 * k, np.array([30.0, 0.0]), R_NE_M2)) is None
    assert rule.refused(Refusal(8.0, np.array([30.0, 0.0]), R_NE_M2)) is None  # a new run
    off = VisionReadmission(replace(NavParams(), vision_readmit_fixes=0))
    assert all(v is None for v in _run(off, np.tile([30.0, 0.0], (10, 1))))


def test_drift_rate_and_median_inliers():
    t = np.array([0.0, 1.0, 2.0, 3.0])
    nu = np.column_stack([5.0 + 2.0 * t, -1.0 * t])
    nu[2] += [50.0, 0.0]  # one outlier: the median of the slopes ignores it
    assert np.allclose(drift_rate_ne_mps(t, nu), [2.0, -1.0])
    keep = median_inliers(np.array([[0.0, 0.0], [1.0, 0.0], [40.0, 0.0]]),
                          np.array([R_NE_M2] * 3), 13.8)
    assert keep.tolist() == [True, True, False]


def test_an_opened_fix_is_opened_again_when_a_late_fix_rewinds_past_it(flight_120s):
    """Fix A (stamped at 25.0 s) arrives after fix B (25.2 s), which was fused with the INS
    opened: the rewind for A re-runs B with its opening, so the result equals fusing A then
    B in stamp order (to 1e-9), and B's opening is counted once."""
    from companion.nav.filter import NavFilter
    from companion.types import VisionFix

    def fix(t_s: float, rng) -> VisionFix:
        g = flight_120s.gnss(t_s, rng, NavParams(gnss_pos_var_ned_m2=(4.0, 4.0, 1.0)))
        return VisionFix(t_s, True, g.lat_deg, g.lon_deg, cov_neh=np.diag([4.0, 4.0, 1e-4]))

    rng = np.random.default_rng(4)
    fix_a, fix_b = fix(25.0, rng), fix(25.2, rng)
    runs = []
    for in_order in (True, False):
        f = NavFilter(NavParams())
        llh, vel = flight_120s.truth_at(0.0)
        f.initialize(0.0, llh[0], llh[1], llh[2], vel, flight_120s.q_nb)
        for k in range(2600):
            f.predict(flight_120s.imu[k])
            if k == 2520 and in_order:
                assert f.update_vision(fix_a).accepted
            if k == 2540:
                assert f.readmit_vision(fix_b, 400.0, 1.0).accepted
            if k == 2545 and not in_order:
                assert f.update_vision(fix_a).accepted
        runs.append(f)
    a, b = (r.state() for r in runs)
    assert abs(a.lat_deg - b.lat_deg) < 1e-11 and abs(a.lon_deg - b.lon_deg) < 1e-11
    assert np.allclose(a.cov, b.cov, rtol=1e-9, atol=1e-15)
    assert runs[1].counters["vision_inflated"] == runs[0].counters["vision_inflated"] == 1
    assert runs[1].counters["vision_delayed"] == 2  # both late; B re-run for A, not recounted
