"""``companion sim --autopilot``: the spec, its refusals, and the GNSS attack's schedule (the
real-SITL flight itself is too long for CI: docs/sitl.md has the command and its figures)."""

from __future__ import annotations

import json
import math
import socket
import struct

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from companion.cli import main
from companion.loopback.autopilot import free_udp_port
from companion.loopback.gcs import Pose, Track, param_value, truth_pose
from companion.loopback.sitl import SHARED_SITL
from companion.loopback.sitl_flight import (
    ARDUCOPTER,
    ARDUPLANE,
    PX4_QUAD,
    AutopilotSpec,
    SitlPlan,
    service_config,
    vehicle_for,
    write_truth,
)
from companion.loopback.sitl_mission import GnssAttack, MissionLog, MissionPlan
from companion.loopback.sitl_plane import (
    APPROACH_AGL_M,
    APPROACH_NE_M,
    PLANE_MISSION,
    mission_items,
)
from companion.loopback.sitl_score import TrackTruth, window
from companion.loopback.sitl_spoofer import SpoofingRelay
from companion.loopback.sitl_stacks import ArduPilotGnss, Px4Gnss
from companion.mavlink._pymavlink import mavlink
from companion.nav.earth import horizontal_distance_m, offset_ne_m
from companion.nav.rotations import euler_to_dcm, quat_to_dcm
from companion.service.config import ServiceConfig


def test_autopilot_spec_parses_the_three_kinds():
    assert AutopilotSpec.parse("builtin") == AutopilotSpec("builtin")
    assert AutopilotSpec.parse("ardupilot:/opt/arducopter") == AutopilotSpec(
        "ardupilot", "/opt/arducopter")
    assert AutopilotSpec.parse("px4:") == AutopilotSpec("px4", "")
    assert str(AutopilotSpec.parse("ardupilot:/a:b")) == "ardupilot:/a:b"


@pytest.mark.parametrize("spec", ["", "betaflight:/x", "builtin:/x", "ArduPilot"])
def test_autopilot_spec_refuses_the_unknown(spec):
    with pytest.raises(ValueError, match="builtin, ardupilot:PATH or px4:PATH"):
        AutopilotSpec.parse(spec)


@pytest.mark.parametrize(("argv", "says"), [
    (["--autopilot", "inav:/x"], "expected builtin"),
    (["--autopilot", "ardupilot:/nonexistent/arducopter"], "absent or not executable"),
    (["--autopilot", "ardupilot:", "--speedup", "4"], "real time"),
    (["--autopilot", "px4:/nonexistent/px4"], "absent or not executable"),
])
def test_sim_autopilot_refusals_exit_2_with_a_reason(argv, says, capsys):
    assert main(["sim", *argv]) == 2
    assert says in capsys.readouterr().err


def test_record_turns_the_services_recorder_on_for_a_real_stack(tmp_path):
    spec = AutopilotSpec.parse("ardupilot:")
    cfg = service_config(SitlPlan(spec, record_dir=str(tmp_path)), 14551)
    assert cfg.recorder.enabled and cfg.recorder.directory == str(tmp_path)
    assert service_config(SitlPlan(spec), 14551).recorder == ServiceConfig().recorder


class Params:
    """What the attack sets, as the SITL would hold it."""

    def __init__(self) -> None:
        self.values: dict[str, float] = {}
        self.int32: set[str] = set()

    def set_param(self, name: str, value: float, int32: bool = False) -> None:
        self.values[name] = value
        if int32:
            self.int32.add(name)


