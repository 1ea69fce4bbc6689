"""sitl-mock over real UDP with a pymavlink-codec client: identity, start-up refusals, arming,
takeoff, the PX4 offboard gate and offboard-loss failsafe, ArduPilot GUIDED and its velocity
timeout, land and auto-disarm. Runs sped up; time checks use the vehicle's own time_boot_ms."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from agent.fc import profiles as pf
from mavclient import ARDUPILOT_STREAMS, NAN, messages_of, px4_mode_params, start_mock

pytestmark = pytest.mark.protocol

ACCEPTED, TEMP_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4


def _mode(hb, profile=pf.PX4):
    return profile.decode_custom_mode(hb.custom_mode)


def _velocity(client, sysid, vn, ve, vd, frame=1):
    client.send(mavlink2.MAVLink_set_position_target_local_ned_message(
        0, sysid, 1, frame, pf.TYPEMASK_VELOCITY_ONLY, 0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0))


def _local(client, timeout_s=3.0):
    return client.wait("LOCAL_POSITION_NED", timeout_s)


def _stream_velocity(client, sysid, vel, count, period_s=0.03, until=None, timeout_s=15.0):
    """Stream a velocity setpoint `count` times, or (with `until`) until a received message
    satisfies it: the vehicle's own telemetry decides, not wall time (a loaded machine runs slow)."""
    import time as _time

    end = _time.monotonic() + timeout_s
    n = 0
    while True:
        _velocity(client, sysid, *vel)
        msgs = client.collect(period_s)
        n += 1
        if until is None:
            if n >= count:
                return None
        else:
            for m in msgs:
                if until(m):
                    return m
            assert _time.monotonic() < end, "the vehicle never got there"


def test_px4_identity_startup_refusal_arm_takeoff_offboard_failsafe_land():
    with start_mock("--startup-delay-s", "3", speedup=4.0) as mock:
        c = mock.client()
        hb = c.heartbeat_from(1)
        assert (hb.type, hb.autopilot) == (pf.MAV_TYPE_QUADROTOR, pf.MAV_AUTOPILOT_PX4)
        assert _mode(hb) == "AUTO.LOITER" and not hb.base_mode & pf.MAV_MODE_FLAG_SAFETY_ARMED
        # Start-up: no position yet; arming refused with a reason, GPS not healthy, no fix.
        status = c.wait("SYS_STATUS")
        assert status.onboard_control_sensors_present & 0x20 and not status.onboard_control_sensors_health & 0x20
        assert not status.onboard_control_sensors_health & 0x10000000  # pre-arm check not passing
        assert c.wait("GPS_RAW_INT").fix_type < 2
        ack = c.ack(1, 400, 1)
        assert ack.result == TEMP_REJECTED
        assert "denied" in c.wait("STATUSTEXT").text.lower()
        assert c.ack(1, 22, NAN, 0, 0, NAN, NAN, NAN, NAN).result == TEMP_REJECTED  # takeoff refused too
        # Ready: home appears, GPS 3D fix, pre-arm healthy.
        home = c.wait("HOME_POSITION", 6.0)
        assert home.latitude != 0
        c.wait(lambda m: m.get_type() == "SYS_STATUS" and m.onboard_control_sensors_health & 0x10000020 == 0x10000020)
        assert c.wait("GPS_RAW_INT").fix_type >= 3
        # Arm: ACK and an immediate heartbeat showing armed.
        assert c.ack(1, 400, 1).result == ACCEPTED
        hb = c.heartbeat_from(1, 0.5)
        assert hb.base_mode & pf.MAV_MODE_FLAG_SAFETY_ARMED
        # PX4 takeoff with NaN altitude climbs to MIS_TAKEOFF_ALT (2.5 m), then holds (AUTO.LOITER).
        assert c.ack(1, 22, NAN, 0, 0, NAN, NAN, NAN, NAN).result == ACCEPTED
        assert _mode(c.heartbeat_from(1, 0.5)) == "AUTO.TAKEOFF"
        c.wait(lambda m: m.get_type() == "HEARTBEAT" and _mode(m) == "AUTO.LOITER", 10.0)
        z = _local(c).z
        assert -2.9 < z < -2.0
        # Offboard gate: refused without a setpoint stream...
        assert c.ack(1, 176, *px4_mode_params("OFFBOARD")).result == TEMP_REJECTED
        # ...accepted while streaming; then the vehicle flies north.
        _stream_velocity(c, 1, (2.0, 0.0, 0.0), 5)
        assert c.ack(1, 176, *px4_mode_params("OFFBOARD")).result == ACCEPTED
        # The mode shows in the next 1 Hz heartbeat; keep streaming meanwhile, as a real client
        # must (at speedup 4 the 1 s offboard-loss timeout is 0.25 s of wall time).
        hb = _stream_velocity(c, 1, (2.0, 0.0, 0.0), 0, timeout_s=2.0,
                              until=lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1)
        assert _mode(hb) == "OFFBOARD"
        x0 = _local(c).x
        lp = _stream_velocity(c, 1, (2.0, 0.0, 0.0), 0,
                              until=lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.x - x0 > 3.0)
        assert lp.vx > 1.5 and abs(lp.y) < 0.3
        # Offboard loss: stop streaming; after COM_OF_LOSS_T (1 s) PX4 switches to COM_OBL_RC_ACT's
        # mode, position control by default, even without RC (as PX4 SIH does), and holds there.
        text = c.wait(lambda m: m.get_type() == "STATUSTEXT" and "offboard" in m.text.lower(), 5.0)
        assert text.severity <= 2
        hb = c.wait(lambda m: m.get_type() == "HEARTBEAT", 1.0)
        assert _mode(hb) == "POSCTL"
        # When, in the vehicle's own time: last setpoint received -> failsafe (exact to a physics step).
        ap = mock.autopilot()
        t_last = mock.call(lambda: ap._setpoint.stamp_s)
        t_fs = mock.call(lambda: [t for t, _, txt in ap.events if "offboard" in txt.lower()][-1])
        assert 1.0 < t_fs - t_last <= 1.0 + 0.011
        # It brakes: speed decays.
        c.collect(1.0)
        assert abs(_local(c).vx) < 0.5
        # Land, land detector, auto-disarm.
        assert c.ack(1, 21).result == ACCEPTED
        assert _mode(c.heartbeat_from(1, 0.5)) == "AUTO.LAND"
        c.wait(lambda m: m.get_type() == "EXTENDED_SYS_STATE" and m.landed_state == 4, 2.0)
        hb = c.wait(lambda m: m.get_type() == "HEARTBEAT" and not m.base_mode & pf.MAV_MODE_FLAG_SAFETY_ARMED, 15.0)
        assert c.wait("EXTENDED_SYS_STATE").landed_state == 1
        assert abs(_local(c).z) < 0.05
        c.close()


