"""Offline driving of the service pipeline (``companion.core.pipeline``) by a log.

The log's streams are merged into one time-ordered list of pipeline events (at equal times the
IMU comes first, so a fix is fused against a state that has reached its time) and fed through the
same ``Pipeline`` that ``companion run`` uses; only where samples come from and how time passes
differ. ``realtime`` paces the events by the log's clock; otherwise they go as fast as possible.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from companion.core.initializer import (
    REST_ACCEL_STD_MPS2,
    REST_GYRO_RADPS,
    REST_MAX_SPEED_MPS,
    InitConfig,
)
from companion.core.pipeline import Pipeline, PipelineOptions
from companion.logs.model import LogData, ParseIssue
from companion.nav.aiding.vehicle import VehicleDecision
from companion.nav.kalman import UpdateResult
from companion.nav.params import NavParams
from companion.recorder.format import FormatError
from companion.replay.estimates import Estimates
from companion.replay.outage import OutageResult
from companion.replay.reader import RecordingReader
from companion.replay.recording import pipeline_from_meta, replay_recording
from companion.replay.status import describe
from companion.types import Event, GnssFix, NavState

KIND_ORDER = {"imu": 0, "attitude": 1, "baro": 2, "gnss": 3, "speed": 4}


@dataclass(slots=True)
class Innovation:
    """One GNSS update as the filter saw it (innovation = measured minus predicted)."""

    t_s: float
    accepted: bool  # at least one part (position, velocity) fused
    innovation: np.ndarray
    nis: float
    reason: str
    position_accepted: bool = False  # the position part itself fused (the plotted rows)
    deweighted: bool = False  # the barometer showed the receiver's height off: de-weighted


class RecordingPipeline(Pipeline):
    """The service pipeline, keeping each GNSS update's innovation for the report and each
    ground-vehicle constraint epoch (so a comparison filter can be given the same decisions).

    It uses the pipeline's hooks (``on_gnss``, ``on_constraint``): the pipeline itself keeps no
    update results.
    """

    def __post_init__(self) -> None:
        super().__post_init__()
        self.innovations: list[Innovation] = []
        self.constraints: list[VehicleDecision] = []

    def on_constraint(self, decision: VehicleDecision, result: UpdateResult) -> None:
        self.constraints.append(decision)

    def on_gnss(self, fix: GnssFix, result: UpdateResult) -> None:
        pos = result.part("gnss_pos")
        self.innovations.append(Innovation(fix.t_s, bool(result.accepted),
                                           np.asarray(result.innovation, dtype=float).copy(),
                                           float(result.nis), result.reason,
                                           bool(pos.accepted) if pos is not None else False,
                                           self.filter.gnss_deweighted))


@dataclass
class ReplayResult:
    estimates: Estimates
    innovations: list[Innovation]
    counters: dict[str, int]
    status: str  # the pipeline's last status and what happened (companion.replay.status)
    started_how: str
    start_t_s: float  # NaN when the filter never started
    wall_s: float
    log_span_s: float
    cpu_s: float = math.nan  # process CPU time: steadier than wall time on a shared machine
    filter_counters: dict[str, int] = field(default_factory=dict)
    constraints: list[VehicleDecision] = field(default_factory=list)  # epochs applied
    # the wheel-speed scale error k and its 1-sigma at the end (NaN without the scale state):
    # what an odometer calibration wants to know
    speed_scale: float = math.nan
    speed_scale_sigma: float = math.nan
    outages: list[OutageResult] = field(default_factory=list)  # --gnss-outage cuts

    @property
    def speed_x_realtime(self) -> float:
        return self.log_span_s / self.wall_s if self.wall_s > 0 else math.inf


def static_log(data: LogData) -> bool:
    """At rest for the whole log, by the service initializer's own rest test thresholds."""
    if len(data.imu) < 10:
        return False
    accel = np.array([s.accel_mps2 for s in data.imu])
    gyro = np.array([s.gyro_radps for s in data.imu])
    speeds = [math.hypot(*f.vel_ned_mps[:2]) for f in data.gnss
              if np.all(np.isfinite(f.vel_ned_mps[:2]))]
    return (float(np.linalg.norm(gyro.mean(axis=0))) < REST_GYRO_RADPS
            and float(accel.std(axis=0).max()) < REST_ACCEL_STD_MPS2
            and all(v < REST_MAX_SPEED_MPS for v in speeds))


def choose_init(data: LogData, cfg: InitConfig) -> InitConfig:
    """``auto`` on a log at rest throughout means static coarse alignment: starting from the
    first fix would skip it (the live service only aligns once it has ``static_s`` of IMU)."""
    if cfg.mode == "auto" and static_log(data):
        return replace(cfg, mode="static")
    return cfg


def start_problem(data: LogData, cfg: InitConfig) -> str:
    """Why this log cannot start the filter at all, before trying (empty if it may)."""
    if not data.imu:
        return "no IMU samples"
    if not data.gnss:
        return "no GNSS fix to start from"
    if cfg.mode == "static" and data.duration_s < 0.9 * cfg.static_s:
        return (f"too short to align: static alignment needs {cfg.static_s:g} s at rest "
                f"(init.static_s), the log has {data.duration_s:.2f} s of IMU")
    return ""


