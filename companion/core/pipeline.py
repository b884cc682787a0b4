"""The deterministic core: samples in time order -> filter -> states.

``companion run``, ``companion sim`` and a replay all drive this one class, so a recording of its
inputs (``Pipeline.events``) replays to the same estimates (``replay``). It owns the start
(``Initializer``), holds GNSS fixes until the IMU has reached their time (so a fix is never fused
ahead of the state), re-starts a diverged filter, and counts every reset in ``reset_counter``
(what VISION_POSITION_ESTIMATE carries so the autopilot's EKF resets instead of fighting a jump).
"""

from __future__ import annotations

import logging
import math
from collections import Counter, deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.stats import chi2

from companion.core.initializer import InitConfig, Initializer
from companion.nav import earth
from companion.nav.aiding import optical
from companion.nav.aiding.vehicle import ConstraintScheduler, VehicleDecision
from companion.nav.earth import offset_ne_m
from companion.nav.filter import NavFilter
from companion.nav.imunoise import ImuNoiseMonitor
from companion.nav.kalman import UpdateResult
from companion.nav.params import NavParams
from companion.nav.readmission import Refusal, VisionReadmission
from companion.types import Event, GnssFix, ImuSample, NavState, SpeedSample, VisionFix

GNSS_HOLD_MAX_S = 1.0  # a fix further than this ahead of the IMU is fused at once (clock trouble)
GNSS_UNBLOCK_FIXES = 10  # consecutive fixes consistent with the solution before GNSS is trusted
GNSS_AGREE_D2 = float(chi2.ppf(0.999, 2))
REPOSITION_VEL_VAR_M2PS2 = 1.0  # velocity variance added on a reposition (the INS drifted)
ATTITUDE_REJECTS_TO_INFLATE = 3  # consecutive refusals of the autopilot's attitude: the INS is off

log = logging.getLogger(__name__)


# the methods whose calls are recorded as events (and so may be replayed)
INPUT_KINDS = frozenset({"imu", "gnss", "attitude", "baro", "vision", "speed", "reset",
                         "reposition", "block_gnss", "unblock_gnss"})


@dataclass
class PipelineOptions:
    use_vision: bool = True
    use_gnss: bool = True
    diverged_sigma_m: float = 1000.0
    record: bool = False


