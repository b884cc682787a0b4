"""The terminal dashboard: a fleet table, a detail block for a single vehicle, recent events.

Plain text with optional ANSI colour; redraw is "cursor home + clear" (no curses), so the same
renderer serves a live terminal, ``--once`` and a text capture.
"""

from __future__ import annotations

import math
import time
from typing import Any

from companion.monitor.fleet import FleetModel, VehicleView

CLEAR = "\x1b[H\x1b[2J"
_COLOURS = {"green": "32", "yellow": "33", "red": "31", "dim": "2", "bold": "1"}
_BAD_WORDS = ("lost", "fail", "spoof", "diverg", "error", "offline", "dead", "no-link")
_OK_WORDS = ("ok", "online", "tracking", "good", "healthy", "aiding")
STALE_S = 3.0  # no state for this long: the age is shown as a warning


def _paint(text: str, colour: str | None, enabled: bool) -> str:
    return f"\x1b[{_COLOURS[colour]}m{text}\x1b[0m" if enabled and colour else text


def _word_colour(word: str) -> str | None:
    w = word.lower()
    if any(b in w for b in _BAD_WORDS):
        return "red"
    if any(w.startswith(g) for g in _OK_WORDS):
        return "green"
    return "yellow"


def _f(value: Any, fmt: str, missing: str = "-") -> str:
    return missing if value is None or (isinstance(value, float) and math.isnan(value)) else (
        format(value, fmt))


def _deg(rad: float | None) -> float | None:
    return math.degrees(rad) if rad is not None else None


def _age(view: VehicleView, now_s: float) -> str:
    return "never" if view.last_rx_s == float("-inf") else f"{now_s - view.last_rx_s:.1f}s"


def render(model: FleetModel, now_s: float, *, colour: bool = False, title: str = "") -> str:
    """The whole screen as text (no trailing clear code; the caller adds CLEAR when live)."""
    stamp = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    heading = f"companion monitor  {title}  {stamp}  vehicles: {len(model.vehicles)}"
    lines = [_paint(heading, "bold", colour), ""]
    if not model.vehicles:
        lines.append("  no vehicle seen yet (waiting for companion/<vehicle>/... messages)")
    else:
        header = (f"{'VEHICLE':<12} {'STATUS':<8} {'AGE':>6} {'LAT':>11} {'LON':>12} "
                  f"{'H m':>7} {'σH m':>6} {'σV m':>6} {'GS m/s':>6} {'HDG':>5} {'FIX/s':>5} "
                  f"{'OK%':>4}  HEALTH")
        lines += [_paint(header, "dim", colour)]
        for vid in sorted(model.vehicles):
            lines.append(_row(model.vehicles[vid], now_s, colour))
    if model.invalid:
        lines += ["", f"  {model.invalid} message(s) from outside the fleet rejected, last: "
                      f"{model.last_invalid}"]
    if model.evicted:
        lines += [f"  fleet full ({model.max_vehicles}): {model.evicted} vehicle(s) heard least "
                  "recently dropped"]
    if len(model.vehicles) == 1:
        lines += ["", *_detail(next(iter(model.vehicles.values())), colour)]
    events = model.recent_events(8)
    lines += ["", _paint("recent events", "bold", colour)]
    if not events:
        lines.append("  none")
    for e in events:
        when = time.strftime("%H:%M:%S", time.gmtime(e["time_unix_s"]))
        sev = {"info": None, "warning": "yellow", "critical": "red"}[e["severity"]]
        severity = _paint(f"{e['severity'].upper():<8}", sev, colour)
        message = f": {e['message']}" if e["message"] else ""
        lines.append(f"  {when} {e['vehicle']:<12} {severity} {e['kind']}{message}")
    return "\n".join(lines) + "\n"


