"""Strapdown mechanization in the local-level NED frame at IMU rate.

One step takes bias-corrected body increments (delta-angle rad, delta-velocity m/s) over dt:

* coning and sculling with the previous interval's increments, Savage (1998, "Strapdown
  inertial navigation integration algorithm design", parts 1-2: "two-sample" forms
  beta = dtheta_prev x dtheta / 12 and
  dv_scul = (dtheta_prev x dv + dv_prev x dtheta) / 12) plus the rotation compensation
  dtheta x dv / 2 (Groves 2013 section 5.5.4);
* attitude: q_nb+ = q(-omega_in dt) * q_nb * q(alpha), Earth rate and transport rate from
  the previous state (Groves section 5.4.1, Savage 2000 section 7.1);
* velocity: dv_ned = C_nb dv_comp - (omega_in dt) x (C_nb dv_comp) / 2, then gravity and
  Coriolis, Groves eq. 5.54 with the section 5.5.2 frame-rotation correction;
* position: trapezoidal height, latitude and longitude updates, Groves eq. 5.56.

The hot path uses Python floats: for 3-vectors that is several times faster than numpy.
"""

from __future__ import annotations

import math

import numpy as np

from companion.nav import earth
from companion.nav.rotations import quat_to_dcm

_OM = earth.OMEGA_IE_RADPS