@dataclass
class Pipeline:
    """INS/GNSS/vision fusion fed one sample at a time; see the module docstring."""

    params: NavParams
    init_cfg: InitConfig
    options: PipelineOptions = field(default_factory=PipelineOptions)
    filter: NavFilter | None = None
    reset_counter: int = 0
    counters: Counter = field(default_factory=Counter)
    events: list[Event] = field(default_factory=list)
    last_vision_ok_t_s: float = -math.inf

    def __post_init__(self) -> None:
        self.initializer = Initializer(self.init_cfg)
        self._pending_gnss: deque[GnssFix] = deque()
        self._last_imu_t_s = -math.inf
        self._last_fix_t_s = -math.inf
        self._last_attitude_t_s = -math.inf
        self._attitude_rejects = 0
        self._noise = ImuNoiseMonitor(self.params)
        self._vision_refusals = VisionReadmission(self.params)
        self.started_how = ""
        self.reset_reason = ""  # why the filter was dropped, until it starts again
        self.gnss_blocked = ""  # why GNSS is not fused (vision disagreed), empty when trusted
        self._gnss_agree = 0
        p = self.params
        self._constraints = ConstraintScheduler(p) if (p.vehicle_nhc or p.vehicle_zupt
                                                       or p.vehicle_zaru) else None

    @property
    def status(self) -> str:
        return "navigating" if self.filter is not None else self.initializer.status

    @property
    def t_s(self) -> float:
        """Time of the latest IMU sample processed."""
        return self._last_imu_t_s

    def _record(self, kind: str, payload: Any) -> None:
        if self.options.record:
            self.events.append(Event(kind, payload))

    def imu(self, sample: ImuSample) -> bool:
        """Propagate with one IMU sample; False if not navigating yet or the filter rejected it."""
        self._record("imu", sample)
        self._last_imu_t_s = max(self._last_imu_t_s, sample.t_s)
        level = self._noise.push(sample.t_s, tuple(sample.accel_mps2), tuple(sample.gyro_radps))
        if self.filter is None:
            self.initializer.imu(sample)
            return False
        if level is not None:
            if self._rate_problem():
                self.reset("imu_rate_low")
                return False
            self._apply_noise()
        elif self._noise.level.rate_hz == 0.0:  # the first window: what it has measured so far
            self._apply_noise()
        ok = self.filter.predict(sample)
        if not ok:
            self.counters["imu_rejected"] += 1
        while self._pending_gnss and self._pending_gnss[0].t_s <= sample.t_s:
            self._fuse_gnss(self._pending_gnss.popleft())
        if ok and self._constraints is not None:
            self._apply_constraints(sample)
        return ok

    def _apply_constraints(self, sample: ImuSample) -> None:
        """Ground-vehicle constraints (``NavParams.vehicle_*``) at their own rate, from the IMU
        alone, so a replay repeats them; the decision is kept for comparisons (bench_real)."""
        decision = self._constraints.push(sample)
        if decision is None:
            return
        result = self.filter.update_vehicle(decision)
        if result.reason != "vehicle_none":
            self.counters["vehicle_stationary" if decision.stationary else "vehicle_moving"] += 1
            self.on_constraint(decision, result)

    def on_constraint(self, decision: VehicleDecision, result: UpdateResult) -> None:
        """Hook called after each applied constraint epoch (a replay keeps them)."""

    def attitude(self, t_s: float, euler_rad: np.ndarray) -> None:
        """The autopilot's own attitude (roll, pitch, yaw): starts the filter, and once it
        runs is fused as a measurement (``nav.attitude_aiding``) every
        ``nav.attitude_interval_s`` at most; each fusion counted ``attitude_accepted`` or
        ``attitude_rejected_<reason>``."""
        self._record("attitude", (t_s, euler_rad))
        self.initializer.attitude(t_s, euler_rad)
        p = self.params
        if (self.filter is None or p.attitude_aiding == "off"
                or 0.0 <= t_s - self._last_attitude_t_s < p.attitude_interval_s):
            return
        result = self.filter.update_attitude(t_s, euler_rad)
        self._last_attitude_t_s = t_s
        self._attitude_rejects = 0 if result.accepted else self._attitude_rejects + 1
        if result.reason == "attitude_gate" and \
                self._attitude_rejects >= ATTITUDE_REJECTS_TO_INFLATE:
            # the autopilot integrates its full-rate IMU: the decimated INS is the one that is
            # off; its attitude variance grows by the disagreement and the sample is fused
            self.filter.inflate_attitude(float(np.max(np.square(result.innovation))))
            self.counters["attitude_inflated"] += 1
            result = self.filter.update_attitude(t_s, euler_rad)
            self._attitude_rejects = 0 if result.accepted else self._attitude_rejects
        self.counters["attitude_accepted" if result.accepted else
                      f"attitude_rejected_{result.reason}"] += 1
        self.on_attitude(t_s, result)

    def on_attitude(self, t_s: float, result: UpdateResult) -> None:
        """Hook called after each fused (or refused) autopilot attitude (a replay keeps NIS)."""

    def gnss(self, fix: GnssFix) -> None:
        """A GNSS fix: starts the filter, or is fused once the IMU has reached its time."""
        self._record("gnss", fix)
        self._last_fix_t_s = max(self._last_fix_t_s, fix.t_s)
        if not self.options.use_gnss:
            return
        if self.gnss_blocked and (self.gnss_blocked != "vision_disagrees"
                                  or not self._gnss_agrees(fix)):
            self.counters["gnss_blocked"] += 1
            return
        if self.filter is None:
            self._start(fix)
        elif fix.t_s <= self._last_imu_t_s or fix.t_s > self._last_imu_t_s + GNSS_HOLD_MAX_S:
            self._fuse_gnss(fix)
        else:
            self._pending_gnss.append(fix)

    def baro(self, t_s: float, alt_m: float) -> None:
        """A barometric altitude (m, the barometer's own datum): GNSS height's witness, and
        the height while GNSS height cannot be used (``NavFilter.baro``); counted when fused."""
        self._record("baro", (t_s, alt_m))
        if self.filter is None:
            return
        result = self.filter.baro(t_s, alt_m)
        if result is not None:
            self.counters["baro_accepted" if result.accepted else
                          f"baro_rejected_{result.reason}"] += 1

    def vision(self, fix: VisionFix) -> bool:
        """A map-matching fix, fused at its own (late) capture time; True if accepted."""
        self._record("vision", fix)
        if not self.options.use_vision or self.filter is None:
            return False
        if not fix.ok:
            self.counters[f"vision_nofix_{fix.reason or 'unknown'}"] += 1
            return False
        result = self.filter.update_vision(fix)
        if result.reason == "vision_gate":
            result = self._readmit_vision(fix, result)
        key = "vision_accepted" if result.accepted else f"vision_rejected_{result.reason}"
        self.counters[key] += 1
        if result.accepted:
            self.last_vision_ok_t_s = max(self.last_vision_ok_t_s, fix.t_s)
            self._vision_refusals.clear()
        return bool(result.accepted)

    def _readmit_vision(self, fix: VisionFix, refused: UpdateResult) -> UpdateResult:
        """A fix the gate refused: when enough refused fixes agree with one another
        (``companion.nav.readmission``), the INS is the one that is off; its horizontal position
        and velocity variances are opened by what they say and this fix is fused."""
        r_ne_m2 = optical.fix_covariance(fix, self.params, 2)
        verdict = self._vision_refusals.refused(
            Refusal(fix.t_s, np.asarray(refused.innovation[:2], dtype=float), r_ne_m2))
        if verdict is None:
            return refused
        result = self.filter.readmit_vision(fix, verdict.pos_var_m2, verdict.vel_var_m2ps2)
        self.counters["vision_inflated"] += 1
        log.warning("vision re-admitted at t=%.2f: %d of %d refused fixes agree, the INS off by "
                    "%.1f m drifting %.2f m/s (position variance + %.0f m^2); fix %s", fix.t_s,
                    verdict.agreeing, verdict.window, math.sqrt(verdict.pos_var_m2),
                    math.sqrt(verdict.vel_var_m2ps2), verdict.pos_var_m2,
                    "fused" if result.accepted else f"still refused ({result.reason})")
        return result

    def speed(self, sample: SpeedSample) -> bool:
        """A wheel speed (ground vehicles), fused at its own time; True if accepted."""
        self._record("speed", sample)
        if self.filter is None:
            return False
        result = self.filter.update_speed(sample.t_s, sample.speed_mps, sample.sigma_mps)
        self.counters["speed_accepted" if result.accepted else
                      f"speed_rejected_{result.reason}"] += 1
        return bool(result.accepted)

    def block_gnss(self, reason: str) -> None:
        """Stop fusing GNSS (the service's vision checks disagree with it). Blocked for
        ``vision_disagrees`` it comes back by itself after ``GNSS_UNBLOCK_FIXES`` consecutive
        fixes agree with the solution; any other reason waits for ``unblock_gnss``. Blocking
        again for the same reason changes nothing and is not recorded (the service repeats it
        with every disagreeing vision fix)."""
        if self.gnss_blocked == reason:
            return
        self._record("block_gnss", reason)
        if not self.options.use_vision:
            return
        self.counters[f"gnss_block_{reason}"] += 1
        self.gnss_blocked = reason
        self._gnss_agree = 0
        self._pending_gnss.clear()

    def unblock_gnss(self, reason: str) -> None:
        """Trust GNSS again: the service's GNSS-vs-vision check, which compares the two directly
        without the INS, is consistent. The filter's integrity monitor is told as well, so a
        spoofing flag raised before the block ends once GNSS agrees with the INS again."""
        self._record("unblock_gnss", reason)
        if self.gnss_blocked and self.options.use_vision:
            self.gnss_blocked = ""
            self.counters[f"gnss_unblock_{reason}"] += 1
            if self.filter is not None:
                self.filter.confirm_gnss()

    def _gnss_agrees(self, fix: GnssFix) -> bool:
        """While blocked: count fixes within the chi-square bound of the solution."""
        nav = self.filter.state() if self.filter is not None else None
        if nav is None or not (math.isfinite(fix.lat_deg) and math.isfinite(fix.lon_deg)):
            return False
        d = offset_ne_m(fix.lat_deg, fix.lon_deg, nav.lat_deg, nav.lon_deg, nav.height_m)
        var = (fix.sigma_h_m**2 if math.isfinite(fix.sigma_h_m)
               else self.params.gnss_pos_var_ned_m2[0])
        s = nav.cov[:2, :2] + np.eye(2) * var
        self._gnss_agree = self._gnss_agree + 1 if d @ np.linalg.solve(s, d) < GNSS_AGREE_D2 else 0
        if self._gnss_agree < GNSS_UNBLOCK_FIXES:
            return False
        self.counters["gnss_unblocked"] += 1
        self.gnss_blocked = ""
        return True

    def reposition(self, offset_ne_m: np.ndarray, cov_ne_m2: np.ndarray, reason: str) -> None:
        """Move the solution by a horizontal offset measured by the map (the service's vision
        cross-check): the filter restarts there keeping velocity, attitude and biases, with the
        fix's covariance for the position and extra velocity variance; ``reset_counter`` + 1.

        Uses ``NavFilter.initialize(p0=...)`` and the filter's ``ba``/``bg`` attributes (nav has
        no reposition call). The offset was measured at the fix's time and is applied now.
        """
        self._record("reposition", (offset_ne_m, cov_ne_m2, reason))
        if self.filter is None or not self.options.use_vision:
            return
        f = self.filter
        nav = f.state()
        new_lat, new_lon, _ = earth.offset_geodetic(
            math.radians(nav.lat_deg), math.radians(nav.lon_deg), nav.height_m,
            [float(offset_ne_m[0]), float(offset_ne_m[1]), 0.0])
        p0 = np.array(nav.cov, dtype=float)
        p0[:2, :] = 0.0
        p0[:, :2] = 0.0
        p0[:2, :2] = cov_ne_m2
        p0[3:6, 3:6] += np.eye(3) * REPOSITION_VEL_VAR_M2PS2
        ba, bg = f.ba, f.bg
        f.initialize(f.t, new_lat, new_lon, nav.height_m, nav.vel_ned_mps, nav.q_nb, p0=p0)
        f.ba, f.bg = ba, bg
        self._pending_gnss.clear()
        self._vision_refusals.clear()
        self.reset_counter += 1
        self.counters[f"reposition_{reason}"] += 1

    def reset(self, reason: str) -> None:
        """Drop the filter (autopilot reboot, divergence): it re-starts from the next good fix."""
        self._record("reset", reason)
        if self.filter is not None:
            self.reset_counter += 1
        self.counters[f"reset_{reason}"] += 1
        self.filter = None
        self.reset_reason = reason
        self._pending_gnss.clear()
        self._vision_refusals.clear()
        self.gnss_blocked = ""
        self.initializer = Initializer(self.init_cfg)
        self.initializer.status = f"waiting for GNSS (reset: {reason})"

    def apply(self, ev: Event) -> None:
        """Hand one recorded input to the method that recorded it: each input is recorded
        under its method's name with its arguments as payload (a tuple when there are several),
        so a new kind replays without a change here."""
        if ev.kind not in INPUT_KINDS:
            raise ValueError(f"pipeline event {ev.kind!r}: Pipeline has no such input")
        method = getattr(self, ev.kind)
        if isinstance(ev.payload, tuple):
            method(*ev.payload)
        else:
            method(ev.payload)

    def state(self) -> NavState | None:
        """The current estimate, or None while not navigating; a diverged filter is re-started."""
        if self.filter is None:
            return None
        nav = self.filter.state()
        cov = nav.cov
        sigma_h = math.sqrt(max(cov[0, 0], 0.0) + max(cov[1, 1], 0.0))
        finite = (np.isfinite(cov).all() and math.isfinite(nav.lat_deg)
                  and math.isfinite(nav.lon_deg) and math.isfinite(nav.height_m))
        diverged = nav.health.get("filter") == "diverged"
        if diverged or not finite or sigma_h > self.options.diverged_sigma_m:
            self.reset("diverged")
            return None
        return nav

    def _rate_problem(self) -> str:
        """Why the IMU is too slow to integrate (``nav.strapdown_min_rate_hz``), or empty."""
        rate, floor = self._noise.rate_hz, self.params.strapdown_min_rate_hz
        if 0.0 < rate < floor:
            return (f"IMU at {rate:.1f} Hz is below nav.strapdown_min_rate_hz = {floor:g} Hz: "
                    "strapdown not attempted")
        return ""

    def _apply_noise(self) -> None:
        """The IMU noise measured from the data, into the filter (``nav.imu_noise_from_data``)."""
        if self.params.imu_noise_from_data:
            level = self._noise.current()
            self.filter.set_imu_noise(level.accel_psd, level.gyro_psd)

    def _start(self, fix: GnssFix) -> None:
        problem = self._rate_problem()
        if problem:
            self.initializer.status = f"waiting: {problem}"
            return
        nav = NavFilter(self.params)
        how = self.initializer.try_start(nav, fix)
        if how is None:
            return
        if self.params.imu_noise_from_data and not self._noise.measured:
            self.initializer.status = "waiting: measuring the IMU noise"
            return
        self.filter = nav
        self._apply_noise()
        self.started_how = how
        self.reset_reason = ""
        if self._constraints is not None:
            self._constraints.reset()  # no window across the time without a filter
        self.counters[f"start_{how}"] += 1

    def _fuse_gnss(self, fix: GnssFix) -> None:
        assert self.filter is not None
        integrity = self.filter.integrity
        flags, followed, back = integrity.flags, integrity.inconsistencies, integrity.readmissions
        result = self.filter.update_gnss(fix)
        self.counters["gnss_accepted" if result.accepted else f"gnss_rejected_{result.reason}"] += 1
        if result.accepted:  # the INS no longer coasts: refused fixes are the service's question
            self._vision_refusals.clear()
        # kept here as well: a reset drops the filter and its own counts
        if integrity.flags > flags:
            self.counters["gnss_spoof_suspected"] += 1
        if integrity.inconsistencies > followed:
            self.counters["gnss_followed_inconsistent"] += 1
        if integrity.readmissions > back:
            self.counters["gnss_readmitted"] += 1
        if self.filter.gnss_deweighted:
            self.counters["gnss_baro_deweighted"] += 1
        self.on_gnss(fix, result)

    def on_gnss(self, fix: GnssFix, result: UpdateResult) -> None:
        """Hook called after each GNSS update (a replay report keeps the innovations)."""

    @property
    def gnss_status(self) -> str:
        """GNSS verdict: the filter's integrity monitor (good/degraded/lost/spoof_suspected),
        or spoof_suspected while fixes arrive that the vision cross-check blocked."""
        if self.filter is None:
            return "lost"
        if self.gnss_blocked and self._last_imu_t_s - self._last_fix_t_s < 2.0:
            return "spoof_suspected"
        return str(self.filter.integrity.status)


def replay(
    events: Iterable[Event], pipeline: Pipeline, every_s: float = 0.0
) -> Iterator[NavState]:
    """Feed recorded events through ``pipeline``; yield its state at most every ``every_s``."""
    next_t_s = -math.inf
    for ev in events:
        if ev.kind == "imu":
            pipeline.imu(ev.payload)
            if pipeline.filter is not None and ev.payload.t_s >= next_t_s:
                nav = pipeline.state()
                if nav is not None:
                    next_t_s = ev.payload.t_s + every_s
                    yield nav
        else:
            pipeline.apply(ev)
