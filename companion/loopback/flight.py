"""The SITL loopback flight behind ``companion sim``.

A simulated autopilot (``companion.loopback.autopilot``) flies a seeded racetrack over the shipped
map at 750 m above ground with Table 1 IMU and GNSS errors, a 60 s GNSS-denied segment (no fixes)
and a slow spoofing ramp (1 m/s, position and velocity consistent). A simulated camera renders
frames from the 2017 NAIP image (the map is 2020). The service runs exactly as ``companion run``
does (same ``Service``; only the connection string, the camera source and the clock differ:
everything runs ``speedup`` times faster than real time on one shared clock).

Scoring: positions as the autopilot received them (VISION_POSITION_ESTIMATE decoded through its
EKF origin) against truth at the time of the state each message carries; velocity and attitude
from the same states on the service side (VPE carries no velocity). The "without vision" figure
is a second, offline pass of the very inputs the service's pipeline received (recorded) through
the same ``Pipeline`` with vision off.
"""

from __future__ import annotations

import asyncio
import logging
import math
import multiprocessing
import os
import queue
import signal
import sys
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, replace
from typing import Any, TextIO

import numpy as np

from companion.core.pipeline import Pipeline, PipelineOptions, replay
from companion.loopback.autopilot import ScaledClock, SimAutopilot, free_udp_port
from companion.loopback.scoring import Truth
from companion.nav.earth import G0_MPS2, offset_geodetic
from companion.nav.params import NavParams
from companion.service.camera import ScheduledFrameSource
from companion.service.config import ServiceConfig
from companion.service.health import Health
from companion.service.service import STOP_SIGNALS, Service, ServiceObserver
from companion.shipped import shipped
from companion.sim import sensors
from companion.sim.run import Scenario, SensorData, simulate
from companion.sim.source import TrajectorySource
from companion.sim.trajectory import Flight, Straight, Turn
from companion.telemetry.config import MqttConfig
from companion.types import Event, GnssFix, NavState, VisionFix

MAP_DIR = shipped("maps", "naip2020")
SIM_IMAGE_DIR = shipped("maps", "sim", "naip2017")
# The shipped 640x480 sim calibration scaled by 0.5: a quarter of the rendering cost, still finer
# (1.4-2.7 m/px at 750 m) than the 5 m/px map the matcher works at.
SIM_CALIBRATION = shipped("config", "sim_camera_320x240.yaml")
# West-centre of the shipped NAIP quarter-quad (m_4709963_se, UTM 14N), heading east.
START_LAT_DEG, START_LON_DEG = 47.0185, -99.1690
GROUND_HEIGHT_M = 500.0  # flat ground, ellipsoidal (the area is ~520 m MSL; geoid ~-25 m)
SPOOF_RATE_NED_MPS = (0.7071, 0.7071, 0.0)  # 1 m/s horizontal drift


@dataclass(frozen=True)
class LoopbackPlan:
    """One loopback flight; segment times scale with the duration (60 s denial at 240 s)."""

    duration_s: float = 240.0
    speedup: float = 4.0
    dialect: str = "ardupilot"
    seed: int = 1
    imu_rate_hz: float = 200.0
    agl_m: float = 750.0
    speed_mps: float = 20.0
    camera: bool = True
    camera_fps: float = 2.0
    # render every frame before the flight starts: the frames then never depend on how busy the
    # machine is (tests); off, the camera renders live and a slow one skips frames, as real ones do
    camera_prerender: bool = False
    denied: bool = True
    spoof: bool = True
    spoof_start_s: float | None = None  # default: 62.5 % of the flight
    jumps: tuple[sensors.GnssJump, ...] = ()
    # the receiver's white error north, east, down (m), which it also reports; None: Table 1's
    # (ArduPilot SITL's receiver claims 0.1-0.3 m)
    gnss_sigma_ned_m: tuple[float, float, float] | None = None
    ekf_source_switch: bool = False  # health.ekf_source_switch: EKF source set follows GNSS

    @property
    def denied_s(self) -> tuple[float, float] | None:
        if not self.denied:
            return None
        t0 = 0.25 * self.duration_s
        return t0, t0 + min(60.0, 0.25 * self.duration_s)

    @property
    def spoof_s(self) -> tuple[float, float] | None:
        if not self.spoof:
            return None
        start = 0.625 * self.duration_s if self.spoof_start_s is None else self.spoof_start_s
        return start, max(start, 0.95 * self.duration_s)


