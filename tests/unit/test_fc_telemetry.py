"""Pure telemetry -> OwnState conversion and forward prediction."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from agent.fc import profiles as pf  # noqa: E402
from agent.fc.telemetry import (  # noqa: E402
    MAV_SYS_STATUS_PREARM_CHECK,
    OwnState,
    ReadinessGate,
    TelemetryTracker,
    estimator_good,
    predict,
    prearm_healthy,
)
from agent.geo import GeoPoint, geodetic_to_ned, ned_to_geodetic  # noqa: E402

ORIGIN = GeoPoint(47.397742, 8.545594, 488.0)
MAV = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)


def gpi(point: GeoPoint, rel_alt_m: float, vel=(0.0, 0.0, 0.0), hdg_cdeg: int = 65535):
    return MAV.global_position_int_encode(
        0, round(point.lat_deg * 1e7), round(point.lon_deg * 1e7), round(point.alt_m * 1000),
        round(rel_alt_m * 1000), round(vel[0] * 100), round(vel[1] * 100), round(vel[2] * 100), hdg_cdeg,
    )


def home(point: GeoPoint):
    return MAV.home_position_encode(round(point.lat_deg * 1e7), round(point.lon_deg * 1e7),
                                    round(point.alt_m * 1000), 0, 0, 0, [1, 0, 0, 0], 0, 0, 0)


def test_position_in_the_configured_shared_frame_not_the_local_one() -> None:
    t = TelemetryTracker(origin=ORIGIN, profile=pf.PX4)
    true_ned = np.array([12.0, -7.0, -10.0])
    p = ned_to_geodetic(ORIGIN, true_ned)
    # A home 30 m east of the origin: must not shift the shared frame when an origin is configured.
    t.update(home(ned_to_geodetic(ORIGIN, (0.0, 30.0, 0.0))), 1.0)
    # LOCAL_POSITION_NED in the vehicle's own frame is ignored for position.
    t.update(MAV.local_position_ned_encode(0, 99.0, 99.0, 99.0, 1.5, -0.5, 0.25), 1.99)
    t.update(gpi(p, 10.0, vel=(1.0, 0.0, 0.0)), 2.0)
    s = t.state()
    assert s is not None and s.stamp_s == 2.0
    assert np.allclose(s.pos_ned_m, true_ned, atol=0.02)  # 1e-7 deg ~ 1 cm quantisation
    assert np.allclose(s.vel_ned_m_s, [1.5, -0.5, 0.25])  # the fresher float velocity wins
    assert s.relative_alt_m == pytest.approx(10.0)
    assert not s.pos_ned_m.flags.writeable


def test_home_is_the_origin_when_none_is_configured_and_does_not_jump() -> None:
    t = TelemetryTracker(origin=None)
    t.update(gpi(ORIGIN, 0.0), 1.0)
    assert t.state() is None  # no frame yet
    h = ned_to_geodetic(ORIGIN, (5.0, 5.0, 0.0))
    t.update(home(h), 1.1)
    t.update(gpi(ORIGIN, 0.0), 1.2)
    assert np.allclose(t.state().pos_ned_m, geodetic_to_ned(h, ORIGIN), atol=0.02)
    t.update(home(ORIGIN), 1.3)  # a new home later
    t.update(gpi(ORIGIN, 0.0), 1.4)
    assert np.allclose(t.state().pos_ned_m, [-5.0, -5.0, 0.0], atol=0.02)
    assert t.latest_home == GeoPoint(round(ORIGIN.lat_deg * 1e7) * 1e-7, round(ORIGIN.lon_deg * 1e7) * 1e-7, 488.0)


def test_old_local_velocity_is_not_used_and_gpi_velocity_is_cm_s() -> None:
    t = TelemetryTracker(origin=ORIGIN)
    t.update(MAV.local_position_ned_encode(0, 0, 0, 0, 9.0, 9.0, 9.0), 1.0)
    t.update(gpi(ORIGIN, 0.0, vel=(0.5, -0.25, 0.1)), 2.0)
    assert np.allclose(t.state().vel_ned_m_s, [0.5, -0.25, 0.1])


def test_heartbeat_mode_arming_landed_battery_and_yaw() -> None:
    t = TelemetryTracker(origin=ORIGIN, profile=pf.ARDUPILOT)
    t.update(MAV.heartbeat_encode(2, 3, pf.ARDUPILOT.base_mode("GUIDED", True), 4, 4), 1.0)
    t.update(MAV.extended_sys_state_encode(0, mavlink.MAV_LANDED_STATE_IN_AIR), 1.0)
    t.update(MAV.sys_status_encode(0, 0, 0, 0, 0, 0, 77, 0, 0, 0, 0, 0, 0), 1.0)
    t.update(MAV.attitude_encode(0, 0.0, 0.0, -1.2, 0, 0, 0), 1.0)
    t.update(gpi(ORIGIN, 0.05, hdg_cdeg=9000), 1.0)
    s = t.state()
    assert s.armed and s.mode == "GUIDED" and s.in_air and not s.landed
    assert s.battery_remaining == 77
    assert s.yaw_rad == pytest.approx(-1.2)
    t.update(MAV.extended_sys_state_encode(0, mavlink.MAV_LANDED_STATE_ON_GROUND), 2.0)
    assert t.state().landed and not t.state().in_air


def test_landed_fallback_without_extended_sys_state_and_heading_yaw() -> None:
    t = TelemetryTracker(origin=ORIGIN)
    t.update(gpi(ORIGIN, 0.1, hdg_cdeg=27000), 1.0)
    s = t.state()
    assert s.landed and not s.in_air
    assert s.yaw_rad == pytest.approx(-math.pi / 2)
    t.update(gpi(ORIGIN, 3.0), 1.1)
    assert t.state().in_air


def test_readiness_items() -> None:
    t = TelemetryTracker(origin=ORIGIN)
    r = t.readiness(0.0)
    assert not r.ready and set(r.missing()) == {"position estimate", "3D GPS fix", "home position", "pre-arm checks"}
    t.update(gpi(ORIGIN, 0.0), 1.0)
    t.update(home(ORIGIN), 1.0)
    t.update(MAV.gps_raw_int_encode(0, 2, 0, 0, 0, 0, 0, 0, 0, 5), 1.0)
    bits = MAV_SYS_STATUS_PREARM_CHECK | 1
    t.update(MAV.sys_status_encode(bits, bits, 1, 0, 0, 0, 50, 0, 0, 0, 0, 0, 0), 1.0)
    assert t.readiness(1.5).missing() == ["3D GPS fix", "pre-arm checks"]
    t.update(MAV.gps_raw_int_encode(0, 3, 0, 0, 0, 0, 0, 0, 0, 9), 1.6)
    t.update(MAV.sys_status_encode(bits, bits, bits, 0, 0, 0, 50, 0, 0, 0, 0, 0, 0), 1.6)
    assert t.readiness(1.7).ready
    assert not t.readiness(3.0).position  # the position estimate went stale


def test_ardupilot_readiness_needs_the_ekf_using_gps() -> None:
    t = TelemetryTracker(origin=ORIGIN, profile=pf.ARDUPILOT)
    assert "EKF using GPS" in t.readiness(0.0).missing()
    t.update(MAV.ekf_status_report_encode(0xA7, 0, 0, 0, 0, 0), 1.0)  # seen on ArduCopter until ~41 s
    assert not t.readiness(1.0).estimator
    t.update(MAV.ekf_status_report_encode(0x33F, 0, 0, 0, 0, 0), 2.0)  # after "EKF3 IMU0 is using GPS"
    assert t.readiness(2.0).estimator
    assert TelemetryTracker(origin=ORIGIN, profile=pf.PX4).readiness(0.0).estimator  # PX4: SYS_STATUS covers it
    assert not estimator_good(0x33F | 1024)  # uninitialised
    assert not estimator_good(0x33F & ~16)  # no absolute horizontal position


def test_uptime_from_the_autopilots_boot_clock() -> None:
    t = TelemetryTracker(origin=ORIGIN)
    assert t.uptime_s(5.0) is None
    msg = MAV.global_position_int_encode(12_500, int(ORIGIN.lat_deg * 1e7), int(ORIGIN.lon_deg * 1e7),
                                         int(ORIGIN.alt_m * 1000), 0, 0, 0, 0, 65535)
    t.update(msg, 100.0)
    assert t.uptime_s(101.0) == pytest.approx(13.5)


def test_readiness_gate_needs_an_unbroken_hold() -> None:
    g = ReadinessGate(2.0)
    assert not g.update(0.0, True)
    assert not g.update(1.9, True)
    assert not g.update(2.0, False)  # a flap restarts the hold
    assert g.flaps == 1
    assert not g.update(2.5, True) and not g.update(4.4, True)
    assert g.update(4.5, True) and g.held_s(5.0) == pytest.approx(2.5)
    assert ReadinessGate(0.0).update(0.0, True)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.floats(0.0, 1.0), st.booleans()), min_size=1, max_size=60))
def test_readiness_gate_is_true_only_after_hold_s_of_good_samples(samples) -> None:
    g = ReadinessGate(1.0)
    t = 0.0
    good_since = None
    for dt, ok in samples:
        t += dt
        good_since = (good_since if good_since is not None else t) if ok else None
        assert g.update(t, ok) == (good_since is not None and t - good_since >= 1.0)


def test_prearm_without_the_prearm_bit_uses_sensor_health() -> None:
    assert prearm_healthy(present=0b111, enabled=0b011, health=0b011)
    assert not prearm_healthy(present=0b111, enabled=0b011, health=0b001)
    assert not prearm_healthy(MAV_SYS_STATUS_PREARM_CHECK, MAV_SYS_STATUS_PREARM_CHECK, 0)


def _state(stamp_s: float, pos, vel) -> OwnState:
    return OwnState(stamp_s, np.array(pos, float), np.array(vel, float), 0.0, True, "OFFBOARD", False, True,
                    -float(pos[2]), 90, 3)


def test_prediction_is_constant_velocity_and_not_held() -> None:
    s = _state(10.0, [1.0, 2.0, -5.0], [2.0, -1.0, -0.5])
    p = predict(s, 10.1, max_horizon_s=0.5)
    assert np.allclose(p.pos_ned_m, [1.2, 1.9, -5.05])
    assert p.relative_alt_m == pytest.approx(5.05)
    assert p.stamp_s == 10.1 and p.horizon_s == pytest.approx(0.1)
    assert predict(s, 9.0, 0.5) is s  # never predicts backwards


finite = st.floats(-50, 50, allow_nan=False)


@settings(deadline=None)  # wall-time deadlines flake on the shared, loaded machine
@given(st.tuples(finite, finite, finite), st.tuples(finite, finite, finite), st.floats(0, 100), st.floats(0.01, 2))
def test_prediction_is_bounded_by_the_horizon(pos, vel, age_s, horizon_s) -> None:
    s = _state(0.0, pos, vel)
    p = predict(s, age_s, horizon_s)
    step = np.linalg.norm(p.pos_ned_m - s.pos_ned_m)
    assert step <= np.linalg.norm(vel) * min(age_s, horizon_s) + 1e-9
    assert p.horizon_s == pytest.approx(age_s)
    assert np.array_equal(p.vel_ned_m_s, s.vel_ned_m_s)


def test_own_state_is_built_once_per_position_sample() -> None:
    """Messages that change nothing the OwnState carries do not rebuild it; a newer float
    velocity or yaw is taken with the next position sample; a new arming state at once."""
    t = TelemetryTracker(origin=ORIGIN, profile=pf.PX4)
    hb = MAV.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 0)
    t.update(hb, 0.5)
    t.update(gpi(ORIGIN, 10.0, vel=(1.0, 0.0, 0.0)), 1.0)
    first = t.state()
    assert first is not None and first.vel_ned_m_s[0] == pytest.approx(1.0)
    t.update(MAV.local_position_ned_encode(0, 0.0, 0.0, 0.0, 2.0, 0.0, 0.0), 1.01)
    t.update(MAV.attitude_encode(0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0), 1.01)
    t.update(hb, 1.01)  # the same arming state and mode
    t.update(MAV.extended_sys_state_encode(0, mavlink.MAV_LANDED_STATE_IN_AIR), 1.01)
    assert t.state() is not first or first.in_air  # landed state changed only if it differs
    same = t.state()
    t.update(MAV.extended_sys_state_encode(0, mavlink.MAV_LANDED_STATE_IN_AIR), 1.015)
    assert t.state() is same  # nothing changed: the same object, not rebuilt
    t.update(gpi(ORIGIN, 10.0, vel=(1.0, 0.0, 0.0)), 1.02)
    nxt = t.state()
    assert nxt is not same and nxt.stamp_s == 1.02
    assert nxt.vel_ned_m_s[0] == pytest.approx(2.0) and nxt.yaw_rad == pytest.approx(0.5)
    t.update(MAV.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                  mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 0, 0), 1.03)
    armed = t.state()
    assert armed is not nxt and armed.armed and armed.stamp_s == 1.02
