"""Map matching off the event loop: a slow match never delays IMU processing.

One worker thread takes the newest captured frame, drops it if it is already older than
``max_frame_age_s`` on the navigation's own time (counted), looks up the navigation state at the
frame's capture time as the prior (waiting for it while navigation lags the camera), runs the
matcher and delivers the VisionFix (stamped with the capture time, so the filter
fuses it at that time) through a thread-safe callback. OpenCV releases the GIL in its heavy calls,
so the loop keeps running while a frame is matched.

Beside the worker, the glue between the service and the matcher: ``StateHistory`` (the priors, by
time), ``build_matcher`` (the matcher ``[vision]``/``[camera]`` describe) and
``attitude_cov_ne_m2`` (the fix's attitude error as the service's consistency checks see it).
"""

from __future__ import annotations

import bisect
import logging
import math
import threading
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from companion.nav.rotations import skew
from companion.service.camera import CaptureThread, Clock
from companion.service.config import ServiceConfig
from companion.service.logsetup import event
from companion.shipped import shipped
from companion.types import Frame, NavState, VisionFix

log = logging.getLogger(__name__)
STOP_CHECK_S = 0.1  # a frame waiting for its prior re-checks the stop and the clock this often (s)

Matcher = Callable[[Frame, NavState], VisionFix]


class VisionWorker:
    """Runs ``matcher`` on frames from ``capture`` and hands each fix, with the prior it was
    matched against, to ``deliver`` (so checks against the prior use that very state)."""

    def __init__(
        self,
        capture: CaptureThread,
        matcher: Matcher,
        history: StateHistory,
        deliver: Callable[[VisionFix, NavState], None],
        clock: Clock,
        max_frame_age_s: float,
    ) -> None:
        self.capture = capture
        self.matcher = matcher
        self.history = history
        self.deliver = deliver
        self.clock = clock
        self.max_frame_age_s = max_frame_age_s
        self.counters: Counter[str] = Counter()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="vision", daemon=True)

    def start(self) -> None:
        self.capture.start()
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self.capture.stop()
        self._thread.join(timeout=5.0)

    def _run(self) -> None:
        while not self._stop.is_set():
            frame = self.capture.take(timeout_s=0.2)
            if frame is None:
                if self.capture.ended:
                    event(log, "camera_ended", logging.WARNING, frames=self.capture.frames)
                    return
                continue
            self.process(frame)

    def process(self, frame: Frame) -> VisionFix | None:
        """Match one frame (also the synchronous entry for tests and replay)."""
        prior = self._prior(frame.t_s)
        if prior is None:
            return None
        try:
            fix = self.matcher(frame, prior)
        except Exception as exc:  # a matcher bug on one frame is a counted no-fix, not a crash
            log.exception("vision matcher failed on the frame captured at t=%.3f", frame.t_s)
            fix = VisionFix(t_s=frame.t_s, ok=False, reason=f"error:{type(exc).__name__}")
        self.counters["matched" if fix.ok else "no_fix"] += 1
        self.deliver(fix, prior)
        return fix

    def _prior(self, t_s: float) -> NavState | None:
        """The state at capture time ``t_s``, or None (counted: stale or no prior).

        Age is judged on the navigation's newest state, not on the clock: the filter fuses a fix
        against its own time, so a navigation loop that lags the camera (a busy CPU) must not
        make every frame look stale. A frame newer than the newest state waits for it, for at
        most the history's horizon on the clock (navigation stopped, not merely late).
        """
        if not math.isfinite(t_s):
            self.counters["dropped_bad_stamp"] += 1
            return None
        waited = False
        while True:
            newest_s = self.history.newest_t_s()
            if newest_s is not None and newest_s - t_s > self.max_frame_age_s:
                self.counters["dropped_stale"] += 1
                return None
            caught_up = newest_s is not None and newest_s >= t_s
            if caught_up or self.clock.now() - t_s > self.history.horizon_s or \
                    self._stop.is_set():
                break
            self.history.wait_for(t_s, STOP_CHECK_S)  # woken by the state it waits for
            waited = True
        prior = self.history.at(t_s)
        if prior is None:
            self.counters["dropped_no_prior"] += 1
        elif waited:
            self.counters["prior_late"] += 1
        return prior


class StateHistory:
    """Recent output states by time, readable from the vision thread."""

    def __init__(self, horizon_s: float) -> None:
        self.horizon_s = horizon_s
        self._t: deque[float] = deque()
        self._states: deque[NavState] = deque()
        self._lock = threading.Lock()
        self._added = threading.Condition(self._lock)

    def add(self, state: NavState) -> None:
        with self._lock:
            self._t.append(state.t_s)
            self._states.append(state)
            while self._t and self._t[0] < state.t_s - self.horizon_s:
                self._t.popleft()
                self._states.popleft()
            self._added.notify_all()

    def wait_for(self, t_s: float, timeout_s: float) -> bool:
        """Block until a state at or after ``t_s`` is held, or ``timeout_s`` (wall) passes."""
        with self._lock:
            return self._added.wait_for(lambda: bool(self._t) and self._t[-1] >= t_s,
                                        timeout_s)

    def clear(self) -> None:
        with self._lock:
            self._t.clear()
            self._states.clear()

    def newest_t_s(self) -> float | None:
        with self._lock:
            return self._t[-1] if self._t else None

    def at(self, t_s: float) -> NavState | None:
        """The state nearest to ``t_s``, or None if none within one output period or so."""
        with self._lock:
            if not self._t:
                return None
            i = bisect.bisect_left(self._t, t_s)
            best = min((j for j in (i - 1, i) if 0 <= j < len(self._t)),
                       key=lambda j: abs(self._t[j] - t_s))
            state = self._states[best]
        return state if abs(state.t_s - t_s) <= 0.5 else None