def test_gnss_attack_jams_then_ramps_the_glitch_at_the_planned_rate():
    plan = MissionPlan(jam_s=(5.0, 65.0), spoof_s=(95.0, 155.0),
                       spoof_rate_ne_mps=(0.3, 0.4))
    sitl, log = Params(), MissionLog()
    attack = GnssAttack(ArduPilotGnss(sitl, plan), plan, log)
    seen = {}
    for k in range(0, 1700):
        t_s = 0.1 * k
        attack.tick(t_s, 1000.0 + t_s)
        seen[round(t_s, 1)] = dict(sitl.values)
    assert seen[4.9].get("SIM_GPS1_ENABLE", 1) == 1
    assert seen[5.0]["SIM_GPS1_ENABLE"] == 0 and seen[64.9]["SIM_GPS1_ENABLE"] == 0
    assert seen[65.0]["SIM_GPS1_ENABLE"] == 1
    assert "SIM_GPS1_GLTCH_X" not in seen[94.9]
    assert log.jam_s == [1005.0, 1065.0] and log.spoof_s == [1095.0]

    def offset_m(t_s: float) -> float:  # the glitch (degrees) as metres on the ground
        v = seen[t_s]
        return horizontal_distance_m(plan.home_lat_deg, plan.home_lon_deg,
                            plan.home_lat_deg + v["SIM_GPS1_GLTCH_X"],
                            plan.home_lon_deg + v["SIM_GPS1_GLTCH_Y"])

    assert offset_m(95.0) == pytest.approx(0.5, rel=0.01)  # one second's step at once
    assert offset_m(124.5) == pytest.approx(0.5 * 30, rel=0.01)  # stepped once a second
    assert offset_m(169.9) == pytest.approx(0.5 * 61, rel=0.01)  # held after the ramp
    assert attack.done(155.0) and not attack.done(154.9)
    attack.clear(1200.0)
    assert sitl.values["SIM_GPS1_GLTCH_X"] == 0 and sitl.values["SIM_GPS1_ENABLE"] == 1


def test_mission_is_at_least_a_kilometre_inside_the_map():
    plan = MissionPlan()
    assert plan.path_m() >= 1000.0 and plan.agl_m >= 100.0
    # the shipped map (maps/naip2020) spans 47.0041-47.0366 N, 99.1856-99.1241 W; the camera's
    # footprint reaches ~175 m to either side at 300 m
    for ne_m in ((0.0, 0.0), *plan.legs_ne_m):
        lat, lon = plan.point(ne_m)
        assert 47.0041 + 0.002 < lat < 47.0366 - 0.002
        assert -99.1856 + 0.003 < lon < -99.1241 - 0.003


def test_the_spec_picks_the_vehicle():
    assert vehicle_for(AutopilotSpec.parse("ardupilot:/build/sitl/bin/arduplane")) is ARDUPLANE
    assert vehicle_for(AutopilotSpec.parse("ardupilot:")) is ARDUCOPTER  # as before
    assert vehicle_for(AutopilotSpec.parse("ardupilot:/opt/arducopter")) is ARDUCOPTER
    assert vehicle_for(AutopilotSpec.parse("px4:")) is PX4_QUAD
    assert vehicle_for(AutopilotSpec.parse("px4:/build/px4_sitl_default/bin/px4")) is PX4_QUAD


def test_each_stack_sets_up_the_service_for_its_link():
    """ArduPilot SITL's receiver lag (SIM_GPS1_LAG_MS 100); PX4's IMU at SIH's integration
    rate, its vision output at 30 Hz."""
    ardupilot = service_config(SitlPlan(AutopilotSpec.parse("ardupilot:")), 14551)
    px4 = service_config(SitlPlan(AutopilotSpec.parse("px4:")), 14551)
    assert ardupilot.link.gnss_lag_s == 0.1 and px4.link.gnss_lag_s == 0.0
    assert px4.link.imu_rate_hz == 250.0 and px4.output.rate_hz == 30.0
    assert px4.link.imu_candidates[0] == "SCALED_IMU"  # not EKF2-corrected, as HIGHRES_IMU is
    assert ardupilot.link.imu_candidates[0] == "RAW_IMU"
    assert ardupilot.link.connect == px4.link.connect == "udpin:127.0.0.1:14551"
    assert ardupilot.health.ekf_source_switch and px4.health.ekf_source_switch