def racetrack(plan: LoopbackPlan) -> Flight:
    """East/west legs joined by wide right turns (10 deg bank, ~230 m radius), over the map."""
    segs: list[Any] = []
    total_s = 0.0
    turn_s = math.pi * plan.speed_mps / (G0_MPS2 * math.tan(math.radians(10.0))) + 6.0
    while total_s < plan.duration_s + 5.0:
        segs += [Straight(80.0), Turn(180.0, 10.0)]
        total_s += 80.0 + turn_s
    return Flight(tuple(segs), lat_deg=START_LAT_DEG, lon_deg=START_LON_DEG,
                  height_m=GROUND_HEIGHT_M + plan.agl_m, heading_deg=90.0,
                  speed_mps=plan.speed_mps)


def sensor_data(plan: LoopbackPlan, params: NavParams) -> SensorData:
    """Truth and sensor errors for the plan (seeded)."""
    receiver = {} if plan.gnss_sigma_ned_m is None else {"pos_sigma_ned_m": plan.gnss_sigma_ned_m}
    gnss = sensors.GnssConfig.from_params(
        params,
        **receiver,
        outages=(plan.denied_s,) if plan.denied_s else (),
        jumps=plan.jumps,
        spoof=sensors.SpoofRamp(plan.spoof_s[0], SPOOF_RATE_NED_MPS, plan.spoof_s[1])
        if plan.spoof_s else None,
        report_sigmas=True,
    )
    scenario = Scenario(flight=racetrack(plan), imu_rate_hz=plan.imu_rate_hz, gnss=gnss,
                        optical=None, baro=sensors.BaroConfig(bias_sigma_m=1.0))
    return simulate(scenario, params, np.random.default_rng(plan.seed))


class FreshGnssSource(TrajectorySource):
    """TrajectorySource ending at ``end_s``, whose fix is carried forward to its send time.

    The simulated autopilot stamps GPS_RAW_INT with its send time, up to one fix interval after
    the fix epoch; without this a 20 m/s vehicle would see ~2 m of lag error. The fix keeps its
    error and moves with the true velocity (a constant-velocity step over <= 0.2 s).
    """

    def __init__(self, data: SensorData, end_s: float) -> None:
        super().__init__(data)
        self.end_s = end_s

    def next_imu(self) -> tuple[float, np.ndarray, np.ndarray] | None:
        sample = super().next_imu()
        return None if sample is None or sample[0] > self.end_s else sample

    def gnss_at(self, t_s: float) -> GnssFix | None:
        fix = super().gnss_at(t_s)
        if fix is None or self.data.gnss is None:
            return fix
        i = int(np.searchsorted(self._fix_t, fix.t_s))
        k = int(self.data.gnss.index[i])
        dt_s = t_s - fix.t_s
        lat, lon, h = offset_geodetic(
            math.radians(fix.lat_deg), math.radians(fix.lon_deg), fix.height_m,
            self.data.traj.vel_ned_mps[k] * dt_s)
        return replace(fix, t_s=t_s, lat_deg=math.degrees(lat), lon_deg=math.degrees(lon),
                       height_m=h)


def service_config(plan: LoopbackPlan, port: int) -> ServiceConfig:
    """The configuration ``companion run`` would use, pointed at the simulated autopilot.

    Time budgets that are wall time in reality scale with the speedup: the history for late
    fixes and the frame age limit get the default 0.5 s of a real-time run, or 0.25 s of wall
    time, whichever is longer in sim time.
    """
    cfg = ServiceConfig()
    budget_s = max(cfg.nav.max_delay_s, 0.25 * plan.speedup)
    return replace(
        cfg,
        nav=replace(cfg.nav, max_delay_s=budget_s),
        link=replace(cfg.link, connect=f"udpin:127.0.0.1:{port}", imu_rate_hz=plan.imu_rate_hz,
                     timeout_s=max(cfg.link.timeout_s, 1.0 * plan.speedup)),
        camera=replace(cfg.camera, source="sim" if plan.camera else "none",
                       fps=plan.camera_fps, calibration=str(SIM_CALIBRATION)),
        vision=replace(cfg.vision, map=str(MAP_DIR), ground_height_m=GROUND_HEIGHT_M,
                       max_frame_age_s=budget_s),
        logging=replace(cfg.logging, status_s=1e9),
        health=replace(cfg.health, ekf_source_switch=plan.ekf_source_switch),
    )


