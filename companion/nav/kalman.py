"""Kalman measurement update shared by every aiding source: gate, Joseph form, guards."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import scipy.stats


@dataclass(frozen=True)
class PartResult:
    """Outcome of one gated part of a measurement (e.g. ``gnss_pos``, ``gnss_vel``)."""

    kind: str
    accepted: bool
    nis: float  # against the covariance at the gate (NaN when not computed)
    dof: int
    reason: str = ""  # empty when fused


@dataclass
class UpdateResult:
    """Outcome of one measurement update.

    ``accepted`` is True when at least one part was fused; ``reason`` is empty only when every
    part was fused, else it names the refusals (e.g. ``gnss_vel_gate``), so a partly fused
    GNSS fix has ``accepted`` True and a non-empty ``reason``. ``nis``/``dof`` are those of the
    fused rows (of all rows when nothing was fused); ``parts`` gives each part's own outcome.
    """

    accepted: bool
    nis: float
    dof: int
    reason: str = ""
    innovation: np.ndarray = field(default_factory=lambda: np.zeros(0))
    parts: tuple[PartResult, ...] = ()

    def part(self, kind: str) -> PartResult | None:
        """The outcome of part ``kind``, or None if the measurement had no such part."""
        return next((p for p in self.parts if p.kind == kind), None)


@lru_cache(maxsize=4096)
def chi2_threshold(probability: float, dof: float) -> float:
    """Chi-square quantile: the innovation gate for ``dof`` rows at ``probability`` (cached:
    also the integrity monitor's scaled sums, whose fractional dof repeat at a steady rate)."""
    return float(scipy.stats.chi2.ppf(probability, dof))


def innovation_stats(
    p: np.ndarray, h: np.ndarray, r: np.ndarray, innov: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float] | None:
    """S = H P H^T + R, P H^T and the NIS nu^T S^-1 nu; None if S is not positive definite."""
    pht = p @ h.T
    s = h @ pht + r
    s = 0.5 * (s + s.T)
    try:
        chol = np.linalg.cholesky(s)
    except np.linalg.LinAlgError:
        return None
    y = np.linalg.solve(chol, innov)
    return s, pht, float(y @ y)


def joseph_update(
    p: np.ndarray, h: np.ndarray, r: np.ndarray, innov: np.ndarray,
    s: np.ndarray, pht: np.ndarray,
) -> tuple[np.ndarray, np.ndarray] | None:
    """Error-state correction K nu and Joseph-form P+ (Bucy & Joseph 1968; Groves eq. 3.58).

    Returns None (P untouched) if the result is not symmetric positive definite: the caller
    counts that as a rejection instead of corrupting the covariance.
    """
    k = np.linalg.solve(s, pht.T).T
    ikh = np.eye(p.shape[0]) - k @ h
    p_new = ikh @ p @ ikh.T + k @ r @ k.T
    p_new = 0.5 * (p_new + p_new.T)
    d = p_new.diagonal()
    if not (np.isfinite(d).all() and (d > 0.0).all()):
        return None
    return k @ innov, p_new


def inflate_leading(p: np.ndarray, n: int, scale: float) -> np.ndarray:
    """P with its first ``n`` states' errors taken as sqrt(scale) larger: T P T with
    T = diag(sqrt(scale) I_n, I). Their block grows by ``scale``, their cross terms by
    sqrt(scale), the rest is untouched, and P stays positive definite. The INS block is inflated
    when GNSS is re-admitted after INS drift; augmented states (the GNSS error) keep theirs."""
    t = np.ones(p.shape[0])
    t[:n] = np.sqrt(scale)
    return p * np.outer(t, t)
