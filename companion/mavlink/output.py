"""Messages to the autopilot: the navigation solution in four forms, plus origin, EKF source and
health messages. Encoders are pure (NavState → pymavlink message); ``AutopilotOutput`` sends
them on a link.

Position convention: local NED relative to the autopilot's EKF origin computed with
ArduPilot's spherical formulas (``companion.mavlink.apgeo``), so a fix lands where we mean it.
NavState.cov is the filter's 15×15 error covariance ordered as paper eq. 5: position 0:3
(north, east, down, m), velocity 3:6, attitude 6:9 (rad).
"""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np

from companion.mavlink import apgeo
from companion.mavlink._pymavlink import mavlink
from companion.mavlink.decode import GlobalOrigin, Rejected
from companion.mavlink.origin import MAX_ORIGIN_DISTANCE_M
from companion.nav.rotations import quat_to_dcm
from companion.types import NavState

Encoding = Literal["ardupilot", "variance"]
POS = slice(0, 3)
VEL = slice(3, 6)
ATT = slice(6, 9)
# upper-triangle row-major indices of the diagonal of a 6×6 (x y z roll pitch yaw) covariance
DIAG21 = (0, 6, 11, 15, 18, 20)
GPS_EPOCH_UNIX_S = 315_964_800  # 1980-01-06T00:00:00Z
GPS_LEAP_S = 18  # GPS - UTC since 2017-01-01
EXT_POS_TIME_WRAP_S = 250.0  # MAV_CMD_EXTERNAL_POSITION_ESTIMATE param1 wraps at ≤ 250 s


def ardupilot_variance_for_sigma(sigma: float) -> float:
    """The value each of three variance slots must hold for ArduPilot to read ``sigma``.

    ArduPilot reduces them to ``err = cbrt(c0² + c6² + c11²)`` (GCS_MAVLink
    handle_vision_position_estimate). Three equal slots v give cbrt(3 v²) = s, hence
    v = sqrt(s³/3); the same holds for the attitude slots c15, c18, c20.
    """
    return math.sqrt(sigma**3 / 3.0)


def ardupilot_errors(cov21: Sequence[float]) -> tuple[float, float]:
    """(position error m, angle error rad) as ArduPilot derives them from ``covariance``."""
    pos = np.cbrt(cov21[0] ** 2 + cov21[6] ** 2 + cov21[11] ** 2)
    ang = np.cbrt(cov21[15] ** 2 + cov21[18] ** 2 + cov21[20] ** 2)
    return float(pos), float(ang)


def _upper21(cov6: np.ndarray) -> list[float]:
    return [float(cov6[i, j]) for i in range(6) for j in range(i, 6)]


def horizontal_sigma_m(pos_cov_ned_m2: np.ndarray) -> float:
    """Worst-direction horizontal 1-σ: sqrt of the largest eigenvalue of the N/E block."""
    return math.sqrt(max(float(np.linalg.eigvalsh(pos_cov_ned_m2[:2, :2])[-1]), 0.0))


def encode_covariance(
    pos_cov_m2: np.ndarray, att_cov_rad2: np.ndarray, encoding: Encoding, min_sigma_m: float
) -> list[float]:
    """21-element upper triangle of the (x y z roll pitch yaw) covariance.

    ``variance`` (PX4, EKF2_EV_NOISE_MD=0 reads the slots as variances): the true blocks,
    horizontal variances floored at ``min_sigma_m``². ``ardupilot``: one equal 1-σ per group
    (worst horizontal σ, floored; largest attitude σ) encoded with
    ``ardupilot_variance_for_sigma``, off-diagonals zero (ArduPilot reads only the diagonal).
    """
    if encoding == "ardupilot":
        s_pos = max(horizontal_sigma_m(pos_cov_m2), min_sigma_m)
        s_att = math.sqrt(max(float(np.max(np.diag(att_cov_rad2))), 0.0))
        cov = [0.0] * 21
        for k, idx in enumerate(DIAG21):
            cov[idx] = ardupilot_variance_for_sigma(s_pos if k < 3 else s_att)
        return cov
    cov6 = np.zeros((6, 6))
    cov6[:3, :3] = pos_cov_m2
    cov6[3:, 3:] = att_cov_rad2
    for i in range(2):
        cov6[i, i] = max(cov6[i, i], min_sigma_m**2)
    return _upper21(cov6)