def test_plane_mission_is_a_kilometre_at_400_m_with_its_circles_inside_the_map():
    """Every waypoint and circle of the plane's mission (takeoff, climb, legs, loiter, descent,
    approach, landing), widened by the loiter radius and the camera's level footprint at 400 m
    (60 x 46 deg: 231 x 170 m half-widths), stays inside the shipped map (3.6 x 4.7 km about
    home: 1.81 km to the north and south, 2.33 km to the east and west)."""
    plan = PLANE_MISSION
    assert plan.path_m() >= 1000.0 and plan.agl_m >= 400.0
    margin_m = ARDUPLANE.params["WP_LOITER_RAD"] + math.hypot(231.0, 170.0)
    items = mission_items(plan)
    placed = [i for i in items[1:] if i.command != mavlink.MAV_CMD_DO_LAND_START]
    for item in placed:
        north_m, east_m = offset_ne_m(item.lat_deg, item.lon_deg, plan.home_lat_deg,
                                         plan.home_lon_deg, 0.0)
        assert abs(north_m) + margin_m < 1810.0 and abs(east_m) + margin_m < 2330.0
    assert [i.alt_m for i in items if i.command == mavlink.MAV_CMD_NAV_WAYPOINT][1:5] == [
        400.0] * 4
    land = items[-1]
    assert land.command == mavlink.MAV_CMD_NAV_LAND
    assert (land.lat_deg, land.lon_deg) == plan.point(plan.legs_ne_m[-1])


def test_the_plane_flares_by_time_from_below_the_height_its_glide_slope_aims_at():
    """ArduPlane flares at LAND_FLARE_ALT or LAND_FLARE_SEC x the sink rate above the ground,
    whichever comes first, and aims its glide slope at the second (capped at twice the first):
    with LAND_FLARE_ALT above that aim height the flare starts early and the touchdown moves
    short (plane.parm's LAND_FLARE_ALT 3 m with a 1.5 s flare: 60 m out, 18 m short). The sink
    rate is the final approach's: 40 m over 600 m at ArduPlane's landing airspeed (without
    TECS_LAND_ARSPD, midway between plane.parm's AIRSPEED_CRUISE and AIRSPEED_MIN)."""
    parm = (SHARED_SITL / ARDUPLANE.shared_relpath).parent / ARDUPLANE.parm_name
    if not parm.is_file():
        pytest.skip(f"{parm} absent")
    defaults = dict(line.split()[:2] for line in parm.read_text().splitlines()
                    if line.strip() and not line.startswith("#"))
    params = {**{k: float(v) for k, v in defaults.items()}, **ARDUPLANE.params}
    land_airspeed_mps = 0.5 * (params["AIRSPEED_CRUISE"] + params["AIRSPEED_MIN"])
    assert "TECS_LAND_ARSPD" not in params
    sink_mps = land_airspeed_mps * APPROACH_AGL_M / math.hypot(*APPROACH_NE_M)
    aim_height_m = params["LAND_FLARE_SEC"] * sink_mps
    assert params["LAND_FLARE_ALT"] < aim_height_m < 2.0 * params["LAND_FLARE_ALT"]


def test_track_truth_is_interpolated_in_time_and_none_outside():
    track = Track(truth_t_s=[10.0, 11.0], truth_latlon_deg=[(47.0, -99.0), (47.001, -99.002)])
    lat, lon = track.truth_at(10.25)
    assert lat == pytest.approx(47.00025) and lon == pytest.approx(-99.0005)
    assert track.truth_at(9.9) is None and track.truth_at(11.5) is None
    assert math.isfinite(horizontal_distance_m(47.0, -99.0, lat, lon))


class Relay:
    """What the attack asks of the spoofing relay."""

    def __init__(self) -> None:
        self.offsets: list[tuple[float, float]] = []

    def offset(self, north_m: float, east_m: float) -> None:
        self.offsets.append((north_m, east_m))