def build_matcher(cfg: ServiceConfig) -> Matcher:
    """The scene matcher for ``[vision]``/``[camera]``, adapted to (frame, prior state)."""
    from companion.nav.rotations import euler_to_dcm
    from companion.vision.camera import C_BC_DOWN, load_calibration
    from companion.vision.mapstore import MapStore
    from companion.vision.matcher import SceneMatcher

    calibration = cfg.camera.calibration or str(default_calibration())
    mount = None
    if any(cfg.camera.mount_rpy_deg):  # a rotation of the camera in the body frame
        mount = euler_to_dcm(*(math.radians(a) for a in cfg.camera.mount_rpy_deg)) @ C_BC_DOWN
    camera = load_calibration(calibration, mount)
    matcher = SceneMatcher(MapStore.open(cfg.vision.map or shipped("maps", "naip2020")), camera,
                           cfg.vision.matcher)
    ground_m = ground_height_m(cfg)
    min_agl_m = cfg.vision.min_height_agl_m
    floor_m2 = cfg.vision.min_prior_sigma_m**2

    def match(frame: Any, prior: NavState) -> VisionFix:
        agl_m = prior.height_m - ground_m
        if agl_m < min_agl_m:
            return VisionFix(t_s=frame.t_s, ok=False, reason="too_low")
        search_cov = np.array(prior.cov[:2, :2]) + np.eye(2) * floor_m2
        fix = matcher.match(frame, prior.euler_rad, agl_m, prior.lat_deg, prior.lon_deg,
                            search_cov)
        fix.ground_height_m = ground_m  # the flat ground the line of sight ends on
        return fix

    return match


def attitude_cov_ne_m2(fix: VisionFix, prior: NavState, agl_m: float,
                       floor_rad2: float = 0.0) -> np.ndarray:
    """North/east covariance (m^2) the prior's attitude uncertainty gives the camera position.

    The matcher orthorectifies with the INS attitude, so an attitude error phi (C_true = (I +
    [phi x]) C_est) turns the line of sight l (camera to ground, NED m, ``fix.los_ned_m``) into
    l + phi x l and moves the flat-ground intersection by d o = d l_h - l_h d l_d / l_d, i.e.
    J = [I_2, -l_h / l_d] (-[l x]) (the optical sensitivity the filter's H carries,
    ``companion.nav.aiding.optical``). Looking straight down at ``agl_m`` this is agl * (phi_E,
    -phi_N): 13 m per degree at 750 m; in a 35 deg bank the roll term grows by sec^2 = 1.5 and
    the heading error moves the fix by the line of sight's horizontal length (280 m at 400 m),
    terms a nadir model misses. The matcher's own covariance cannot see any of it. The tilt
    variances are floored at ``floor_rad2``. Without a line of sight: straight down."""
    los = np.asarray(fix.los_ned_m, dtype=float)
    if not (np.all(np.isfinite(los)) and los[2] > 0.0):
        los = np.array([0.0, 0.0, agl_m])
    a = np.array([[1.0, 0.0, -los[0] / los[2]], [0.0, 1.0, -los[1] / los[2]]])
    j = a @ -skew(los)
    p_att = np.array(prior.cov[6:9, 6:9], dtype=float)
    for i in (0, 1):
        p_att[i, i] = max(p_att[i, i], floor_rad2)
    return j @ p_att @ j.T


def with_added_cov_ne(fix: VisionFix, cov_ne_m2: np.ndarray) -> VisionFix:
    """A copy of the fix with ``cov_ne_m2`` added to its north/east covariance (the attitude
    term, ``attitude_cov_ne_m2``, for the service's checks that compare the fix with the prior;
    the filter models the attitude through its H instead)."""
    fix = replace(fix)
    if not fix.ok or not np.all(np.isfinite(fix.cov_neh)):
        return fix
    cov = fix.cov_neh.copy()
    cov[:2, :2] += cov_ne_m2
    fix.cov_neh = cov
    return fix


def ground_height_m(cfg: ServiceConfig) -> float:
    """The flat-ground model's height (``vision.ground_height_m``; 0 when not given)."""
    return cfg.vision.ground_height_m if math.isfinite(cfg.vision.ground_height_m) else 0.0


def default_calibration() -> Path:
    """The shipped sim camera calibration (``maps/sim_camera_640x480.yaml``)."""
    return shipped("maps", "sim_camera_640x480.yaml")
