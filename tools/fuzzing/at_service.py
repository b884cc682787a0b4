"""Hostile MAVLink at a running service: the loopback flight with a third sender on the link.

The service is the one ``companion run`` runs, on 127.0.0.1 UDP, flying the simulated
autopilot's racetrack in real time. A separate process (another machine, its own interpreter)
fires bursts of frames from ``frames.frames`` at the service's port, several frames per
datagram as a radio bridge would pack them: ``via="link"`` from inside the autopilot's own path
(a relay between autopilot and service, as a router or a radio link is, so the frames come from
the autopilot's address: only signing could tell them apart), ``via="stray"`` from another
address on the network. Measured per burst: how far the output
moved from the truth (and in units of its own stated sigma), and the recovery time: from the
burst's end to the first output within ``RECOVERED_M`` of the truth. An escape is an exception
out of the service or an error it logged with a traceback; a hang is an output gap longer than
``STALL_S`` or a burst it did not recover from within its window.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import multiprocessing
import select
import socket
import time
import traceback
from collections import Counter
from dataclasses import dataclass
from typing import Any

import numpy as np

from companion.loopback.autopilot import ScaledClock, free_udp_port
from companion.loopback.flight import LoopbackPlan, ServiceLog, fly, sensor_data
from companion.loopback.scoring import Truth
from companion.nav.earth import horizontal_distance_m
from companion.nav.params import NavParams
from fuzzing.frames import frames
from fuzzing.tally import Tally

RECOVERED_M = 15.0
STALL_S = 2.0
DATAGRAM_BYTES = 1200


@dataclass(frozen=True)
class Plan:
    frames: int = 1_000_000
    rate_fps: float = 20_000.0
    bursts: int = 5
    seed: int = 1
    via: str = "link"  # or "stray"
    warmup_s: float = 25.0  # navigating before the first burst
    window_s: float = 30.0  # after each burst: time to recover

    @property
    def burst_s(self) -> float:
        return self.frames / self.bursts / self.rate_fps

    def starts_s(self) -> list[float]:
        return [self.warmup_s + k * (self.burst_s + self.window_s) for k in range(self.bursts)]

    @property
    def duration_s(self) -> float:
        return self.warmup_s + self.bursts * (self.burst_s + self.window_s)


def _sender(port: int, relay_port: int, plan: Plan, start_s: Any, go: Any, counts: Any) -> None:
    """Sender process: relays the autopilot's traffic through ``relay_port`` both ways and, on
    each ``go``, sends one burst of ``frames / bursts`` frames at ``rate_fps``, from the relay's
    socket (``via="link"``) or from a socket of its own (``via="stray"``)."""
    stream = frames(plan.seed)
    per_burst = plan.frames // plan.bursts
    relay = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    relay.bind(("127.0.0.1", relay_port))
    relay.setblocking(False)
    stray = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    out = relay if plan.via == "link" else stray
    service = ("127.0.0.1", port)
    autopilot: tuple[str, int] | None = None
    kinds: Counter[str] = Counter()
    k, sent, t_start = 0, 0, math.nan
    deadline = time.monotonic() + plan.duration_s + 60.0
    while k < plan.bursts and time.monotonic() < deadline:
        readable, _, _ = select.select([relay], [], [], 0.0005 if go[k].is_set() else 0.005)
        while readable:
            try:
                datagram, sender = relay.recvfrom(65536)
            except BlockingIOError:
                break
            if sender == service:
                if autopilot is not None:
                    relay.sendto(datagram, autopilot)
            else:
                autopilot = sender
                relay.sendto(datagram, service)
        if not go[k].is_set():
            continue
        if math.isnan(t_start):
            t_start, sent = time.monotonic(), 0
        due = min(per_burst, int((time.monotonic() - t_start) * plan.rate_fps) + 1)
        while sent < due:
            buf = bytearray()
            while len(buf) < DATAGRAM_BYTES and sent < due:
                kind, frame = next(stream)
                kinds[kind] += 1
                buf += frame
                sent += 1
            with contextlib.suppress(OSError):  # a full socket buffer is the link's loss
                out.sendto(buf, service)
        if sent >= per_burst:
            start_s[k] = t_start
            counts.put((k, time.monotonic(), sent, dict(kinds)))
            kinds.clear()
            k, t_start = k + 1, math.nan
    while time.monotonic() < deadline:  # keep relaying until the flight ends
        if select.select([relay], [], [], 0.1)[0]:
            with contextlib.suppress(BlockingIOError):
                datagram, sender = relay.recvfrom(65536)
                relay.sendto(datagram, autopilot if sender == service else service)


class _Errors(logging.Handler):
    """Records the service logged at ERROR or with a traceback: escapes caught too late."""

    def __init__(self) -> None:
        super().__init__(logging.ERROR)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


class _Scheduler:
    """Stands in for the loopback's progress line: starts each burst at its flight time."""

    def __init__(self, starts_s: list[float], go: list[Any]) -> None:
        self.starts_s = starts_s
        self.go = go

    def show(self, t_s: float, text: str) -> None:
        for start_s, event in zip(self.starts_s, self.go, strict=True):
            if t_s >= start_s and not event.is_set():
                event.set()

    def done(self) -> None:
        for event in self.go:
            event.set()  # a flight that ended early must not leave the sender waiting