def _require_finite(state: NavState) -> None:
    values = [state.t_s, state.lat_deg, state.lon_deg, state.height_m]
    arrays = [state.vel_ned_mps, state.euler_rad, state.q_nb, state.cov[:9, :9]]
    if not (all(math.isfinite(v) for v in values) and all(np.all(np.isfinite(a)) for a in arrays)):
        raise Rejected("state_not_finite")


class Counter:
    """MAVLink ``reset_counter``: bumped on a filter reset or on a position jump."""

    def __init__(self, jump_m: float) -> None:
        self.value = 0
        self.jump_m = jump_m
        self._last: tuple[float, np.ndarray, np.ndarray] | None = None

    def bump(self) -> None:
        self.value = (self.value + 1) % 256

    def update(self, t_s: float, ned_m: np.ndarray, vel_ned_mps: np.ndarray) -> int:
        """Bump when the position moved more than ``jump_m`` from its dead-reckoned value."""
        if self._last is not None:
            t0, p0, v0 = self._last
            predicted = p0 + v0 * (t_s - t0)
            if float(np.linalg.norm(ned_m - predicted)) > self.jump_m:
                self.bump()
        self._last = (t_s, ned_m.copy(), vel_ned_mps.copy())
        return self.value


@dataclass
class VpeEncoder:
    """NavState → VISION_POSITION_ESTIMATE relative to ``origin``; never NaN, usec increasing."""

    origin: GlobalOrigin
    encoding: Encoding = "ardupilot"
    min_sigma_m: float = 0.2
    jump_m: float = 2.0
    # ODOMETRY frame_id: ArduPilot takes only LOCAL_FRD; PX4 reads LOCAL_NED as north-aligned
    # and LOCAL_FRD as of unknown heading
    odometry_frame: int = mavlink.MAV_FRAME_LOCAL_FRD
    # further from the origin is no position the autopilot can decode sensibly (a wrong origin)
    max_offset_m: float = MAX_ORIGIN_DISTANCE_M

    def __post_init__(self) -> None:
        self.reset_counter = Counter(self.jump_m)
        self._last_usec = -1

    def local_ned_m(self, state: NavState) -> np.ndarray:
        """Position relative to the origin; ``Rejected`` beyond ``max_offset_m``."""
        o = self.origin
        ned_m = apgeo.ned_from_geodetic(
            o.lat_deg, o.lon_deg, o.height_m, state.lat_deg, state.lon_deg, state.height_m
        )
        offset_m = math.hypot(float(ned_m[0]), float(ned_m[1]))
        if offset_m > self.max_offset_m:
            raise Rejected("far_from_origin", f"{offset_m / 1000.0:.1f} km from the EKF origin")
        return ned_m

    def _usec(self, t_s: float) -> int:
        usec = round(t_s * 1e6)
        if usec <= self._last_usec:
            raise Rejected("output_time_not_increasing", f"{usec} <= {self._last_usec}")
        self._last_usec = usec
        return usec

    def encode(self, state: NavState) -> object:
        """Raises ``Rejected`` (state_not_finite, far_from_origin, output_time_not_increasing)
        instead of sending."""
        _require_finite(state)
        ned_m = self.local_ned_m(state)
        usec = self._usec(state.t_s)
        counter = self.reset_counter.update(state.t_s, ned_m, state.vel_ned_mps)
        cov = encode_covariance(
            state.cov[POS, POS], state.cov[ATT, ATT], self.encoding, self.min_sigma_m
        )
        roll, pitch, yaw = (float(a) for a in state.euler_rad)
        return mavlink.MAVLink_vision_position_estimate_message(
            usec, *(float(v) for v in ned_m), roll, pitch, yaw, cov, counter
        )

    def encode_odometry(self, state: NavState) -> object:
        """ODOMETRY, frame ``odometry_frame`` / child MAV_FRAME_BODY_FRD; position
        origin-relative and north-aligned, velocity in the body frame (ArduPilot rotates it
        back with q), angular rates unknown (NaN: NavState carries none)."""
        _require_finite(state)
        ned_m = self.local_ned_m(state)
        usec = self._usec(state.t_s)
        counter = self.reset_counter.update(state.t_s, ned_m, state.vel_ned_mps)
        c_nb = quat_to_dcm(state.q_nb)
        vel_body = c_nb.T @ state.vel_ned_mps
        vel_cov_body = c_nb.T @ state.cov[VEL, VEL] @ c_nb
        pose_cov = encode_covariance(
            state.cov[POS, POS], state.cov[ATT, ATT], self.encoding, self.min_sigma_m
        )
        vel_cov = encode_covariance(vel_cov_body, np.zeros((3, 3)), self.encoding, 0.0)
        return mavlink.MAVLink_odometry_message(
            usec, self.odometry_frame, mavlink.MAV_FRAME_BODY_FRD,
            *(float(v) for v in ned_m), [float(q) for q in state.q_nb],
            *(float(v) for v in vel_body), math.nan, math.nan, math.nan,
            pose_cov, vel_cov, counter, mavlink.MAV_ESTIMATOR_TYPE_VIO, 0,
        )