PARENT_POLL_S = 0.5  # wall: how often the renderer looks whether the sim is still there


def die_with_parent(parent_pid: int) -> None:
    """Ask the kernel to SIGKILL this process when its parent dies (Linux prctl
    PR_SET_PDEATHSIG); elsewhere, or should the parent be gone already, the caller's own
    liveness checks (``parent_alive``) end it."""
    if sys.platform.startswith("linux"):
        import ctypes

        pr_set_pdeathsig = 1  # <linux/prctl.h>
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(pr_set_pdeathsig, signal.SIGKILL, 0, 0, 0)
    if not parent_alive(parent_pid):
        os._exit(0)


def parent_alive(parent_pid: int) -> bool:
    """Whether the process that started us is still our parent (an orphan is re-parented)."""
    return os.getppid() == parent_pid


def put_while_parent(out: Any, item: Any, parent_pid: int) -> bool:
    """``out.put(item)``, waiting no longer than the parent lives; False when it is gone."""
    while parent_alive(parent_pid):
        try:
            out.put(item, timeout=PARENT_POLL_S)
            return True
        except queue.Full:
            continue
    return False


def _render_frames(poses: np.ndarray, seed: int, clock: ScaledClock, t0: Any, out: Any,
                   prerender: bool, ready: Any, parent_pid: int) -> None:
    """Render process: one frame per pose row (t, lat, lon, agl, roll, pitch, yaw), in order.

    Live (``prerender`` off), a frame that could no longer be ready by its capture time (``t0`` +
    t on ``clock``) is skipped: a camera slower than the sim runs delivers fewer frames, never
    stale ones. Prerendered, every frame is made before ``ready`` is set and none is skipped.
    It ends with its parent (killed, crashed or stopped), never waiting for ever on a full queue.
    """
    die_with_parent(parent_pid)
    from companion.sim.camera import Photometric, render_view
    from companion.vision.camera import load_calibration
    from companion.vision.mapstore import MapStore

    camera = load_calibration(SIM_CALIBRATION)
    source = MapStore.open(SIM_IMAGE_DIR)
    photometric = Photometric()
    rng = np.random.default_rng(seed + 1000)

    def render(row: np.ndarray) -> np.ndarray:
        return render_view(source, camera, *row[1:], photometric, rng)

    if prerender:
        images = [render(row) for row in poses]
        ready.set()
        for row, image in zip(poses, images, strict=True):
            if not put_while_parent(out, (float(row[0]), image), parent_pid):
                return
        put_while_parent(out, None, parent_pid)
        return
    ready.set()
    render_sim_s = 0.0
    while math.isnan(t0.value):
        if not parent_alive(parent_pid):
            return
        time.sleep(0.01)
    for row in poses:
        image = None  # skipped: counted by the reader
        if clock.now() + render_sim_s <= t0.value + row[0]:
            start = time.monotonic()
            image = render(row)
            render_sim_s = (time.monotonic() - start) * clock.speedup
        if not put_while_parent(out, (float(row[0]), image), parent_pid):
            return
    put_while_parent(out, None, parent_pid)


class SimCamera:
    """The simulated camera: the 2017 image rendered at the true pose, seeded photometry.

    Rendering runs in its own process (the camera is other hardware: it must not share the
    service's interpreter); frames wait in a bounded queue and are released at their capture
    time on the shared clock (``t0_s`` + flight time).
    """

    def __init__(self, truth: Truth, fps: float, seed: int, clock: ScaledClock,
                 prerender: bool = False) -> None:
        times = np.arange(1.0, truth.end_s, 1.0 / fps)
        rows = []
        for t in times:
            lat, lon, h, euler = truth.pose_at(float(t))
            rows.append((t, lat, lon, h - GROUND_HEIGHT_M, *euler))
        # fork, before any thread exists (run_loopback builds the camera first): spawn would
        # re-run the parent's __main__ (the CLI) in the child
        ctx = multiprocessing.get_context("fork")
        self._t0 = ctx.Value("d", math.nan)
        self.queue = ctx.Queue(maxsize=8)
        self._ready = ctx.Event()
        self.process = ctx.Process(
            target=_render_frames,
            args=(np.array(rows), seed, clock, self._t0, self.queue, prerender, self._ready,
                  os.getpid()),
            name="sim-camera", daemon=True)
        self.process.start()
        self.skipped = 0

    def wait_ready(self, timeout_s: float = 600.0) -> None:
        """Block until the renderer has loaded the map (and, prerendering, made every frame)."""
        if not self._ready.wait(timeout_s):
            raise TimeoutError(f"simulated camera not ready after {timeout_s:.0f} s")

    def start_at(self, t0_s: float) -> None:
        """Flight time 0 on the shared clock: rendering starts."""
        self._t0.value = t0_s

    def __iter__(self) -> Iterator[tuple[float, np.ndarray]]:
        while math.isnan(self._t0.value):  # prerendered frames queue up before the flight starts
            time.sleep(0.01)
        while True:
            try:
                item = self.queue.get(timeout=30.0)
            except queue.Empty:
                return
            if item is None:
                return
            if item[1] is None:
                self.skipped += 1
                continue
            yield self._t0.value + item[0], item[1]

    def close(self) -> None:
        if self.process.is_alive():
            self.process.terminate()
        self.process.join(timeout=2.0)


