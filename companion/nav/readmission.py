"""Vision re-admission: map fixes the filter keeps refusing but that agree with one another say
the INS is the one that is off.

The filter's gate judges each fix against its P. An INS whose P understates its error (an
unmodelled tilt, optimistic IMU noise) refuses the very fixes that would correct it, and goes on
refusing them as it drifts further (ArduPlane SITL, issue 11: 14 good fixes refused running, the
solution 41 m off before P had grown enough to pass one). Scattered false matches are refused
too. What tells the two apart is that fixes of one true track agree with one another once the
INS's own drift between them is taken out; false matches do not.

While the INS coasts (no position update between the refused fixes), the innovation of fix k is
the INS's position error at its time plus the fix's own error:

    nu_k = e(t_k) + w_k,   e(t) = e_n + dv (t - t_n) + a (t - t_n)² / 2             (1)

(the position error integrates the velocity error, Titterton & Weston 2004 eq. 12.13, which
integrates the specific-force error of a tilt, g x phi: Groves 2013 eq. 14.64). The drift rate
dv is estimated per axis as the median of the pairwise slopes (Theil 1950, Sen 1968: robust to
29 % of outliers); each innovation moved by it to the latest fix's time t_n is judged against
the window's median by its own covariance R_k + (sigma_a (t_k - t_n)² / 2)² I
(``consensus.median_inliers``, the rule ``GnssVisionCheck`` leaves false matches out by), with
sigma_a = g x the unmodelled tilt the GNSS integrity monitor allows between two fixes
(``integrity_disturbance_att_rad``). When at least ``vision_readmit_fixes`` of the window agree,
a majority and the latest among them, the INS is judged off: its horizontal position variance
is to be opened by the latest squared innovation and its velocity variance by the squared drift
rate, the size of the error (1) says the INS has (the attitude counterpart is
``NavFilter.inflate_attitude``, GNSS's the integrity monitor's NIS / dof), and the fix fused.

The caller must clear the window whenever anything else corrects the position (a fused GNSS
fix: then (1) does not hold, and vision against a GNSS-held solution is the service's question,
``companion.service.crosscheck``), and after an accepted fix.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from companion.nav.consensus import median_inliers
from companion.nav.earth import G0_MPS2
from companion.nav.kalman import chi2_threshold
from companion.nav.params import NavParams

__all__ = ["Readmission", "Refusal", "VisionReadmission", "drift_rate_ne_mps", "fit_drift"]


@dataclass(frozen=True, slots=True)
class Refusal:
    """A vision fix the filter's gate refused: its position innovation and own covariance."""

    t_s: float
    innov_ne_m: np.ndarray  # fix minus INS prediction at the fix's time, north/east (m)
    r_ne_m2: np.ndarray  # the fix's own north/east covariance (m^2)


@dataclass(frozen=True, slots=True)
class Readmission:
    """The verdict: how far to open the INS before fusing the latest refused fix."""

    pos_var_m2: float  # added to the north and east position variances
    vel_var_m2ps2: float  # added to the north and east velocity variances
    drift_ne_mps: np.ndarray  # the INS position error's rate over the window (1)
    agreeing: int  # refusals of the window that agree
    window: int  # refusals in the window


def drift_rate_ne_mps(t_s: np.ndarray, innov_ne_m: np.ndarray) -> np.ndarray:
    """Theil-Sen rate of the innovations (north, east m/s): per axis the median of the slopes
    between every pair of distinct times; zero when there is no such pair."""
    t = np.asarray(t_s, dtype=float)
    nu = np.asarray(innov_ne_m, dtype=float)
    i, j = np.triu_indices(len(t), k=1)
    dt = t[j] - t[i]
    ok = dt > 1e-6
    if not ok.any():
        return np.zeros(2)
    return np.median((nu[j[ok]] - nu[i[ok]]) / dt[ok, None], axis=0)


