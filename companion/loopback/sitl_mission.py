"""The jammed-and-spoofed mission a real autopilot SITL flies on companion: what every vehicle
shares (the plan, the GNSS attack, the log, the ticking while it flies).

Takeoff over home to ``agl_m``, a closed circuit of legs, until the GNSS attack is over, a
landing on the planned point; how a vehicle flies that is its own module's
(``companion.loopback.sitl_copter``, ``companion.loopback.sitl_plane``). The attack runs on
the time since the first leg began: GNSS jammed, then spoofed with a slow ramp (stepped once a
second), cleared when the landing begins; how a stack's simulated receiver is jammed and
offset is ``companion.loopback.sitl_stacks``'s.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

from companion.loopback.gcs import Gcs, SitlTimeout, error_m
from companion.mavlink._pymavlink import mavlink
from companion.nav.earth import horizontal_distance_m, offset_geodetic
from companion.service.service import Service

TICK_S = 0.2
MAP_RADIUS_M = 1800.0  # truth this far from home: off the shipped map, the flight is ended
TOUCHDOWN_M = 0.5  # the autopilot's height above home at touchdown
# the centre of the shipped map (maps/naip2020), its ground about 520 m above mean sea level
HOME_LAT_DEG, HOME_LON_DEG, HOME_AMSL_M = 47.0204, -99.1548, 520.0


@dataclass(frozen=True)
class MissionPlan:
    """Where and how the vehicle flies and when GNSS is attacked (seconds after the first leg)."""

    home_lat_deg: float = HOME_LAT_DEG
    home_lon_deg: float = HOME_LON_DEG
    agl_m: float = 300.0
    legs_ne_m: tuple[tuple[float, float], ...] = ((300.0, 0.0), (300.0, 500.0), (0.0, 500.0),
                                                  (0.0, 0.0))
    jam_s: tuple[float, float] = (5.0, 65.0)
    spoof_s: tuple[float, float] = (95.0, 155.0)
    spoof_rate_ne_mps: tuple[float, float] = (0.35, 0.35)  # 0.5 m/s to the north-east

    def point(self, ne_m: tuple[float, float]) -> tuple[float, float]:
        lat, lon, _ = offset_geodetic(math.radians(self.home_lat_deg),
                                      math.radians(self.home_lon_deg), 0.0, (*ne_m, 0.0))
        return math.degrees(lat), math.degrees(lon)

    def path_m(self) -> float:
        corners = [(0.0, 0.0), *self.legs_ne_m]
        return sum(math.dist(a, b) for a, b in itertools.pairwise(corners))


@dataclass
class MissionLog:
    """What happened when (monotonic seconds, the service's clock)."""

    armed_s: float = math.nan
    first_leg_s: float = math.nan
    land_s: float = math.nan
    landed_s: float = math.nan
    jam_s: list[float] = field(default_factory=list)  # on, off
    spoof_s: list[float] = field(default_factory=list)  # first step, cleared
    source_sets: list[tuple[float, int]] = field(default_factory=list)  # the service's commands
    landing_point: tuple[float, float] | None = None  # truth at touchdown
    stop_point: tuple[float, float] | None = None  # truth where it came to rest (a plane rolls on)
    failure: str = ""  # why the mission did not end on the ground, if it did not


class GnssReceiver(Protocol):
    """A stack's simulated receiver as the attacker drives it."""

    def jam(self, on: bool) -> None: ...

    def offset(self, north_m: float, east_m: float) -> None: ...


class GnssAttack:
    """Drives the receiver through the attack at each tick."""

    def __init__(self, receiver: GnssReceiver, plan: MissionPlan, log: MissionLog) -> None:
        self.receiver, self.plan, self.log = receiver, plan, log
        self._jammed = False
        self._step = -1

    def tick(self, t_s: float, now_s: float) -> None:
        """``t_s``: seconds since the first leg; ``now_s``: monotonic time."""
        jam = self.plan.jam_s[0] <= t_s < self.plan.jam_s[1]
        if jam != self._jammed:
            self._jammed = jam
            self.receiver.jam(jam)
            self.log.jam_s.append(now_s)
        start, end = self.plan.spoof_s
        if t_s >= start:
            step = int(min(t_s, end) - start)
            if step != self._step:
                self._step = step
                ramp_s = step + 1.0  # one second's step at once
                self.receiver.offset(*(r * ramp_s for r in self.plan.spoof_rate_ne_mps))
                if not self.log.spoof_s:
                    self.log.spoof_s.append(now_s)

    def done(self, t_s: float) -> bool:
        return t_s >= max(self.plan.jam_s[1], self.plan.spoof_s[1])

    def clear(self, now_s: float) -> None:
        self.receiver.offset(0.0, 0.0)
        self.receiver.jam(False)
        if self.log.spoof_s:
            self.log.spoof_s.append(now_s)


def status_line(gcs: Gcs, service: Service) -> str:
    """One progress line: the vehicle, the autopilot's error, the service's verdicts."""
    h = service.health.current
    est = gcs.track.estimate
    summary = service.summary()
    state = service.last_state
    # the service's newest state may be a little newer than the newest truth (PX4: its IMU is
    # stamped by TIMESYNC, truth by the boot time of the message before it)
    truth = (gcs.track.truth_at(min(state.t_s, gcs.track.truth_t_s[-1] - 1e-6))
             if state is not None and gcs.track.truth_t_s else None)
    ours_m = horizontal_distance_m(*truth, state.lat_deg, state.lon_deg) if truth else math.nan
    return (f"alt={est[2] if est else math.nan:5.0f} m  autopilot err={error_m(gcs):6.1f} m  "
            f"companion err={ours_m:6.1f} m  "
            f"gnss={h.gnss:<15} vision={h.vision:<5} fixes={summary['vision_accepted']} "
            f"(refused {summary['vision_rejected']}, none {summary['vision_nofix']})  "
            f"set={service.health.source_set}")


class Flying:
    """What every vehicle's mission does while it flies: the attack on its schedule from the
    first leg, the service's EKF source set commands logged, progress told, the flight ended
    if the vehicle leaves the map."""

    def __init__(self, gcs: Gcs, service: Service, plan: MissionPlan, log: MissionLog,
                 receiver: GnssReceiver, progress: Callable[[str], None] | None,
                 progress_every_s: float) -> None:
        self.gcs, self.service, self.plan, self.log = gcs, service, plan, log
        self.attack = GnssAttack(receiver, plan, log)
        self.progress, self.progress_every_s = progress, progress_every_s
        self._next_progress_s = -math.inf

    def arm(self) -> None:
        """Arm (the ground station records the error against truth from here to touchdown)."""
        self.gcs.recording = True
        self.gcs.arm()
        self.log.armed_s = time.monotonic()

    def tick(self) -> float:
        """One step of the attack and the log, then a short sleep; seconds since the first leg
        (the attack waits for ``log.first_leg_s``)."""
        now_s = time.monotonic()
        t_s = now_s - self.log.first_leg_s
        if self.progress is not None and now_s >= self._next_progress_s:
            self._next_progress_s = now_s + self.progress_every_s
            when = f"t={t_s:6.1f} s" if math.isfinite(t_s) else "climbing"
            self.progress(f"{when}  {status_line(self.gcs, self.service)}")
        if math.isfinite(t_s):
            self.attack.tick(t_s, now_s)
        source_set = self.service.health.source_set
        if not self.log.source_sets or self.log.source_sets[-1][1] != source_set:
            self.log.source_sets.append((now_s, source_set))
        if horizontal_distance_m(*self.gcs.track.truth, self.plan.home_lat_deg,
                        self.plan.home_lon_deg) > MAP_RADIUS_M:
            raise SitlTimeout(f"the vehicle left the map ({MAP_RADIUS_M:g} m from home)")
        time.sleep(TICK_S)
        return t_s

    def until_touchdown(self, timeout_s: float) -> None:
        """Tick until the autopilot's height above home says it is down (or it disarmed);
        truth there is the landing point."""
        while armed(self.gcs) and self.gcs.track.estimate[2] > TOUCHDOWN_M:
            self.tick()
            if time.monotonic() - self.log.land_s > timeout_s:
                raise SitlTimeout(f"no touchdown: {self.gcs.last_texts(5)}")
        self.log.landed_s = time.monotonic()
        self.log.landing_point = self.log.stop_point = self.gcs.track.truth


def fly_mission(gcs: Gcs, service: Service, plan: MissionPlan, fly: Callable[[Flying], None],
                receiver: GnssReceiver, progress: Callable[[str], None] | None = None,
                progress_every_s: float = 10.0) -> MissionLog:
    """The vehicle's mission ``fly`` (the attack on ``receiver``) and its log; one that could
    not be flown to the end is logged up to there, with ``failure`` saying why."""
    log = MissionLog()
    try:
        fly(Flying(gcs, service, plan, log, receiver, progress, progress_every_s))
    except SitlTimeout as exc:
        log.failure = str(exc)
    now_s = time.monotonic()
    log.landed_s = now_s if math.isnan(log.landed_s) else log.landed_s
    log.first_leg_s = now_s if math.isnan(log.first_leg_s) else log.first_leg_s
    gcs.recording = False
    return log


def armed(gcs: Gcs) -> bool:
    hb = gcs.get("HEARTBEAT")
    return hb is not None and bool(hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)


def from_landing_point_m(plan: MissionPlan, point: tuple[float, float] | None) -> float:
    """A point (truth at touchdown, at rest) from the planned landing point (the last leg's
    end)."""
    if point is None:
        return math.nan
    return horizontal_distance_m(*point, *plan.point(plan.legs_ne_m[-1]))