@dataclass
class ServiceLog(ServiceObserver):
    """What the service did, on the companion clock."""

    states: list[NavState] = field(default_factory=list)
    health_changes: list[tuple[float, Health]] = field(default_factory=list)
    fixes: list[tuple[VisionFix, bool]] = field(default_factory=list)

    def output(self, state: NavState, sent: bool) -> None:
        self.states.append(state)

    def health(self, t_s: float, health: Health) -> None:
        self.health_changes.append((t_s, health))

    def vision(self, fix: VisionFix, accepted: bool) -> None:
        self.fixes.append((fix, accepted))


class Progress:
    """One updating line on a TTY, plain lines every ``plain_every_s`` otherwise."""

    def __init__(self, stream: TextIO, duration_s: float, plain_every_s: float = 10.0) -> None:
        self.stream = stream
        self.tty = stream.isatty()
        self.duration_s = duration_s
        self.plain_every_s = plain_every_s
        self._next_plain_s = 0.0

    def show(self, t_s: float, text: str) -> None:
        line = f"sim {t_s:6.1f}/{self.duration_s:.0f} s  {text}"
        if self.tty:
            self.stream.write("\r" + line[:150].ljust(150))
            self.stream.flush()
        elif t_s >= self._next_plain_s:
            self._next_plain_s = t_s + self.plain_every_s
            self.stream.write(line + "\n")
            self.stream.flush()

    def done(self) -> None:
        if self.tty:
            self.stream.write("\n")




async def fly(plan: LoopbackPlan, data: SensorData, truth: Truth, clock: ScaledClock,
              camera: SimCamera | None, progress: Progress | None, mqtt: MqttConfig | None = None,
              record_dir: str | None = None, port: int | None = None,
              autopilot_to: int | None = None, *, stopped_by: list[int] | None = None
              ) -> tuple[Service, SimAutopilot, ServiceLog, float]:
    """Run autopilot + service until the flight ends; return them for scoring.

    ``mqtt`` publishes telemetry as ``companion run --mqtt`` does; ``record_dir`` records the
    flight as ``--record`` does (the in-memory copy of the inputs is kept for scoring too);
    ``port`` is the service's UDP port on 127.0.0.1 (a free one by default), for a third party
    on the link such as the fuzzing bench; ``autopilot_to`` is where the autopilot sends
    instead (a router or radio link in between that forwards to ``port``). With ``stopped_by``
    a list, SIGINT, SIGTERM and SIGHUP end the flight early (cleanly, so the part flown is
    scored) and their numbers are appended to it.
    """
    loop = asyncio.get_running_loop()
    if stopped_by is not None:
        for sig in STOP_SIGNALS:
            loop.add_signal_handler(sig, stopped_by.append, sig)
    port = free_udp_port() if port is None else port
    cfg = service_config(plan, port)
    if record_dir:
        cfg = replace(cfg, recorder=replace(cfg.recorder, enabled=True, directory=record_dir))
    observed = ServiceLog()
    frames = ScheduledFrameSource(camera, clock) if camera is not None else None
    if camera is not None:
        camera.wait_ready()
    service = Service(cfg, clock=clock, frame_source=frames, observer=observed, record=True,
                      mqtt=mqtt)
    task = asyncio.create_task(service.run())
    await asyncio.sleep(0.2)  # the link is bound before the autopilot sends
    autopilot = SimAutopilot(FreshGnssSource(data, truth.end_s), plan.dialect,
                             f"udpout:127.0.0.1:{autopilot_to or port}", clock)
    t0_s = clock.now() - autopilot.time_boot_s()  # source time 0 on the shared clock
    if camera is not None:
        camera.start_at(t0_s)
    autopilot.start()
    try:
        while ((t_src := clock.now() - t0_s) < truth.end_s + 0.5 and not task.done()
               and not stopped_by):
            if progress is not None:
                progress.show(t_src, status_text(service, observed, truth, t0_s))
            await asyncio.sleep(0.25)
    finally:
        service.request_stop()
        await task
        autopilot.stop()
        if camera is not None:
            camera.close()
        if progress is not None:
            progress.done()
        if stopped_by is not None:  # a second signal while scoring ends the process at once
            for sig in STOP_SIGNALS:
                loop.remove_signal_handler(sig)
    return service, autopilot, observed, t0_s


