"""GNSS position error as Gauss-Markov filter states (``NavParams.gnss_error_states``).

Monte Carlo on a simulated flight whose fixes carry a small white error plus a first-order
Gauss-Markov error (companion.sim.sensors.GnssConfig corr_sigma / corr_tau): the augmented
filter, told the process's sigma and tau, against the same filter with the white-equivalent R
(sigma^2 (1 + phi) / (1 - phi), phi = e^(-T / tau): the low-frequency power of the sampled
process, Brown & Hwang 2012) on the same data.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pytest
import scipy.stats

from companion.nav.augmented import GNSS_ERR
from companion.nav.filter import NavFilter
from companion.nav.kalman import inflate_leading
from companion.nav.params import NavParams
from companion.sim import sensors
from companion.sim import trajectory as tr
from companion.sim.run import (
    Scenario,
    UpdateLog,
    _apply,
    epochs,
    initial_estimate,
    simulate,
    state_error,
)
from companion.types import GnssFix

IMU_HZ = 50.0
GNSS_HZ = 1.0
WHITE_NED_M = (0.3, 0.3, 0.6)
CORR_NED_M = (3.0, 3.0, 5.0)
TAU_S = 20.0
SEEDS = range(8)


def _white_equivalent_var(sigma: float) -> float:
    phi = math.exp(-1.0 / (GNSS_HZ * TAU_S))
    return sigma**2 * (1.0 + phi) / (1.0 - phi)


AUGMENTED = NavParams(gnss_error_states=True, gnss_error_tau_s=TAU_S,
                      gnss_error_sigma_ned_m=CORR_NED_M,
                      gnss_pos_var_ned_m2=tuple(w * w for w in WHITE_NED_M))
WHITE_EQUIVALENT = replace(AUGMENTED, gnss_error_states=False, gnss_pos_var_ned_m2=tuple(
    w * w + _white_equivalent_var(c) for w, c in zip(WHITE_NED_M, CORR_NED_M, strict=True)))


@dataclass
class Run:
    nees: np.ndarray  # (n,) 15 INS states
    pos_err_ned_m: np.ndarray  # (n, 3)
    gnss_err_ned_m: np.ndarray  # (m, 3) simulated error at each fix
    gnss_err_est_ned_m: np.ndarray  # (m, 3) the filter's estimate after fusing it
    gnss_err_nees: np.ndarray  # (m,) 3 dof, of the estimate against its own covariance
    gnss_nis: UpdateLog


def _run(params: NavParams, seed: int, traj: tr.Trajectory, scenario: Scenario) -> Run:
    rng = np.random.default_rng(seed)
    data = simulate(scenario, params, rng, traj)
    f = NavFilter(params)
    f.initialize(float(traj.t_s[0]), *initial_estimate(traj, params, rng))
    updates = {k: UpdateLog() for k in ("gnss", "vision", "heading", "baro")}
    b_true = data.gnss.pos_err_ned_m
    nees, pos_err, b_est, b_nees = [], [], [], []
    for k, (imu, due) in enumerate(epochs(data), start=1):
        f.predict(imu)
        for item in due:
            _apply(f, item, updates, [], [])
            if isinstance(item, GnssFix) and params.gnss_error_states:
                b_est.append(f.gnss_err_ned_m.copy())
                d = b_true[len(b_est) - 1] - b_est[-1]
                b_nees.append(float(d @ np.linalg.solve(f.gnss_error_covariance(), d)))
        if k % 10:
            continue
        s = f.state()
        e = state_error(traj, k, data.imu.accel_bias_mps2[k - 1],
                        data.imu.gyro_bias_radps[k - 1], s)
        nees.append(float(e @ np.linalg.solve(s.cov, e)))
        pos_err.append(e[:3])
    return Run(np.array(nees), np.array(pos_err), b_true, np.array(b_est).reshape(-1, 3),
               np.array(b_nees), updates["gnss"])


@pytest.fixture(scope="module")
def monte_carlo() -> dict[str, list[Run]]:
    flight = tr.Flight((tr.Straight(10.0), tr.FigureEight(30.0), tr.Turn(180.0, 30.0),
                        tr.FigureEight(30.0)), height_m=500.0)
    sc = Scenario(flight=flight, imu_rate_hz=IMU_HZ, optical=None, gnss=sensors.GnssConfig(
        rate_hz=GNSS_HZ, pos_sigma_ned_m=WHITE_NED_M, corr_sigma_ned_m=CORR_NED_M,
        corr_tau_s=TAU_S))
    traj = tr.generate(flight, IMU_HZ)
    return {name: [_run(p, seed, traj, sc) for seed in SEEDS]
            for name, p in (("augmented", AUGMENTED), ("white", WHITE_EQUIVALENT))}


def test_ins_nees_inside_chi2_bounds(monte_carlo: dict[str, list[Run]]) -> None:
    """The 15 INS states stay consistent with the augmentation (Bar-Shalom et al. 2001, 5.4.2):
    per epoch the mean NEES of N runs ~ chi2(15 N) / N."""
    runs = monte_carlo["augmented"]
    n = len(runs)
    per_epoch = np.mean([r.nees for r in runs], axis=0)
    lo, hi = scipy.stats.chi2.ppf([0.025, 0.975], 15 * n) / n
    assert lo <= per_epoch.mean() <= hi
    assert np.mean((per_epoch >= lo) & (per_epoch <= hi)) > 0.85


def test_gnss_innovations_white_again(monte_carlo: dict[str, list[Run]]) -> None:
    """With the correlated part as states the GNSS NIS sum is chi2(sum of dof)."""
    nis = np.concatenate([r.gnss_nis.nis for r in monte_carlo["augmented"]])
    dof = np.concatenate([r.gnss_nis.dof for r in monte_carlo["augmented"]])
    assert np.isfinite(nis).all() and len(nis) > 500
    lo, hi = scipy.stats.chi2.ppf([0.0005, 0.9995], dof.sum())
    assert lo <= nis.sum() <= hi


def test_position_better_than_white_equivalent(monte_carlo: dict[str, list[Run]]) -> None:
    """Same data, same seeds: horizontal and vertical RMS below the white-equivalent filter's
    (measured 2.43 vs 2.77 m horizontal, 3.73 vs 4.80 m vertical)."""
    def rms(name: str) -> np.ndarray:
        e = np.concatenate([r.pos_err_ned_m for r in monte_carlo[name]])
        return np.array([math.sqrt(np.mean(e[:, 0] ** 2 + e[:, 1] ** 2)),
                         math.sqrt(np.mean(e[:, 2] ** 2))])

    aug, white = rms("augmented"), rms("white")
    assert (aug < 0.95 * white).all()


def test_gnss_error_estimate_tracks_the_simulated_error(
        monte_carlo: dict[str, list[Run]]) -> None:
    """The estimate follows the simulated error (measured residual 0.55-0.6 of its RMS, N/E)
    and is consistent with its own covariance: the NEES at each run's last fix ~ chi2(3)
    (independent runs), and its mean over all fixes near 3 (correlated epochs: no chi2 bound)."""
    runs = monte_carlo["augmented"]
    skip = 20  # the first tau: the estimate starts at 0
    true = np.concatenate([r.gnss_err_ned_m[skip:] for r in runs])
    est = np.concatenate([r.gnss_err_est_ned_m[skip:] for r in runs])
    resid = np.sqrt(np.mean((true - est) ** 2, axis=0))
    spread = np.sqrt(np.mean(true**2, axis=0))
    assert (resid < 0.75 * spread).all()
    corr = [np.corrcoef(true[:, i], est[:, i])[0, 1] for i in range(3)]
    assert min(corr) > 0.6
    last = np.array([r.gnss_err_nees[-1] for r in runs])
    lo, hi = scipy.stats.chi2.ppf([0.005, 0.995], 3 * len(last))
    assert lo <= last.sum() <= hi
    assert 2.0 < np.concatenate([r.gnss_err_nees[skip:] for r in runs]).mean() < 4.5


def _started(params: NavParams, flight) -> NavFilter:
    """A filter started at the flight's true initial state."""
    f = NavFilter(params)
    f.initialize(0.0, *flight.truth_llh[0], flight.truth_vel[0], flight.q_nb)
    return f


