"""GNSS outages cut into a replay (``companion replay --gnss-outage START,END``).

The dead-reckoning test a user asks of an INS: remove the log's GNSS over an interval, let the
filter coast on its IMU (and whatever else aids it), and compare its estimate at the end of the
cut with the GNSS fix that was withheld there. The report gives that error and the filter's
stated horizontal 1-sigma at the same epoch, so "is it good" and "does it know" are read side
by side.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from companion.logs.model import Reference
from companion.replay.compare import compare
from companion.replay.estimates import Estimates
from companion.types import GnssFix


@dataclass(frozen=True, slots=True)
class Outage:
    """GNSS withheld for log times start_s <= t < end_s (seconds of the log's own clock)."""

    start_s: float
    end_s: float


@dataclass(frozen=True, slots=True)
class OutageResult:
    """The estimate against the last withheld fix of one outage (NaN when not navigating)."""

    start_s: float
    end_s: float
    fixes_removed: int
    t_s: float  # the fix compared with (the last one inside the cut)
    error_ned_m: tuple[float, float, float]  # estimate minus the withheld fix
    sigma_ned_m: tuple[float, float, float]  # the filter's stated 1-sigma there

    @property
    def error_h_m(self) -> float:
        return math.hypot(self.error_ned_m[0], self.error_ned_m[1])

    @property
    def sigma_h_m(self) -> float:
        """Horizontal 1-sigma, sqrt(sigma_N^2 + sigma_E^2): the RMS of the radial error."""
        return math.hypot(self.sigma_ned_m[0], self.sigma_ned_m[1])

    @property
    def within_3sigma(self) -> bool:
        return self.error_h_m <= 3.0 * self.sigma_h_m

    def as_dict(self) -> dict[str, object]:
        return {"start_s": self.start_s, "end_s": self.end_s, "fixes_removed": self.fixes_removed,
                "t_s": self.t_s, "error_ned_m": list(self.error_ned_m),
                "sigma_ned_m": list(self.sigma_ned_m), "error_h_m": self.error_h_m,
                "sigma_h_m": self.sigma_h_m, "within_3sigma": self.within_3sigma}

    def line(self) -> str:
        return (f"GNSS outage {self.start_s:.1f}-{self.end_s:.1f} s ({self.fixes_removed} fixes "
                f"withheld): at t={self.t_s:.2f} s horizontal error {self.error_h_m:.2f} m, "
                f"stated 1-sigma {self.sigma_h_m:.2f} m ("
                f"{'within' if self.within_3sigma else 'OUTSIDE'} 3 sigma)")


def parse_outages(text: str) -> list[Outage]:
    """``START,END[,START,END...]`` in seconds (an argparse ``type``): ValueError says why."""
    try:
        values = [float(v) for v in text.replace(";", ",").split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"{text!r}: expected START,END in seconds") from None
    if not values or len(values) % 2 or not all(math.isfinite(v) for v in values):
        raise ValueError(f"{text!r}: expected finite START,END pairs in seconds")
    out = [Outage(values[i], values[i + 1]) for i in range(0, len(values), 2)]
    for o in out:
        if not o.start_s < o.end_s:
            raise ValueError(f"{text!r}: START {o.start_s:g} must be before END {o.end_s:g}")
    return out


def check_disjoint(outages: list[Outage]) -> None:
    """ValueError when two outages overlap (each end-of-cut error needs GNSS before it)."""
    ordered = sorted(outages, key=lambda o: o.start_s)
    for a, b in itertools.pairwise(ordered):
        if b.start_s < a.end_s:
            raise ValueError(f"GNSS outages {a.start_s:g}-{a.end_s:g} and {b.start_s:g}-"
                             f"{b.end_s:g} overlap")


def cut_gnss(fixes: list[GnssFix], outages: list[Outage]
             ) -> tuple[list[GnssFix], list[list[GnssFix]]]:
    """The fixes kept, and per outage the fixes withheld (time-ordered as given)."""
    removed: list[list[GnssFix]] = [[] for _ in outages]
    kept = []
    for fix in fixes:
        inside = [i for i, o in enumerate(outages) if o.start_s <= fix.t_s < o.end_s]
        if inside:
            removed[inside[0]].append(fix)
        else:
            kept.append(fix)
    return kept, removed


def outage_results(estimates: Estimates, outages: list[Outage],
                   removed: list[list[GnssFix]]) -> list[OutageResult]:
    """Estimate minus the last withheld fix of each outage, with the stated sigma there.

    Only estimates stamped before the outage's end are used, so none has fused a fix after the
    cut; the comparison takes the first estimate at or after a fix, moved back by its velocity
    (``compare``), and the last fix that has such an estimate is the one reported."""
    t_e = estimates.col("t_s")
    out = []
    for outage, fixes in zip(outages, removed, strict=True):
        nan3 = (math.nan,) * 3
        result = OutageResult(outage.start_s, outage.end_s, len(fixes), math.nan, nan3, nan3)
        if fixes:
            inside = Estimates(estimates.table[(t_e >= outage.start_s) & (t_e < outage.end_s)])
            c = compare(inside, _fixes_reference(fixes))
            if len(c):
                result = OutageResult(outage.start_s, outage.end_s, len(fixes), float(c.t_s[-1]),
                                      tuple(float(v) for v in c.d_ned_m[-1]),
                                      tuple(float(v) for v in c.sigma[-1, 0:3]))
        out.append(result)
    return out


def _fixes_reference(fixes: list[GnssFix]) -> Reference:
    nan3 = np.full((len(fixes), 3), np.nan)
    return Reference("withheld GNSS", np.array([f.t_s for f in fixes]),
                     np.array([f.lat_deg for f in fixes]), np.array([f.lon_deg for f in fixes]),
                     np.array([f.height_m for f in fixes]), nan3, nan3)