def test_px4_attack_jams_with_sim_gps_used_and_spoofs_through_the_relay():
    """PX4 SIH: SIM_GPS_USED 0 (INT32) jams, the relay's offset ramps, both cleared."""
    plan = MissionPlan()
    sitl, relay, log = Params(), Relay(), MissionLog()
    attack = GnssAttack(Px4Gnss(sitl, relay), plan, log)
    jammed = []
    for k in range(0, 1700):
        t_s = 0.1 * k
        attack.tick(t_s, t_s)
        jammed.append(sitl.values.get("SIM_GPS_USED", 10) == 0)
    assert sitl.int32 == {"SIM_GPS_USED"}
    assert jammed.index(True) == 50 and len(jammed) - jammed[::-1].index(True) == 650
    assert len(relay.offsets) == 61  # one step a second, 95-155 s
    rate_mps = math.hypot(*plan.spoof_rate_ne_mps)
    assert math.hypot(*relay.offsets[0]) == pytest.approx(rate_mps)
    assert math.hypot(*relay.offsets[-1]) == pytest.approx(rate_mps * 61)
    attack.clear(200.0)
    assert relay.offsets[-1] == (0.0, 0.0) and sitl.values["SIM_GPS_USED"] == 10


def test_px4_params_keep_gnss_and_vision_both_in_ekf2():
    assert PX4_QUAD.params["EKF2_GPS_CTRL"] == 7 and PX4_QUAD.params["EKF2_EV_CTRL"] & 1
    assert PX4_QUAD.params["COM_RC_IN_MODE"] == 4


def _udp() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(2.0)
    return s


def test_spoofing_relay_shifts_gps_raw_int_and_passes_the_rest_both_ways():
    """Real sockets on 127.0.0.1: PX4's datagram (GPS_RAW_INT + HEARTBEAT in one, as PX4
    batches them) reaches the service with only the fix moved by the offset; the service's
    reply reaches PX4's address."""
    px4, service = _udp(), _udp()
    ap_port = free_udp_port()
    relay = SpoofingRelay(ap_port, service.getsockname()[1])
    mav = mavlink.MAVLink(None, srcSystem=2, srcComponent=1)
    try:
        def datagram() -> bytes:
            gps = mavlink.MAVLink_gps_raw_int_message(0, 3, 470204000, -991548000, 520000,
                                                      70, 110, 0, 0, 10)
            hb = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3)
            return gps.pack(mav) + hb.pack(mav)

        parser = mavlink.MAVLink(None)

        def through() -> list:
            px4.sendto(datagram(), ("127.0.0.1", ap_port))
            data, relay_addr[:] = service.recvfrom(65536)
            return parser.parse_buffer(data)

        relay_addr: list = []
        plain = through()
        assert [m.get_type() for m in plain] == ["GPS_RAW_INT", "HEARTBEAT"]
        assert plain[0].lat == 470204000
        relay.offset(30.0, -40.0)
        moved = through()
        assert [m.get_type() for m in moved] == ["GPS_RAW_INT", "HEARTBEAT"]
        assert moved[0].get_srcSystem() == 2 and moved[0].alt == 520000
        north_m, east_m = ((moved[0].lat - 470204000) * 1e-7 * math.pi / 180 * 6.3675e6,
                           (moved[0].lon + 991548000) * 1e-7 * math.pi / 180 * 6.3675e6
                           * math.cos(math.radians(47.0204)))
        assert (north_m, east_m) == pytest.approx((30.0, -40.0), abs=0.3)
        assert relay.shifter.rewritten == 1
        service.sendto(b"reply", tuple(relay_addr))
        assert px4.recvfrom(100)[0] == b"reply"
    finally:
        relay.close()
        px4.close()
        service.close()


def test_param_value_reads_px4_int32_bytewise_and_floats_as_they_are():
    """PX4 reports EKF2_GPS_CTRL's echo as the int's bytes (how the switch is seen to land)."""
    as_bytes = struct.unpack("<f", struct.pack("<i", 7))[0]  # the bytes, independently
    px4 = mavlink.MAVLink_param_value_message(b"EKF2_GPS_CTRL", as_bytes,
                                              mavlink.MAV_PARAM_TYPE_INT32, 1, 0)
    real = mavlink.MAVLink_param_value_message(b"SIH_KDV", 0.25, mavlink.MAV_PARAM_TYPE_REAL32,
                                               1, 0)
    assert param_value(px4) == 7.0 and param_value(real) == 0.25