def _horizontal(observed: ServiceLog, truth: Truth, t0_s: float) -> np.ndarray:
    """(t, error m, error / stated sigma) of every output against the truth."""
    rows = []
    for s in observed.states:
        pos = truth.position_at(s.t_s - t0_s)
        if pos is None:
            continue
        err = horizontal_distance_m(s.lat_deg, s.lon_deg, math.degrees(pos[0]),
                                    math.degrees(pos[1]), pos[2])
        sigma = math.sqrt(max(float(s.cov[0, 0] + s.cov[1, 1]), 1e-12))
        rows.append((s.t_s, err, err / sigma))
    return np.array(rows).reshape(-1, 3)


def run(plan: Plan) -> Tally:
    """One flight with ``plan.bursts`` bursts; the tally of what the service did."""
    tally = Tally(f"mavlink→service/{plan.via}")
    loop_plan = LoopbackPlan(duration_s=plan.duration_s, speedup=1.0, camera=False,
                             denied=False, spoof=False, seed=plan.seed)
    data = sensor_data(loop_plan, NavParams())
    truth = Truth(data.traj, loop_plan.duration_s)
    port, relay_port = free_udp_port(), free_udp_port()
    ctx = multiprocessing.get_context("fork")
    go = [ctx.Event() for _ in range(plan.bursts)]
    start_s = ctx.Array("d", [math.nan] * plan.bursts)
    counts = ctx.Queue()
    sender = ctx.Process(target=_sender, args=(port, relay_port, plan, start_s, go, counts),
                         daemon=True, name="fuzz-sender")
    sender.start()
    errors = _Errors()
    logging.getLogger().addHandler(errors)
    clock = ScaledClock(1.0)
    try:
        service, _, observed, t0_s = asyncio.run(
            fly(loop_plan, data, truth, clock, None, _Scheduler(plan.starts_s(), go), port=port,
                autopilot_to=relay_port))
    except Exception as exc:  # the service itself fell over: the worst escape
        where = traceback.extract_tb(exc.__traceback__)[-1]
        tally.escape(f"service run raised {type(exc).__name__}: {exc} "
                     f"({where.filename}:{where.lineno})")
        return tally
    finally:
        logging.getLogger().removeHandler(errors)
        sender.terminate()  # its relay outlives the flight by design
        sender.join(timeout=5.0)
    for record in errors.records:
        tally.escape(f"{record.name}: {record.getMessage()[:200]}")
    bursts = []
    while not counts.empty():
        bursts.append(counts.get())
    offset_s = clock.now() - time.monotonic()  # the sender stamps on the monotonic clock
    _score(tally, plan, observed, truth, t0_s, sorted(bursts), [t + offset_s for t in start_s],
           offset_s)
    tally.figures["service_counters"] = {k: v for k, v in sorted(service.counters.items())}
    tally.figures["link_counters"] = dict(service.link.counters.most_common(25))
    tally.figures["pipeline_counters"] = dict(service.pipeline.counters.most_common(25))
    tally.figures["health"] = [(round(t - t0_s, 1), h.gnss, h.filter)
                               for t, h in observed.health_changes]
    tally.figures["resets"] = service.pipeline.reset_counter
    return tally


def _score(tally: Tally, plan: Plan, observed: ServiceLog, truth: Truth, t0_s: float,
           bursts: list[tuple[int, float, int, dict[str, int]]], start_s: list[float],
           offset_s: float) -> None:
    """Bursts as (index, end on the monotonic clock, frames, mutations); ``start_s`` on the
    flight's clock, which is the monotonic one plus ``offset_s``."""
    err = _horizontal(observed, truth, t0_s)
    gaps = np.diff(err[:, 0]) if len(err) > 1 else np.array([math.inf])
    tally.figures["max_output_gap_s"] = float(gaps.max()) if len(gaps) else math.inf
    if tally.figures["max_output_gap_s"] > STALL_S:
        tally.hang(f"output stalled for {tally.figures['max_output_gap_s']:.1f} s")
    moved_m, moved_sigma = [], []
    for k, end_mono_s, sent, kinds in bursts:
        tally.cases += sent
        tally.outcomes.update(kinds)
        t_start, t_end = start_s[k], end_mono_s + offset_s
        during = err[(err[:, 0] >= t_start) & (err[:, 0] <= t_end + plan.window_s)]
        after = err[(err[:, 0] >= t_end) & (err[:, 0] <= t_end + plan.window_s)]
        good = after[after[:, 1] <= RECOVERED_M]
        recovery = float(good[0, 0] - t_end) if len(good) else math.inf
        tally.recovery_s.append(recovery)
        if not math.isfinite(recovery):
            tally.hang(f"burst {k + 1}: not back within {RECOVERED_M:.0f} m in "
                       f"{plan.window_s:.0f} s")
        moved_m.append(float(during[:, 1].max()) if len(during) else math.nan)
        moved_sigma.append(float(during[:, 2].max()) if len(during) else math.nan)
    before = err[err[:, 0] < np.nanmin(start_s)] if np.isfinite(start_s).any() else err
    tally.figures["error_before_m"] = float(np.median(before[:, 1])) if len(before) else None
    tally.figures["max_error_per_burst_m"] = moved_m
    tally.figures["max_error_per_burst_sigma"] = moved_sigma
    if len(bursts) < plan.bursts:
        tally.hang(f"only {len(bursts)} of {plan.bursts} bursts were sent")