def fit_drift(lead_s: np.ndarray, innov_ne_m: np.ndarray, covs_ne_m2: np.ndarray
              ) -> tuple[np.ndarray, float] | None:
    """Generalised least squares of (1) without its acceleration term, nu_k = e_n + dv lead_k
    + w_k, cov(w_k) = covs_ne_m2[k]: the drift rate dv (north, east m/s) and the residual
    chi-square, 2n - 4 dof (Bar-Shalom, Li & Kirubarajan 2001 eq. 3.4.1-9: a consistent fit's
    weighted residual sum is chi-square). None when the times do not span an interval."""
    n = len(lead_s)
    a = np.zeros((2 * n, 4))
    a[:, 0:2] = np.tile(np.eye(2), (n, 1))
    a[:, 2:4] = np.kron(np.asarray(lead_s, dtype=float)[:, None], np.eye(2))
    w = np.zeros((2 * n, 2 * n))
    for k in range(n):
        w[2 * k:2 * k + 2, 2 * k:2 * k + 2] = np.linalg.inv(covs_ne_m2[k])
    y = np.asarray(innov_ne_m, dtype=float).ravel()
    normal = a.T @ w @ a
    if np.linalg.cond(normal) > 1e12:
        return None
    x = np.linalg.solve(normal, a.T @ w @ y)
    r = y - a @ x
    return x[2:4], float(r @ w @ r)


class VisionReadmission:
    """Watches consecutive gate refusals of vision fixes; ``refused`` returns a ``Readmission``
    once enough of them agree (module docstring). ``vision_readmit_fixes`` 0: never."""

    def __init__(self, params: NavParams) -> None:
        self.fixes = params.vision_readmit_fixes
        self.max_gap_s = params.vision_readmit_max_gap_s
        self.gate_probability = params.gate_probability
        self.threshold = chi2_threshold(params.gate_probability, 2)
        self.accel_sigma_mps2 = G0_MPS2 * params.integrity_disturbance_att_rad
        # a majority of this window must agree: up to fixes - 2 false matches among them
        self._recent: deque[Refusal] = deque(maxlen=max(2 * self.fixes - 2, self.fixes, 1))
        self.readmissions = 0

    def refused(self, item: Refusal) -> Readmission | None:
        """Feed one refused fix (in time order); a verdict empties the window."""
        if self.fixes <= 0:
            return None
        if self._recent and not 0.0 <= item.t_s - self._recent[-1].t_s <= self.max_gap_s:
            self._recent.clear()  # (1) holds over a run of seconds, not across a long gap
        self._recent.append(item)
        if len(self._recent) < self.fixes:
            return None
        t = np.array([r.t_s for r in self._recent])
        nu = np.array([r.innov_ne_m for r in self._recent], dtype=float)
        rate = drift_rate_ne_mps(t, nu)
        lead = t - t[-1]
        moved = nu - np.outer(lead, rate)  # each innovation at the latest fix's time, (1)
        growth = (self.accel_sigma_mps2 * lead**2 / 2.0) ** 2
        covs = np.array([r.r_ne_m2 for r in self._recent], dtype=float) \
            + growth[:, None, None] * np.eye(2)
        keep = median_inliers(moved, covs, self.threshold)
        agreeing = int(keep.sum())
        if not (keep[-1] and agreeing >= self.fixes and 2 * agreeing > len(keep)):
            return None
        fit = fit_drift(lead[keep], nu[keep], covs[keep])
        if fit is None or fit[1] > chi2_threshold(self.gate_probability, 2 * agreeing - 4):
            return None  # each near the median, but not on one drift together
        self._recent.clear()
        self.readmissions += 1
        rate = fit[0]
        return Readmission(float(nu[-1] @ nu[-1]), float(rate @ rate), rate, agreeing, len(keep))

    def clear(self) -> None:
        """Something else corrected the position, or a fix was accepted: start again."""
        self._recent.clear()