def status_text(service: Service, observed: ServiceLog, truth: Truth, t0_s: float) -> str:
    h = service.health.current
    err = ""
    if observed.states:
        s = observed.states[-1]
        e = truth.horizontal_error_m(s.t_s - t0_s, s.lat_deg, s.lon_deg)
        err = f" err={e:5.1f} m" if math.isfinite(e) else ""
    fixes = service.pipeline.counters["vision_accepted"]
    vpe = service.output.sent if service.output is not None else 0
    return f"gnss={h.gnss:<15} vision={h.vision:<5} fixes={fixes:4d} vpe={vpe:6d}{err}"


def rms(x: np.ndarray) -> float:
    """RMS of the finite values (NaN when there are none)."""
    x = np.asarray(x)[np.isfinite(x)]
    return float(np.sqrt(np.mean(np.square(x)))) if len(x) else math.nan


def in_window(t: np.ndarray, window: tuple[float, float] | None) -> np.ndarray:
    if window is None:
        return np.zeros(len(t), bool)
    return (t >= window[0]) & (t < window[1])


def recorded_inputs(service: Service) -> list[Event]:
    """The pipeline inputs of a flight for an offline pass: the live run's own divergence resets
    are consequences of its state, not inputs (the offline pass judges divergence itself)."""
    return [e for e in service.pipeline.events
            if not (e.kind == "reset" and e.payload == "diverged")]


def offline_errors(service: Service, truth: Truth, t0_s: float, events: Iterable[Event],
                   options: PipelineOptions) -> tuple[np.ndarray, np.ndarray]:
    """(flight time, horizontal error) at the output rate of ``events`` replayed through a fresh
    ``Pipeline`` with ``options``; its integrity warnings are kept quiet (they would read as the
    flight's own, after the flight)."""
    cfg = service.cfg
    pipeline = Pipeline(cfg.nav, cfg.init, options)
    integrity_log = logging.getLogger("companion.nav.integrity")
    level = integrity_log.level
    integrity_log.setLevel(logging.ERROR)
    try:
        rows = [(s.t_s - t0_s, truth.horizontal_error_m(s.t_s - t0_s, s.lat_deg, s.lon_deg))
                for s in replay(events, pipeline, every_s=1.0 / cfg.output.rate_hz)]
    finally:
        integrity_log.setLevel(level)
    return np.array([t for t, _ in rows]), np.array([e for _, e in rows])