def test_off_ignores_the_new_settings_and_keeps_15_states(flight_120s) -> None:
    rng = np.random.default_rng(2)
    fixes = [flight_120s.gnss(t, rng, NavParams()) for t in (1.0, 2.0)]
    out = []
    for params in (NavParams(), NavParams(gnss_error_sigma_ned_m=(9.0, 9.0, 9.0))):
        f = _started(params, flight_120s)
        for s in flight_120s.imu[:250]:
            f.predict(s)
            if fixes[0].t_s <= s.t_s < fixes[0].t_s + 0.005 or \
                    fixes[1].t_s <= s.t_s < fixes[1].t_s + 0.005:
                f.update_gnss(fixes[0] if s.t_s < 1.5 else fixes[1])
        assert f.p.shape == (15, 15) and not f.gnss_err_ned_m.any()
        out.append(f.state())
    assert np.array_equal(out[0].cov, out[1].cov) and out[0].lat_deg == out[1].lat_deg
    with pytest.raises(RuntimeError):
        f.gnss_error_covariance()


def test_augmented_p_is_block_diagonal_until_gnss_and_exports_15x15(flight_120s) -> None:
    """Propagation and non-GNSS updates leave the GNSS error block uncoupled and its estimate
    0; the INS block equals the 15-state filter's; ``state().cov`` is 15x15."""
    p15 = NavParams()
    p18 = replace(p15, gnss_error_states=True, gnss_error_tau_s=30.0)
    f15, f18 = _started(p15, flight_120s), _started(p18, flight_120s)
    for f in (f15, f18):
        for s in flight_120s.imu[:1000]:
            f.predict(s)
        assert f.update_baro(f.t, float(flight_120s.truth_at(f.t)[0][2]), 4.0).accepted
        assert f.update_heading(f.t, 0.3, 1e-4).accepted
    assert f18.p.shape == (18, 18) and f18.state().cov.shape == (15, 15)
    assert np.allclose(f18.p[:15, :15], f15.p, rtol=1e-10, atol=1e-18)
    assert not f18.p[:15, GNSS_ERR].any()
    steady = np.square(p18.gnss_error_sigma_ned_m)
    assert np.allclose(np.diag(f18.gnss_error_covariance()), steady)
    assert not f18.gnss_err_ned_m.any()


