"""``companion sim --autopilot``: the spec, its refusals, and the GNSS attack's schedule (the
real-SITL flight itself is too long for CI: docs/sitl.md has the command and its figures)."""

from __future__ import annotations

import math

import pytest

from companion.cli import main
from companion.loopback.gcs import Track
from companion.loopback.sitl import SHARED_SITL
from companion.loopback.sitl_flight import (
    ARDUCOPTER,
    ARDUPLANE,
    AutopilotSpec,
    SitlPlan,
    service_config,
    vehicle_for,
)
from companion.loopback.sitl_mission import GnssAttack, MissionLog, MissionPlan
from companion.loopback.sitl_plane import (
    APPROACH_AGL_M,
    APPROACH_NE_M,
    PLANE_MISSION,
    mission_items,
)
from companion.mavlink._pymavlink import mavlink
from companion.nav.earth import horizontal_distance_m, offset_ne_m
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
    (["--autopilot", "px4:/nonexistent/px4"], "only ardupilot"),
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

    def set_param(self, name: str, value: float) -> None:
        self.values[name] = value


def test_gnss_attack_jams_then_ramps_the_glitch_at_the_planned_rate():
    plan = MissionPlan(jam_s=(5.0, 65.0), spoof_s=(95.0, 155.0),
                       spoof_rate_ne_mps=(0.3, 0.4))
    sitl, log = Params(), MissionLog()
    attack = GnssAttack(sitl, plan, log)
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


def test_the_binary_name_picks_the_vehicle():
    assert vehicle_for("/build/sitl/bin/arduplane") is ARDUPLANE
    assert vehicle_for("") is ARDUCOPTER  # ardupilot: alone, as before
    assert vehicle_for("/opt/arducopter") is ARDUCOPTER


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
