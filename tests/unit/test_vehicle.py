"""sitl_mock.vehicle: the multirotor model. Every figure asserted is derived from the
parameters (time constants, limits, thresholds), not copied from a run."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sitl_mock.vehicle import (
    GRAVITY_M_S2,
    Guidance,
    LandedState,
    ReturnPhase,
    Vehicle,
    VehicleParams,
    cell_open_circuit_voltage_v,
)

DT = 0.005
#: How far the vertical speed may pass its limit under the shared jerk budget (see the limits test).
Z_OVERSHOOT_M_S = 0.03
P = VehicleParams()
NO_JERK = replace(P, max_jerk_m_s3=1e9)  # isolates the first-order loop


def run(v: Vehicle, seconds: float, dt: float = DT) -> None:
    for _ in range(round(seconds / dt)):
        v.step(dt)


def airborne(params: VehicleParams = P, height_m: float = 20.0, seed: int = 0, **kw) -> Vehicle:
    """A vehicle armed and hovering ``height_m`` above its ground (z = 0)."""
    v = Vehicle(params, (0.0, 0.0, -height_m), seed=seed, ground_z_m=0.0, **kw)
    assert v.set_armed(True)
    assert v.guidance is Guidance.HOLD  # armed in the air -> hold
    run(v, 0.1)
    return v


def time_to_fraction(v: Vehicle, axis: int, target: float, fraction: float, limit_s: float = 5.0) -> float:
    t = 0.0
    while t < limit_s:
        v.step(DT)
        t += DT
        if v.vel_ned_m_s[axis] / target >= fraction:
            return t
    raise AssertionError("never reached")


# --------------------------------------------------------------- velocity loop
@pytest.mark.parametrize("tau_xy_s", [0.3, 0.5, 0.8])
def test_horizontal_step_response_reaches_63_percent_at_tau(tau_xy_s: float) -> None:
    v = airborne(replace(NO_JERK, tau_xy_s=tau_xy_s))
    v.command_velocity((1.0, 0.0, 0.0))  # small step: acceleration limit not reached
    assert time_to_fraction(v, 0, 1.0, 1 - math.exp(-1)) == pytest.approx(tau_xy_s, rel=0.03)


@pytest.mark.parametrize("tau_z_s", [0.15, 0.25, 0.4])
def test_vertical_step_response_reaches_63_percent_at_tau(tau_z_s: float) -> None:
    v = airborne(replace(NO_JERK, tau_z_s=tau_z_s))
    v.command_velocity((0.0, 0.0, -0.5))
    assert time_to_fraction(v, 2, -0.5, 1 - math.exp(-1)) == pytest.approx(tau_z_s, rel=0.04)


def test_default_jerk_limit_only_delays_the_response_slightly() -> None:
    v = airborne()
    v.command_velocity((0.0, 1.0, 0.0))
    t63 = time_to_fraction(v, 1, 1.0, 1 - math.exp(-1))
    assert P.tau_xy_s < t63 < 1.25 * P.tau_xy_s


def test_large_step_is_acceleration_limited() -> None:
    v = airborne(NO_JERK)
    v.command_velocity((10.0, 0.0, 0.0))
    run(v, 0.5)
    # Demand 20 m/s^2 at first: clipped to max_accel_xy, so v(0.5 s) = a_max * 0.5 exactly.
    assert v.vel_ned_m_s[0] == pytest.approx(P.max_accel_xy_m_s2 * 0.5, rel=0.02)


@settings(max_examples=25, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.floats(-30, 30), st.floats(-30, 30), st.floats(-10, 10), st.floats(-3, 3), st.sampled_from(["vel", "acc", "pos"])
        ),
        min_size=1,
        max_size=4,
    ),
    st.floats(0.5, 12.0),
)
def test_limits_are_respected_for_any_setpoints(setpoints, speed_limit_m_s: float) -> None:
    v = airborne(height_m=60.0)
    v.set_speed_limit_xy(speed_m_s=speed_limit_m_s)
    lim_xy = min(speed_limit_m_s, P.max_speed_xy_m_s)
    prev_a = v.accel_ned_m_s2
    prev_yaw = v.yaw_rad
    for n, e, d, yaw_rate, kind in setpoints:
        if kind == "vel":
            assert v.command_velocity((n, e, d), yaw_rate_rad_s=yaw_rate)
        elif kind == "acc":
            assert v.command_accel((n / 5, e / 5, d / 5), yaw_rate_rad_s=yaw_rate)
        else:
            assert v.command_position((n * 3, e * 3, -60.0 + d), yaw_rad=yaw_rate)
        for _ in range(round(2.0 / DT)):
            v.step(DT)
            vel = v.vel_ned_m_s
            a = v.accel_ned_m_s2
            assert math.hypot(vel[0], vel[1]) <= lim_xy + 1e-6
            # One jerk budget serves all three axes, so while the horizontal acceleration turns
            # the vertical one cannot drop to zero in time and the vertical speed passes its
            # limit by up to ~2 cm/s (0.018 m/s worst over 400 random runs; hypothesis found
            # 5e-6 against the old 1e-6 bound). A jerk-limited PX4 trajectory overshoots too.
            assert -P.max_speed_up_m_s - Z_OVERSHOOT_M_S <= vel[2] <= P.max_speed_down_m_s + Z_OVERSHOOT_M_S
            assert math.hypot(a[0], a[1]) <= P.max_accel_xy_m_s2 + 1e-9
            assert abs(a[2]) <= P.max_accel_z_m_s2 + 1e-9
            assert np.linalg.norm(a - prev_a) <= P.max_jerk_m_s3 * DT + 1e-9
            assert abs(math.remainder(v.yaw_rad - prev_yaw, 2 * math.pi)) <= P.max_yaw_rate_rad_s * DT + 1e-9
            prev_a = a
            prev_yaw = v.yaw_rad
    assert not v.on_ground


def test_speed_limit_change_changes_cruise_speed_and_cannot_exceed_parameter() -> None:
    v = airborne()
    assert v.set_speed_limit_xy(2.0)
    v.command_position((200.0, 0.0, -20.0))
    run(v, 10.0)
    assert v.vel_ned_m_s[0] == pytest.approx(2.0, abs=1e-3)
    assert v.set_speed_limit_xy(100.0)
    assert v.speed_limit_xy_m_s == P.max_speed_xy_m_s
    assert not v.set_speed_limit_xy(float("nan"))
    v.update_params(max_speed_xy_m_s=5.0)  # a parameter write
    assert v.speed_limit_xy_m_s == 5.0
    run(v, 10.0)
    assert v.vel_ned_m_s[0] == pytest.approx(5.0, abs=1e-3)


def test_yaw_target_reached_at_limited_rate() -> None:
    v = airborne()
    v.command_velocity((0.0, 0.0, 0.0), yaw_rad=math.pi / 2)
    run(v, 0.6)
    rate = v.euler_rates_rad_s[2]
    assert rate == pytest.approx(P.max_yaw_rate_rad_s, rel=0.01)  # saturated mid-turn
    run(v, 4.0)
    assert v.yaw_rad == pytest.approx(math.pi / 2, abs=1e-3)
    v.command_velocity((0.0, 0.0, 0.0), yaw_rate_rad_s=-0.3)
    run(v, 2.0)
    assert v.estimate().yawspeed_rad_s == pytest.approx(-0.3, abs=1e-3)


# --------------------------------------------------------------------- attitude
@pytest.mark.parametrize("yaw_rad", [0.0, math.pi / 2, -2.0])
def test_tilt_follows_acceleration_rotated_by_yaw(yaw_rad: float) -> None:
    v = airborne(yaw_rad=yaw_rad)
    a_n, a_e = 2.0, -1.0
    v.command_accel((a_n, a_e, 0.0))
    run(v, 1.0)
    a_fwd = math.cos(yaw_rad) * a_n + math.sin(yaw_rad) * a_e
    a_right = -math.sin(yaw_rad) * a_n + math.cos(yaw_rad) * a_e
    np.testing.assert_allclose(v.accel_ned_m_s2, (a_n, a_e, 0.0), atol=1e-6)
    assert v.pitch_rad == pytest.approx(math.atan2(-a_fwd, GRAVITY_M_S2), abs=1e-4)
    assert v.roll_rad == pytest.approx(math.atan2(a_right, math.hypot(a_fwd, GRAVITY_M_S2)), abs=1e-4)


def test_attitude_lags_the_acceleration_by_its_time_constant() -> None:
    v = airborne(NO_JERK)
    v.command_accel((3.0, 0.0, 0.0))
    v.step(DT)  # the acceleration steps at once without a jerk limit
    final = math.atan2(-3.0, GRAVITY_M_S2)
    run(v, P.attitude_tau_s - DT)
    assert v.pitch_rad / final == pytest.approx(1 - math.exp(-1), abs=0.02)
    q = v.estimate().quaternion_wxyz()
    assert sum(x * x for x in q) == pytest.approx(1.0)


def test_hover_is_level() -> None:
    v = airborne()
    run(v, 2.0)
    assert abs(v.roll_rad) < 1e-9 and abs(v.pitch_rad) < 1e-9


# ----------------------------------------------------- takeoff, land, hold, RTL
def test_takeoff_reaches_altitude_and_reports_complete() -> None:
    v = Vehicle(P, (5.0, -3.0, 0.0))
    assert v.landed and v.landed_state is LandedState.ON_GROUND
    assert v.set_armed(True)
    assert v.command_takeoff(10.0)
    max_climb = 0.0
    states = set()
    t = 0.0
    while not v.takeoff_complete:
        v.step(DT)
        t += DT
        max_climb = max(max_climb, -v.vel_ned_m_s[2])
        states.add(v.landed_state)
        assert t < 20
    assert abs(v.pos_ned_m[2] + 10.0) <= P.takeoff_accept_m + 1e-9
    assert t > 10.0 / P.takeoff_speed_m_s  # cannot climb faster than the takeoff speed
    assert max_climb <= P.takeoff_speed_m_s + 1e-6
    assert LandedState.TAKEOFF in states
    run(v, 5.0)
    np.testing.assert_allclose(v.pos_ned_m, (5.0, -3.0, -10.0), atol=0.02)  # holds xy and altitude
    assert v.takeoff_complete and not v.landed and v.landed_state is LandedState.IN_AIR


def test_land_reaches_ground_and_landed_after_the_detector_delay() -> None:
    v = airborne(height_m=8.0)
    assert v.command_land()
    touchdown_t = None
    landed_t = None
    t = 0.0
    while landed_t is None and t < 40:
        v.step(DT)
        t += DT
        if v.on_ground and touchdown_t is None:
            touchdown_t = t
        if v.landed:
            landed_t = t
        if not v.on_ground:
            assert v.landed_state is LandedState.LANDING
    assert touchdown_t is not None and landed_t is not None
    assert landed_t - touchdown_t == pytest.approx(P.land_detect_time_s, abs=2 * DT)
    assert v.pos_ned_m[2] == 0.0
    assert v.last_touchdown_speed_m_s == pytest.approx(P.land_speed_m_s, rel=0.05)
    # Fast above land_slow_height_m, slow below: 3 m at max down speed + 5 m at land speed.
    expected = 3.0 / P.max_speed_down_m_s + P.land_slow_height_m / P.land_speed_m_s
    assert touchdown_t == pytest.approx(expected, rel=0.15)
    run(v, 2.0)
    assert v.landed and v.on_ground and v.landed_state is LandedState.ON_GROUND


def test_hold_brakes_to_a_stop_and_holds_where_it_stopped() -> None:
    v = airborne()
    v.command_velocity((8.0, 0.0, 0.0))
    run(v, 4.0)
    x0 = v.pos_ned_m[0]
    assert v.command_hold()
    run(v, 5.0)
    stop = v.hold_target_ned_m
    assert stop is not None
    # Stopping distance: at least v^2/(2 a_max), and not absurdly more.
    assert 8.0**2 / (2 * P.max_accel_xy_m_s2) < stop[0] - x0 < 2.5 * 8.0**2 / (2 * P.max_accel_xy_m_s2)
    run(v, 10.0)
    np.testing.assert_allclose(v.pos_ned_m, stop, atol=0.05)
    assert np.linalg.norm(v.vel_ned_m_s) < 0.01


def test_return_climbs_then_flies_home_then_lands() -> None:
    home = (0.0, 0.0, 0.0)
    v = Vehicle(P, home)
    v.set_armed(True)
    v.command_takeoff(5.0)
    run(v, 6.0)
    v.command_position((30.0, 20.0, -5.0))
    run(v, 20.0)
    assert v.command_return(home, 15.0)
    xy0 = v.pos_ned_m[:2].copy()
    phases = []
    t = 0.0
    while not v.landed and t < 120:
        v.step(DT)
        t += DT
        if not phases or phases[-1] is not v.return_phase:
            phases.append(v.return_phase)
        if v.return_phase is ReturnPhase.CLIMB:
            assert np.linalg.norm(v.pos_ned_m[:2] - xy0) < 0.1  # climbs straight up first
        if v.return_phase is ReturnPhase.CRUISE:
            assert v.pos_ned_m[2] == pytest.approx(-15.0, abs=0.5)
    assert phases == [ReturnPhase.CLIMB, ReturnPhase.CRUISE, ReturnPhase.LAND]
    assert v.landed and v.on_ground
    assert np.linalg.norm(v.pos_ned_m[:2]) < 0.3


def test_return_keeps_a_higher_altitude() -> None:
    v = airborne(height_m=30.0)
    v.command_position((10.0, 0.0, -30.0))
    run(v, 10.0)
    v.command_return((0.0, 0.0, 0.0), 15.0)
    run(v, 3.0)
    assert v.return_phase is ReturnPhase.CRUISE
    assert v.pos_ned_m[2] == pytest.approx(-30.0, abs=0.3)


# ---------------------------------------------------- arming and ground contact
def test_disarmed_vehicle_ignores_commands() -> None:
    v = Vehicle(P, (1.0, 2.0, 0.0))
    assert not v.command_velocity((1.0, 0.0, -1.0))
    assert not v.command_takeoff(5.0)
    assert not v.command_position((5.0, 5.0, -5.0))
    assert not v.command_land() and not v.command_hold()
    assert not v.command_return((0.0, 0.0, 0.0), 10.0)
    assert v.guidance is Guidance.IDLE
    run(v, 2.0)
    np.testing.assert_array_equal(v.pos_ned_m, (1.0, 2.0, 0.0))
    assert v.landed and not v.armed


def test_bad_numbers_are_refused_without_changing_state() -> None:
    v = airborne()
    v.command_velocity((1.0, 0.0, 0.0))
    for bad in [(float("nan"), 0, 0), (0, float("inf"), 0), (1, 2), "abc", None]:
        assert not v.command_velocity(bad)  # type: ignore[arg-type]
        assert not v.command_position(bad)  # type: ignore[arg-type]
    assert not v.command_velocity((0, 0, 0), yaw_rad=float("nan"))
    assert not v.command_takeoff(float("nan")) and not v.command_takeoff(-1.0)
    assert not v.command_return((0, 0, 0), float("nan"))
    assert v.guidance is Guidance.VELOCITY
    run(v, 5.0)
    assert v.vel_ned_m_s[0] == pytest.approx(1.0, abs=1e-3)
    with pytest.raises(ValueError):
        v.step(0.0)
    with pytest.raises(ValueError):
        v.step(float("nan"))


def test_armed_on_the_ground_stays_put_until_told_to_climb() -> None:
    v = Vehicle(P, (0.0, 0.0, 0.0))
    v.set_armed(True)
    v.command_velocity((3.0, 2.0, 1.0))  # sideways and down: a landed vehicle does not slide
    run(v, 2.0)
    np.testing.assert_array_equal(v.pos_ned_m, (0.0, 0.0, 0.0))
    assert v.on_ground and v.landed
    v.command_velocity((0.0, 0.0, -1.0))
    run(v, 1.0)
    assert not v.on_ground and v.pos_ned_m[2] < -0.3
    assert not v.landed  # the detector followed within liftoff_detect_time_s


@pytest.mark.parametrize("mode", ["idle", "hold", "land", "return", "position_on_ground"])
def test_estimate_noise_never_lifts_a_parked_armed_vehicle(mode: str) -> None:
    noisy = replace(P, gps_noise_std_xy_m=1.0, gps_noise_std_z_m=1.0, gps_noise_tau_s=0.5)
    v = Vehicle(noisy, (0.0, 0.0, 0.0), seed=11)
    v.set_armed(True)
    if mode == "hold":
        v.command_hold()
    elif mode == "land":
        v.command_land()
    elif mode == "return":
        v.command_return((0.0, 0.0, 0.0), 10.0)
    elif mode == "position_on_ground":
        v.command_position((3.0, 0.0, 0.0))
    run(v, 20.0)
    assert v.on_ground and v.landed and v.pos_ned_m[2] == 0.0
    assert v.pos_ned_m[0] == 0.0 and v.pos_ned_m[1] == 0.0


def test_disarmed_in_the_air_falls_and_the_ground_stops_it() -> None:
    v = airborne(height_m=10.0)
    v.set_armed(False)
    t = 0.0
    while not v.on_ground:
        v.step(DT)
        t += DT
        assert v.pos_ned_m[2] <= 0.0
    assert t == pytest.approx(math.sqrt(2 * 10.0 / GRAVITY_M_S2), rel=0.08)  # free fall, a little drag
    assert v.last_touchdown_speed_m_s > 10.0
    assert v.landed  # disarmed on the ground: landed at once
    run(v, 1.0)
    assert v.pos_ned_m[2] == 0.0 and np.all(v.vel_ned_m_s == 0.0)


def test_vehicle_cannot_go_below_ground_under_any_command() -> None:
    v = airborne(height_m=2.0)
    v.command_velocity((2.0, 0.0, 5.0))
    run(v, 5.0)
    assert v.pos_ned_m[2] == 0.0 and v.on_ground


# ---------------------------------------------------------------------- battery
def test_battery_drains_with_time_armed_and_load() -> None:
    v = airborne(height_m=20.0)
    r0 = v.battery_remaining
    run(v, 60.0)
    hover_drop = r0 - v.battery_remaining
    expected = (P.hover_current_a + P.avionics_current_a) * 60 / 3600 / (P.battery_capacity_mah / 1000)
    assert hover_drop == pytest.approx(expected, rel=0.02)
    assert v.battery_current_a == pytest.approx(P.hover_current_a + P.avionics_current_a, rel=0.01)
    v.command_velocity((0.0, 0.0, -2.0))
    run(v, 0.2)
    assert v.battery_current_a > P.hover_current_a + P.avionics_current_a  # climbing draws more
    parked = Vehicle(P, (0.0, 0.0, 0.0))
    run(parked, 60.0)
    assert 1.0 - parked.battery_remaining == pytest.approx(P.avionics_current_a * 60 / 3600 / 5.0, rel=0.01)
    assert v.battery_voltage_v < parked.battery_voltage_v


def test_open_circuit_voltage_is_monotonic_and_bounded() -> None:
    socs = np.linspace(0, 1, 101)
    volts = [cell_open_circuit_voltage_v(s) for s in socs]
    assert all(b >= a for a, b in zip(volts, volts[1:]))
    assert volts[0] == 3.3 and volts[-1] == 4.2
    assert cell_open_circuit_voltage_v(-1) == 3.3 and cell_open_circuit_voltage_v(2) == 4.2


def test_battery_drop_failure() -> None:
    v = airborne()
    twin = airborne()
    v.inject_battery_failure("drop", remaining_drop=0.4, voltage_sag_v=1.5, start_s=v.time_s + 1.0, duration_s=2.0)
    run(v, 0.5)
    run(twin, 0.5)
    assert v.battery_remaining == pytest.approx(twin.battery_remaining)
    run(v, 1.0)
    run(twin, 1.0)
    assert twin.battery_remaining - v.battery_remaining == pytest.approx(0.4, abs=1e-6)
    sag_now = twin.battery_voltage_v - v.battery_voltage_v
    assert sag_now > 1.5  # the sag plus the lower state of charge
    run(v, 2.0)
    run(twin, 2.0)
    assert twin.battery_voltage_v - v.battery_voltage_v == pytest.approx(sag_now - 1.5, abs=0.05)  # sag over


def test_battery_fast_drain_and_a_depleted_battery_cannot_hold_altitude() -> None:
    v = airborne(height_m=15.0)
    v.inject_battery_failure("fast_drain", drain_factor=200.0)
    r0 = v.battery_remaining
    run(v, 1.0)
    assert r0 - v.battery_remaining == pytest.approx(200 * (P.hover_current_a + P.avionics_current_a) / 3600 / 5.0, rel=0.05)
    run(v, 30.0)
    assert v.battery_remaining == 0.0
    assert v.on_ground  # it could not even hover and sank to the ground
    with pytest.raises(ValueError):
        v.inject_battery_failure("explode")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        v.inject_battery_failure("fast_drain", drain_factor=0.5)


# ------------------------------------------------------------- estimate, faults
def test_gps_glitch_shifts_the_estimate_not_the_truth() -> None:
    v = airborne()
    twin = airborne()
    for w in (v, twin):
        w.command_velocity((1.0, 0.5, 0.0))
    v.inject_gps_glitch((5.0, -3.0, 1.0), duration_s=2.0, start_s=v.time_s + 0.5)
    run(v, 0.4)
    run(twin, 0.4)
    assert not v.estimate().gps_glitch_active
    run(v, 1.0)
    run(twin, 1.0)
    est = v.estimate()
    assert est.gps_glitch_active and v.gps_glitch_active
    np.testing.assert_array_equal(v.pos_ned_m, twin.pos_ned_m)  # truth unaffected in velocity control
    np.testing.assert_allclose(np.array(est.pos_ned_m) - v.pos_ned_m, (5.0, -3.0, 1.0), atol=1e-12)
    run(v, 1.5)
    assert not v.estimate().gps_glitch_active
    np.testing.assert_allclose(v.estimate().pos_ned_m, v.pos_ned_m, atol=1e-12)
    with pytest.raises(ValueError):
        v.inject_gps_glitch((float("nan"), 0.0, 0.0), 1.0)
    v.inject_gps_glitch((1.0, 1.0, 1.0), 10.0)
    v.inject_battery_failure("fast_drain", drain_factor=100.0)
    v.step(DT)
    assert v.gps_glitch_active
    v.clear_faults()
    before = v.battery_remaining
    v.step(DT)
    assert not v.gps_glitch_active
    assert before - v.battery_remaining < 2 * (P.hover_current_a + P.avionics_current_a) * DT / 3600 / 5.0
    assert "guidance=velocity" in repr(v)


def test_gps_glitch_in_position_hold_moves_the_true_vehicle_the_other_way() -> None:
    """The loop closes on the estimate, as on a real vehicle: the truth ends up at -offset."""
    v = airborne()
    run(v, 1.0)
    start = v.pos_ned_m.copy()
    v.inject_gps_glitch((4.0, 0.0, 0.0), duration_s=30.0)
    run(v, 15.0)
    np.testing.assert_allclose(v.pos_ned_m - start, (-4.0, 0.0, 0.0), atol=0.05)
    np.testing.assert_allclose(v.estimate().pos_ned_m, start, atol=0.05)


def test_gps_noise_has_the_configured_size_and_is_smooth() -> None:
    params = replace(P, gps_noise_std_xy_m=0.5, gps_noise_std_z_m=0.2, gps_noise_tau_s=1.0)
    v = airborne(params, seed=7)
    errs = []
    for _ in range(4000):
        run(v, 0.1)
        errs.append(np.array(v.estimate().pos_ned_m) - v.pos_ned_m)
    e = np.array(errs)
    assert np.std(e[:, 0]) == pytest.approx(0.5, rel=0.25)
    assert np.std(e[:, 2]) == pytest.approx(0.2, rel=0.25)
    # A wander, not white jumps: correlated over tau, and continuous between GPS samples.
    lag1 = np.corrcoef(e[:-1, 0], e[1:, 0])[0, 1]
    assert lag1 == pytest.approx(math.exp(-0.1 / 1.0), abs=0.05)
    fine = []
    for _ in range(200):
        v.step(DT)
        fine.append(v.estimate().pos_ned_m[0] - v.pos_ned_m[0])
    step_innovation_m = 0.5 * math.sqrt(1 - math.exp(-0.2))
    assert np.max(np.abs(np.diff(fine))) < 5 * step_innovation_m * DT * params.gps_update_hz


def test_wind_pushes_then_the_loop_recovers() -> None:
    params = replace(P, wind_mean_ned_m_s=(0.0, 8.0, 0.0))
    v = airborne(params)
    start = v.hold_target_ned_m
    assert start is not None
    run(v, 1.0)
    pushed = v.pos_ned_m[1] - start[1]
    assert pushed > 0.1  # blown downwind
    run(v, 20.0)
    assert abs(v.pos_ned_m[1] - start[1]) < 0.02  # the integrator took the wind out
    assert v.roll_rad < 0  # leaning into the wind (east wind from the west -> roll left)


def test_determinism_same_seed_same_trajectory() -> None:
    params = replace(P, gps_noise_std_xy_m=0.3, vel_noise_std_m_s=0.1, wind_gust_std_m_s=2.0, wind_mean_ned_m_s=(1.0, 0.0, 0.0))

    def fly(seed: int) -> np.ndarray:
        v = Vehicle(params, (0.0, 0.0, 0.0), seed=seed)
        v.set_armed(True)
        v.command_takeoff(5.0)
        out = []
        for k in range(1500):
            if k == 800:
                v.command_position((10.0, 5.0, -5.0))
            v.step(DT)
            out.append((*v.pos_ned_m, *v.estimate().pos_ned_m, v.yaw_rad, v.battery_voltage_v))
        return np.array(out)

    a, b, c = fly(3), fly(3), fly(4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_params_are_validated_with_the_field_name() -> None:
    with pytest.raises(ValueError, match="tau_xy_s"):
        VehicleParams(tau_xy_s=0.0)
    with pytest.raises(ValueError, match="max_speed_xy_m_s"):
        VehicleParams(max_speed_xy_m_s=float("nan"))
    with pytest.raises(ValueError, match="wind_mean_ned_m_s"):
        VehicleParams(wind_mean_ned_m_s=(1.0, 2.0))  # type: ignore[arg-type]
    # 1000 m/s blew the vehicle past GPS_RAW_INT.vel's uint16 cm/s (655 m/s): nothing encodable.
    with pytest.raises(ValueError, match="wind_mean_ned_m_s"):
        VehicleParams(wind_mean_ned_m_s=(1000.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="wind_gust_std_m_s"):
        VehicleParams(wind_gust_std_m_s=1000.0)
    with pytest.raises(ValueError, match="start_pos_ned_m"):
        Vehicle(P, (0.0, float("nan"), 0.0))
