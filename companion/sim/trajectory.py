"""Flight trajectories with truth and the ideal IMU output that reproduces them.

A flight is a start state plus a list of segments (take-off roll, speed change, climb, straight
leg, coordinated turn, figure-eight). Each segment is compiled into *pieces* over which three
command channels (bank angle, flight-path angle, airspeed) move from one value to another along a
quintic smoothstep, so attitude rates and accelerations are continuous. Heading follows the
coordinated-turn relation psi_dot = g tan(phi) / V; pitch equals the flight-path angle (no angle of
attack, no wind, no sideslip).

Truth is evaluated on a fine grid (``substeps`` per IMU interval), position is integrated on the
WGS-84 ellipsoid, and the ideal IMU *increments* are the integrals over each IMU interval of

* specific force  f_b = C_bn (dv_n/dt + (2 w_ie + w_en) x v_n - g_n)  (Groves 2013 eq. 5.46
  inverted)
* angular rate    w_ib_b = w_nb_b + C_bn (w_ie + w_en)  (Groves 2013 eq. 5.54 inverted)

by composite Simpson over the sub-steps, as a real IMU integrates its sensors between outputs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.integrate import cumulative_simpson
from scipy.interpolate import RegularGridInterpolator

from companion.nav import earth
from companion.nav.earth import G0_MPS2

_GL_X, _GL_W = np.polynomial.legendre.leggauss(24)
_GL_TAU = 0.5 * (_GL_X + 1.0)  # Gauss-Legendre nodes on [0, 1]
_GL_W01 = 0.5 * _GL_W


# ---------------------------------------------------------------- segments


@dataclass(frozen=True)
class Takeoff:
    """Ground roll from rest to ``speed_mps`` with peak acceleration ``accel_mps2``."""

    speed_mps: float = 20.0
    accel_mps2: float = 2.5


@dataclass(frozen=True)
class SpeedChange:
    """Level change of airspeed to ``speed_mps`` with peak acceleration ``accel_mps2``."""

    speed_mps: float
    accel_mps2: float = 1.0


@dataclass(frozen=True)
class Straight:
    """Constant-speed leg along the current heading and flight-path angle."""

    duration_s: float


@dataclass(frozen=True)
class Climb:
    """Height change (negative: descent) at flight-path angle ``angle_deg``, entered and left
    over ``ramp_s``."""

    delta_height_m: float
    angle_deg: float = 5.0
    ramp_s: float = 4.0


@dataclass(frozen=True)
class Turn:
    """Coordinated level turn by ``angle_deg`` (positive: to the right) at ``bank_deg``."""

    angle_deg: float
    bank_deg: float = 25.0
    ramp_s: float = 3.0


@dataclass(frozen=True)
class FigureEight:
    """A full right turn followed by a full left turn at ``bank_deg``."""

    bank_deg: float = 30.0
    ramp_s: float = 3.0


Segment = Takeoff | SpeedChange | Straight | Climb | Turn | FigureEight


@dataclass(frozen=True)
class Flight:
    """Initial state and segments of a flight; ``speed_mps=0`` starts at rest (before take-off)."""

    segments: tuple[Segment, ...]
    lat_deg: float = 50.45
    lon_deg: float = 30.52
    height_m: float = 600.0
    heading_deg: float = 0.0
    speed_mps: float = 20.0


def paper_flight(legs: int = 4, leg_s: float = 40.0) -> Flight:
    """Paper-like flight at 20 m/s and ~600 m: straight legs joined by 90 deg turns, a climb,
    a descent and a figure-eight (about 8 minutes with the defaults)."""
    segs: list[Segment] = [Straight(30.0), Climb(100.0, 5.0)]
    for i in range(legs):
        segs += [Straight(leg_s), Turn(90.0 if i % 2 == 0 else -90.0, 25.0)]
    segs += [FigureEight(30.0), Straight(30.0), Climb(-100.0, 4.0), Straight(30.0)]
    return Flight(tuple(segs), height_m=600.0, speed_mps=20.0)


def turn_flight() -> Flight:
    """A ~40 s flight over the shipped map's area for pipeline tests: leg, 90 deg turn, leg."""
    return Flight((Straight(10.0), Turn(90.0, 20.0), Straight(10.0)), lat_deg=47.02,
                  lon_deg=-99.15, height_m=1250.0, heading_deg=90.0, speed_mps=20.0)


def short_flight() -> Flight:
    """A ~100 s flight for tests: leg, climb, coordinated turns both ways, leg."""
    return Flight(
        (Straight(10.0), Climb(30.0, 6.0), Turn(120.0, 30.0), Straight(10.0),
         Turn(-120.0, 30.0), Straight(10.0)),
        height_m=500.0,
        speed_mps=20.0,
    )