def test_start_from_gnss_correlates_position_and_gnss_error() -> None:
    """A start at a GNSS fix carries the fix's correlated error: cross-covariance -S."""
    params = NavParams(gnss_error_states=True, gnss_error_tau_s=10.0,
                       gnss_error_sigma_ned_m=(2.0, 2.0, 3.0))
    f = NavFilter(params)
    p0 = np.diag(np.full(15, 1e-2))
    f.initialize(0.0, 0.9, 0.5, 100.0, np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), p0=p0,
                 pos_from_gnss=True)
    s_b = np.diag([4.0, 4.0, 9.0])
    assert np.allclose(f.p[:3, GNSS_ERR], -s_b)
    assert np.allclose(f.state().cov[:3, :3], 1e-2 * np.eye(3) + s_b)
    assert np.all(np.linalg.eigvalsh(f.p) > 0.0)
    # a static alignment at a fix's position (the service's initializer) does the same
    from companion.nav.align import align_static

    g = NavFilter(params)
    align_static(g, 0.0, 0.9, 0.5, 100.0, np.array([0.0, 0.0, -9.8]), 0.3, pos_from_gnss=True)
    assert np.allclose(g.p[:3, GNSS_ERR], -s_b)


def test_late_gnss_fix_equals_on_time_fusion(flight_120s) -> None:
    """The history keeps the GNSS error estimate and the 18x18 P: a fix delivered 0.3 s late
    gives the state of on-time fusion (to the one-IMU-interval stamp rounding)."""
    params = NavParams(gnss_error_states=True, gnss_error_tau_s=20.0)
    rng = np.random.default_rng(3)
    fixes = [flight_120s.gnss(t, rng, params) for t in (1.0, 2.0, 3.0)]
    out = []
    for late in (False, True):
        f = _started(params, flight_120s)
        pending = list(fixes)
        for s in flight_120s.imu[:400]:
            f.predict(s)
            while pending and s.t_s >= pending[0].t_s + (0.3 if late else 0.0) - 1e-9:
                assert f.update_gnss(pending.pop(0)).accepted
        out.append((f.state(), f.gnss_err_ned_m.copy(), f.p.copy()))
    (s0, b0, p0), (s1, b1, p1) = out
    assert f.counters.get("gnss_delayed") == 3
    assert np.any(b0 != 0.0)
    assert np.allclose(b0, b1, atol=1e-6) and np.allclose(p0, p1, rtol=1e-6, atol=1e-12)
    assert abs(s0.lat_deg - s1.lat_deg) < 1e-10 and abs(s0.height_m - s1.height_m) < 1e-5


