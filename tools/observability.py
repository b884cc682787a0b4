"""Observability of the 15-state error model along a flight, with and without manoeuvres.

The linearised system is piecewise constant: F is evaluated every ``--dt`` seconds along
an analytic trajectory (speed, heading, climb rate and coordinated-turn bank as functions
of time), Phi_k = discretize(F_k) and the total observability matrix (Goshen-Meskin &
Bar-Itzhack 1992) stacks H_j Phi(t_j, t_0) for every measurement epoch j of the segment.
States are scaled by the initial sigmas of NavParams and rows by the measurement sigmas,
so the singular values are comparable: s^2 is the information the segment adds relative
to the prior in that direction. Two ranks are reported:

* ``rank``: SVD rank with relative tolerance ``--tol`` (default 1e-6 of the largest
  singular value): observability in the strict, noise-free sense;
* ``rank_info``: directions with s >= 1, i.e. the measurements of the segment at least
  halve the prior variance there (process noise ignored): what a filter actually learns.

For each scenario the weakest states (largest share of the weak subspace) are listed.

    python tools/observability.py [--duration 180] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from companion.nav import earth
from companion.nav.aiding.optical import heading_row
from companion.nav.errormodel import continuous_model, discretize_q, state_noise_psd
from companion.nav.filter import initial_covariance
from companion.nav.params import NavParams
from companion.nav.rotations import euler_to_dcm

STATE_NAMES = ["dpN", "dpE", "dpD", "dvN", "dvE", "dvD", "phiN", "phiE", "phiD",
               "baX", "baY", "baZ", "bgX", "bgY", "bgZ"]
LAT0, H0, G = math.radians(50.45), 600.0, earth.G0_MPS2


@dataclass(frozen=True)
class Profile:
    """Speed (m/s), heading rate (rad/s), climb rate (m/s) as functions of time."""

    speed: Callable[[float], float]
    turn_rate: Callable[[float], float]
    climb: Callable[[float], float]


def manoeuvring(duration_s: float) -> Profile:
    """Legs joined by 90 deg turns at 0.1 rad/s, a speed change and a climb (paper-like)."""
    def turn(t: float) -> float:
        ph = t % 60.0
        return (0.1 if (t // 60.0) % 2 == 0 else -0.1) if 40.0 <= ph < 55.7 else 0.0

    def speed(t: float) -> float:
        return 20.0 + (5.0 * min(1.0, (t - 20.0) / 10.0) if t > 20.0 else 0.0)

    def climb(t: float) -> float:
        return 3.0 if 70.0 <= t < 100.0 else 0.0

    return Profile(speed, turn, climb)


def straight_level(_duration_s: float) -> Profile:
    return Profile(lambda t: 20.0, lambda t: 0.0, lambda t: 0.0)


def observability_matrix(profile: Profile, duration_s: float, dt_s: float, params: NavParams,
                         heading: bool, gnss_vel: bool, meas_every_s: float = 1.0
                         ) -> np.ndarray:
    """Scaled stacked H_j Phi(t_j, t_0) over the segment."""
    q = state_noise_psd(params)
    scale = np.sqrt(np.diag(initial_covariance(params)))
    lat, h, psi = LAT0, H0, 0.0
    phi = np.eye(15)
    rows = []
    n = round(duration_s / dt_s)
    every = max(1, round(meas_every_s / dt_s))
    sig_pos = np.sqrt(params.gnss_pos_var_ned_m2)
    for k in range(n + 1):
        t = k * dt_s
        v_h, w, vc = profile.speed(t), profile.turn_rate(t), profile.climb(t)
        vel = np.array([v_h * math.cos(psi), v_h * math.sin(psi), -vc])
        dv = (profile.speed(t + 1e-3) - v_h) / 1e-3
        acc = np.array([dv * math.cos(psi) - v_h * w * math.sin(psi),
                        dv * math.sin(psi) + v_h * w * math.cos(psi), 0.0])
        w_ie = earth.earth_rate_ned_radps(lat)
        w_en = earth.transport_rate_ned_radps(lat, h, vel)
        f_ned = acc - earth.gravity_ned_mps2(lat, h) + np.cross(2 * w_ie + w_en, vel)
        roll = math.atan2(v_h * w, G)  # coordinated turn
        pitch = math.atan2(vc, v_h)
        c_nb = euler_to_dcm(roll, pitch, psi)
        if k % every == 0:
            hs = [np.hstack([np.eye(3), np.zeros((3, 12))]) / sig_pos[:, None]]
            if gnss_vel:
                hv = np.zeros((3, 15))
                hv[:, 3:6] = np.eye(3) / math.sqrt(params.gnss_vel_var_m2ps2)
                hs.append(hv)
            if heading:
                hs.append(heading_row(c_nb) / math.sqrt(params.optical_heading_var_rad2))
            rows.append(np.vstack(hs) @ phi * scale)
        f_mat, _ = continuous_model(lat, h, vel, c_nb, f_ned, params)
        phi_k, _ = discretize_q(f_mat, q, dt_s, "taylor2")
        phi = phi_k @ phi
        r_n, _ = earth.radii_m(lat)
        lat += vel[0] / (r_n + h) * dt_s
        h += vc * dt_s
        psi += w * dt_s
    return np.vstack(rows)


def analyse(o: np.ndarray, tol: float) -> dict:
    _, s, vt = np.linalg.svd(o, full_matrices=False)
    rank = int((s > tol * s[0]).sum())
    rank_info = int((s >= 1.0).sum())
    weak = vt[rank_info:]  # directions the segment does not pin down (s < 1)
    share = (weak**2).sum(axis=0) if len(weak) else np.zeros(15)
    weakest = [STATE_NAMES[i] for i in np.argsort(-share) if share[i] > 0.5]
    return {"rank": rank, "rank_info": rank_info, "singular_values": s.tolist(),
            "weak_states": weakest}


SCENARIOS = {
    "manoeuvring, GNSS pos+vel + optical heading": (manoeuvring, True, True),
    "manoeuvring, GNSS pos+vel": (manoeuvring, False, True),
    "manoeuvring, GNSS pos only + optical heading": (manoeuvring, True, False),
    "straight level, GNSS pos+vel + optical heading": (straight_level, True, True),
    "straight level, GNSS pos+vel": (straight_level, False, True),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=180.0, help="segment length, s")
    ap.add_argument("--dt", type=float, default=0.1, help="piecewise-constant F interval, s")
    ap.add_argument("--tol", type=float, default=1e-6, help="relative SVD rank tolerance")
    ap.add_argument("--json", type=str, default=None)
    a = ap.parse_args()
    params = NavParams()
    out = {}
    print(f"{'scenario':50s} rank rank_info  s_min/s_max  weak states (s < 1)")
    for name, (prof, heading, vel) in SCENARIOS.items():
        o = observability_matrix(prof(a.duration), a.duration, a.dt, params, heading, vel)
        res = analyse(o, a.tol)
        out[name] = res
        s = res["singular_values"]
        print(f"{name:50s} {res['rank']:4d} {res['rank_info']:9d}  {s[-1] / s[0]:.2e}    "
              f"{' '.join(res['weak_states']) or '-'}")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump({"duration_s": a.duration, "tol": a.tol, "scenarios": out}, fh, indent=2)


if __name__ == "__main__":
    main()