def test_px4_offboard_loss_action_parameter_changes_behaviour():
    """COM_OBL_RC_ACT = 4 (Land): the failsafe now lands instead of holding."""
    # No lost first ARM ACK here: this one-threaded client cannot stream setpoints while it waits
    # for an ACK, so a resend would make it lose offboard before the test is about offboard loss.
    with start_mock("--param", "COM_OBL_RC_ACT=4", "--param", "COM_OF_LOSS_T=1.5", "--first-ack-loss", "0",
                    speedup=2.0) as mock:
        c = mock.client()
        c.wait("HOME_POSITION", 5.0)
        _stream_velocity(c, 1, (0.0, 0.0, -1.0), 5)
        assert c.ack(1, 176, *px4_mode_params("OFFBOARD")).result == ACCEPTED
        assert c.ack(1, 400, 1).result == ACCEPTED  # arming in offboard needs the stream: it is there
        # offboard takeoff by climbing
        _stream_velocity(c, 1, (0.0, 0.0, -1.5), 0, until=lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.z < -2.0)
        hb = c.wait(lambda m: m.get_type() == "HEARTBEAT" and _mode(m) != "OFFBOARD", 4.0)
        assert _mode(hb) == "AUTO.LAND"
        ap = mock.autopilot()
        t_last = mock.call(lambda: ap._setpoint.stamp_s)
        t_fs = mock.call(lambda: [t for t, _, txt in ap.events if "offboard" in txt.lower()][-1])
        assert 1.5 < t_fs - t_last <= 1.5 + 0.011  # COM_OF_LOSS_T = 1.5
        c.close()


def test_px4_auto_disarm_when_armed_without_takeoff():
    with start_mock("--param", "COM_DISARM_PRFLT=2", speedup=5.0) as mock:
        c = mock.client()
        c.wait("HOME_POSITION", 5.0)
        assert c.ack(1, 400, 1).result == ACCEPTED
        armed = c.wait(lambda m: m.get_type() == "SYS_STATUS")  # a timestamped point after arming
        t_arm = _local(c).time_boot_ms
        c.wait(lambda m: m.get_type() == "HEARTBEAT" and not m.base_mode & pf.MAV_MODE_FLAG_SAFETY_ARMED, 6.0)
        t_dis = _local(c).time_boot_ms
        assert 1.5 <= (t_dis - t_arm) / 1000.0 <= 3.0
        assert armed is not None
        c.close()


