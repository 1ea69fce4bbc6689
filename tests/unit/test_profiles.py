"""The autopilot profiles are the contract between agent.fc and sitl_mock: round trips must hold."""

import math

import pytest
from hypothesis import given, strategies as st

from agent.fc import profiles as pf


@pytest.mark.parametrize("profile", list(pf.PROFILES.values()), ids=lambda p: p.name)
def test_every_mode_round_trips_through_heartbeat_and_do_set_mode(profile: pf.AutopilotProfile) -> None:
    for mode in profile.custom_modes:
        assert profile.decode_custom_mode(profile.encode_custom_mode(mode)) == mode
        assert profile.mode_from_set_mode_params(*profile.set_mode_params(mode)) == mode


def test_px4_packs_main_and_sub_mode_like_px4() -> None:
    assert pf.PX4.encode_custom_mode("OFFBOARD") == 6 << 16
    assert pf.PX4.encode_custom_mode("AUTO.LOITER") == (4 << 16) | (3 << 24)
    assert pf.PX4.set_mode_params("AUTO.LAND") == (1.0, 4.0, 6.0)


def test_ardupilot_mode_is_plain_number() -> None:
    assert pf.ARDUPILOT.encode_custom_mode("GUIDED") == 4
    assert pf.ARDUPILOT.set_mode_params("LAND") == (1.0, 9.0, 0.0)


def test_unknown_mode_and_profile_are_clear_errors() -> None:
    with pytest.raises(ValueError, match="unknown flight mode"):
        pf.PX4.encode_custom_mode("GUIDED")
    with pytest.raises(ValueError, match="unknown autopilot profile"):
        pf.profile_named("betaflight")
    assert pf.profile_for_autopilot(12) is pf.PX4
    assert pf.profile_for_autopilot(3) is pf.ARDUPILOT


def _is_signalling_nan_bits(value: int) -> bool:
    bits = value & 0xFFFFFFFF
    return (bits & 0x7F800000) == 0x7F800000 and (bits & 0x007FFFFF) != 0 and not bits & 0x00400000


@given(st.integers(min_value=-(2**31), max_value=2**31 - 1).filter(lambda v: not _is_signalling_nan_bits(v)))
def test_px4_int32_params_are_bytewise(value: int) -> None:
    # pymavlink carries param_value as a Python float, which quiets signalling-NaN bit
    # patterns; no PX4 integer parameter uses those values, so they are excluded here.
    wire = pf.PX4.encode_param_value(value, pf.MAV_PARAM_TYPE_INT32)
    assert pf.PX4.decode_param_value(wire, pf.MAV_PARAM_TYPE_INT32) == value


@given(st.integers(min_value=-(2**23), max_value=2**23))
def test_ardupilot_int_params_are_cast(value: int) -> None:
    wire = pf.ARDUPILOT.encode_param_value(value, pf.MAV_PARAM_TYPE_INT32)
    assert wire == float(value)
    assert pf.ARDUPILOT.decode_param_value(wire, pf.MAV_PARAM_TYPE_INT32) == value


def test_px4_takeoff_nan_means_parameter_altitude() -> None:
    params = pf.PX4.takeoff_command_params(None, home_amsl_m=488.0)
    assert math.isnan(params[6])
    assert pf.PX4.takeoff_altitude_rel_m(params, 488.0, default_rel_m=2.5) == 2.5
    params = pf.PX4.takeoff_command_params(10.0, home_amsl_m=488.0)
    assert pf.PX4.takeoff_altitude_rel_m(params, 488.0, default_rel_m=2.5) == pytest.approx(10.0)
    params = pf.ARDUPILOT.takeoff_command_params(7.0, home_amsl_m=488.0)
    assert pf.ARDUPILOT.takeoff_altitude_rel_m(params, 488.0, default_rel_m=2.5) == 7.0