def takeoff_flight() -> Flight:
    """Take-off roll from rest, climb-out and a circuit: exercises the ground-start path."""
    return Flight(
        (Straight(5.0), Takeoff(22.0, 2.5), Climb(150.0, 8.0), Turn(180.0, 25.0),
         Straight(30.0), SpeedChange(28.0), Turn(-180.0, 25.0), Straight(20.0)),
        height_m=150.0,
        speed_mps=0.0,
    )


# ---------------------------------------------------------------- compilation


@dataclass(frozen=True)
class _Piece:
    duration_s: float
    bank0: float
    bank1: float
    gamma0: float
    gamma1: float
    speed0: float
    speed1: float


def _smooth(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Quintic smoothstep s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 and ds/dtau (C2 at both ends)."""
    s = tau**3 * (10.0 + tau * (-15.0 + 6.0 * tau))
    ds = 30.0 * tau**2 * (1.0 - tau) ** 2
    return s, ds


def _ramp_mean(fn, a: float, b: float) -> float:
    """Mean of fn(a + (b - a) s(tau)) over tau in [0, 1] (Gauss-Legendre)."""
    s, _ = _smooth(_GL_TAU)
    return float(_GL_W01 @ fn(a + (b - a) * s))


def _symmetric(total: float, level: float, ramp_s: float, rate, what: str) -> float:
    """Hold time so that ramp-up + hold + ramp-down accumulates ``total`` of ``rate(level)``."""
    per_ramp = ramp_s * _ramp_mean(rate, 0.0, level)
    hold = (total - 2.0 * per_ramp) / float(rate(np.array(level)))
    if hold < 0.0:
        raise ValueError(f"{what}: too small for its {ramp_s} s ramps; shorten ramp_s")
    return hold


def _compile(flight: Flight) -> list[_Piece]:
    """Turn segments into pieces, checking each one is flyable from the state it starts in."""
    pieces: list[_Piece] = []
    speed = flight.speed_mps
    if speed < 0.0:
        raise ValueError("Flight.speed_mps must be >= 0")

    def hold(duration: float, bank: float = 0.0, gamma: float = 0.0) -> None:
        if duration > 0.0:
            pieces.append(_Piece(duration, bank, bank, gamma, gamma, speed, speed))

    def ramp(duration: float, bank=(0.0, 0.0), gamma=(0.0, 0.0), v1: float | None = None) -> None:
        pieces.append(_Piece(duration, *bank, *gamma, speed, speed if v1 is None else v1))

    for seg in flight.segments:
        if isinstance(seg, Straight):
            if seg.duration_s <= 0.0:
                raise ValueError(f"{seg}: duration_s must be > 0")
            hold(seg.duration_s)
        elif isinstance(seg, Takeoff | SpeedChange):
            if seg.speed_mps <= 0.0 or seg.accel_mps2 <= 0.0:
                raise ValueError(f"{seg}: speed_mps and accel_mps2 must be > 0")
            if isinstance(seg, Takeoff) and speed != 0.0:
                raise ValueError(f"{seg}: take-off must start at rest")
            # quintic smoothstep peaks at 1.875x its mean slope
            duration = 1.875 * abs(seg.speed_mps - speed) / seg.accel_mps2
            if duration > 0.0:
                ramp(duration, v1=seg.speed_mps)
                speed = seg.speed_mps
        else:
            if speed < 5.0:
                raise ValueError(f"{seg}: needs airspeed >= 5 m/s (add Takeoff/SpeedChange)")
            if isinstance(seg, Climb):
                gamma = math.copysign(math.radians(seg.angle_deg), seg.delta_height_m)
                climb_rate = lambda g, v=speed: v * np.sin(g)  # noqa: E731
                h = _symmetric(seg.delta_height_m, gamma, seg.ramp_s, climb_rate, str(seg))
                ramp(seg.ramp_s, gamma=(0.0, gamma))
                hold(h, gamma=gamma)
                ramp(seg.ramp_s, gamma=(gamma, 0.0))
            else:
                turns = [(seg.angle_deg, seg.bank_deg)] if isinstance(seg, Turn) else [
                    (360.0, seg.bank_deg), (-360.0, seg.bank_deg)]
                for angle_deg, bank_deg in turns:
                    if not 0.0 < bank_deg < 60.0:
                        raise ValueError(f"{seg}: bank_deg must be in (0, 60)")
                    bank = math.copysign(math.radians(bank_deg), angle_deg)
                    rate = lambda b, v=speed: G0_MPS2 * np.tan(b) / v  # noqa: E731
                    h = _symmetric(math.radians(angle_deg), bank, seg.ramp_s, rate, str(seg))
                    ramp(seg.ramp_s, bank=(0.0, bank))
                    hold(h, bank=bank)
                    ramp(seg.ramp_s, bank=(bank, 0.0))
    if not pieces:
        raise ValueError("Flight has no segments")
    return pieces


# ---------------------------------------------------------------- evaluation


@dataclass
class Trajectory:
    """Truth at IMU epochs ``t_s[0..N]`` and the ideal IMU for the N intervals between them.

    ``accel_mps2[k]``/``gyro_radps[k]`` are the mean specific force / angular rate (body FRD)
    over ``(t_s[k], t_s[k+1]]``, i.e. increment / dt, the sample an IMU outputs at ``t_s[k+1]``.
    ``accel_bias``-free, noise-free; add errors with companion.sim.sensors.
    """

    t_s: np.ndarray
    lat_rad: np.ndarray
    lon_rad: np.ndarray
    height_m: np.ndarray
    vel_ned_mps: np.ndarray
    q_nb: np.ndarray
    euler_rad: np.ndarray
    accel_mps2: np.ndarray
    gyro_radps: np.ndarray
    dt_s: float
    flight: Flight = field(repr=False)

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0])


def _euler_to_quat(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """q_nb = q_z(yaw) q_y(pitch) q_x(roll), vectorised ZYX (same as rotations.euler_to_quat)."""
    cr, sr = np.cos(0.5 * roll), np.sin(0.5 * roll)
    cp, sp = np.cos(0.5 * pitch), np.sin(0.5 * pitch)
    cy, sy = np.cos(0.5 * yaw), np.sin(0.5 * yaw)
    q = np.stack(
        [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
         cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], axis=-1)
    return np.where(q[:, :1] < 0.0, -q, q)


def _euler_to_dcm(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """C_nb, vectorised Groves 2013 eq. 2.24 (same as rotations.euler_to_dcm)."""
    cr, sr, cp, sp, cy, sy = (np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch),
                              np.cos(yaw), np.sin(yaw))
    c = np.empty((len(roll), 3, 3))
    c[:, 0, 0], c[:, 0, 1], c[:, 0, 2] = cp * cy, -cr * sy + sr * sp * cy, sr * sy + cr * sp * cy
    c[:, 1, 0], c[:, 1, 1], c[:, 1, 2] = cp * sy, cr * cy + sr * sp * sy, -sr * cy + cr * sp * sy
    c[:, 2, 0], c[:, 2, 1], c[:, 2, 2] = -sp, sr * cp, cr * cp
    return c


class _EarthTable:
    """earth.radii_m / earth.gravity_mps2 tabulated over a flight's small lat/height box.

    Linear interpolation error is < 1e-9 relative over the box (the functions are nearly
    linear there); this keeps the Earth model in one place while evaluating it on 10^5+ points.
    """

    def __init__(self, lat_rad: float, h_min_m: float, h_max_m: float, span_rad: float = 0.02):
        self.lat = np.linspace(lat_rad - span_rad, lat_rad + span_rad, 41)
        self.h = np.linspace(h_min_m - 100.0, h_max_m + 100.0, 9)
        radii = np.array([earth.radii_m(x) for x in self.lat])
        self.r_n, self.r_e = radii[:, 0], radii[:, 1]
        g = np.array([[earth.gravity_mps2(a, b) for b in self.h] for a in self.lat])
        self._g = RegularGridInterpolator((self.lat, self.h), g)

    def radii(self, lat_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self._check(lat_rad)
        return np.interp(lat_rad, self.lat, self.r_n), np.interp(lat_rad, self.lat, self.r_e)

    def gravity(self, lat_rad: np.ndarray, height_m: np.ndarray) -> np.ndarray:
        self._check(lat_rad)
        return self._g(np.column_stack([lat_rad, height_m]))

    def _check(self, lat_rad: np.ndarray) -> None:
        if lat_rad.min() < self.lat[0] or lat_rad.max() > self.lat[-1]:
            raise ValueError("flight leaves the tabulated latitude band (> ~100 km north-south)")


def generate(flight: Flight, imu_rate_hz: float = 100.0, substeps: int = 4) -> Trajectory:
    """Evaluate ``flight`` at ``imu_rate_hz`` with ideal IMU increments (Simpson over
    ``substeps`` sub-intervals, an even number)."""
    if imu_rate_hz <= 0.0 or substeps < 2 or substeps % 2:
        raise ValueError("imu_rate_hz must be > 0 and substeps an even number >= 2")
    pieces = _compile(flight)
    dt = 1.0 / imu_rate_hz
    starts = np.concatenate([[0.0], np.cumsum([p.duration_s for p in pieces])])
    n_imu = math.floor(starts[-1] / dt + 1e-9)
    h_fine = dt / substeps
    t = np.arange(n_imu * substeps + 1) * h_fine

    # command channels and their time derivatives
    idx = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(pieces) - 1)
    dur = np.array([p.duration_s for p in pieces])[idx]
    s, ds = _smooth(np.clip((t - starts[idx]) / dur, 0.0, 1.0))
    ch = {}
    for name in ("bank", "gamma", "speed"):
        a = np.array([getattr(p, name + "0") for p in pieces])[idx]
        b = np.array([getattr(p, name + "1") for p in pieces])[idx]
        ch[name], ch[name + "_dot"] = a + (b - a) * s, (b - a) * ds / dur
    roll, roll_dot = ch["bank"], ch["bank_dot"]
    pitch, pitch_dot = ch["gamma"], ch["gamma_dot"]
    speed, speed_dot = ch["speed"], ch["speed_dot"]
    moving = speed > 1e-9
    yaw_dot = np.where(moving, G0_MPS2 * np.tan(roll) / np.where(moving, speed, 1.0), 0.0)
    yaw = math.radians(flight.heading_deg) + cumulative_simpson(yaw_dot, dx=h_fine, initial=0.0)

    # velocity and its derivative (NED)
    cg, sg, cy, sy = np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    u = np.column_stack([cg * cy, cg * sy, -sg])
    du_dgamma = np.column_stack([-sg * cy, -sg * sy, -cg])
    du_dyaw = np.column_stack([-cg * sy, cg * cy, np.zeros_like(cg)])
    vel = speed[:, None] * u
    acc = speed_dot[:, None] * u + speed[:, None] * (
        pitch_dot[:, None] * du_dgamma + yaw_dot[:, None] * du_dyaw)

    # position on the ellipsoid (Groves 2013 eqs. 5.56: h' = -vD, L' = vN/(RN+h), l' = vE/(..))
    lat0, lon0 = math.radians(flight.lat_deg), math.radians(flight.lon_deg)
    height = flight.height_m + cumulative_simpson(-vel[:, 2], dx=h_fine, initial=0.0)
    table = _EarthTable(lat0, float(height.min()), float(height.max()))
    lat = np.full_like(t, lat0)
    for _ in range(3):  # fixed point: radii depend (weakly) on latitude
        r_n, r_e = table.radii(lat)
        lat = lat0 + cumulative_simpson(vel[:, 0] / (r_n + height), dx=h_fine, initial=0.0)
    r_n, r_e = table.radii(lat)
    lon = lon0 + cumulative_simpson(
        vel[:, 1] / ((r_e + height) * np.cos(lat)), dx=h_fine, initial=0.0)

    # Earth and transport rates (Groves 2013 eqs. 2.123, 5.44), gravity (earth.gravity_mps2)
    w_ie = earth.OMEGA_IE_RADPS * np.column_stack(
        [np.cos(lat), np.zeros_like(lat), -np.sin(lat)])
    w_en = np.column_stack([vel[:, 1] / (r_e + height), -vel[:, 0] / (r_n + height),
                            -vel[:, 1] * np.tan(lat) / (r_e + height)])
    g_ned = np.zeros_like(vel)
    g_ned[:, 2] = table.gravity(lat, height)

    c_nb = _euler_to_dcm(roll, pitch, yaw)
    f_ned = acc + np.cross(2.0 * w_ie + w_en, vel) - g_ned
    f_body = np.einsum("kji,kj->ki", c_nb, f_ned)  # C_bn = C_nb^T
    w_nb_body = np.column_stack([  # Euler-rate kinematics, ZYX
        roll_dot - yaw_dot * np.sin(pitch),
        pitch_dot * np.cos(roll) + yaw_dot * np.sin(roll) * np.cos(pitch),
        yaw_dot * np.cos(roll) * np.cos(pitch) - pitch_dot * np.sin(roll),
    ])
    w_ib_body = w_nb_body + np.einsum("kji,kj->ki", c_nb, w_ie + w_en)

    # composite Simpson over each IMU interval -> mean rate = increment / dt
    weights = np.ones(substeps + 1)
    weights[1:-1:2], weights[2:-1:2] = 4.0, 2.0
    weights /= 3.0 * substeps

    def interval_mean(x: np.ndarray) -> np.ndarray:
        win = np.lib.stride_tricks.sliding_window_view(x, substeps + 1, axis=0)[::substeps]
        return np.einsum("kcs,s->kc", win, weights)

    e = slice(None, None, substeps)
    return Trajectory(
        t_s=t[e], lat_rad=lat[e], lon_rad=lon[e], height_m=height[e], vel_ned_mps=vel[e],
        q_nb=_euler_to_quat(roll[e], pitch[e], yaw[e]),
        euler_rad=np.column_stack([roll[e], pitch[e], (yaw[e] + np.pi) % (2 * np.pi) - np.pi]),
        accel_mps2=interval_mean(f_body), gyro_radps=interval_mean(w_ib_body),
        dt_s=dt, flight=flight,
    )