def _row(view: VehicleView, now_s: float, colour: bool) -> str:
    s = view.state or {}
    word = view.link_status()
    status = _paint(f"{word:<8}", _word_colour(word), colour)
    age = _age(view, now_s)
    stale = now_s - view.last_state_rx_s > STALE_S
    age_txt = _paint(f"{age:>6}", "yellow" if stale else None, colour)
    vel = s.get("vel_ned_mps") or [None, None, None]
    speed = math.hypot(vel[0], vel[1]) if None not in vel[:2] else None
    euler = s.get("euler_rad") or [None, None, None]
    hdg = math.degrees(euler[2]) % 360.0 if euler[2] is not None else None
    rate, ok_ratio = view.fix_rate_hz()
    health = (view.health or {}).get("components") or s.get("health") or {}
    words = " ".join(f"{k}={_paint(v, _word_colour(v), colour)}" for k, v in sorted(health.items()))
    sigma_v = (s.get("sigma_pos_ned_m") or [None] * 3)[2]
    return (f"{view.vehicle:<12} {status} {age_txt} {_f(s.get('lat_deg'), '11.6f'):>11} "
            f"{_f(s.get('lon_deg'), '12.6f'):>12} {_f(s.get('height_m'), '7.1f'):>7} "
            f"{_f(s.get('sigma_h_m'), '6.1f'):>6} {_f(sigma_v, '6.1f'):>6} "
            f"{_f(speed, '6.1f'):>6} {_f(hdg, '5.0f'):>5} {rate:5.1f} {100 * ok_ratio:4.0f}  "
            f"{words}")


def _detail(view: VehicleView, colour: bool) -> list[str]:
    s = view.state
    out = [_paint(f"vehicle {view.vehicle}", "bold", colour)]
    if s is None:
        out.append("  no state received yet")
    else:
        deg = [_f(_deg(a), "7.2f") for a in s["euler_rad"]]
        sig_att = [_f(_deg(a), "5.2f") for a in s["sigma_att_rad"]]
        vel = [_f(v, "7.2f") for v in s["vel_ned_mps"]]
        sig_v = [_f(v, "5.2f") for v in s["sigma_vel_ned_mps"]]
        sig_p = [_f(v, "5.1f") for v in s["sigma_pos_ned_m"]]
        out += [
            f"  position   {s['lat_deg']:.7f} {s['lon_deg']:.7f}  h {s['height_m']:.1f} m   "
            f"1σ NED {' '.join(sig_p)} m",
            f"  velocity   NED {' '.join(vel)} m/s   1σ {' '.join(sig_v)} m/s",
            f"  attitude   roll/pitch/yaw {' '.join(deg)} deg   1σ {' '.join(sig_att)} deg",
            f"  biases     accel {' '.join(_f(b, '.4f') for b in s['accel_bias_mps2'])} m/s²   "
            f"gyro {' '.join(_f(b, '.2e') for b in s['gyro_bias_radps'])} rad/s",
            f"  t_s        {_f(s['t_s'], '.2f')}   state seq {s['seq']}",
        ]
    rate, ok_ratio = view.fix_rate_hz()
    fix = view.last_fix
    last = "none yet"
    if fix is not None:
        last = (f"ok q={_f(fix['quality'], '.2f')} inliers={fix['inliers']} "
                f"σ={_f(fix['sigma_north_m'], '.1f')}/{_f(fix['sigma_east_m'], '.1f')} m "
                f"{_f(fix['ms'], '.0f')} ms" if fix["ok"] else f"rejected: {fix['reason']}")
    out.append(f"  fixes      {rate:.1f}/s, {100 * ok_ratio:.0f}% accepted "
               f"(total {view.fixes_ok} ok, {view.fixes_rejected} rejected); last {last}")
    if view.health is not None:
        counters = " ".join(f"{k}={v}" for k, v in view.health["telemetry"].items())
        out.append(f"  telemetry  {counters}")
    if view.invalid:
        text = f"  invalid    {view.invalid} messages rejected, last: {view.last_invalid}"
        out.append(_paint(text, "red", colour))
    return out
