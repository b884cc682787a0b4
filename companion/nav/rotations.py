"""Quaternion, DCM and Euler helpers (scalar-first quaternions, ZYX Euler, FRD/NED).

``q_nb`` / ``C_nb`` rotate body-frame vectors into the navigation frame.
Formulas: Groves (2013) 2.22-2.24 (Euler<->DCM), 2.34-2.35 (quaternion<->DCM),
Savage, *Strapdown Analytics* (2000) 7.2 (rotation vector to quaternion).
"""

from __future__ import annotations

import math

import numpy as np


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix [v x]."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def quat_mult(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product p * q."""
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return np.array(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ]
    )


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternion with a non-negative scalar part."""
    q = q / math.sqrt(float(q @ q))
    return -q if q[0] < 0.0 else q


def rotvec_to_quat(rv: np.ndarray) -> np.ndarray:
    """Quaternion of a rotation vector (axis * angle, rad); series form near zero."""
    ang2 = float(rv @ rv)
    if ang2 < 1e-12:
        half = 0.5 - ang2 / 48.0
        return np.array([1.0 - ang2 / 8.0, rv[0] * half, rv[1] * half, rv[2] * half])
    ang = math.sqrt(ang2)
    s = math.sin(0.5 * ang) / ang
    return np.array([math.cos(0.5 * ang), rv[0] * s, rv[1] * s, rv[2] * s])


def quat_to_dcm(q: np.ndarray) -> np.ndarray:
    """DCM of a unit quaternion (for q_nb this is C_nb)."""
    w, x, y, z = q
    return np.array(
        [
            [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
        ]
    )


def dcm_to_quat(c: np.ndarray) -> np.ndarray:
    """Unit quaternion of a DCM (Shepperd's method, robust for every attitude)."""
    tr = c[0, 0] + c[1, 1] + c[2, 2]
    k = int(np.argmax([tr, c[0, 0], c[1, 1], c[2, 2]]))
    if k == 0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = [0.25 * s, (c[2, 1] - c[1, 2]) / s, (c[0, 2] - c[2, 0]) / s, (c[1, 0] - c[0, 1]) / s]
    elif k == 1:
        s = 2.0 * math.sqrt(1.0 + c[0, 0] - c[1, 1] - c[2, 2])
        q = [(c[2, 1] - c[1, 2]) / s, 0.25 * s, (c[0, 1] + c[1, 0]) / s, (c[0, 2] + c[2, 0]) / s]
    elif k == 2:
        s = 2.0 * math.sqrt(1.0 + c[1, 1] - c[0, 0] - c[2, 2])
        q = [(c[0, 2] - c[2, 0]) / s, (c[0, 1] + c[1, 0]) / s, 0.25 * s, (c[1, 2] + c[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + c[2, 2] - c[0, 0] - c[1, 1])
        q = [(c[1, 0] - c[0, 1]) / s, (c[0, 2] + c[2, 0]) / s, (c[1, 2] + c[2, 1]) / s, 0.25 * s]
    return quat_normalize(np.array(q))


def euler_to_dcm(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """C_nb from ZYX Euler angles (yaw, then pitch, then roll), Groves 2.24."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array(
        [
            [cp * cy, -cr * sy + sr * sp * cy, sr * sy + cr * sp * cy],
            [cp * sy, cr * cy + sr * sp * sy, -sr * cy + cr * sp * sy],
            [-sp, sr * cp, cr * cp],
        ]
    )


def dcm_to_euler(c_nb: np.ndarray) -> np.ndarray:
    """ZYX Euler angles [roll, pitch, yaw] (rad) of C_nb, Groves 2.23."""
    roll = math.atan2(c_nb[2, 1], c_nb[2, 2])
    pitch = -math.asin(max(-1.0, min(1.0, c_nb[2, 0])))
    yaw = math.atan2(c_nb[1, 0], c_nb[0, 0])
    return np.array([roll, pitch, yaw])


def euler_to_quat(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    return dcm_to_quat(euler_to_dcm(roll_rad, pitch_rad, yaw_rad))


def quat_to_euler(q: np.ndarray) -> np.ndarray:
    return dcm_to_euler(quat_to_dcm(q))


def wrap_pi(angle_rad: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi
