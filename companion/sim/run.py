"""Drive the navigation filter over a simulated flight and score it against truth.

:func:`simulate` turns a :class:`Scenario` into sensor data, :func:`epochs` merges the data into
one time-ordered stream (what a live link would deliver: IMU samples, GNSS fixes at their epoch,
optical fixes at capture time + latency), and :func:`run` feeds the stream to a NavFilter and
records, at a fixed rate, the errors in the filter's own error-state convention
(companion.nav.errormodel: true minus estimate, attitude C_true = (I + [phi x]) C_est) with the
filter's covariance, NEES, per-update NIS and the integrity status.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from companion.nav.earth import geodetic_offset_ned_m, offset_geodetic
from companion.nav.filter import NavFilter, UpdateResult
from companion.nav.params import NavParams
from companion.nav.rotations import quat_mult, rotvec_to_quat
from companion.sim import sensors
from companion.sim.trajectory import Flight, Trajectory, generate, paper_flight
from companion.types import GnssFix, ImuSample, NavState, VisionFix


@dataclass(frozen=True)
class Scenario:
    """What to simulate; ``None`` disables a sensor, ``imu=None`` means NavParams' IMU."""

    flight: Flight = field(default_factory=paper_flight)
    imu_rate_hz: float = 100.0
    imu: sensors.ImuErrors | None = None
    gnss: sensors.GnssConfig | None = field(default_factory=sensors.GnssConfig)
    optical: sensors.OpticalConfig | None = field(default_factory=sensors.OpticalConfig)
    baro: sensors.BaroConfig | None = None
    init_error: bool = True  # start from truth plus an error drawn from the filter's P0
    record_hz: float = 5.0


@dataclass
class SensorData:
    traj: Trajectory
    imu: sensors.ImuMeasurements
    gnss: sensors.GnssSeries | None
    optical: list[sensors.OpticalFix]
    baro: sensors.BaroSeries | None


def simulate(scenario: Scenario, params: NavParams, rng: np.random.Generator,
             traj: Trajectory | None = None) -> SensorData:
    """Sensor data for one run (pass ``traj`` to reuse a generated trajectory)."""
    if traj is None:
        traj = generate(scenario.flight, scenario.imu_rate_hz)
    imu_err = scenario.imu or sensors.ImuErrors.from_params(params)
    return SensorData(
        traj,
        sensors.simulate_imu(traj, imu_err, rng),
        sensors.simulate_gnss(traj, scenario.gnss, rng) if scenario.gnss else None,
        sensors.simulate_optical(traj, scenario.optical, rng) if scenario.optical else [],
        sensors.simulate_baro(traj, scenario.baro, rng) if scenario.baro else None,
    )


@dataclass(frozen=True)
class HeadingFix:
    t_s: float
    heading_rad: float
    var_rad2: float


@dataclass(frozen=True)
class BaroFix:
    t_s: float
    height_m: float
    var_m2: float


Event = ImuSample | GnssFix | VisionFix | HeadingFix | BaroFix


def epochs(data: SensorData) -> Iterator[tuple[ImuSample, list[Event]]]:
    """Each IMU sample with the aiding items delivered right after it, in delivery order.

    GNSS and barometer items follow the IMU sample of their epoch; optical fixes (stamped at
    capture) follow the first IMU sample at or after their arrival (capture + latency).
    """
    aiding: list[tuple[float, int, Event]] = []
    if data.gnss is not None:
        aiding += [(f.t_s, 0, f) for f in data.gnss.fixes]
    for o in data.optical:
        item = o.fix if o.has_position else HeadingFix(
            o.fix.t_s, o.fix.heading_rad, float(o.fix.cov_neh[2, 2]))
        aiding.append((o.arrival_s, 1, item))
    if data.baro is not None:
        var = data.baro.var_m2
        aiding += [(float(t), 2, BaroFix(float(t), float(h), var))
                   for t, h in zip(data.baro.t_s, data.baro.height_m, strict=True)]
    aiding.sort(key=lambda e: (e[0], e[1]))
    t, dt = data.traj.t_s, data.traj.dt_s
    acc, gyr = data.imu.accel_mps2, data.imu.gyro_radps
    j = 0
    for k in range(len(acc)):
        tk = float(t[k + 1])
        due: list[Event] = []
        while j < len(aiding) and aiding[j][0] <= tk + 1e-9:
            due.append(aiding[j][2])
            j += 1
        yield ImuSample(tk, acc[k], gyr[k], dt), due


@dataclass
class UpdateLog:
    """Per-update outcomes of one aiding type."""

    t_s: list[float] = field(default_factory=list)
    nis: list[float] = field(default_factory=list)
    dof: list[int] = field(default_factory=list)
    accepted: list[bool] = field(default_factory=list)
    reason: list[str] = field(default_factory=list)

    def add(self, t_s: float, r: UpdateResult) -> None:
        self.t_s.append(t_s)
        self.nis.append(float(r.nis))
        self.dof.append(int(r.dof))
        self.accepted.append(bool(r.accepted))
        self.reason.append(r.reason)


@dataclass
class RunResult:
    """Recorded at ``t_s``: errors (true minus estimate, eq. 5 order), filter sigmas, NEES."""

    t_s: np.ndarray
    err: np.ndarray  # (n, 15): pos NED m, vel NED m/s, att rad, accel bias m/s^2, gyro rad/s
    sigma: np.ndarray  # (n, 15) sqrt(diag P)
    nees: np.ndarray  # (n,) 15-state
    nees_pva: np.ndarray  # (n,) position, velocity, attitude (9 states)
    gnss_pos_err_ned_m: np.ndarray  # the GNSS receiver's own errors (GNSS-alone solution)
    gnss_vel_err_ned_mps: np.ndarray
    updates: dict[str, UpdateLog]
    integrity_t_s: np.ndarray
    integrity_status: list[str]
    counters: dict[str, int]


