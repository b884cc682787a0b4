"""The link's settings: the ``[link]`` section of the service's file, and the rest set in code.

``LinkOptions`` is a section of the configuration kit: the fields the TOML file holds carry their
documentation and range; the ``internal`` ones (timing and decoding details that the tests, the
tools and the replay of a recording set) are documented the same way but never read from or
printed to the file.
"""

from __future__ import annotations

from dataclasses import dataclass

from companion.config import ConfigError, check_section, option
from companion.mavlink import connection
from companion.mavlink.decode import ImuLimits
from companion.mavlink.origin import MAX_ORIGIN_DISTANCE_M
from companion.mavlink.streams import IMU_CANDIDATES


@dataclass(frozen=True)
class LinkOptions:
    """How ``MavlinkLink`` talks to the autopilot; ``LinkOptions()`` is the default ``[link]``."""

    connect: str = option(
        "udpin:0.0.0.0:14550",
        "MAVLink connection string: udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, "
        "tcpin:HOST:PORT, or a serial device path (baud below)",
    )
    baud: int = option(921600, "serial baud rate (serial devices only)", min=50, max=20_000_000)
    system_id: int = option(0, "vehicle system id; 0 = learn it from the autopilot's HEARTBEAT",
                            min=0, max=255)
    component_id: int = option(197, "our component id (197 = MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY)",
                               min=1, max=255)
    imu_rate_hz: float = option(200.0, "IMU stream rate requested from the autopilot",
                                gt=0, max=1000)
    gnss_rate_hz: float = option(5.0, "GPS_RAW_INT stream rate requested", gt=0, max=50)
    attitude_rate_hz: float = option(10.0, "ATTITUDE stream rate requested (initial attitude)",
                                     gt=0, max=400)
    baro_rate_hz: float = option(5.0, "SCALED_PRESSURE stream rate requested: the barometer, "
                                      "witness of GNSS height (0 = not asked for)", min=0, max=50)
    geoid_undulation_m: float = option(
        0.0, "geoid height N (m): ellipsoidal height = GPS_RAW_INT MSL altitude + N"
    )
    gnss_lag_s: float = option(
        0.0, "receiver latency: a GPS_RAW_INT fix is of this long before its time_usec "
             "(ArduPilot stamps a fix when the receiver delivers it; its own EKF allows for that "
             "with GPS1_DELAY_MS, 0 = the driver's lag); at flying speed an uncorrected lag is an "
             "along-track error and, in turns, a GNSS/INS disagreement (s)", min=0, max=1.0)
    signing_key_file: str = option("", "file with a 32-byte MAVLink 2 signing key (hex or raw); "
                                       "empty = unsigned")
    origin_max_distance_m: float = option(
        MAX_ORIGIN_DISTANCE_M, "an EKF origin (GPS_GLOBAL_ORIGIN) further than this from the "
                               "vehicle (GNSS fix or our solution) is refused as implausible, "
                               "and no position this far from the origin is sent (m)", gt=0)
    timeout_s: float = option(3.0, "no autopilot HEARTBEAT for this long = link lost; a stream "
                                   "connection is then reopened", gt=0)
    reconnect_s: float = option(1.0, "delay between reconnection attempts", gt=0)
    system_time_rate_hz: float = option(1.0, "SYSTEM_TIME stream rate requested (relates the "
                                             "autopilot's UNIX and boot clocks to stamp GNSS "
                                             "fixes)", internal=True)
    autopilot_component: int = option(1, "component id whose HEARTBEATs are the autopilot's "
                                         "(MAV_COMP_ID_AUTOPILOT1); others are ignored",
                                      internal=True)
    imu_candidates: tuple[str, ...] = option(IMU_CANDIDATES, "IMU messages requested in this "
                                                             "order until one is accepted",
                                             internal=True)
    uere_m: float = option(3.0, "range error turning HDOP/VDOP into a sigma when the receiver "
                                "reports no accuracy (m)", internal=True)
    reboot_threshold_s: float = option(1.0, "autopilot boot time going back by more than this = "
                                            "a reboot (streams are requested again)",
                                       internal=True)
    reboot_samples: int = option(5, "consecutive low boot-time stamps that prove a reboot "
                                    "(fewer: rejected, counted)", internal=True, min=1)
    reboot_confirm_s: float = option(0.5, "the low stamps must span this long and include an "
                                          "autopilot HEARTBEAT", internal=True, min=0)
    reboot_holdoff_s: float = option(5.0, "no second reboot within this long of one",
                                     internal=True, min=0)
    origin_confirmations: int = option(3, "reports in a row that a held EKF origin changed "
                                          "before the new one is taken", internal=True, min=1)
    peer_relock_heartbeats: int = option(2, "udpin: autopilot HEARTBEATs in a row from a new "
                                            "address, the locked one silent for timeout_s, "
                                            "before replies go there", internal=True, min=1)
    imu_gap_s: float = option(0.1, "IMU samples further apart than this are counted and "
                                   "reported as a gap", internal=True)
    imu_switch_s: float = option(1.0, "the IMU message in use silent this long: take another",
                                 internal=True)
    stall_s: float = option(2.0, "no IMU for this long while HEARTBEATs arrive: request the "
                                 "streams again", internal=True)
    timesync_period_s: float = option(1.0, "interval of our TIMESYNC requests", internal=True)
    queue_size: int = option(4096, "decoded items waiting for the event loop; beyond it the "
                                   "oldest are dropped and counted", internal=True)
    imu_limits: ImuLimits = option(ImuLimits(), "IMU readings beyond these bounds are rejected",
                                   internal=True)

    def __post_init__(self) -> None:
        check_section("link", self)
        try:
            connection.check_connection_string(self.connect)
        except ValueError as exc:
            raise ConfigError("link.connect", str(exc)) from exc
        if self.signing_key_file:  # read as ``run`` will, so ``config --check`` refuses it too
            try:
                connection.read_signing_key(self.signing_key_file)
            except OSError as exc:
                raise ConfigError("link.signing_key_file",
                                  f"cannot read {self.signing_key_file}: {exc.strerror}") from exc
            except ValueError as exc:
                raise ConfigError("link.signing_key_file", str(exc)) from exc