def test_gnss_error_estimate_decays_in_an_outage(flight_120s) -> None:
    """Without fixes the estimate follows the Gauss-Markov mean, e^(-t / tau), and its variance
    returns towards the steady state."""
    params = NavParams(gnss_error_states=True, gnss_error_tau_s=5.0)
    rng = np.random.default_rng(4)
    fixes = {round(t * 100): flight_120s.gnss(t, rng, params) for t in (1.0, 2.0, 3.0)}
    f = _started(params, flight_120s)
    for s in flight_120s.imu[:1300]:
        f.predict(s)
        if round(s.t_s * 100) in fixes:
            assert f.update_gnss(fixes[round(s.t_s * 100)]).accepted
            b3, var3, t3 = f.gnss_err_ned_m.copy(), np.diag(f.gnss_error_covariance()), f.t
    a = math.exp(-(f._last_p_t - t3) / params.gnss_error_tau_s)
    assert np.linalg.norm(b3) > 0.1
    assert np.allclose(f.gnss_err_ned_m, b3 * a, rtol=1e-9)
    steady = np.square(params.gnss_error_sigma_ned_m)
    var = np.diag(f.gnss_error_covariance())
    assert (var3 < var).all() and (var < steady).all()


def test_gnss_jump_rejected_with_augmented_p(flight_120s) -> None:
    """Gating and the integrity monitor (P + D0) on the 18x18 P: a 50 m jump is refused."""
    params = NavParams(gnss_error_states=True, gnss_error_tau_s=20.0)
    rng = np.random.default_rng(5)
    f = _started(params, flight_120s)
    results = []
    for s in flight_120s.imu[:3000]:
        f.predict(s)
        if abs(s.t_s - round(s.t_s)) < 1e-6 and s.t_s > 0.5:
            jump = np.array([50.0, 0.0, 0.0]) if 20.0 <= s.t_s < 25.0 else None
            results.append((s.t_s, f.update_gnss(flight_120s.gnss(s.t_s, rng, params, jump))))
    jumped = [r for t, r in results if 20.0 <= t < 25.0]
    assert jumped and all("gnss_pos_gate" in r.reason or r.reason == "integrity"
                          for r in jumped)
    assert all(r.accepted for t, r in results if t < 20.0)
    assert f.counters["gnss_pos_gate"] >= 1
    assert np.isfinite(f.p).all() and np.linalg.norm(f.gnss_err_ned_m) < 10.0


@pytest.mark.parametrize("kwargs, field", [
    ({"gnss_error_states": True, "gnss_error_tau_s": 0.0}, "gnss_error_tau_s"),
    ({"gnss_error_states": 1}, "gnss_error_states"),
    ({"gnss_error_sigma_ned_m": (1.0, 0.0, 1.0)}, "gnss_error_sigma_ned_m"),
    ({"gnss_error_sigma_ned_m": (1.0, 1.0)}, "gnss_error_sigma_ned_m"),
])
def test_bad_settings_rejected(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        NavParams(**kwargs)


def test_settings_round_trip() -> None:
    p = NavParams(gnss_error_states=True, gnss_error_tau_s=5.0,
                  gnss_error_sigma_ned_m=(2.5, 2.5, 4.0))
    assert NavParams.from_dict(p.to_dict()) == p


def test_drift_inflation_leaves_the_gnss_error_block() -> None:
    """Re-admission after INS drift inflates the INS block (x scale, cross terms x sqrt(scale))
    and keeps the GNSS error states' own covariance; P stays positive definite."""
    rng = np.random.default_rng(3)
    a = rng.normal(size=(18, 18))
    p = a @ a.T + 18.0 * np.eye(18)
    q = inflate_leading(p, 15, 9.0)
    assert np.allclose(q[:15, :15], 9.0 * p[:15, :15])
    assert np.allclose(q[:15, 15:], 3.0 * p[:15, 15:]) and np.allclose(q[15:, 15:], p[15:, 15:])
    assert np.linalg.eigvalsh(q).min() > 0.0
    assert np.allclose(inflate_leading(p[:15, :15], 15, 9.0), 9.0 * p[:15, :15])