def events_from_log(data: LogData) -> list[Event]:
    """IMU, attitude, barometer, GNSS and wheel-speed samples as one time-ordered event list."""
    keyed = [(s.t_s, KIND_ORDER["imu"], Event("imu", s)) for s in data.imu]
    keyed += [(a.t_s, KIND_ORDER["attitude"], Event("attitude", (a.t_s, a.euler_rad)))
              for a in data.attitude]
    keyed += [(b.t_s, KIND_ORDER["baro"], Event("baro", (b.t_s, b.alt_m))) for b in data.baro]
    keyed += [(f.t_s, KIND_ORDER["gnss"], Event("gnss", f)) for f in data.gnss]
    keyed += [(s.t_s, KIND_ORDER["speed"], Event("speed", s)) for s in data.speed]
    keyed.sort(key=lambda k: (k[0], k[1]))
    return [k[2] for k in keyed]


def log_params(params: NavParams, data: LogData) -> NavParams:
    """``params`` with what the log says of the autopilot's own set-up where they leave it
    open: the AHRS trim between its attitude and the IMU frame (``attitude_trim_rad``)."""
    trim = data.meta.get("ahrs_trim_rad")
    if trim is not None and not any(params.attitude_trim_rad):
        return replace(params, attitude_trim_rad=tuple(float(v) for v in trim))
    return params


def run_replay(data: LogData, params: NavParams | None = None,
               init_cfg: InitConfig | None = None, every_s: float = 0.1,
               realtime: bool = False, progress: Callable[[float], None] | None = None,
               events: list[Event] | None = None) -> ReplayResult:
    """Replay ``data`` (or prepared ``events``) through a fresh pipeline; estimates every
    ``every_s`` of IMU time (0 = every IMU sample)."""
    params = log_params(params if params is not None else NavParams(), data)
    init_cfg = init_cfg if init_cfg is not None else InitConfig()
    events = events if events is not None else events_from_log(data)
    pipe = RecordingPipeline(params, init_cfg, PipelineOptions())
    states: list[NavState] = []
    next_t_s = -math.inf
    t0_log = data.imu[0].t_s if data.imu else 0.0
    wall0 = time.perf_counter()
    cpu0 = time.process_time()
    n = len(events)
    step = max(n // 200, 1)
    for i, ev in enumerate(events):
        if ev.kind == "imu":
            t_s = ev.payload.t_s
            if realtime:
                delay = (t_s - t0_log) - (time.perf_counter() - wall0)
                if delay > 0:
                    time.sleep(delay)
            pipe.imu(ev.payload)
            if pipe.filter is not None and t_s >= next_t_s:
                nav = pipe.state()
                if nav is not None:
                    states.append(nav)
                    next_t_s = t_s + every_s
        else:
            pipe.apply(ev)
        if progress is not None and i % step == 0:
            progress(i / n)
    wall = time.perf_counter() - wall0
    cpu = time.process_time() - cpu0
    if progress is not None:
        progress(1.0)
    start_t = states[0].t_s if states else math.nan
    estimates = Estimates.from_states(states)
    return ReplayResult(
        estimates=estimates,
        innovations=pipe.innovations,
        counters=dict(pipe.counters),
        status=describe(pipe.status, pipe.gnss_status, pipe.counters, estimates, data.gnss),
        started_how=pipe.started_how,
        start_t_s=start_t,
        wall_s=wall,
        log_span_s=data.duration_s,
        cpu_s=cpu,
        filter_counters=pipe.filter.counters if pipe.filter is not None else {},
        constraints=pipe.constraints,
        **_speed_scale(pipe),
    )


def _speed_scale(pipe: Pipeline) -> dict[str, float]:
    """The filter's wheel-speed scale estimate and 1-sigma, when it has the state."""
    f = pipe.filter
    if f is None or not f.params.vehicle_speed_scale_state:
        return {}
    return {"speed_scale": f.speed_scale, "speed_scale_sigma": math.sqrt(f.p[-1, -1])}


def replay_recorded(path: str, data: LogData) -> ReplayResult:
    """A ``companion run`` recording (``companion.recorder``) replayed exactly: every recorded
    pipeline input (vision fixes, resets, repositions included) through a pipeline built from the
    recorded configuration, states where the recording stored one. Without a readable META
    record the default configuration replays the readable events, said in ``data.issues``."""
    try:
        base = pipeline_from_meta(RecordingReader(path).meta())
    except FormatError as exc:
        data.issues.append(ParseIssue(path, f"{exc}: replayed with the default configuration, "
                                            "not as recorded"))
        base = Pipeline(NavParams(), InitConfig(), PipelineOptions())
    pipe = RecordingPipeline(base.params, base.init_cfg, base.options)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    states = replay_recording(path, pipe)
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    estimates = Estimates.from_states(states)
    return ReplayResult(
        estimates=estimates, innovations=pipe.innovations, counters=dict(pipe.counters),
        status=describe(pipe.status, pipe.gnss_status, pipe.counters, estimates, data.gnss),
        started_how=pipe.started_how,
        start_t_s=states[0].t_s if states else math.nan, wall_s=wall,
        log_span_s=data.duration_s, cpu_s=cpu,
        filter_counters=pipe.filter.counters if pipe.filter is not None else {},
        **_speed_scale(pipe))