def test_ardupilot_guided_takeoff_velocity_and_guid_timeout_brake():
    ap = pf.ARDUPILOT
    with start_mock(profile="ardupilot", speedup=4.0) as mock:
        c = mock.client(streams=ARDUPILOT_STREAMS)
        hb = c.heartbeat_from(1)
        assert hb.autopilot == pf.MAV_AUTOPILOT_ARDUPILOTMEGA and _mode(hb, ap) == "STABILIZE"
        c.wait("HOME_POSITION", 5.0)
        # Takeoff only when armed in GUIDED.
        assert c.ack(1, 176, *ap.set_mode_params("GUIDED")).result == ACCEPTED
        assert _mode(c.heartbeat_from(1, 0.5), ap) == "GUIDED"
        assert c.ack(1, 22, 0, 0, 0, 0, 0, 0, 4.0).result == FAILED  # not armed
        assert c.ack(1, 400, 1).result == ACCEPTED
        # Setpoints before takeoff do nothing (the vehicle stays on the ground).
        _stream_velocity(c, 1, (1.0, 0.0, -1.0), 10)
        assert abs(_local(c).z) < 0.05
        assert c.ack(1, 22, 0, 0, 0, 0, 0, 0, 4.0).result == ACCEPTED
        c.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.z < -3.6, 10.0)
        hb = c.heartbeat_from(1)
        assert _mode(hb, ap) == "GUIDED"  # ArduPilot stays in GUIDED after the takeoff
        c.collect(0.5)
        # One velocity target east, then silence: it flies on for GUID_TIMEOUT (3 s), then brakes.
        _velocity(c, 1, 0.0, 2.0, 0.0)
        fast = c.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.vy > 1.5, 3.0)
        slow = c.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.vy < 0.3, 6.0)
        assert (slow.time_boot_ms - fast.time_boot_ms) / 1000.0 > 1.5  # it flew on for a while, then braked
        ap_ = mock.autopilot()
        t_sp = mock.call(lambda: ap_._setpoint.stamp_s)
        t_brake = mock.call(lambda: [t for t, _, txt in ap_.events if "timed out" in txt][-1])
        assert 3.0 < t_brake - t_sp <= 3.0 + 0.011  # GUID_TIMEOUT, exact to a physics step
        assert _mode(c.heartbeat_from(1), ap) == "GUIDED"  # braked and hovering, still GUIDED
        # Land; ArduPilot disarms once the land detector triggers.
        assert c.ack(1, 21).result == ACCEPTED
        assert _mode(c.heartbeat_from(1, 0.5), ap) == "LAND"
        c.wait(lambda m: m.get_type() == "HEARTBEAT" and not m.base_mode & pf.MAV_MODE_FLAG_SAFETY_ARMED, 20.0)
        c.close()


def test_ardupilot_setpoints_ignored_outside_guided():
    ap = pf.ARDUPILOT
    with start_mock(profile="ardupilot", speedup=4.0) as mock:
        c = mock.client(streams=ARDUPILOT_STREAMS)
        c.wait("HOME_POSITION", 5.0)
        assert c.ack(1, 176, *ap.set_mode_params("GUIDED")).result == ACCEPTED
        assert c.ack(1, 400, 1).result == ACCEPTED
        assert c.ack(1, 22, 0, 0, 0, 0, 0, 0, 3.0).result == ACCEPTED
        c.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.z < -2.6, 10.0)
        assert c.ack(1, 176, *ap.set_mode_params("LOITER")).result == ACCEPTED
        c.collect(0.5)
        x0 = _local(c).x
        _stream_velocity(c, 1, (3.0, 0.0, 0.0), 30)
        assert abs(_local(c).x - x0) < 0.3
        assert mock.call(lambda: mock.autopilot().counters.setpoints_inactive) >= 25
        c.close()


def test_two_clients_and_default_remote_both_get_the_stream():
    from mavclient import MavClient

    gcs = MavClient()
    with start_mock("--remote-port-base", str(gcs.port - 1), speedup=2.0) as mock:
        # gcs never sends: it gets the stream as the default remote (127.0.0.1:B+N).
        assert gcs.heartbeat_from(1).autopilot == pf.MAV_AUTOPILOT_PX4
        agent = mock.client(compid=191)
        assert agent.heartbeat_from(1).autopilot == pf.MAV_AUTOPILOT_PX4
        assert messages_of(gcs.collect(0.3), "ATTITUDE") and messages_of(agent.collect(0.3), "ATTITUDE")
        # A reply goes to everyone; the ACK names who asked.
        ack = agent.ack(1, 512, 148)
        assert ack.target_system == 255 and ack.target_component == 191
        assert gcs.wait("AUTOPILOT_VERSION").uid == agent.wait("AUTOPILOT_VERSION").uid
        agent.close()
    gcs.close()


def test_count_serves_distinct_vehicles_with_unique_uids():
    with start_mock(count=3, speedup=2.0) as mock:
        uids = set()
        positions = set()
        for vid in (1, 2, 3):
            c = mock.client(vid)
            assert c.heartbeat_from(vid).get_srcSystem() == vid
            assert c.ack(vid, 512, 148).result == ACCEPTED
            uids.add(c.wait("AUTOPILOT_VERSION").uid)
            gp = c.wait("GLOBAL_POSITION_INT", 5.0)
            positions.add((gp.lat, gp.lon))
            # LOCAL_POSITION_NED is relative to each vehicle's own origin: all start at ~0.
            lp = c.wait("LOCAL_POSITION_NED")
            assert math.hypot(lp.x, lp.y) < 0.01
            c.close()
        assert len(uids) == 3 and len(positions) == 3
