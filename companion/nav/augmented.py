"""Augmented error states after the 15 INS ones (opt-in), each a first-order Gauss-Markov state.

Correlated GNSS error (``params.gnss_error_states``): P grows to 18x18 with the GNSS
position error b (NED) as first-order Gauss-Markov states, b' = -b / tau + w (state
augmentation for coloured measurement noise: Brown & Hwang 2012; Groves 2013 ch. 14):
Phi = blkdiag(Phi15, e^(-dt/tau) I), Qd = blkdiag(Qd15, sigma^2 (1 - e^(-2 dt/tau)) I).
The GNSS position model becomes z = p + b + white, so its H gets +I on b and its innovation
subtracts the estimate of b; every other model keeps its 15 columns (zero on b). The estimate
of b is a nominal state, propagated by e^(-dt/tau) and corrected (closed loop) like the
others. A wheel speed's scale error k (``params.vehicle_speed_scale_state``) is augmented the
same way, as the last state: s = (1 + k) v_x, whose H column on k is v_x
(``companion.nav.aiding.vehicle``).

Everything the filter does with these states is here: their indices, P0, the Phi and Qd
blocks, their H columns, the nominal estimates (propagation, closed-loop correction) and the
covariance accessor. The filter's ``state().cov`` stays the 15x15 INS block.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.nav.aiding import Measurement
from companion.nav.aiding.vehicle import SpeedMeasurement
from companion.nav.errormodel import N_STATES, POS
from companion.nav.params import NavParams

GNSS_ERR = slice(N_STATES, N_STATES + 3)  # the GNSS error states, when on


@dataclass(frozen=True, slots=True)
class AugmentedEstimate:
    """Nominal values of the augmented states (zero while a state is off). Replaced, never
    changed in place, so that a history snapshot can keep the object itself."""

    gnss_err_ned_m: np.ndarray
    speed_scale: float = 0.0


class AugmentedStates:
    """Layout, dynamics, H columns and estimates of the augmented states: the GNSS error (3)
    first, then the wheel-speed scale (1)."""

    def __init__(self, params: NavParams) -> None:
        self.params = params
        self.gnss_error = params.gnss_error_states
        self.n = N_STATES + 3 * self.gnss_error + params.vehicle_speed_scale_state  # size of P
        self.scale = self.n - 1 if params.vehicle_speed_scale_state else None  # index of k
        self.estimate = AugmentedEstimate(np.zeros(3))

    def embed(self, m: np.ndarray) -> np.ndarray:
        """An INS-state square matrix in the top-left corner of zeros over all the states."""
        return _embed(m, self.n)

    def start(self, p_ins: np.ndarray, pos_from_gnss: bool) -> np.ndarray:
        """Zero the estimates; P0 over all states from the INS block ``p_ins``.

        The GNSS error starts with the steady-state variance S; ``pos_from_gnss``: the start
        position is a GNSS fix, so its error holds -b: the position block gets + S and the
        position/GNSS-error cross-covariance -S (without it a start error of b would be taken
        for GNSS error and kept)."""
        self.estimate = AugmentedEstimate(np.zeros(3))
        p = _embed(p_ins, self.n)
        if self.scale is not None:
            p[self.scale, self.scale] = self.params.vehicle_speed_scale_sigma**2
        if self.gnss_error:
            s_b = np.diag(np.square(self.params.gnss_error_sigma_ned_m))
            p[GNSS_ERR, GNSS_ERR] = s_b
            if pos_from_gnss:
                p[POS, POS] += s_b
                p[POS, GNSS_ERR] = p[GNSS_ERR, POS] = -s_b
        return p

    def propagate(self, phi: np.ndarray, qd: np.ndarray, dt: float
                  ) -> tuple[np.ndarray, np.ndarray]:
        """Phi and Qd over all states from the INS ones over ``dt``, each augmented state
        first-order Gauss-Markov (Phi a = e^(-dt/tau), Qd S (1 - a^2)); its estimate decays
        by a."""
        if self.n == N_STATES:  # none on: the INS ones as they are (P epochs, hot path)
            return phi, qd
        phi, qd = _embed(phi, self.n), _embed(qd, self.n)
        prm = self.params
        gnss_err, k = self.estimate.gnss_err_ned_m, self.estimate.speed_scale
        if self.gnss_error:
            a = math.exp(-dt / prm.gnss_error_tau_s)
            phi[GNSS_ERR, GNSS_ERR] = np.eye(3) * a
            qd[GNSS_ERR, GNSS_ERR] = np.diag(np.square(prm.gnss_error_sigma_ned_m) * (1 - a * a))
            gnss_err = gnss_err * a
        if self.scale is not None:
            a = math.exp(-dt / prm.vehicle_speed_scale_tau_s)
            phi[self.scale, self.scale] = a
            qd[self.scale, self.scale] = prm.vehicle_speed_scale_sigma**2 * (1.0 - a * a)
            k *= a
        self.estimate = AugmentedEstimate(gnss_err, k)
        return phi, qd

    def extend(self, m: Measurement) -> Measurement:
        """``m`` (a model's, over the 15 INS states) over all the states: zero columns on the
        augmented states, except GNSS position as p + b + white (+I on b, the innovation less
        the estimate of b) and a wheel speed's column v_x on its scale error."""
        h = _embed(m.h, self.n, rows=False)
        innovation = m.innovation
        if m.kind == "gnss_pos" and self.gnss_error:
            h[:, GNSS_ERR] = np.eye(3)
            innovation = innovation - self.estimate.gnss_err_ned_m
        elif isinstance(m, SpeedMeasurement) and self.scale is not None:
            h[0, self.scale] = m.v_forward_mps
        return Measurement(m.kind, innovation, h, m.r)

    def correct(self, dx: np.ndarray) -> None:
        """Closed-loop feedback of the augmented part of the error estimate ``dx``."""
        gnss_err, k = self.estimate.gnss_err_ned_m, self.estimate.speed_scale
        if self.gnss_error:
            gnss_err = gnss_err + dx[GNSS_ERR]
        if self.scale is not None:
            k += float(dx[self.scale])
        self.estimate = AugmentedEstimate(gnss_err, k)

    def gnss_error_covariance(self, p: np.ndarray) -> np.ndarray:
        """3x3 covariance of the GNSS error estimate in ``p`` (GNSS error states only)."""
        if not self.gnss_error:
            raise RuntimeError("gnss_error_covariance: params.gnss_error_states is off")
        return p[GNSS_ERR, GNSS_ERR].copy()


def _embed(m: np.ndarray, n: int, rows: bool = True) -> np.ndarray:
    """``m`` in the top-left corner of zeros with ``n`` columns (and ``n`` rows if ``rows``);
    ``m`` itself when it already has ``n`` columns."""
    if m.shape[1] == n:
        return m
    out = np.zeros((n if rows else m.shape[0], n))
    out[:m.shape[0], :m.shape[1]] = m
    return out