def external_position_command(
    state: NavState, now_s: float, target: tuple[int, int], min_sigma_m: float = 0.2
) -> object:
    """MAV_CMD_EXTERNAL_POSITION_ESTIMATE (43003) as COMMAND_INT: a global fix with its
    1-σ accuracy and age (processing time = now - state time). Altitude is not used by the
    command and is sent as NaN, as the spec asks."""
    _require_finite(state)
    accuracy_m = max(horizontal_sigma_m(state.cov[POS, POS]), min_sigma_m)
    return mavlink.MAVLink_command_int_message(
        target[0], target[1], mavlink.MAV_FRAME_GLOBAL,
        mavlink.MAV_CMD_EXTERNAL_POSITION_ESTIMATE, 0, 0,
        now_s % EXT_POS_TIME_WRAP_S, max(now_s - state.t_s, 0.0), accuracy_m, math.nan,
        round(state.lat_deg * 1e7), round(state.lon_deg * 1e7), math.nan,
    )


def gps_week_ms(unix_s: float) -> tuple[int, int]:
    """(GPS week, ms of week) of a Unix time (leap seconds fixed at 18, valid since 2017)."""
    gps_s = unix_s - GPS_EPOCH_UNIX_S + GPS_LEAP_S
    week = int(gps_s // 604_800)
    return week, round((gps_s - week * 604_800) * 1000.0)


def gps_input_message(
    state: NavState, unix_s: float, geoid_undulation_m: float, min_sigma_m: float = 0.2,
    satellites: int = 10,
) -> object:
    """GPS_INPUT (mock GPS, ArduPilot GPS1_TYPE=14): alt in m MSL (height - N); DOPs are not
    known and are ignored via ``ignore_flags``; ``satellites`` is nominal (arming checks need
    ≥ 6)."""
    _require_finite(state)
    week, week_ms = gps_week_ms(unix_s)
    sigma_h = max(horizontal_sigma_m(state.cov[POS, POS]), min_sigma_m)
    sigma_v = math.sqrt(max(float(state.cov[2, 2]), 0.0))
    sigma_vel = math.sqrt(max(float(np.max(np.diag(state.cov[VEL, VEL]))), 0.0))
    ignore = mavlink.GPS_INPUT_IGNORE_FLAG_HDOP | mavlink.GPS_INPUT_IGNORE_FLAG_VDOP
    vn, ve, vd = (float(v) for v in state.vel_ned_mps)
    return mavlink.MAVLink_gps_input_message(
        round(state.t_s * 1e6), 0, ignore, week_ms, week, mavlink.GPS_FIX_TYPE_3D_FIX,
        round(state.lat_deg * 1e7), round(state.lon_deg * 1e7),
        state.height_m - geoid_undulation_m, 0.0, 0.0, vn, ve, vd,
        sigma_vel, sigma_h, sigma_v, satellites, 0,
    )


def set_origin_messages(
    origin: GlobalOrigin, geoid_undulation_m: float, target: tuple[int, int]
) -> tuple[object, object]:
    """MAV_CMD_DO_SET_GLOBAL_ORIGIN (611, COMMAND_INT, alt m MSL) and the older
    SET_GPS_GLOBAL_ORIGIN (alt mm MSL); ArduPilot accepts either, once."""
    lat_e7, lon_e7 = round(origin.lat_deg * 1e7), round(origin.lon_deg * 1e7)
    alt_msl_m = origin.height_m - geoid_undulation_m
    cmd = mavlink.MAVLink_command_int_message(
        target[0], target[1], mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_CMD_DO_SET_GLOBAL_ORIGIN,
        0, 0, 0, 0, 0, 0, lat_e7, lon_e7, alt_msl_m,
    )
    msg = mavlink.MAVLink_set_gps_global_origin_message(
        target[0], lat_e7, lon_e7, round(alt_msl_m * 1000.0)
    )
    return cmd, msg


def ekf_source_set_command(source_set: int, target: tuple[int, int]) -> object:
    """MAV_CMD_SET_EKF_SOURCE_SET (42007): switch ArduPilot's EKF3 to source set 1..3."""
    if source_set not in (1, 2, 3):
        raise ValueError(f"EKF source set must be 1, 2 or 3, not {source_set}")
    return mavlink.MAVLink_command_long_message(
        target[0], target[1], mavlink.MAV_CMD_SET_EKF_SOURCE_SET, 0,
        source_set, 0, 0, 0, 0, 0, 0,
    )


def int32_as_param_float(value: int) -> float:
    """An INT32 parameter in PX4's bytewise encoding: the int's four bytes read as the float
    of PARAM_SET / PARAM_VALUE's ``param_value`` (MAVLink parameter protocol)."""
    return struct.unpack("<f", struct.pack("<i", value))[0]


def param_float_as_int32(param_value: float) -> int:
    """The INT32 a bytewise-encoded ``param_value`` carries (inverse of the above)."""
    return struct.unpack("<i", struct.pack("<f", param_value))[0]


def px4_gps_ctrl_message(gps_ctrl: int, target: tuple[int, int]) -> object:
    """PARAM_SET EKF2_GPS_CTRL: PX4 has no EKF source sets (it answers
    MAV_CMD_SET_EKF_SOURCE_SET with UNSUPPORTED); 0 takes GNSS out of EKF2, which then keeps
    to external vision, and the integrator's mask puts it back. An INT32 parameter, sent in
    PX4's bytewise encoding (the int's four bytes in the float field)."""
    if not 0 <= gps_ctrl <= 15:
        raise ValueError(f"EKF2_GPS_CTRL is a 4-bit mask, not {gps_ctrl}")
    return mavlink.MAVLink_param_set_message(target[0], target[1], b"EKF2_GPS_CTRL",
                                             int32_as_param_float(gps_ctrl),
                                             mavlink.MAV_PARAM_TYPE_INT32)


def statustext_messages(text: str, severity: int, text_id: int) -> list[object]:
    """STATUSTEXT, split into 50-byte chunks sharing ``text_id`` (MAVLink 2) when longer."""
    data = text.encode("utf-8", errors="replace")
    if len(data) <= 50:
        return [mavlink.MAVLink_statustext_message(severity, data, 0, 0)]
    chunks = [data[i : i + 50] for i in range(0, len(data), 50)]
    return [mavlink.MAVLink_statustext_message(severity, c, text_id, k)
            for k, c in enumerate(chunks)]


def named_value_float_message(name: str, value: float, time_boot_ms: int) -> object:
    """NAMED_VALUE_FLOAT (name ≤ 10 characters, shown in GCS and logged by ArduPilot)."""
    if len(name) > 10:
        raise ValueError(f"NAMED_VALUE_FLOAT name {name!r} is longer than 10 characters")
    return mavlink.MAVLink_named_value_float_message(
        time_boot_ms & 0xFFFFFFFF, name.encode("ascii"), float(value)
    )


class LinkLike(Protocol):
    """What the output needs from a link (``MavlinkLink`` provides it)."""

    origin: GlobalOrigin | None
    geoid_undulation_m: float

    def clock(self) -> float: ...
    def target(self) -> tuple[int, int]: ...
    def autopilot_kind(self) -> str: ...
    def send(self, msg: object) -> None: ...


class AutopilotOutput:
    """Sends the solution in the selected form and counts what it refused to send."""

    MESSAGES = ("vision_position_estimate", "external_position_estimate", "gps_input", "odometry")

    def __init__(
        self,
        link: LinkLike,
        message: str = "vision_position_estimate",
        min_sigma_m: float = 0.2,
        encoding: Encoding | None = None,
        jump_m: float = 2.0,
        unix_clock: Callable[[], float] = time.time,
        max_offset_m: float = MAX_ORIGIN_DISTANCE_M,
    ) -> None:
        if message not in self.MESSAGES:
            raise ValueError(f"output message {message!r} is not one of {self.MESSAGES}")
        self.link = link
        self.message = message
        self.min_sigma_m = min_sigma_m
        self.encoding = encoding
        self.jump_m = jump_m
        self.unix_clock = unix_clock  # GPS week/ms of GPS_INPUT
        self.max_offset_m = max_offset_m
        self.rejected: dict[str, int] = {}
        self.sent = 0
        self._encoder: VpeEncoder | None = None
        self._text_id = 0

    def _reject(self, reason: str) -> bool:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        return False

    def encoder(self) -> VpeEncoder | None:
        """The local-NED encoder for the current EKF origin (rebuilt if the origin changes)."""
        origin = self.link.origin
        if origin is None:
            return None
        if self._encoder is None or self._encoder.origin != origin:
            old = self._encoder
            px4 = self.link.autopilot_kind() == "px4"
            encoding = self.encoding or ("variance" if px4 else "ardupilot")
            frame = mavlink.MAV_FRAME_LOCAL_NED if px4 else mavlink.MAV_FRAME_LOCAL_FRD
            self._encoder = VpeEncoder(origin, encoding, self.min_sigma_m, self.jump_m, frame,
                                       self.max_offset_m)
            if old is not None:  # a new origin moves every local position: a jump
                self._encoder.reset_counter.value = (old.reset_counter.value + 1) % 256
        return self._encoder

    def mark_reset(self) -> None:
        """Call on every filter reset: the autopilot's EKF then resets instead of fighting."""
        if self._encoder is not None:
            self._encoder.reset_counter.bump()

    def send(self, state: NavState) -> bool:
        """Send ``state`` in the configured form; False (counted by reason) if not sent."""
        try:
            if self.message == "external_position_estimate":
                msg = external_position_command(
                    state, self.link.clock(), self.link.target(), self.min_sigma_m
                )
            elif self.message == "gps_input":
                msg = gps_input_message(
                    state, self.unix_clock(), self.link.geoid_undulation_m, self.min_sigma_m
                )
            else:
                enc = self.encoder()
                if enc is None:
                    return self._reject("no_ekf_origin")
                if self.message == "odometry":
                    msg = enc.encode_odometry(state)
                else:
                    msg = enc.encode(state)
        except Rejected as exc:
            return self._reject(exc.reason)
        self.link.send(msg)
        self.sent += 1
        return True

    def set_origin(self, origin: GlobalOrigin) -> None:
        """Set the EKF origin where the autopilot has none (both message forms)."""
        for msg in set_origin_messages(origin, self.link.geoid_undulation_m, self.link.target()):
            self.link.send(msg)

    def set_ekf_source_set(self, source_set: int, px4_gps_ctrl: int) -> None:
        """ArduPilot: MAV_CMD_SET_EKF_SOURCE_SET ``source_set``; PX4: EKF2_GPS_CTRL
        ``px4_gps_ctrl`` (its way to the same end)."""
        if self.link.autopilot_kind() == "px4":
            self.link.send(px4_gps_ctrl_message(px4_gps_ctrl, self.link.target()))
        else:
            self.link.send(ekf_source_set_command(source_set, self.link.target()))

    def statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        self._text_id = self._text_id % 65535 + 1
        for msg in statustext_messages(text, severity, self._text_id):
            self.link.send(msg)

    def named_value(self, name: str, value: float) -> None:
        self.link.send(named_value_float_message(name, value, round(self.link.clock() * 1e3)))