def test_an_attack_still_on_when_the_mission_failed_is_scored_to_its_end():
    """A flight that left the map during the spoof: the spoofing window runs to the end, so
    its verdicts count as detections, not false alarms."""
    assert window([100.0, 160.0], 300.0) == (100.0, 160.0)
    assert window([100.0], 300.0) == (100.0, 300.0)
    assert window([], 300.0) is None


def test_attitude_errors_against_the_nearest_true_pose_split_off_the_tilt():
    """A 2 deg roll error is all tilt; a 5 deg yaw error swings the axis, pitched 3 deg, only
    round the vertical (by 2 asin(sin 3 deg sin 2.5 deg) = 0.26 deg); no pose near, NaN."""
    poses = [Pose(t, 47.0, -99.0, 820.0, 0.0, math.radians(3.0), math.radians(40.0))
             for t in (10.0, 10.04, 10.08)]
    truth = TrackTruth(Track(poses=poses))

    def q_nb(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
        x, y, z, w = Rotation.from_euler("xyz", [roll_deg, pitch_deg, yaw_deg],
                                         degrees=True).as_quat()
        return np.array([w, x, y, z])

    whole, tilt = truth.attitude_errors_deg(10.05, q_nb(2.0, 3.0, 40.0))
    assert whole == pytest.approx(2.0, abs=1e-6) and tilt == pytest.approx(2.0, abs=1e-6)
    whole, tilt = truth.attitude_errors_deg(10.0, q_nb(0.0, 3.0, 45.0))
    swing_deg = math.degrees(2.0 * math.asin(math.sin(math.radians(3.0))
                                             * math.sin(math.radians(2.5))))
    assert whole == pytest.approx(5.0, abs=1e-6) and tilt == pytest.approx(swing_deg, abs=1e-6)
    assert all(math.isnan(e) for e in truth.attitude_errors_deg(10.3, q_nb(0.0, 3.0, 40.0)))
    assert all(math.isnan(e) for e in TrackTruth(Track()).attitude_errors_deg(10.0, q_nb(0, 0, 0)))


def test_the_truth_written_beside_a_recording_reads_back(tmp_path):
    track = Track(errors_m=[1.5], times_s=[10.02], truth_t_s=[10.0, 10.04],
                  truth_latlon_deg=[(47.0, -99.0), (47.00001, -99.0)],
                  poses=[Pose(10.0, 47.0, -99.0, 820.0, 0.01, 0.02, 0.3)])
    log = MissionLog(armed_s=5.0, jam_s=[20.0, 80.0], source_sets=[(21.0, 2)])
    write_truth(tmp_path / "t.json", track, [(12.0, "Takeoff detected")], log)
    back = json.loads((tmp_path / "t.json").read_text())
    assert back["truth_latlon_deg"][1] == [47.00001, -99.0]
    assert back["poses"] == [[10.0, 47.0, -99.0, 820.0, 0.01, 0.02, 0.3]]
    assert back["autopilot_err_m"] == [1.5] and back["mission"]["jam_s"] == [20.0, 80.0]
    assert back["autopilot_texts"] == [[12.0, "Takeoff detected"]]


def test_the_truth_quaternion_is_read_as_companions_body_to_ned_attitude():
    """HIL_STATE_QUATERNION (w, x, y, z, body to NED, as PX4's vehicle_attitude_groundtruth):
    the pose's roll, pitch, yaw rebuild companion's own DCM of the quaternion."""

    class Msg:
        def __init__(self, q: list[float]) -> None:
            self.attitude_quaternion, self.lat, self.lon, self.alt = q, 470204000, -991548000, 0

        def get_type(self) -> str:
            return "HIL_STATE_QUATERNION"

    rng = np.random.default_rng(11)
    for q in rng.normal(size=(200, 4)):
        q /= np.linalg.norm(q)
        pose = truth_pose(Msg(list(q)), 0.0)
        np.testing.assert_allclose(euler_to_dcm(pose.roll_rad, pose.pitch_rad, pose.yaw_rad),
                                   quat_to_dcm(q), atol=1e-9)