def score(plan: LoopbackPlan, truth: Truth, service: Service, autopilot: SimAutopilot,
          observed: ServiceLog, t0_s: float, wall_s: float, camera_skipped: int = 0,
          flown_s: float | None = None) -> dict[str, Any]:
    """The summary figures (keys as documented in docs/service.md); ``flown_s`` for a flight
    stopped before its end."""
    end_s = truth.end_s if flown_s is None else max(min(flown_s, truth.end_s), 1e-3)
    vpe = [v for v in autopilot.state.vpe if math.isfinite(v.lat_deg)]
    # the state's own time on the source axis: usec is the state's companion time
    t_vpe = np.array([v.usec * 1e-6 - (v.recv_t_s - v.time_boot_s) for v in vpe])
    e_vpe = np.array([truth.horizontal_error_m(t, v.lat_deg, v.lon_deg)
                      for t, v in zip(t_vpe, vpe, strict=True)])
    # per-axis errors against what ArduPilot reads from the covariance (one sigma for N, E, D)
    ned_vpe = np.array([truth.ned_error_m(t, v.lat_deg, v.lon_deg, v.height_m)
                        for t, v in zip(t_vpe, vpe, strict=True)]).reshape(-1, 3)
    sig_vpe = np.array([v.pos_err_m for v in vpe])
    ok = np.isfinite(e_vpe)
    t_vpe, e_vpe = t_vpe[ok], e_vpe[ok]
    inside = np.abs(ned_vpe[ok]) <= 3.0 * sig_vpe[ok, None]
    states = observed.states
    t_st = np.array([s.t_s - t0_s for s in states])
    vel_err = np.array([truth.velocity_error_mps(t, s.vel_ned_mps) for t, s in zip(t_st, states,
                                                                                  strict=True)])
    att_err = np.array([truth.attitude_error_deg(t, s.q_nb) for t, s in zip(t_st, states,
                                                                           strict=True)])
    # the filter's own per-axis 3-sigma coverage, to tell its covariance from the encoding's
    ned_st = np.array([truth.ned_error_m(t, s.lat_deg, s.lon_deg, s.height_m)
                       for t, s in zip(t_st, states, strict=True)]).reshape(-1, 3)
    sig_st = np.array([np.sqrt(np.clip(np.diag(s.cov)[:3], 0.0, None)) for s in states]
                      ).reshape(-1, 3)
    ok_st = np.isfinite(ned_st).all(axis=1)
    inside_st = np.abs(ned_st[ok_st]) <= 3.0 * sig_st[ok_st]
    # second pass: the recorded inputs through the same pipeline with vision off
    cfg = service.cfg
    t_nv, e_nv = offline_errors(service, truth, t0_s, recorded_inputs(service), PipelineOptions(
        use_vision=False, diverged_sigma_m=cfg.health.diverged_sigma_m))
    spoof_delay = math.nan
    false_spoof = 0
    for t, h in observed.health_changes:
        if h.gnss != "spoof_suspected":
            continue
        t_src = t - t0_s
        if plan.spoof_s and t_src >= plan.spoof_s[0]:
            spoof_delay = t_src - plan.spoof_s[0]
            break
        false_spoof += 1
    fix_err = [truth.horizontal_error_m(f.t_s - t0_s, f.lat_deg, f.lon_deg)
               for f, _ in observed.fixes if f.ok]
    ground_err = [e for f, _ in observed.fixes if f.ok
                  and math.isfinite(e := truth.ground_point_error_m(f, f.t_s - t0_s))]
    summary = service.summary()
    imu_rx = sum(v for k, v in service.link.counters.items()
                 if k in ("rx_RAW_IMU", "rx_HIGHRES_IMU", "rx_SCALED_IMU"))
    denied = in_window(t_vpe, plan.denied_s)
    return {
        "dialect": plan.dialect,
        "imu_message": summary["imu_source"],
        "duration_s": round(end_s, 3),
        "speedup": plan.speedup,
        "wall_s": round(wall_s, 1),
        "imu_rate_hz": round(imu_rx / end_s, 1),
        "vpe_sent": summary["vpe_sent"],
        "vpe_received": len(autopilot.state.vpe),
        "vision_fixes_accepted": summary["vision_accepted"],
        "vision_fixes_rejected": summary["vision_rejected"],
        "vision_no_fix": summary["vision_nofix"],
        "frames_dropped": summary.get("frames_dropped_stale", 0),
        "frames_not_rendered": camera_skipped,
        "vision_fix_median_err_m": float(np.median(fix_err)) if fix_err else math.nan,
        "vision_ground_point_median_err_m": (float(np.median(ground_err)) if ground_err
                                             else math.nan),
        "pos_rms_m": rms(e_vpe),
        "pos_max_m": float(e_vpe.max()) if len(e_vpe) else math.nan,
        "vpe_axes_within_3sigma": float(inside.mean()) if inside.size else math.nan,
        "vpe_horizontal_within_3sigma": (float(inside[:, :2].mean()) if inside.size
                                         else math.nan),
        "state_axes_within_3sigma": (float(inside_st.mean()) if inside_st.size
                                     else math.nan),
        "denied_pos_rms_m": rms(e_vpe[denied]),
        "denied_pos_max_m": float(e_vpe[denied].max()) if denied.any() else math.nan,
        "denied_pos_rms_without_vision_m": rms(e_nv[in_window(t_nv, plan.denied_s)]),
        "spoof_detected_s": spoof_delay,
        "spoof_false_alarms": false_spoof,
        "vel_rms_mps": rms(vel_err),
        "att_rms_deg": rms(att_err),
        "resets": summary["resets"],
        "vision_repositions": summary["vision_repositions"],
        "gnss_rejected": sum(v for k, v in service.pipeline.counters.items()
                             if k.startswith("gnss_rejected")),
        "denied_window_s": list(plan.denied_s) if plan.denied_s else None,
        "spoof_window_s": list(plan.spoof_s) if plan.spoof_s else None,
    }


