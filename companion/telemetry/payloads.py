"""JSON payloads of the telemetry topics (schemas in ``schemas/*.json``, docs/telemetry.md).

Builders turn the shared dataclasses into plain dicts at enqueue time, so a later in-place
update of a NavState by the filter cannot change a message already queued. JSON has no NaN:
an unknown number is sent as ``null``, and a state whose position is not finite is refused
with :class:`PayloadError` (the publisher counts it) rather than sent to a ground station.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from companion.telemetry import topics
from companion.types import NavState, VisionFix


class PayloadError(ValueError):
    """The input cannot become a valid payload; the message says why."""


def _num(value: float) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


def _vec(values: np.ndarray, n: int, what: str) -> list[float | None]:
    arr = np.asarray(values, dtype=float).reshape(-1)
    if arr.size != n:
        raise PayloadError(f"{what} has {arr.size} elements, expected {n}")
    return [_num(v) for v in arr]


def _sigma(variances: np.ndarray) -> list[float | None]:
    """1-sigma from variances; a negative or non-finite variance is reported as unknown."""
    return [math.sqrt(v) if math.isfinite(v) and v >= 0.0 else None for v in map(float, variances)]


def _header(spec: topics.TopicSpec, vehicle: str, seq: int, t_s: float, unix_s: float) -> dict:
    return {
        "schema": spec.schema,
        "vehicle": vehicle,
        "seq": seq,
        "t_s": _num(t_s),
        "time_unix_s": round(unix_s, 3),
    }


def state_payload(state: NavState, vehicle: str, seq: int, unix_s: float) -> dict[str, Any]:
    """``companion/state/1``: the fused solution with 1-sigma from the 15x15 covariance diagonal.

    Covariance order (docs/conventions.md): position error NED m, velocity error NED m/s,
    attitude error rad, accelerometer bias, gyro drift.
    """
    position = (state.lat_deg, state.lon_deg, state.height_m)
    if not all(math.isfinite(float(v)) for v in position):
        raise PayloadError(f"non-finite position {position}")
    if not (-90.0 <= state.lat_deg <= 90.0 and -180.0 <= state.lon_deg <= 180.0):
        raise PayloadError(f"position out of range lat={state.lat_deg} lon={state.lon_deg}")
    cov = np.asarray(state.cov, dtype=float)
    if cov.shape != (15, 15):
        raise PayloadError(f"covariance shape {cov.shape}, expected (15, 15)")
    var = np.diag(cov)
    var_h = var[0] + var[1]
    return {
        **_header(topics.STATE, vehicle, seq, state.t_s, unix_s),
        "lat_deg": float(state.lat_deg),
        "lon_deg": float(state.lon_deg),
        "height_m": float(state.height_m),
        "vel_ned_mps": _vec(state.vel_ned_mps, 3, "vel_ned_mps"),
        "q_nb": _vec(state.q_nb, 4, "q_nb"),
        "euler_rad": _vec(state.euler_rad, 3, "euler_rad"),
        "sigma_pos_ned_m": _sigma(var[0:3]),
        "sigma_h_m": _sigma([var_h])[0],
        "sigma_vel_ned_mps": _sigma(var[3:6]),
        "sigma_att_rad": _sigma(var[6:9]),
        "accel_bias_mps2": _vec(state.accel_bias_mps2, 3, "accel_bias_mps2"),
        "gyro_bias_radps": _vec(state.gyro_bias_radps, 3, "gyro_bias_radps"),
        "health": {str(k): str(v) for k, v in state.health.items()},
    }


def fix_payload(
    fix: VisionFix, vehicle: str, seq: int, unix_s: float, accepted: bool | None = None
) -> dict[str, Any]:
    """``companion/fix/1``: one scene-matching result: a match (``ok``) or why not (``reason``),
    and ``accepted``, whether the filter fused it (None when the caller does not say)."""
    cov = np.asarray(fix.cov_neh, dtype=float)
    if cov.shape != (3, 3):
        raise PayloadError(f"cov_neh shape {cov.shape}, expected (3, 3)")
    ok = bool(fix.ok)
    if ok and not (math.isfinite(fix.lat_deg) and math.isfinite(fix.lon_deg)):
        raise PayloadError(f"fix marked ok with non-finite position {fix.lat_deg}, {fix.lon_deg}")
    sigma = _sigma(np.diag(cov))
    return {
        **_header(topics.FIX, vehicle, seq, fix.t_s, unix_s),
        "ok": ok,
        "lat_deg": _num(fix.lat_deg),
        "lon_deg": _num(fix.lon_deg),
        "north_m": _num(fix.north_m),
        "east_m": _num(fix.east_m),
        "heading_rad": _num(fix.heading_rad),
        "sigma_north_m": sigma[0],
        "sigma_east_m": sigma[1],
        "sigma_heading_rad": sigma[2],
        "quality": _num(fix.quality),
        "inliers": int(fix.inliers),
        "ms": _num(fix.ms),
        "reason": str(fix.reason),
        "accepted": None if accepted is None else bool(accepted),
    }


def health_payload(
    components: Mapping[str, str],
    vehicle: str,
    seq: int,
    t_s: float,
    unix_s: float,
    telemetry: Mapping[str, int],
) -> dict[str, Any]:
    """``companion/health/1``: component -> state words, plus the publisher's own counters."""
    return {
        **_header(topics.HEALTH, vehicle, seq, t_s, unix_s),
        "components": {str(k): str(v) for k, v in components.items()},
        "telemetry": {str(k): int(v) for k, v in telemetry.items()},
    }


def event_payload(
    kind: str,
    message: str,
    severity: str,
    detail: Mapping[str, Any],
    vehicle: str,
    seq: int,
    t_s: float,
    unix_s: float,
) -> dict[str, Any]:
    """``companion/event/1``: one discrete happening from the ``EVENT_KINDS`` vocabulary."""
    if kind not in topics.EVENT_KINDS:
        raise PayloadError(f"unknown event kind {kind!r} (known: {', '.join(topics.EVENT_KINDS)})")
    if severity not in topics.SEVERITIES:
        raise PayloadError(f"unknown severity {severity!r} (known: {', '.join(topics.SEVERITIES)})")
    return {
        **_header(topics.EVENTS, vehicle, seq, t_s, unix_s),
        "kind": kind,
        "severity": severity,
        "message": str(message),
        "detail": _plain(detail),
    }


def _plain(detail: Mapping[str, Any]) -> dict[str, Any]:
    """Detail values as JSON scalars; anything else becomes its string form."""
    out: dict[str, Any] = {}
    for key, value in detail.items():
        if isinstance(value, bool | int | str) or value is None:
            out[str(key)] = value
        elif isinstance(value, float | np.floating):
            out[str(key)] = _num(value)
        else:
            out[str(key)] = str(value)
    return out


def encode(payload: Mapping[str, Any]) -> bytes:
    """Compact UTF-8 JSON; ``allow_nan=False`` makes a stray NaN an error, never invalid JSON,
    and a payload the monitor would refuse as too large is refused here too."""
    try:
        data = json.dumps(payload, separators=(",", ":"), allow_nan=False).encode()
    except (TypeError, ValueError) as exc:
        raise PayloadError(f"not JSON-serialisable: {exc}") from None
    if len(data) > topics.MAX_PAYLOAD_BYTES:
        raise PayloadError(f"{len(data)} bytes, more than {topics.MAX_PAYLOAD_BYTES}")
    return data
