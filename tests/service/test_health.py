"""Service health: the heartbeat state each verdict maps to, and the EKF source-set hysteresis."""

from __future__ import annotations

import numpy as np
import pytest

from companion.mavlink._pymavlink import mavlink
from companion.service import health
from companion.service.config import HealthConfig
from companion.service.health import Health, HealthMonitor
from companion.types import NavState

NAV = NavState(0.0, 47.0, 8.0, 500.0, np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3),
               np.zeros(3), np.zeros(3), np.eye(15))  # a filter navigating


def test_mav_state_numbers_are_common_xml() -> None:
    """health keeps its own copies (it does not import the MAVLink I/O); they must be the
    dialect's."""
    for name in ("STANDBY", "ACTIVE", "CRITICAL", "EMERGENCY"):
        assert getattr(health, f"MAV_STATE_{name}") == getattr(mavlink, f"MAV_STATE_{name}")


@pytest.mark.parametrize("gnss, vision, filt, state", [
    ("good", "off", "ok", mavlink.MAV_STATE_ACTIVE),
    ("degraded", "stale", "ok", mavlink.MAV_STATE_ACTIVE),
    ("spoof_suspected", "ok", "ok", mavlink.MAV_STATE_ACTIVE),  # vision carries the output
    ("spoof_suspected", "stale", "ok", mavlink.MAV_STATE_CRITICAL),
    ("lost", "off", "ok", mavlink.MAV_STATE_CRITICAL),
    ("good", "ok", "initialising", mavlink.MAV_STATE_STANDBY),
    ("good", "ok", "diverged", mavlink.MAV_STATE_EMERGENCY),
])
def test_heartbeat_state_of_each_verdict(gnss: str, vision: str, filt: str, state: int) -> None:
    assert Health(gnss, vision, filt).mav_state == state


def test_source_set_switches_at_once_and_back_after_the_hold() -> None:
    cfg = HealthConfig(ekf_source_switch=True, ekf_switch_back_s=5.0)
    monitor = HealthMonitor(cfg, vision_stale_s=2.0, vision_configured=True)
    monitor.assess(0.0, "good", NAV, 0.0)
    assert monitor.wanted_source_set(0.0) is None  # starts on the GNSS set
    monitor.assess(1.0, "spoof_suspected", NAV, 1.0)
    assert monitor.wanted_source_set(1.0) == cfg.ekf_source_set_vision
    assert monitor.wanted_source_set(1.1) is None  # asked once
    monitor.assess(2.0, "good", NAV, 2.0)
    assert monitor.wanted_source_set(2.0) is None
    assert monitor.wanted_source_set(6.9) is None  # good for 4.9 s: not yet
    monitor.assess(6.95, "degraded", NAV, 6.95)  # not good: the hold starts again
    assert monitor.wanted_source_set(6.95) is None
    monitor.assess(7.0, "good", NAV, 7.0)
    assert monitor.wanted_source_set(7.0) is None
    assert monitor.wanted_source_set(11.9) is None
    assert monitor.wanted_source_set(12.0) == cfg.ekf_source_set_gnss


def test_no_switch_to_vision_before_the_filter_navigates() -> None:
    """At start GNSS reads "lost" until the first fix: the autopilot must stay on GNSS (seen
    on ArduPilot SITL: it was switched to ExternalNav before companion sent anything)."""
    monitor = HealthMonitor(HealthConfig(ekf_source_switch=True), 2.0, False)
    monitor.assess(0.0, "lost", None, 0.0)
    assert monitor.current.filter == "initialising"
    assert monitor.wanted_source_set(0.0) is None


def test_switching_off_never_asks() -> None:
    monitor = HealthMonitor(HealthConfig(ekf_source_switch=False), 2.0, True)
    monitor.assess(0.0, "lost", None, 0.0)
    assert monitor.wanted_source_set(0.0) is None


def test_no_switch_to_vision_on_the_start_up_lost_verdict() -> None:
    """Navigating while the GNSS verdict still reads its start-up "lost" (the filter began on
    a fix the integrity monitor has not judged yet) is no GNSS loss: under load this moved
    ArduPilot SITL's EKF3 to ExternalNav at start (tests/sitl source-set test, `companion sim
    --autopilot`). Never judged good, GNSS counts as lost after ``ekf_switch_back_s`` of
    navigation (denied from power-on); once judged good, a loss switches at once."""
    cfg = HealthConfig(ekf_source_switch=True, ekf_switch_back_s=5.0)
    monitor = HealthMonitor(cfg, 2.0, False)
    monitor.assess(0.0, "lost", None, 0.0)
    monitor.assess(1.0, "lost", NAV, 0.0)
    assert monitor.wanted_source_set(1.0) is None
    assert monitor.wanted_source_set(5.9) is None
    assert monitor.wanted_source_set(6.0) == cfg.ekf_source_set_vision
    judged = HealthMonitor(cfg, 2.0, False)
    judged.assess(0.0, "lost", NAV, 0.0)
    judged.assess(0.5, "good", NAV, 0.0)
    assert judged.wanted_source_set(0.5) is None
    judged.assess(0.6, "lost", NAV, 0.0)
    assert judged.wanted_source_set(0.6) == cfg.ekf_source_set_vision


def test_autopilot_on_our_position_follows_the_source_set() -> None:
    """While the autopilot's EKF runs on companion's position its attitude is not independent
    (the service withholds it from the filter: ArduCopter SITL ran 250 m away in a jam)."""
    cfg = HealthConfig(ekf_source_switch=True, ekf_switch_back_s=1.0)
    monitor = HealthMonitor(cfg, vision_stale_s=2.0, vision_configured=True)
    monitor.assess(0.0, "good", NAV, 0.0)
    assert not monitor.autopilot_on_our_position
    monitor.assess(1.0, "lost", NAV, 1.0)
    monitor.wanted_source_set(1.0)
    assert monitor.autopilot_on_our_position
    monitor.assess(2.0, "good", NAV, 2.0)
    monitor.wanted_source_set(2.0)
    monitor.wanted_source_set(3.5)
    assert not monitor.autopilot_on_our_position
    off = HealthMonitor(HealthConfig(ekf_source_switch=False), 2.0, True)
    off.assess(0.0, "lost", NAV, 0.0)
    off.wanted_source_set(0.0)
    assert not off.autopilot_on_our_position