@dataclass
class LoopbackRun:
    """Everything a flight produced, for tests that look further than the summary."""

    result: dict[str, Any]
    service: Service
    autopilot: SimAutopilot
    observed: ServiceLog
    truth: Truth
    t0_s: float


MIN_IMU_SHARE = 0.5  # of the nominal IMU rate: below, the loopback did not keep up


def pace_problem(plan: LoopbackPlan, result: dict[str, Any]) -> str | None:
    """Why the flight's figures do not describe the service (the machine could not run the
    loopback at ``plan.speedup``: IMU samples lost on the way, no position sent), or None."""
    share = result["imu_rate_hz"] / plan.imu_rate_hz
    if share >= MIN_IMU_SHARE and result["vpe_sent"] > 0:
        return None
    return (f"the loopback did not keep up at speedup {plan.speedup:g}: IMU received at "
            f"{result['imu_rate_hz']:.0f} Hz of {plan.imu_rate_hz:.0f} ({100 * share:.0f} %), "
            f"{result['vpe_sent']} positions sent; lower --speedup")


def fly_loopback(plan: LoopbackPlan, progress_stream: TextIO | None = sys.stderr, *,
                 mqtt: MqttConfig | None = None, record_dir: str | None = None,
                 handle_signals: bool = False) -> LoopbackRun:
    """Simulate, fly and score one loopback flight (telemetry and recording as in ``fly``).

    With ``handle_signals`` (the CLI) SIGINT, SIGTERM and SIGHUP stop the flight early; its
    summary then says ``partial`` and ``stopped_by``. ``pace_problem`` in the summary says
    whether the machine kept up with the speedup (None when it did)."""
    if plan.camera:
        missing = [p for p in (MAP_DIR, SIM_IMAGE_DIR, SIM_CALIBRATION) if not p.exists()]
        if missing:
            raise FileNotFoundError(f"simulated camera needs {', '.join(map(str, missing))} "
                                    "(or fly with --no-camera)")
    params = NavParams()
    data = sensor_data(plan, params)
    truth = Truth(data.traj, plan.duration_s)
    progress = Progress(progress_stream, truth.end_s) if progress_stream is not None else None
    wall0 = time.monotonic()
    clock = ScaledClock(plan.speedup)
    camera = (SimCamera(truth, plan.camera_fps, plan.seed, clock, plan.camera_prerender)
              if plan.camera else None)
    stopped_by: list[int] | None = [] if handle_signals else None
    service, autopilot, observed, t0_s = asyncio.run(
        fly(plan, data, truth, clock, camera, progress, mqtt, record_dir,
            stopped_by=stopped_by))
    flown_s = clock.now() - t0_s if stopped_by else None
    wall_s = time.monotonic() - wall0
    result = score(plan, truth, service, autopilot, observed, t0_s, wall_s,
                   camera.skipped if camera is not None else 0, flown_s)
    if stopped_by:
        result.update(partial=True, stopped_by=signal.Signals(stopped_by[0]).name)
    result["pace_problem"] = pace_problem(plan, result)
    if service.recorder is not None:
        result["recording"] = str(service.recorder.session_dir or service.recorder.status)
    if service.telemetry is not None:
        result["telemetry_published"] = sum(service.telemetry.stats.published.values())
    return LoopbackRun(result, service, autopilot, observed, truth, t0_s)


def run_loopback(plan: LoopbackPlan, progress_stream: TextIO | None = sys.stderr, *,
                 mqtt: MqttConfig | None = None, record_dir: str | None = None,
                 handle_signals: bool = False) -> dict[str, Any]:
    """The summary of one loopback flight (``companion sim``)."""
    return fly_loopback(plan, progress_stream, mqtt=mqtt, record_dir=record_dir,
                        handle_signals=handle_signals).result
