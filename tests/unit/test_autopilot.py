"""The mock autopilot's state machine, driven by hand-stepped time (no sockets, no clock).

Messages go through the real MAVLink 2 codec in both directions (see autopilot_harness)."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from agent.fc import profiles as pf
from autopilot_harness import Harness
from sitl_mock import params as tbl
from sitl_mock.autopilot import STREAM_IDS

NAN = math.nan
ACCEPTED, TEMP_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4


def ready(profile=pf.PX4, **kw) -> Harness:
    h = Harness(profile, **kw)
    h.run(0.6)
    h.clear()
    return h


def flying(profile=pf.PX4, alt_m: float = 3.0, **kw) -> Harness:
    h = ready(profile, **kw)
    if profile is pf.ARDUPILOT:
        assert h.ack(176, *profile.set_mode_params("GUIDED")) == ACCEPTED
    assert h.ack(400, 1) == ACCEPTED
    assert h.ack(22, *profile.takeoff_command_params(alt_m, h.ap.home_amsl_m)) == ACCEPTED
    assert h.run(15.0, until=lambda: h.ap.mode == ("AUTO.LOITER" if profile is pf.PX4 else "GUIDED")
                 and not h.ap._takeoff_pending)
    h.run(1.0)
    h.clear()
    return h


# ------------------------------------------------------------------------ heartbeat, identity
@pytest.mark.parametrize("profile", [pf.PX4, pf.ARDUPILOT], ids=lambda p: p.name)
def test_heartbeat_encodes_mode_and_arming_like_the_stack(profile):
    h = ready(profile)
    h.run(1.1)
    hb = h.take("HEARTBEAT")[-1]
    assert hb.autopilot == profile.mav_autopilot and hb.type == pf.MAV_TYPE_QUADROTOR
    assert hb.custom_mode == profile.encode_custom_mode(h.ap.mode)
    assert hb.base_mode == profile.base_mode(h.ap.mode, False)
    assert hb.system_status == 3  # STANDBY
    # A mode change: ArduCopter announces it with a HEARTBEAT at once, PX4 only in its next 1 Hz one
    # (both seen on the real SITL binaries).
    mode = "GUIDED" if profile is pf.ARDUPILOT else "AUTO.RTL"
    replies = h.command(176, *profile.set_mode_params(mode))
    at_once = [m for m in replies if m.get_type() == "HEARTBEAT"]
    if profile is pf.ARDUPILOT:
        assert len(at_once) == 1 and at_once[0].custom_mode == profile.encode_custom_mode("GUIDED")
    else:
        assert at_once == []
    if profile is pf.PX4:
        h.ack(176, *profile.set_mode_params("AUTO.LOITER"))
    h.clear()
    # Arming is never announced at once: the next periodic HEARTBEAT shows it.
    assert h.ack(400, 1) == ACCEPTED
    assert h.take("HEARTBEAT") == []
    h.run(1.05)
    beats = h.take("HEARTBEAT")
    assert len(beats) == 1 and beats[0].base_mode & pf.MAV_MODE_FLAG_SAFETY_ARMED and beats[0].system_status == 4


def test_heartbeat_rate_is_1_hz():
    h = ready()
    h.run(10.0)
    assert 9 <= len(h.take("HEARTBEAT")) <= 11


def test_autopilot_version_capabilities_and_unique_uid():
    uids = set()
    for sysid in (1, 2, 3):
        for profile in (pf.PX4, pf.ARDUPILOT):
            h = ready(profile, system_id=sysid)
            out = h.command(512, 148, target=sysid)
            ver = [m for m in out if m.get_type() == "AUTOPILOT_VERSION"][0]
            caps = ver.capabilities
            for bit in (tbl.CAP_MAVLINK2, tbl.CAP_COMMAND_INT, tbl.CAP_SET_POSITION_TARGET_LOCAL_NED,
                        tbl.CAP_SET_POSITION_TARGET_GLOBAL_INT, tbl.CAP_MISSION_INT):
                assert caps & bit
            if profile is pf.PX4:
                assert caps & tbl.CAP_PARAM_ENCODE_BYTEWISE and not caps & tbl.CAP_PARAM_ENCODE_C_CAST
            else:
                assert caps & tbl.CAP_PARAM_ENCODE_C_CAST and not caps & tbl.CAP_PARAM_ENCODE_BYTEWISE
            uids.add(ver.uid)
            # the legacy request gives the same answer
            legacy = [m for m in h.command(520, 1, target=sysid) if m.get_type() == "AUTOPILOT_VERSION"][0]
            assert legacy.uid == ver.uid
    assert len(uids) == 6


# ------------------------------------------------------------------------ commands
def test_unknown_command_is_unsupported_and_changes_nothing():
    h = ready()
    assert h.ack(31000, 1, 2, 3) == UNSUPPORTED
    assert h.ap.counters.commands_unsupported == 1 and not h.ap.armed


def test_retried_command_is_acked_again_but_applied_once():
    h = flying()
    h.vehicle.set_speed_limit_xy(12.0)
    # DO_REPOSITION 10 m north, retried with confirmation 1 after the vehicle has moved on a bit.
    lat, lon, alt = h.ap.world_to_geo(h.vehicle.pos_ned_m + [10.0, 0.0, 0.0])
    params = (-1, 0, 0, NAN, lat, lon, alt)
    assert h.ack(192, *params, confirmation=0) == ACCEPTED
    h.run(0.5)
    # Between the original and its retry, something else changes the target: a retry must not undo it.
    h.vehicle.command_hold()
    assert h.ack(192, *params, confirmation=1) == ACCEPTED
    assert h.ap.counters.commands_retried == 1
    assert h.vehicle.guidance.value == "hold"
    # A different command (new params) is applied.
    lat2, lon2, _ = h.ap.world_to_geo(h.vehicle.pos_ned_m + [0.0, 5.0, 0.0])
    assert h.ack(192, -1, 0, 0, NAN, lat2, lon2, alt) == ACCEPTED
    assert h.vehicle.guidance.value == "position"
    # A confirmation going back down is a new command, not a retry.
    assert h.ack(192, *params, confirmation=0) == ACCEPTED
    assert h.ap.counters.commands_retried == 1


def test_refused_command_is_re_evaluated_on_retry():
    h = Harness(startup_delay_s=1.0)
    assert h.ack(400, 1) == TEMP_REJECTED
    h.run(1.1)
    assert h.ack(400, 1, confirmation=1) == ACCEPTED  # now ready: the retry arms
    assert h.ap.armed


@pytest.mark.parametrize("profile", [pf.PX4, pf.ARDUPILOT], ids=lambda p: p.name)
def test_arm_refused_until_ready_with_statustext_then_force_arm_works(profile):
    h = Harness(profile, startup_delay_s=2.0)
    tables = tbl.tables_for(profile)
    assert h.ack(400, 1) == tables.result_not_ready
    assert h.take("STATUSTEXT")[-1].text == tables.text_not_ready[:50]
    assert not h.ap.armed and not h.vehicle.armed
    assert h.ack(400, 1, 21196) == ACCEPTED  # force: bypasses the pre-arm checks, as both stacks allow
    assert h.ap.armed and h.vehicle.armed


def test_disarm_in_air_refused_unless_forced():
    h = flying()
    assert h.ack(400, 0) == TEMP_REJECTED and h.ap.armed
    assert h.ack(400, 0, 21196) == ACCEPTED and not h.ap.armed
    h.run(2.0)
    assert h.vehicle.on_ground  # it fell


def test_arm_param_out_of_range_or_nan_denied():
    h = ready()
    assert h.ack(400, 2) == DENIED
    assert h.ack(400, NAN) == DENIED
    assert not h.ap.armed


def test_px4_takeoff_altitude_from_param7_amsl_or_mis_takeoff_alt():
    h = ready()
    assert h.ack(400, 1) == ACCEPTED
    assert h.ack(22, NAN, 0, 0, NAN, NAN, NAN, h.ap.home_amsl_m + 6.0) == ACCEPTED
    assert h.run(20, until=lambda: h.ap.mode == "AUTO.LOITER")
    assert h.vehicle.height_above_ground_m == pytest.approx(6.0, abs=0.35)
    h2 = ready(param_overrides={"MIS_TAKEOFF_ALT": 4.0})
    h2.ack(400, 1)
    h2.ack(22, *[NAN] * 7)
    assert h2.run(20, until=lambda: h2.ap.mode == "AUTO.LOITER")
    assert h2.vehicle.height_above_ground_m == pytest.approx(4.0, abs=0.35)


def test_takeoff_refusals():
    h = ready()
    assert h.ack(22, *[NAN] * 7) == TEMP_REJECTED  # disarmed
    a = ready(pf.ARDUPILOT)
    a.ack(400, 1, 21196)  # armed in STABILIZE (forced)
    assert a.ack(22, 0, 0, 0, 0, 0, 0, 5.0) == FAILED  # ArduPilot: takeoff only in GUIDED
    a.ack(176, *pf.ARDUPILOT.set_mode_params("GUIDED"))
    assert a.ack(22, 0, 0, 0, 0, 0, 0, 9000.0) == DENIED  # absurd altitude
    assert a.ack(22, 0, 0, 0, 0, 0, 0, 5.0) == ACCEPTED


@pytest.mark.parametrize("profile", [pf.PX4, pf.ARDUPILOT], ids=lambda p: p.name)
def test_land_and_rtl_commands_switch_mode_and_fly_home(profile):
    rtl_alt = {"RTL_RETURN_ALT": 5.0} if profile is pf.PX4 else {"RTL_ALT": 500}
    h = flying(profile, param_overrides=rtl_alt)
    h.vehicle.command_position(h.vehicle.pos_ned_m + [8.0, 0.0, 0.0])
    h.run(6.0)
    assert h.ack(20) == ACCEPTED
    assert h.ap.mode == profile.rtl_mode
    assert h.run(60.0, until=lambda: not h.ap.armed)
    home = h.ap.home_ned_m
    assert math.hypot(*(h.vehicle.pos_ned_m - home)[:2]) < 1.0
    h2 = flying(profile)
    assert h2.ack(21) == ACCEPTED and h2.ap.mode == profile.land_mode
    assert h2.run(30.0, until=lambda: not h2.ap.armed)


def test_do_set_mode_unknown_and_pilot_modes_refused():
    h = ready()
    assert h.ack(176, 1, 42, 0) == DENIED  # no such main mode
    assert h.ack(176, 0, 6, 0) == DENIED  # custom-mode flag not set
    assert h.ack(176, *pf.PX4.set_mode_params("POSCTL")) == TEMP_REJECTED  # no RC
    assert "manual control" in h.take("STATUSTEXT")[-1].text
    assert h.ack(176, *pf.PX4.set_mode_params("AUTO.MISSION")) == TEMP_REJECTED  # no mission
    assert h.ap.mode == "AUTO.LOITER"


def test_legacy_set_mode_is_acked_with_its_message_id():
    h = ready(pf.ARDUPILOT)
    out = h.send(mavlink2.MAVLink_set_mode_message(1, 1, pf.ARDUPILOT.encode_custom_mode("GUIDED")))
    ack = [m for m in out if m.get_type() == "COMMAND_ACK"][0]
    assert ack.command == 11 and ack.result == ACCEPTED and h.ap.mode == "GUIDED"
    out = h.send(mavlink2.MAVLink_set_mode_message(1, 1, 99))
    assert [m for m in out if m.get_type() == "COMMAND_ACK"][0].result == DENIED and h.ap.mode == "GUIDED"


def test_do_change_speed_limits_the_vehicle():
    h = flying()
    assert h.ack(178, 1, 2.0, -1) == ACCEPTED
    h.vehicle.command_velocity((10.0, 0.0, 0.0))
    h.run(5.0)
    assert h.vehicle.vel_ned_m_s[0] == pytest.approx(2.0, abs=0.05)
    assert h.ack(178, 1, -2.0) == ACCEPTED  # back to default
    h.run(5.0)
    assert h.vehicle.vel_ned_m_s[0] > 8.0
    assert h.ack(178, 7, 2.0) == DENIED
    assert h.ack(178, 1, NAN) == DENIED


@pytest.mark.parametrize("profile", [pf.PX4, pf.ARDUPILOT], ids=lambda p: p.name)
def test_do_reposition_goes_there_via_command_int(profile):
    h = flying(profile)
    target = h.vehicle.pos_ned_m + [6.0, -4.0, -2.0]
    lat, lon, alt = h.ap.world_to_geo(target)
    h.clear()
    h.send(mavlink2.MAVLink_command_int_message(1, 1, tbl.MAV_FRAME_GLOBAL_INT, 192, 0, 0, -1, 1, 0, NAN,
                                                int(round(lat * 1e7)), int(round(lon * 1e7)), alt))
    assert h.take("COMMAND_ACK")[-1].result == ACCEPTED
    assert h.ap.mode == tbl.tables_for(profile).reposition_mode
    h.run(15.0)
    assert float(abs(h.vehicle.pos_ned_m - target).max()) < 0.3


def test_ardupilot_reposition_needs_guided_or_change_mode_flag():
    h = flying(pf.ARDUPILOT)
    h.ack(176, *pf.ARDUPILOT.set_mode_params("LOITER"))
    lat, lon, alt = h.ap.world_to_geo(h.vehicle.pos_ned_m + [5.0, 0, 0])
    assert h.ack(192, -1, 0, 0, NAN, lat, lon, alt) == FAILED
    assert h.ack(192, -1, 1, 0, NAN, lat, lon, alt) == ACCEPTED and h.ap.mode == "GUIDED"


def test_reboot_refused_armed_then_reboots_with_new_system_id():
    h = ready()
    h.ack(400, 1)
    assert h.ack(246, 1) == DENIED
    h.ack(400, 0)
    h.send(mavlink2.MAVLink_param_set_message(1, 1, b"MAV_SYS_ID", pf.PX4.encode_param_value(7, 6), 6))
    assert h.ap.system_id == 1  # applies after reboot
    assert h.ack(246, 1) == ACCEPTED
    h.clear()
    h.run(0.9)
    assert not h.out  # silent while rebooting
    h.run(0.2)
    hb = h.take("HEARTBEAT")
    assert hb and hb[0].get_srcSystem() == 7
    assert not h.ap.is_ready(h.now_s)  # the start-up period starts again
    assert h.ap.mode == "AUTO.LOITER"


def test_messages_for_other_systems_and_components_are_ignored():
    h = ready()
    assert h.command(400, 1, target=2) == []
    h.send(mavlink2.MAVLink_command_long_message(1, 50, 400, 0, 1, 0, 0, 0, 0, 0, 0))  # a camera's command
    assert not h.ap.armed and h.ap.counters.ignored_other_target == 2
    assert h.ack(400, 1, target=0) == ACCEPTED  # broadcast is for us


# ------------------------------------------------------------------------ streams
def _rate(h: Harness, name: str, seconds: float) -> float:
    h.clear()
    h.run(seconds)
    return len(h.take(name)) / seconds


def test_default_stream_rates_fit_a_companion_link():
    h = ready()
    h.run(4.0)
    for name, hz in tbl.DEFAULT_STREAM_RATES_HZ.items():
        if hz >= 1.0:
            assert len(h.take(name)) / 4.0 == pytest.approx(hz, rel=0.1), name
    assert tbl.DEFAULT_STREAM_RATES_HZ["LOCAL_POSITION_NED"] >= 30
    assert tbl.DEFAULT_STREAM_RATES_HZ["ATTITUDE"] >= 30


def test_set_message_interval_changes_rate_and_get_reports_it():
    h = ready()
    lp = STREAM_IDS["LOCAL_POSITION_NED"]
    assert h.ack(511, lp, 10_000) == ACCEPTED  # 100 Hz
    assert _rate(h, "LOCAL_POSITION_NED", 2.0) == pytest.approx(100, rel=0.05)
    out = h.command(510, lp)
    assert [m for m in out if m.get_type() == "MESSAGE_INTERVAL"][0].interval_us == 10_000
    assert h.ack(511, lp, -1) == ACCEPTED
    assert _rate(h, "LOCAL_POSITION_NED", 1.0) == 0
    assert h.ack(511, lp, 0) == ACCEPTED  # default again
    assert _rate(h, "LOCAL_POSITION_NED", 2.0) == pytest.approx(30, rel=0.1)
    assert h.ack(511, 12345, 1000) == FAILED  # not a stream it has: PX4 answers FAILED (ArduPilot DENIED)
    assert h.ack(511, lp, NAN) == DENIED


def test_request_message_sends_one_and_denies_unknown():
    h = ready()
    out = h.command(512, STREAM_IDS["HOME_POSITION"])
    assert [m.get_type() for m in out] == ["COMMAND_ACK", "HOME_POSITION"]
    assert h.ack(512, 395) == DENIED  # COMPONENT_INFORMATION: not provided
    out = h.command(410)  # legacy GET_HOME_POSITION
    assert "HOME_POSITION" in [m.get_type() for m in out]


def test_request_data_stream_honoured_by_ardupilot_only():
    for profile, honoured in ((pf.ARDUPILOT, True), (pf.PX4, False)):
        h = ready(profile)
        h.send(mavlink2.MAVLink_request_data_stream_message(1, 1, 6, 5, 1))  # POSITION at 5 Hz
        assert (_rate(h, "GLOBAL_POSITION_INT", 2.0) == pytest.approx(5, rel=0.1)) is honoured


def test_position_streams_wait_for_the_estimate():
    h = Harness(startup_delay_s=2.0)
    h.run(1.9)
    assert not h.take("GLOBAL_POSITION_INT") and not h.take("HOME_POSITION") and not h.take("LOCAL_POSITION_NED")
    assert h.take("ATTITUDE") and all(m.fix_type < 2 for m in h.take("GPS_RAW_INT"))
    assert all(not m.onboard_control_sensors_health & 0x10000000 for m in h.take("SYS_STATUS"))
    h.run(0.2)
    assert h.take("HOME_POSITION") and h.take("GLOBAL_POSITION_INT")


def test_global_position_is_the_world_frame_and_local_is_own_origin():
    from agent.geo import geodetic_to_ned, GeoPoint
    from autopilot_harness import ORIGIN

    h = flying(start_ned_m=(30.0, -20.0, 0.0))
    h.run(0.1)
    gp = h.take("GLOBAL_POSITION_INT")[-1]
    lp = h.take("LOCAL_POSITION_NED")[-1]
    world = geodetic_to_ned(ORIGIN, GeoPoint(gp.lat * 1e-7, gp.lon * 1e-7, gp.alt / 1000.0))
    truth = h.vehicle.pos_ned_m
    assert abs(world[0] - truth[0]) < 0.05 and abs(world[1] - truth[1]) < 0.05 and abs(world[2] - truth[2]) < 0.05
    assert abs(lp.x) < 0.05 and abs(lp.y) < 0.05 and lp.z == pytest.approx(truth[2], abs=0.01)
    assert gp.relative_alt == pytest.approx(-truth[2] * 1000, abs=20)


# ------------------------------------------------------------------------ params
@pytest.mark.parametrize("profile", [pf.PX4, pf.ARDUPILOT], ids=lambda p: p.name)
def test_param_list_read_set_round_trip_with_profile_encoding(profile):
    h = ready(profile)
    tables = tbl.tables_for(profile)
    out = h.send(mavlink2.MAVLink_param_request_list_message(1, 1))
    assert len(out) == len(tables.params)
    assert sorted(m.param_index for m in out) == list(range(len(tables.params)))
    by_name = {m.param_id: m for m in out}
    sysid = by_name[profile.params.system_id]
    assert profile.decode_param_value(sysid.param_value, sysid.param_type) == 1
    if profile is pf.PX4:
        assert sysid.param_value != 1.0  # bytewise: the int's bits, not 1.0
    else:
        assert sysid.param_value == 1.0  # c_cast
    # set an integer parameter and read it back by name and by index
    name = profile.params.disarm_after_land_s if profile is pf.ARDUPILOT else profile.params.offboard_loss_action
    spec = tables.param_spec(name)
    wire = profile.encode_param_value(3, spec.param_type)
    out = h.send(mavlink2.MAVLink_param_set_message(1, 1, name.encode(), wire, spec.param_type))
    assert profile.decode_param_value(out[0].param_value, out[0].param_type) == 3
    out = h.send(mavlink2.MAVLink_param_request_read_message(1, 1, name.encode(), -1))
    assert profile.decode_param_value(out[0].param_value, out[0].param_type) == 3
    out = h.send(mavlink2.MAVLink_param_request_read_message(1, 1, b"", out[0].param_index))
    assert out[0].param_id == name
    # out of range, NaN and wrong type: refused, unchanged value echoed
    for value, ptype in ((1e9, spec.param_type), (NAN, pf.MAV_PARAM_TYPE_REAL32), (3.0, pf.MAV_PARAM_TYPE_REAL32)):
        out = [m for m in h.send(mavlink2.MAVLink_param_set_message(1, 1, name.encode(),
                                 profile.encode_param_value(value, ptype) if value == value else value, ptype))
               if m.get_type() == "PARAM_VALUE"]
        assert profile.decode_param_value(out[0].param_value, out[0].param_type) == 3
    # unknown names: no PARAM_VALUE
    assert not [m for m in h.send(mavlink2.MAVLink_param_request_read_message(1, 1, b"NOPE", -1))]


@pytest.mark.parametrize("profile", [pf.PX4, pf.ARDUPILOT], ids=lambda p: p.name)
def test_speed_parameter_changes_vehicle_speed(profile):
    h = flying(profile)
    name = profile.params.max_speed_xy
    value = 3.0 / profile.params.speed_unit_scale
    h.send(mavlink2.MAVLink_param_set_message(1, 1, name.encode(), value, pf.MAV_PARAM_TYPE_REAL32))
    if profile is pf.PX4:
        h.send(mavlink2.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, pf.TYPEMASK_VELOCITY_ONLY,
                                                                       0, 0, 0, 8, 0, 0, 0, 0, 0, 0, 0))
        assert h.ack(176, *pf.PX4.set_mode_params("OFFBOARD")) == ACCEPTED
        h.stream_velocity((8.0, 0.0, 0.0), 4.0)
    else:
        h.stream_velocity((8.0, 0.0, 0.0), 4.0)
    assert h.vehicle.vel_ned_m_s[0] == pytest.approx(3.0, abs=0.1)


def test_guid_timeout_parameter_changes_brake_time():
    h = flying(pf.ARDUPILOT)
    h.send(mavlink2.MAVLink_param_set_message(1, 1, b"GUID_TIMEOUT", 1.0, pf.MAV_PARAM_TYPE_REAL32))
    h.velocity_setpoint(2.0, 0.0, 0.0)
    h.run(0.9)
    assert h.vehicle.guidance.value == "velocity" and h.vehicle._vsp[0] == 2.0
    h.run(0.2)
    assert h.vehicle._vsp == (0.0, 0.0, 0.0)  # zeroed: brake and hover
    assert h.ap.mode == "GUIDED"


# ------------------------------------------------------------------------ setpoints
def test_px4_setpoints_only_act_in_offboard():
    h = flying()
    h.stream_velocity((3.0, 0.0, 0.0), 1.0)
    assert abs(h.vehicle.vel_ned_m_s[0]) < 0.1  # stored, not acted on, in Hold
    assert h.ap.counters.setpoints_inactive >= 20


def test_body_frame_velocity_is_rotated_by_heading():
    h = flying(pf.ARDUPILOT)
    h.vehicle._yaw = math.pi / 2  # facing east
    h.velocity_setpoint(2.0, 0.0, 0.0, frame=tbl.MAV_FRAME_BODY_NED)
    assert h.vehicle._vsp[0] == pytest.approx(0.0, abs=1e-9) and h.vehicle._vsp[1] == pytest.approx(2.0)


def test_offset_and_global_position_targets():
    h = flying(pf.ARDUPILOT)
    start = h.vehicle.pos_ned_m
    h.send(mavlink2.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, tbl.MAV_FRAME_LOCAL_OFFSET_NED, 0b110111111000, 4.0, 0.0, 0.0, 0, 0, 0, 0, 0, 0, 0, 0))
    assert h.vehicle._psp[0] == pytest.approx(start[0] + 4.0, abs=0.01)
    target = start + [-3.0, 2.0, -1.0]
    lat, lon, alt = h.ap.world_to_geo(target)
    rel = alt - h.ap.home_amsl_m
    h.send(mavlink2.MAVLink_set_position_target_global_int_message(
        0, 1, 1, tbl.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0b110111111000, int(round(lat * 1e7)), int(round(lon * 1e7)),
        rel, 0, 0, 0, 0, 0, 0, 0, 0))
    h.run(10.0)
    assert float(abs(h.vehicle.pos_ned_m - target).max()) < 0.3


def test_bad_setpoints_refused_and_counted_without_state_change():
    h = flying(pf.ARDUPILOT)
    h.velocity_setpoint(1.0, 0.0, 0.0)
    before = h.vehicle._vsp
    bad = [
        (1, pf.TYPEMASK_VELOCITY_ONLY, (0, 0, 0, NAN, 0, 0)),  # NaN velocity
        (1, pf.TYPEMASK_VELOCITY_ONLY, (0, 0, 0, 1e6, 0, 0)),  # absurd velocity
        (1, 0b110111111011, (0, 0, 5, 0, 0, 0)),  # partial position (z only)
        (1, 0b111111111111, (0, 0, 0, 0, 0, 0)),  # everything ignored
        (21, pf.TYPEMASK_VELOCITY_ONLY, (0, 0, 0, 5, 0, 0)),  # unsupported frame
    ]
    for frame, mask, (x, y, z, vx, vy, vz) in bad:
        h.send(mavlink2.MAVLink_set_position_target_local_ned_message(0, 1, 1, frame, mask, x, y, z, vx, vy, vz,
                                                                       0, 0, 0, 0, 0))
    assert h.vehicle._vsp == before
    assert h.ap.counters.setpoints_rejected == len(bad)


def test_mission_ping_timesync_system_time():
    h = ready()
    out = h.send(mavlink2.MAVLink_mission_request_list_message(1, 1, 0))
    assert out[0].get_type() == "MISSION_COUNT" and out[0].count == 0 and out[0].target_system == 255
    out = h.send(mavlink2.MAVLink_mission_request_list_message(1, 1, 1))  # geofence
    assert out[0].count == 0 and out[0].mission_type == 1
    out = h.send(mavlink2.MAVLink_ping_message(123456, 7, 0, 0))
    assert (out[0].time_usec, out[0].seq, out[0].target_system, out[0].target_component) == (123456, 7, 255, 190)
    out = h.send(mavlink2.MAVLink_timesync_message(0, 987654321))
    assert out[0].ts1 == 987654321 and out[0].tc1 > 0
    assert h.send(mavlink2.MAVLink_timesync_message(5, 6)) == []  # a reply, not a request
    h.run(1.1)
    st = h.take("SYSTEM_TIME")[-1]
    assert st.time_unix_usec > 1_600_000_000 * 10**6 and st.time_boot_ms > 0


def test_battery_failure_triggers_landing_failsafe_and_critical_state():
    h = flying()
    h.vehicle.inject_battery_failure("drop", remaining_drop=0.95)
    h.run(0.2)
    assert h.ap.mode == "AUTO.LAND" and h.ap.counters.failsafes == 1
    assert "battery" in h.take("STATUSTEXT")[-1].text.lower()
    h.run(1.1)
    assert h.take("HEARTBEAT")[-1].system_status == 5  # CRITICAL
    status = h.take("SYS_STATUS")[-1]
    assert not status.onboard_control_sensors_health & 0x2000000  # battery unhealthy


def test_gps_glitch_shows_in_reported_position_not_in_truth():
    h = flying()
    h.run(0.5)
    before = h.take("LOCAL_POSITION_NED")[-1]
    truth_before = h.vehicle.pos_ned_m
    h.vehicle.inject_gps_glitch((5.0, 0.0, 0.0), duration_s=2.0)
    h.clear()
    h.run(0.05)
    jumped = h.take("LOCAL_POSITION_NED")[-1]
    assert jumped.x - before.x == pytest.approx(5.0, abs=0.2)
    assert float(abs(h.vehicle.pos_ned_m - truth_before).max()) < 0.2