def state_error(traj: Trajectory, k: int, truth_ba: np.ndarray, truth_bg: np.ndarray,
                s: NavState) -> np.ndarray:
    """15-state error (true minus estimate) of NavState ``s`` against truth epoch ``k``."""
    e = np.empty(15)
    e[0:3] = -geodetic_offset_ned_m(math.radians(s.lat_deg), math.radians(s.lon_deg), s.height_m,
                                    (traj.lat_rad[k], traj.lon_rad[k], traj.height_m[k]))
    e[3:6] = traj.vel_ned_mps[k] - s.vel_ned_mps
    # C_true C_est^T = exp([phi x]); scipy quaternions are scalar-last
    rot = Rotation.from_quat(traj.q_nb[k][[1, 2, 3, 0]]) * Rotation.from_quat(
        np.asarray(s.q_nb)[[1, 2, 3, 0]]).inv()
    e[6:9] = rot.as_rotvec()
    e[9:12] = truth_ba - s.accel_bias_mps2
    e[12:15] = truth_bg - s.gyro_bias_radps
    return e


def initial_estimate(traj: Trajectory, params: NavParams, rng: np.random.Generator | None
                     ) -> tuple[float, float, float, np.ndarray, np.ndarray]:
    """Initial lat, lon, h, velocity, q_nb: truth minus an error drawn from the filter's P0
    (position, velocity, levelling and heading sigmas of NavParams), or truth if rng is None."""
    lat, lon, h = float(traj.lat_rad[0]), float(traj.lon_rad[0]), float(traj.height_m[0])
    vel, q = traj.vel_ned_mps[0].copy(), traj.q_nb[0].copy()
    if rng is None:
        return lat, lon, h, vel, q
    dp = rng.standard_normal(3) * np.asarray(params.init_pos_sigma_ned_m)
    dv = rng.standard_normal(3) * params.init_vel_sigma_mps
    phi = rng.standard_normal(3) * np.array(
        [params.init_level_sigma_rad, params.init_level_sigma_rad, params.init_heading_sigma_rad])
    lat, lon, h = offset_geodetic(lat, lon, h, -dp)
    # C_est = exp(-[phi x]) C_true, so that C_true = (I + [phi x]) C_est to first order
    return lat, lon, h, vel - dv, quat_mult(rotvec_to_quat(-phi), q)


def run(scenario: Scenario, params: NavParams | None = None, seed: int = 0,
        traj: Trajectory | None = None, filt: NavFilter | None = None) -> RunResult:
    """One seeded run of NavFilter over ``scenario``."""
    params = params or NavParams()
    rng = np.random.default_rng(seed)
    data = simulate(scenario, params, rng, traj)
    traj = data.traj
    f = filt or NavFilter(params)
    f.initialize(float(traj.t_s[0]),
                 *initial_estimate(traj, params, rng if scenario.init_error else None))
    record_every = max(1, round(1.0 / (scenario.record_hz * traj.dt_s)))
    n_rec = len(traj.accel_mps2) // record_every
    t_rec, err, sig = np.empty(n_rec), np.empty((n_rec, 15)), np.empty((n_rec, 15))
    nees, nees_pva = np.empty(n_rec), np.empty(n_rec)
    updates = {k: UpdateLog() for k in ("gnss", "vision", "heading", "baro")}
    integ_t: list[float] = []
    integ: list[str] = []
    i_rec = 0
    for k, (imu, due) in enumerate(epochs(data), start=1):
        f.predict(imu)
        for item in due:
            _apply(f, item, updates, integ_t, integ)
        if k % record_every or i_rec >= n_rec:
            continue
        s = f.state()
        e = state_error(traj, k, data.imu.accel_bias_mps2[k - 1],
                        data.imu.gyro_bias_radps[k - 1], s)
        t_rec[i_rec], err[i_rec] = imu.t_s, e
        sig[i_rec] = np.sqrt(np.maximum(np.diag(s.cov), 0.0))
        nees[i_rec] = _nees(s.cov, e)
        nees_pva[i_rec] = _nees(s.cov[:9, :9], e[:9])
        i_rec += 1
    g = data.gnss
    return RunResult(
        t_rec[:i_rec], err[:i_rec], sig[:i_rec], nees[:i_rec], nees_pva[:i_rec],
        g.pos_err_ned_m if g else np.zeros((0, 3)), g.vel_err_ned_mps if g else np.zeros((0, 3)),
        updates, np.array(integ_t), integ, dict(f.counters))


def _apply(f: NavFilter, item: Event, updates: dict[str, UpdateLog], integ_t: list[float],
           integ: list[str]) -> None:
    if isinstance(item, GnssFix):
        updates["gnss"].add(item.t_s, f.update_gnss(item))
        integ_t.append(item.t_s)
        integ.append(f.integrity.status)
    elif isinstance(item, VisionFix):
        updates["vision"].add(item.t_s, f.update_vision(item))
    elif isinstance(item, HeadingFix):
        updates["heading"].add(item.t_s, f.update_heading(item.t_s, item.heading_rad,
                                                          item.var_rad2))
    elif isinstance(item, BaroFix):
        updates["baro"].add(item.t_s, f.update_baro(item.t_s, item.height_m, item.var_m2))


def _nees(p: np.ndarray, e: np.ndarray) -> float:
    """e^T P^-1 e via Cholesky (NaN if P is not positive definite)."""
    try:
        c = np.linalg.cholesky(p)
    except np.linalg.LinAlgError:
        return math.nan
    y = np.linalg.solve(c, e)
    return float(y @ y)