class Strapdown:
    """Nominal INS state (position, velocity, attitude) and its IMU-rate integration."""

    __slots__ = ("dth_prev", "dv_prev", "f_body", "h", "lat", "lon", "q", "v", "w_body")

    def __init__(
        self, lat_rad: float, lon_rad: float, height_m: float, vel_ned_mps, q_nb
    ) -> None:
        self.lat = float(lat_rad)
        self.lon = float(lon_rad)
        self.h = float(height_m)
        self.v = [float(x) for x in vel_ned_mps]
        qn = np.asarray(q_nb, dtype=float)
        qn = qn / math.sqrt(float(qn @ qn))
        self.q = [float(x) for x in qn]
        self.dth_prev = (0.0, 0.0, 0.0)
        self.dv_prev = (0.0, 0.0, 0.0)
        self.w_body = (0.0, 0.0, 0.0)  # last bias-corrected angular rate, for lever arms
        # last bias-corrected specific force, to bridge a gap (None: no sample integrated yet)
        self.f_body: tuple[float, float, float] | None = None

    # --- snapshots (for the delayed-measurement history) ---
    def snapshot(self) -> tuple:
        return (self.lat, self.lon, self.h, tuple(self.v), tuple(self.q),
                self.dth_prev, self.dv_prev, self.w_body, self.f_body)

    def restore(self, s: tuple) -> None:
        self.lat, self.lon, self.h = s[0], s[1], s[2]
        self.v, self.q = list(s[3]), list(s[4])
        self.dth_prev, self.dv_prev, self.w_body, self.f_body = s[5], s[6], s[7], s[8]

    # --- views ---
    def vel_ned(self) -> np.ndarray:
        return np.array(self.v)

    def q_nb(self) -> np.ndarray:
        return np.array(self.q)

    def c_nb(self) -> np.ndarray:
        return quat_to_dcm(np.array(self.q))

    def coast(self, dt: float) -> None:
        """Dead-reckon position at constant velocity and attitude across an IMU outage."""
        r_n, r_e = earth.radii_m(self.lat)
        vn, ve, vd = self.v
        self.h -= vd * dt
        self.lon += ve * dt / ((r_e + self.h) * math.cos(self.lat))
        self.lat += vn * dt / (r_n + self.h)
        self.dth_prev = self.dv_prev = (0.0, 0.0, 0.0)  # no coning/sculling across the gap

    def bridge(self, dt: float) -> None:
        """Hold the last rates and specific force across an IMU outage: one rectangle-rule
        step over it, with no coning or sculling across it (they need both neighbours). A
        vehicle turning at 50 deg/s through a 0.12 s loss of PX4's IMU stream otherwise came
        out of it 6 deg off in heading (``coast``), past the matcher's heading search. Before
        any sample (a gap straight after the start) there is nothing to hold: ``coast``."""
        if self.f_body is None:
            self.coast(dt)
            return
        (wx, wy, wz), (fx, fy, fz) = self.w_body, self.f_body
        self.dth_prev = self.dv_prev = (0.0, 0.0, 0.0)
        self.step((wx * dt, wy * dt, wz * dt), (fx * dt, fy * dt, fz * dt), dt)
        self.dth_prev = self.dv_prev = (0.0, 0.0, 0.0)

    def step(self, dth: tuple[float, float, float], dv: tuple[float, float, float],
             dt: float) -> tuple[float, float, float]:
        """Integrate one interval; returns the specific-force increment resolved in NED (m/s)."""
        ax, ay, az = dth
        ux, uy, uz = dv
        px, py, pz = self.dth_prev
        pvx, pvy, pvz = self.dv_prev
        self.dth_prev, self.dv_prev = dth, dv
        inv_dt = 1.0 / dt
        self.w_body = (ax * inv_dt, ay * inv_dt, az * inv_dt)
        self.f_body = (ux * inv_dt, uy * inv_dt, uz * inv_dt)
        # coning-corrected rotation vector alpha = dth + dth_prev x dth / 12
        bx = ax + (py * az - pz * ay) / 12.0
        by = ay + (pz * ax - px * az) / 12.0
        bz = az + (px * ay - py * ax) / 12.0
        # rotation compensation + sculling
        sx = ux + 0.5 * (ay * uz - az * uy) + ((py * uz - pz * uy) + (pvy * az - pvz * ay)) / 12.0
        sy = uy + 0.5 * (az * ux - ax * uz) + ((pz * ux - px * uz) + (pvz * ax - pvx * az)) / 12.0
        sz = uz + 0.5 * (ax * uy - ay * ux) + ((px * uy - py * ux) + (pvx * ay - pvy * ax)) / 12.0

        lat, h = self.lat, self.h
        vn, ve, vd = self.v
        sl, cl = math.sin(lat), math.cos(lat)
        d = 1.0 - earth.E2 * sl * sl
        r_e = earth.A_M / math.sqrt(d)
        r_n = r_e * (1.0 - earth.E2) / d
        rn_h, re_h = r_n + h, r_e + h
        # Earth rate and transport rate in NED (Groves 2.123, 5.44)
        wie_n, wie_d = _OM * cl, -_OM * sl
        wen_n, wen_e, wen_d = ve / re_h, -vn / rn_h, -ve * sl / cl / re_h
        win_n, win_e, win_d = wie_n + wen_n, wen_e, wie_d + wen_d

        qw, qx, qy, qz = self.q
        # DCM of the start-of-interval attitude
        c00 = qw * qw + qx * qx - qy * qy - qz * qz
        c01 = 2.0 * (qx * qy - qw * qz)
        c02 = 2.0 * (qx * qz + qw * qy)
        c10 = 2.0 * (qx * qy + qw * qz)
        c11 = qw * qw - qx * qx + qy * qy - qz * qz
        c12 = 2.0 * (qy * qz - qw * qx)
        c20 = 2.0 * (qx * qz - qw * qy)
        c21 = 2.0 * (qy * qz + qw * qx)
        c22 = qw * qw - qx * qx - qy * qy + qz * qz
        fn = c00 * sx + c01 * sy + c02 * sz
        fe = c10 * sx + c11 * sy + c12 * sz
        fd = c20 * sx + c21 * sy + c22 * sz
        # nav-frame rotation during the interval (Savage 2000 section 7.2.2.2)
        tn, te, td = win_n * dt, win_e * dt, win_d * dt
        fn, fe, fd = (fn - 0.5 * (te * fd - td * fe), fe - 0.5 * (td * fn - tn * fd),
                      fd - 0.5 * (tn * fe - te * fn))

        # attitude: body rotation q(alpha) on the right ...
        qb = _rotvec_quat(bx, by, bz)
        qw, qx, qy, qz = _qmul(qw, qx, qy, qz, *qb)
        # ... and nav-frame rotation q(-omega_in dt) on the left
        qn = _rotvec_quat(-tn, -te, -td)
        qw, qx, qy, qz = _qmul(*qn, qw, qx, qy, qz)
        inv = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        if qw < 0.0:
            inv = -inv
        self.q = [qw * inv, qx * inv, qy * inv, qz * inv]

        # velocity: Coriolis (2 w_ie + w_en) x v and gravity (Groves 5.54)
        cn, ce, cd = 2.0 * wie_n + wen_n, wen_e, 2.0 * wie_d + wen_d
        g = earth.gravity_mps2(lat, h)
        vn1 = vn + fn - (ce * vd - cd * ve) * dt
        ve1 = ve + fe - (cd * vn - cn * vd) * dt
        vd1 = vd + fd + (g - (cn * ve - ce * vn)) * dt
        self.v = [vn1, ve1, vd1]

        # position: Groves 5.56 (trapezoidal)
        h1 = h - 0.5 * dt * (vd + vd1)
        lat1 = lat + 0.5 * dt * (vn / rn_h + vn1 / (r_n + h1))
        sl1 = math.sin(lat1)
        re1 = earth.A_M / math.sqrt(1.0 - earth.E2 * sl1 * sl1)
        self.lon += 0.5 * dt * (ve / (re_h * cl) + ve1 / ((re1 + h1) * math.cos(lat1)))
        self.lat, self.h = lat1, h1
        return fn, fe, fd


def _rotvec_quat(x: float, y: float, z: float) -> tuple[float, float, float, float]:
    """Quaternion of a rotation vector; Taylor series of cos/sin(a/2)/a for small angles."""
    a2 = x * x + y * y + z * z
    if a2 < 1e-8:
        s = 0.5 - a2 / 48.0
        return 1.0 - a2 / 8.0 + a2 * a2 / 384.0, x * s, y * s, z * s
    a = math.sqrt(a2)
    s = math.sin(0.5 * a) / a
    return math.cos(0.5 * a), x * s, y * s, z * s


def _qmul(pw: float, px: float, py: float, pz: float,
          qw: float, qx: float, qy: float, qz: float) -> tuple[float, float, float, float]:
    """Hamilton product (same as rotations.quat_mult, on floats for the hot path)."""
    return (pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw)
