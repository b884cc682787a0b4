"""The navigation service: link in, pipeline, output and health out, on one asyncio loop.

``companion run`` and ``companion sim`` both build a ``Service``; they differ only in the
connection string, the frame source and the clock (the sim runs ``speedup`` times faster).

Tasks on the loop:

* link consumer: decoded items from ``MavlinkLink`` (its I/O thread never blocks the loop) go to
  the ``Pipeline``; after each IMU sample, when the output is due on IMU time (``output.rate_hz``),
  the state is sent at once, so an output never waits for a timer;
* health: verdicts, STATUSTEXT on change, NAMED_VALUE_FLOAT, heartbeat status, EKF source set;
* status: a periodic structured log line.

Map matching runs in ``VisionWorker``'s thread and hands fixes back with
``call_soon_threadsafe``. Link loss and reconnection are the link's job (it re-requests streams);
an autopilot reboot re-initialises the filter (``reset_counter`` incremented). SIGTERM, SIGINT
and SIGHUP (a closed terminal or ssh session; there is no reload) set the stop event, logged with
the signal's name; shutdown stops the camera and worker threads, closes the link and logs the
``service_stop`` line.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import math
import signal
import time
from collections import Counter
from typing import Any

import numpy as np

from companion import __version__
from companion.config import section_values
from companion.core.pipeline import Pipeline, PipelineOptions
from companion.mavlink._pymavlink import mavlink
from companion.mavlink.decode import AutopilotAttitude, GlobalOrigin
from companion.mavlink.link import LinkEvent, MavlinkLink
from companion.mavlink.output import AutopilotOutput
from companion.recorder.meta import pipeline_meta
from companion.recorder.recorder import Recorder
from companion.service import sdnotify
from companion.service.camera import CaptureThread, Clock, FrameSource, MonotonicClock
from companion.service.config import ServiceConfig, mqtt_config
from companion.service.crosscheck import (
    GnssVisionCheck,
    VisionCrossCheck,
    fix_offset,
)
from companion.service.health import Health, HealthMonitor
from companion.service.logsetup import event
from companion.service.observers import FanOut
from companion.service.recording_source import RecordingFrameSource
from companion.service.vision_worker import (
    Matcher,
    StateHistory,
    VisionWorker,
    attitude_cov_ne_m2,
    build_matcher,
    ground_height_m,
    with_added_cov_ne,
)
from companion.telemetry.bridge import TelemetryObserver
from companion.telemetry.config import MqttConfig
from companion.telemetry.publisher import TelemetryPublisher
from companion.types import BaroSample, GnssFix, ImuSample, NavState, VisionFix

log = logging.getLogger("companion.service")

HISTORY_S = 5.0  # output states kept as priors for frames captured in the past
ORIGIN_WAIT_S = 5.0  # navigating this long with no EKF origin: set it from our own position
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)  # each a clean stop (no reload)


class RecordedEvents(list):
    """``Pipeline.events`` kept in memory (the loopback's second pass) and recorded to disk."""

    def __init__(self, record: Any) -> None:
        super().__init__()
        self._record = record

    def append(self, ev: Any) -> None:
        super().append(ev)
        self._record(ev)


class ServiceObserver:
    """Hooks for the simulator, benchmarks and tests; every method is a no-op here."""

    def output(self, state: NavState, sent: bool) -> None: ...
    def health(self, t_s: float, health: Health) -> None: ...
    def vision(self, fix: VisionFix, accepted: bool) -> None: ...


class Service:
    """One navigation service instance; ``await run()`` until stopped."""

    def __init__(
        self,
        cfg: ServiceConfig,
        *,
        clock: Clock | None = None,
        frame_source: FrameSource | None = None,
        matcher: Matcher | None = None,
        observer: ServiceObserver | None = None,
        record: bool = False,
        mqtt: MqttConfig | None = None,
    ) -> None:
        """``record`` keeps every pipeline input in ``pipeline.events`` (in memory); ``mqtt``
        publishes telemetry to that broker (default: ``[telemetry]`` when enabled)."""
        self.cfg = cfg
        self.clock = clock or MonotonicClock()
        mqtt = mqtt or mqtt_config(cfg)
        self.telemetry = (TelemetryPublisher(mqtt, clock=self.clock.now) if mqtt is not None
                          else None)
        self._telemetry_observer = (TelemetryObserver(self.telemetry)
                                    if self.telemetry is not None else None)
        observers = [o for o in (observer, self._telemetry_observer) if o is not None]
        self.observer: Any = (FanOut(*observers) if len(observers) > 1 else
                              observers[0] if observers else ServiceObserver())
        self.link = MavlinkLink(cfg.link, clock=self.clock.now)
        self.output = (None if cfg.output.message == "none" else
                       AutopilotOutput(self.link, cfg.output.message, cfg.output.min_sigma_m,
                                       max_offset_m=cfg.link.origin_max_distance_m))
        vision_on = cfg.vision.enabled and frame_source is not None
        self.pipeline = Pipeline(cfg.nav, cfg.init, PipelineOptions(
            use_vision=vision_on, diverged_sigma_m=cfg.health.diverged_sigma_m, record=record))
        self.health = HealthMonitor(cfg.health, cfg.vision.stale_s, vision_on)
        self.history = StateHistory(HISTORY_S)
        self.crosscheck = VisionCrossCheck()
        self._tilt_floor_rad2 = math.radians(cfg.vision.min_tilt_sigma_deg) ** 2
        self.gnss_check = GnssVisionCheck(max_sigma_m=cfg.nav.integrity_max_sigma_h_m,
                                          map_sigma_m=cfg.vision.map_accuracy_m)
        self.counters: Counter[str] = Counter()
        self.stop_event = asyncio.Event()
        self._period_s = 1.0 / cfg.output.rate_hz
        self._next_out_s = -math.inf
        self._resets_seen = 0
        self._nav_since_s = math.nan
        self._origin_sent_s = -math.inf
        self._last_imu_wall_s = -math.inf
        self._frame_source = frame_source if vision_on else None
        # built here, not in run(): a missing map or calibration fails before the loop starts
        self._matcher = (matcher or build_matcher(cfg)) if vision_on else None
        self.worker: VisionWorker | None = None
        self.last_state: NavState | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.recorder = self._build_recorder(record) if cfg.recorder.enabled else None

    def _build_recorder(self, keep_events: bool) -> Recorder:
        """The flight recorder tapped into every input (docs/recorder.md, "Wiring")."""
        recorder = Recorder(self.cfg.recorder, clock=self.clock.now,
                            on_event=self._recorder_event)
        self.pipeline.options.record = True
        self.pipeline.events = (RecordedEvents(recorder.record_event) if keep_events
                                else recorder.event_sink())
        self.link.raw_tap = recorder.record_raw
        if self._frame_source is not None:
            self._frame_source = RecordingFrameSource(self._frame_source, recorder)
        return recorder

    # ----- lifecycle ----------------------------------------------------------------------
    def request_stop(self) -> None:
        self.stop_event.set()

    def _on_signal(self, sig: signal.Signals) -> None:
        event(log, "stop_requested", signal=sig.name)
        self.request_stop()

    async def run(self, install_signals: bool = False) -> int:
        """Run until ``request_stop()`` (or one of STOP_SIGNALS with ``install_signals``)."""
        loop = asyncio.get_running_loop()
        if install_signals:
            for sig in STOP_SIGNALS:
                loop.add_signal_handler(sig, self._on_signal, sig)
        event(log, "service_start", connect=self.cfg.link.connect,
              camera="none" if self._frame_source is None else self.cfg.camera.source,
              output=self.cfg.output.message, rate_hz=self.cfg.output.rate_hz)
        self._loop = loop
        if self.telemetry is not None:
            self.telemetry.start()
            self._publish_event("started", f"companion {__version__}, link {self.cfg.link.connect}")
            # the initial verdicts replace whatever a previous run left retained on the broker
            self._telemetry_observer.health(self.clock.now(), self.health.current)
        if self.recorder is not None:
            await asyncio.to_thread(self.recorder.start, self._recording_meta())
        await self.link.start()
        self._start_vision(loop)
        # Everything alive now (modules, pymavlink's message tables, numpy, OpenCV, the map) lives
        # as long as the process: out of the collector's sight, a full collection no longer walks
        # it, which stalled the loop by 20-40 ms (measured) and grows with what is imported.
        gc.collect()
        gc.freeze()
        sdnotify.ready(f"link {self.cfg.link.connect} open, waiting for the autopilot")
        tasks = [asyncio.create_task(coro, name=name) for name, coro in (
            ("link", self._consume_link()), ("health", self._health_loop()),
            ("status", self._status_loop()), ("watchdog", sdnotify.watchdog_loop(self.alive)))]
        stopper = asyncio.create_task(self.stop_event.wait())
        try:
            pending = {stopper, *tasks}
            while stopper in pending:  # a task that simply ends (no watchdog) is no reason to stop
                done, pending = await asyncio.wait(pending, return_when=asyncio.FIRST_COMPLETED)
                for t in done:
                    if t is not stopper and t.exception() is not None:
                        raise t.exception()
        finally:
            for t in [stopper, *tasks]:
                t.cancel()
            await asyncio.gather(stopper, *tasks, return_exceptions=True)
            await self._shutdown()
            gc.unfreeze()  # a later service in this process freezes its own start
            if install_signals:
                for sig in STOP_SIGNALS:
                    loop.remove_signal_handler(sig)
        return 0

    def _start_vision(self, loop: asyncio.AbstractEventLoop) -> None:
        if self._frame_source is None:
            return
        assert self._matcher is not None
        matcher = self._matcher
        capture = CaptureThread(self._frame_source, self.cfg.camera.fps, self.clock)

        def deliver(fix: VisionFix, prior: NavState) -> None:
            if not loop.is_closed():
                loop.call_soon_threadsafe(self._on_vision, fix, prior)

        self.worker = VisionWorker(capture, matcher, self.history, deliver, self.clock,
                                   self.cfg.vision.max_frame_age_s)
        self.worker.start()

    def alive(self) -> bool:
        """For the systemd watchdog: not wedged, i.e. IMU samples are processed whenever the
        autopilot is connected (an absent autopilot is not a reason to restart)."""
        return not self.link.connected or time.monotonic() - self._last_imu_wall_s < 5.0

    async def _shutdown(self) -> None:
        sdnotify.stopping()
        self._publish_event("stopping")
        if self.worker is not None:
            await asyncio.to_thread(self.worker.stop)
        await self.link.close()
        if self.recorder is not None:
            await asyncio.to_thread(self.recorder.stop)
            await asyncio.sleep(0)  # its "recording_stopped" hand-over runs before telemetry stops
        event(log, "service_stop", **self.summary())
        if self.telemetry is not None:
            await self.telemetry.stop()

    def _publish_event(self, kind: str, message: str = "", severity: str = "info",
                       **detail: Any) -> None:
        """An event only the service sees (the observer hooks carry states, fixes, health)."""
        if self.telemetry is not None:
            self.telemetry.publish_event(kind, message, severity=severity,
                                         t_s=self.clock.now(), **detail)

    def _recording_meta(self) -> dict[str, Any]:
        """What a replay needs to rebuild this pipeline and, from raw bytes, this link."""
        return {**pipeline_meta(self.pipeline), "link": section_values(self.cfg.link)}

    def _recorder_event(self, kind: str, detail: str) -> None:
        """The recorder's writer thread: hand the event over to the loop."""
        if self._loop is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(self._on_recorder_event, kind, detail)

    def _on_recorder_event(self, kind: str, detail: str) -> None:
        stopped = kind == "recording_stopped"
        event(log, kind, logging.WARNING if stopped else logging.INFO, detail=detail)
        if stopped and self.output is not None:
            self.output.statustext(f"companion: recording stopped ({detail.split(':')[0]})",
                                   mavlink.MAV_SEVERITY_WARNING)
        self._publish_event(kind, detail, "warning" if stopped else "info")

    # ----- inputs -------------------------------------------------------------------------
    async def _consume_link(self) -> None:
        async for item in self.link:
            if isinstance(item, ImuSample):
                self._last_imu_wall_s = time.monotonic()
                self.pipeline.imu(item)
                if item.t_s >= self._next_out_s:
                    self._output(item.t_s)
            elif isinstance(item, GnssFix):
                self.gnss_check.add_gnss(item)
                self.pipeline.gnss(item)
            elif isinstance(item, AutopilotAttitude):
                self._autopilot_attitude(item)
            elif isinstance(item, BaroSample):
                self.pipeline.baro(item.t_s, item.alt_m)
            elif isinstance(item, LinkEvent):
                self._on_link_event(item)
            elif isinstance(item, GlobalOrigin):
                event(log, "ekf_origin", lat_deg=item.lat_deg, lon_deg=item.lon_deg,
                      height_m=item.height_m)

    def _autopilot_attitude(self, item: AutopilotAttitude) -> None:
        """To the pipeline, but not while the autopilot's EKF runs on our position and we are
        navigating: its tilt then follows our own position error, and fusing it closes a loop
        that ran companion 250 m away in a 60 s jam on ArduCopter SITL (docs/filter.md, "Why
        this is not circular"). A filter that must start again still gets it."""
        if self.health.autopilot_on_our_position and self.pipeline.filter is not None:
            self.counters["attitude_withheld_autopilot_on_us"] += 1
            return
        self.pipeline.attitude(item.t_s, item.euler_rad)

    def _on_link_event(self, ev: LinkEvent) -> None:
        self.counters[f"link_{ev.kind}"] += 1
        level = logging.WARNING if ev.kind in ("link_lost", "reboot", "stream_refused") \
            else logging.INFO
        event(log, f"link_{ev.kind}", level, detail=ev.detail)
        if ev.kind in ("link_lost", "link_restored"):
            self._publish_event(ev.kind, ev.detail, "warning" if ev.kind == "link_lost" else "info")
        if ev.kind == "reboot":
            self.pipeline.reset("autopilot_reboot")

    def _on_vision(self, fix: VisionFix, prior: NavState) -> None:
        """A matched frame: to the filter, then the service's checks against the prior the
        matcher used."""
        accepted = self.pipeline.vision(fix)
        self.observer.vision(fix, accepted)
        attitude_cov = attitude_cov_ne_m2(fix, prior, prior.height_m - ground_height_m(self.cfg),
                                          self._tilt_floor_rad2)
        checked = with_added_cov_ne(fix, attitude_cov)
        item = fix_offset(checked, prior)
        self._check_gnss_against_vision(fix, attitude_cov)
        alarm = self.crosscheck.add(item) if item is not None else None
        if alarm is None:
            return
        gnss_in_use = self.pipeline.gnss_status in ("good", "degraded")
        event(log, "vision_disagrees", logging.WARNING, t_s=fix.t_s,
              north_m=float(alarm.offset_ne_m[0]), east_m=float(alarm.offset_ne_m[1]),
              d2=alarm.d2, gnss=self.pipeline.gnss_status, block_gnss=gnss_in_use)
        self.pipeline.reposition(alarm.offset_ne_m, alarm.cov_ne_m2, "vision")
        if gnss_in_use:
            self.pipeline.block_gnss("vision_disagrees")
        self._sync_resets()

    def _check_gnss_against_vision(self, fix: VisionFix, attitude_cov_ne_m2: np.ndarray) -> None:
        """GNSS vs vision directly: block GNSS while they disagree, unblock after a consistent
        window. A solution GNSS dragged off the map is moved back by the vision cross-check,
        on five consistent fixes, not here on the latest one: a false match at the moment of
        the verdict moved it 55 m off the truth on ArduCopter SITL, with GNSS then blocked."""
        verdict = self.gnss_check.add_vision(fix, attitude_cov_ne_m2)
        blocked = self.pipeline.gnss_blocked == "gnss_vs_vision"
        if verdict is True:
            if not blocked:
                event(log, "gnss_vision_disagree", logging.WARNING, t_s=fix.t_s,
                      d2=self.gnss_check.last_d2)
            self.pipeline.block_gnss("gnss_vs_vision")
        elif verdict is False and blocked:
            event(log, "gnss_vision_agree", t_s=fix.t_s, d2=self.gnss_check.last_d2)
            self.pipeline.unblock_gnss("gnss_vs_vision")

    # ----- outputs ------------------------------------------------------------------------
    def _output(self, t_s: float) -> None:
        """Send the state now (called on the IMU sample that makes the output due)."""
        self._next_out_s = max(self._next_out_s + self._period_s, t_s - 0.5 * self._period_s)
        state = self.pipeline.state()
        self._sync_resets()
        if state is None:
            self._nav_since_s = math.nan
            return
        if math.isnan(self._nav_since_s):
            self._nav_since_s = t_s
            event(log, "navigating", how=self.pipeline.started_how, t_s=t_s,
                  resets=self.pipeline.reset_counter)
        self.last_state = state
        self.link.set_position_hint(state.lat_deg, state.lon_deg)
        self.history.add(state)
        if self.recorder is not None:
            self.recorder.record_state(state)
        sent = self.output.send(state) if self.output is not None else False
        if self.output is not None and not sent:
            self._maybe_set_origin(state, t_s)
        self.observer.output(state, sent)

    def _sync_resets(self) -> None:
        """Every pipeline reset bumps the output's reset_counter (the EKF resets, not fights)."""
        while self._resets_seen < self.pipeline.reset_counter:
            self._resets_seen += 1
            self.history.clear()
            if self.output is not None:
                self.output.mark_reset()
            self._publish_event("filter_reset", self.pipeline.status, "warning",
                                resets=self._resets_seen)

    def _maybe_set_origin(self, state: NavState, t_s: float) -> None:
        """No EKF origin after ORIGIN_WAIT_S of navigation (no GPS on the autopilot): set it."""
        if self.link.origin is not None or t_s - self._nav_since_s < ORIGIN_WAIT_S:
            return
        if t_s - self._origin_sent_s < ORIGIN_WAIT_S:
            return
        self._origin_sent_s = t_s
        origin = GlobalOrigin(state.lat_deg, state.lon_deg, state.height_m)
        event(log, "set_ekf_origin", logging.WARNING, lat_deg=origin.lat_deg,
              lon_deg=origin.lon_deg, height_m=origin.height_m)
        self.output.set_origin(origin)

    async def _sleep(self, sim_s: float) -> None:
        await asyncio.sleep(sim_s / self.clock.speedup)

    async def _health_loop(self) -> None:
        period_s = 1.0 / self.cfg.health.named_value_rate_hz
        while True:
            self._assess_health()
            if self.output is not None:
                values = self.health.named_values(self.last_state,
                                                  self.pipeline.counters["vision_accepted"])
                for name, value in values.items():
                    self.output.named_value(name, value)
            await self._sleep(period_s)

    def _assess_health(self) -> None:
        t_s = self.pipeline.t_s
        nav = self.last_state if self.pipeline.filter is not None else None
        changed = self.health.assess(t_s, self.pipeline.gnss_status, nav,
                                     self.pipeline.last_vision_ok_t_s,
                                     diverged=self.pipeline.reset_reason == "diverged")
        h = self.health.current
        self.link.set_health(h.mav_state)
        if changed is not None:
            self.observer.health(t_s, changed)
            event(log, "health", logging.WARNING if h.mav_state != 4 else logging.INFO,
                  gnss=h.gnss, vision=h.vision, filter=h.filter, status=self.pipeline.status)
            sdnotify.status(f"{changed.text()} ({self.pipeline.status})")
            if self.cfg.health.statustext and self.output is not None:
                severity = (mavlink.MAV_SEVERITY_INFO if h.mav_state == 4
                            else mavlink.MAV_SEVERITY_WARNING)
                self.output.statustext(changed.text(), severity)
        wanted = self.health.wanted_source_set(t_s)
        if wanted is not None and self.output is not None:
            event(log, "ekf_source_set", logging.WARNING, source_set=wanted, gnss=h.gnss)
            hc = self.cfg.health
            self.output.set_ekf_source_set(
                wanted, 0 if wanted == hc.ekf_source_set_vision else hc.px4_gps_ctrl)
            self.output.statustext(f"companion: EKF source set {wanted}",
                                   mavlink.MAV_SEVERITY_WARNING)
            self._publish_event("source_switched", f"EKF source set {wanted} (gnss {h.gnss})",
                                "warning", source_set=wanted)

    async def _status_loop(self) -> None:
        while True:
            await self._sleep(self.cfg.logging.status_s)
            event(log, "status", **self.summary())

    def summary(self) -> dict[str, Any]:
        """Counters for logs, the sim's report and the benchmark."""
        p = self.pipeline
        out = {
            "status": p.status,
            "gnss": self.health.current.gnss,
            "vision": self.health.current.vision,
            "filter": self.health.current.filter,
            "imu_source": self.link.imu_source or "none",
            "resets": p.reset_counter,
            "vpe_sent": self.output.sent if self.output is not None else 0,
            "vision_accepted": p.counters["vision_accepted"],
            "vision_rejected": sum(v for k, v in p.counters.items()
                                   if k.startswith("vision_rejected")),
            "vision_nofix": sum(v for k, v in p.counters.items()
                                if k.startswith("vision_nofix")),
            "queue_drops": self.link.counters["queue_drops"],
            "vision_repositions": p.counters["reposition_vision"],
            "gnss_blocked": p.counters["gnss_blocked"],
        }
        if self.worker is not None:
            capture = self.worker.capture
            out.update(frames_captured=capture.frames, frames_over_rate=capture.skipped,
                       frames_overwritten=capture.overwritten, camera_ended=capture.ended)
            out.update({f"frames_{k}": v for k, v in self.worker.counters.items()})
        if self.output is not None:
            out.update({f"output_rejected_{k}": v for k, v in self.output.rejected.items()})
        if self.telemetry is not None:
            stats = self.telemetry.stats
            out.update(mqtt_connected=stats.connected, mqtt_published=sum(stats.published.values()),
                       mqtt_dropped=sum(stats.dropped.values()), mqtt_reconnects=stats.reconnects)
        if self.recorder is not None:
            out.update(recorder=self.recorder.status,
                       recorder_dropped=self.recorder.counters["dropped"],
                       recorder_mb=round(self.recorder.counters["bytes"] / 1e6, 1))
        return out


def run_service(service: Service, install_signals: bool = True) -> int:
    """Run a service to completion on a fresh event loop (the CLI's entry)."""
    with contextlib.suppress(KeyboardInterrupt):
        return asyncio.run(service.run(install_signals=install_signals))
    return 130
