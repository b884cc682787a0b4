"""Which streams to ask the autopilot for, one MAV_CMD_SET_MESSAGE_INTERVAL at a time.

COMMAND_ACK names only the command, not the message id, so requests are serialised: the next
one goes out after the previous is acknowledged or timed out. A refused IMU message (PX4 answers
FAILED for RAW_IMU) moves on to the next candidate. Pure state: the link sends what ``due``
returns and feeds acknowledgements back.

ArduPilot answers DENIED for a message it cannot send that fast ("Requested rate ... too fast.
Increase SCHED_LOOP_RATE": ArduPlane's default 50 Hz loop sends an IMU message below 50 Hz
only), so a denied IMU stream is asked again at half the rate, down to ``imu_min_rate_hz``,
before the next candidate.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from companion.mavlink._pymavlink import mavlink
from companion.mavlink.decode import IMU_MESSAGES

IMU_CANDIDATES = IMU_MESSAGES  # in order of preference
MSG_IDS = {
    "RAW_IMU": mavlink.MAVLINK_MSG_ID_RAW_IMU,
    "HIGHRES_IMU": mavlink.MAVLINK_MSG_ID_HIGHRES_IMU,
    "SCALED_IMU": mavlink.MAVLINK_MSG_ID_SCALED_IMU,
    "GPS_RAW_INT": mavlink.MAVLINK_MSG_ID_GPS_RAW_INT,
    "ATTITUDE": mavlink.MAVLINK_MSG_ID_ATTITUDE,
    "SYSTEM_TIME": mavlink.MAVLINK_MSG_ID_SYSTEM_TIME,
    "SCALED_PRESSURE": mavlink.MAVLINK_MSG_ID_SCALED_PRESSURE,
}


@dataclass(slots=True)
class StreamStatus:
    name: str
    rate_hz: float
    state: str = "pending"  # pending | accepted | refused | no_ack
    attempts: int = 0


@dataclass
class StreamPlan:
    """Desired streams; ``imu_candidates`` are tried in order until one is accepted."""

    imu_rate_hz: float = 200.0
    gnss_rate_hz: float = 5.0
    attitude_rate_hz: float = 10.0
    system_time_rate_hz: float = 1.0
    imu_candidates: tuple[str, ...] = IMU_CANDIDATES
    baro_rate_hz: float = 0.0  # 0: not asked for
    imu_min_rate_hz: float = 20.0  # the strapdown's floor (NavParams.strapdown_min_rate_hz)
    ack_timeout_s: float = 1.0
    max_attempts: int = 3
    status: dict[str, StreamStatus] = field(default_factory=dict)
    imu_index: int = 0
    _inflight: tuple[str, float] | None = None

    def __post_init__(self) -> None:
        unknown = set(self.imu_candidates) - set(IMU_CANDIDATES)
        if unknown or not self.imu_candidates:
            raise ValueError(f"imu_candidates must be drawn from {IMU_CANDIDATES}")
        self.restart()

    @property
    def imu_requested(self) -> str | None:
        """The IMU message currently asked for, or None once every candidate was refused."""
        if self.imu_index < len(self.imu_candidates):
            return self.imu_candidates[self.imu_index]
        return None

    @property
    def idle(self) -> bool:
        """Nothing in flight and nothing pending: every request was answered or given up."""
        return self._inflight is None and all(s.state != "pending" for s in self.status.values())

    def restart(self) -> None:
        """Ask for everything again (autopilot reboot, link restored)."""
        self.imu_index = 0
        self._inflight = None
        self.status = {}
        wanted = [
            (self.imu_candidates[0], self.imu_rate_hz),
            ("GPS_RAW_INT", self.gnss_rate_hz),
            ("ATTITUDE", self.attitude_rate_hz),
            ("SYSTEM_TIME", self.system_time_rate_hz),
        ]
        if self.baro_rate_hz > 0.0:
            wanted.append(("SCALED_PRESSURE", self.baro_rate_hz))
        for name, rate_hz in wanted:
            self.status[name] = StreamStatus(name, rate_hz)

    def due(self, now_s: float) -> tuple[int, int] | None:
        """(message id, interval µs) to send now, or None (waiting for an ack / all done)."""
        if self._inflight is not None:
            name, sent_s = self._inflight
            if now_s - sent_s < self.ack_timeout_s:
                return None
            st = self.status[name]
            if st.attempts >= self.max_attempts:
                st.state = "no_ack"
            self._inflight = None
        for st in self.status.values():
            if st.state == "pending":
                st.attempts += 1
                self._inflight = (st.name, now_s)
                return MSG_IDS[st.name], round(1e6 / st.rate_hz)
        return None

    def on_ack(self, result: int) -> str | None:
        """Feed a COMMAND_ACK for SET_MESSAGE_INTERVAL; returns the name of a refused stream."""
        if self._inflight is None:
            return None
        name, _ = self._inflight
        self._inflight = None
        st = self.status[name]
        if result in (mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_IN_PROGRESS):
            st.state = "accepted"
            return None
        if result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED and st.attempts < self.max_attempts:
            return None  # stays pending, asked again
        if (name == self.imu_requested and result == mavlink.MAV_RESULT_DENIED
                and st.rate_hz / 2.0 >= self.imu_min_rate_hz):
            self.status[name] = StreamStatus(name, st.rate_hz / 2.0)  # asked again, slower
            return name
        st.state = "refused"
        if name == self.imu_requested:
            self.imu_index += 1
            nxt = self.imu_requested
            if nxt is not None:
                self.status[nxt] = StreamStatus(nxt, self.imu_rate_hz)
        return name
