"""Every command the mock handles, over real UDP with a pymavlink-codec client, with its ACK;
the mode in the next heartbeat; parameter round trips; measured stream rates after
SET_MESSAGE_INTERVAL; mission/ping/timesync; and bad input that must change nothing."""

from __future__ import annotations


import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from agent.fc import profiles as pf
from mavclient import ARDUPILOT_STREAMS, NAN, messages_of, px4_mode_params, start_mock

pytestmark = pytest.mark.protocol

ACCEPTED, TEMP_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4


def _mode(hb, profile=pf.PX4):
    return profile.decode_custom_mode(hb.custom_mode)


def _fly_up(c, profile=pf.PX4, alt_m=3.0):
    c.wait("HOME_POSITION", 5.0)
    if profile is pf.ARDUPILOT:
        assert c.ack(1, 176, *profile.set_mode_params("GUIDED")).result == ACCEPTED
    assert c.ack(1, 400, 1).result == ACCEPTED
    home_amsl = c.wait("HOME_POSITION", 3.0).altitude / 1000.0 if profile is pf.PX4 else 0.0
    assert c.ack(1, 22, *profile.takeoff_command_params(alt_m, home_amsl)).result == ACCEPTED
    c.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.z < -(alt_m - 0.4), 10.0)


def test_every_command_acked_over_udp_px4():
    with start_mock(speedup=4.0) as mock:
        c = mock.client()
        c.wait("HOME_POSITION", 5.0)
        # REQUEST_MESSAGE, legacy capability and home requests, GET/SET_MESSAGE_INTERVAL.
        assert c.ack(1, 512, 148).result == ACCEPTED and c.wait("AUTOPILOT_VERSION", 1.0).uid
        assert c.ack(1, 520, 1).result == ACCEPTED and c.wait("AUTOPILOT_VERSION", 1.0)
        assert c.ack(1, 410).result == ACCEPTED and c.wait("HOME_POSITION", 1.0)
        assert c.ack(1, 511, 30, 50_000).result == ACCEPTED  # ATTITUDE at 20 Hz
        assert c.ack(1, 510, 30).result == ACCEPTED and c.wait("MESSAGE_INTERVAL", 1.0).interval_us == 50_000
        assert c.ack(1, 512, 9999).result == DENIED
        assert c.ack(1, 42424).result == UNSUPPORTED
        # DO_SET_MODE: the mode shows in the very next heartbeat.
        assert c.ack(1, 176, *px4_mode_params("AUTO.LOITER")).result == ACCEPTED
        assert c.ack(1, 176, *px4_mode_params("POSCTL")).result == TEMP_REJECTED
        # Arm (COMMAND_INT path too), takeoff, DO_CHANGE_SPEED, DO_REPOSITION, RTL, LAND, disarm.
        assert c.command_int(1, 400, 0, 1).result == ACCEPTED
        assert c.heartbeat_from(1, 0.5).base_mode & pf.MAV_MODE_FLAG_SAFETY_ARMED
        assert c.ack(1, 22, NAN, 0, 0, NAN, NAN, NAN, NAN).result == ACCEPTED
        assert _mode(c.heartbeat_from(1, 0.5)) == "AUTO.TAKEOFF"
        c.wait(lambda m: m.get_type() == "HEARTBEAT" and _mode(m) == "AUTO.LOITER", 10.0)
        assert c.ack(1, 178, 1, 3.0, -1).result == ACCEPTED
        gp = c.wait("GLOBAL_POSITION_INT")
        lat, lon = gp.lat + 900, gp.lon  # ~10 m north
        ack = c.command_int(1, 192, 6, -1, 1, 0, NAN, lat, lon, 4.0)  # GLOBAL_RELATIVE_ALT_INT
        assert ack.result == ACCEPTED
        c.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.vx > 1.0, 3.0)
        fast = max(m.vx for m in messages_of(c.collect(2.0), "LOCAL_POSITION_NED"))
        assert fast <= 3.1  # DO_CHANGE_SPEED 3 m/s holds
        assert c.ack(1, 400, 0).result == TEMP_REJECTED  # disarm in the air refused
        assert c.ack(1, 246, 1).result == DENIED  # reboot while armed refused
        assert c.ack(1, 20).result == ACCEPTED
        assert _mode(c.heartbeat_from(1, 0.5)) == "AUTO.RTL"
        assert c.ack(1, 21).result == ACCEPTED
        assert _mode(c.heartbeat_from(1, 0.5)) == "AUTO.LAND"
        c.wait(lambda m: m.get_type() == "HEARTBEAT" and not m.base_mode & pf.MAV_MODE_FLAG_SAFETY_ARMED, 20.0)
        # Reboot: ACK, silence, then a new boot (time_boot_ms restarts).
        uptime_ms = c.wait("ATTITUDE").time_boot_ms
        assert uptime_ms > 5000
        assert c.ack(1, 246, 1).result == ACCEPTED
        att = c.wait("ATTITUDE", 3.0)
        assert att.time_boot_ms < 1000  # a fresh boot
        assert c.ack(1, 400, 1).result == TEMP_REJECTED  # and its start-up period again
        c.close()


def test_retry_with_confirmation_is_reacked_not_reapplied():
    # No simulated first-ACK loss: the one retry counted must be this test's own, not the client's
    # resend after the ARM ACK the PX4 profile loses with p 0.25 (seen once in a CI run: 2 retries).
    with start_mock("--first-ack-loss", "0", speedup=2.0) as mock:
        c = mock.client()
        c.wait("HOME_POSITION", 5.0)
        a1 = c.ack(1, 400, 1, confirmation=0)
        a2 = c.ack(1, 400, 1, confirmation=1)
        assert a1.result == a2.result == ACCEPTED
        assert mock.call(lambda: mock.autopilot().counters.commands_retried) == 1
        c.close()


def test_legacy_set_mode_and_request_data_stream_ardupilot():
    ap = pf.ARDUPILOT
    with start_mock(profile="ardupilot", speedup=2.0) as mock:
        c = mock.client(streams=ARDUPILOT_STREAMS)
        c.wait("HOME_POSITION", 5.0)
        c.send(mavlink2.MAVLink_set_mode_message(1, 1, ap.encode_custom_mode("GUIDED")))
        ack = c.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == 11, 2.0)
        assert ack.result == ACCEPTED and _mode(c.heartbeat_from(1, 0.5), ap) == "GUIDED"
        c.send(mavlink2.MAVLink_request_data_stream_message(1, 1, 10, 5, 1))  # EXTRA1 (attitude) at 5 Hz
        c.collect(0.5)
        msgs = c.collect(2.0)
        att = messages_of(msgs, "ATTITUDE")
        span_s = (att[-1].time_boot_ms - att[0].time_boot_ms) / 1000.0
        assert (len(att) - 1) / span_s == pytest.approx(5.0, rel=0.15)
        c.close()


@pytest.mark.parametrize("profile", ["px4", "ardupilot"])
def test_param_round_trips_over_udp(profile):
    prof = pf.profile_named(profile)
    with start_mock(profile=profile, speedup=2.0) as mock:
        c = mock.client()
        c.send(mavlink2.MAVLink_param_request_list_message(1, 1))
        first = c.wait("PARAM_VALUE", 2.0)
        values = {first.param_id: first}
        while len(values) < first.param_count:
            m = c.wait("PARAM_VALUE", 2.0)
            values[m.param_id] = m
        sysid = values[prof.params.system_id]
        assert prof.decode_param_value(sysid.param_value, sysid.param_type) == 1
        name = prof.params.max_speed_xy
        new = 4.0 / prof.params.speed_unit_scale
        c.send(mavlink2.MAVLink_param_set_message(1, 1, name.encode(), new, pf.MAV_PARAM_TYPE_REAL32))
        echo = c.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name, 2.0)
        assert echo.param_value == pytest.approx(new)
        c.send(mavlink2.MAVLink_param_request_read_message(1, 1, name.encode(), -1))
        assert c.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name, 2.0).param_value == pytest.approx(new)
        assert mock.call(lambda: mock.server.world.vehicles[1].params.max_speed_xy_m_s) == pytest.approx(4.0)
        c.close()


def test_set_message_interval_changes_measured_rate():
    with start_mock(speedup=1.0) as mock:
        c = mock.client()
        c.wait("HOME_POSITION", 5.0)

        def measured(name, seconds):
            c.collect(0.2)
            msgs = messages_of(c.collect(seconds), name)
            span = (msgs[-1].time_boot_ms - msgs[0].time_boot_ms) / 1000.0
            return (len(msgs) - 1) / span

        assert measured("GLOBAL_POSITION_INT", 1.5) == pytest.approx(30.0, rel=0.15)
        assert c.ack(1, 511, 33, 10_000).result == ACCEPTED  # 100 Hz
        assert measured("GLOBAL_POSITION_INT", 1.5) == pytest.approx(100.0, rel=0.15)
        assert c.ack(1, 511, 33, 200_000).result == ACCEPTED  # 5 Hz
        assert measured("GLOBAL_POSITION_INT", 2.0) == pytest.approx(5.0, rel=0.15)
        assert c.ack(1, 511, 33, -1).result == ACCEPTED
        c.collect(0.2)
        assert not messages_of(c.collect(0.6), "GLOBAL_POSITION_INT")
        c.close()


def test_mission_ping_timesync_answered():
    with start_mock(speedup=2.0) as mock:
        c = mock.client()
        c.send(mavlink2.MAVLink_mission_request_list_message(1, 1, 0))
        mc = c.wait("MISSION_COUNT", 2.0)
        assert mc.count == 0 and mc.target_system == 255
        c.send(mavlink2.MAVLink_ping_message(42, 9, 0, 0))
        ping = c.wait("PING", 2.0)
        assert (ping.time_usec, ping.seq, ping.target_system) == (42, 9, 255)
        c.send(mavlink2.MAVLink_timesync_message(0, 777))
        ts = c.wait(lambda m: m.get_type() == "TIMESYNC" and m.ts1 == 777, 2.0)
        assert ts.tc1 > 0
        assert c.wait("SYSTEM_TIME", 3.0).time_unix_usec > 0
        c.close()


def test_bad_input_is_dropped_counted_and_changes_nothing():
    with start_mock(speedup=2.0) as mock:
        c = mock.client()
        c.wait("HOME_POSITION", 5.0)
        good = mavlink2.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(c.mav)
        corrupt = bytearray(good)
        corrupt[-1] ^= 0xFF  # bad CRC
        c.send_raw(b"\x00garbage\xff" * 20)
        c.send_raw(bytes(corrupt))
        c.send_raw(good[:8])  # truncated
        c.send_raw(b"")
        c.send_raw(bytes(range(256)) * 4)
        c.command_long(2, 400, 1)  # another system's command
        c.command_long(1, 400, NAN)  # NaN: DENIED
        c.send(mavlink2.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, 1, pf.TYPEMASK_VELOCITY_ONLY, 0, 0, 0, NAN, 0, 0, 0, 0, 0, 0, 0))
        c.send(mavlink2.MAVLink_param_set_message(1, 1, b"MPC_XY_VEL_MAX", NAN, pf.MAV_PARAM_TYPE_REAL32))
        nack = c.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == 400, 2.0)
        assert nack.result == DENIED
        c.collect(0.5)
        hb = c.heartbeat_from(1, 2.0)
        assert not hb.base_mode & pf.MAV_MODE_FLAG_SAFETY_ARMED
        counters = mock.call(lambda: mock.server.counters()[1])
        assert counters["bad_frames"] >= 2
        assert counters["truncated_frames"] >= 1
        assert counters["ignored_other_target"] >= 1
        assert counters["invalid_fields"] >= 3
        assert mock.call(lambda: mock.server.world.vehicles[1].params.max_speed_xy_m_s) == 12.0
        # still alive and obeying
        assert c.ack(1, 400, 1).result == ACCEPTED
        c.close()


def test_link_faults_drop_and_loss():
    # Link down from 1 s to 3 s of simulation (speedup 2: 0.5-1.5 s wall).
    with start_mock("--fault-link-drop", "1:2", speedup=2.0) as mock:
        c = mock.client()
        stamps: list[int] = []
        for _ in range(300):  # until the vehicle's clock passes 4 s; keep beating so we stay a client
            c.heartbeat()
            stamps += [m.time_boot_ms for m in messages_of(c.collect(0.1), "ATTITUDE")]
            if stamps and stamps[-1] > 4000:
                break
        gaps = [(a, b) for a, b in zip(stamps, stamps[1:]) if b - a > 500]
        assert len(gaps) == 1, gaps
        before, after = gaps[0]
        assert 900 <= before <= 1000 and 3000 <= after <= 3100  # nothing from 1 s to 3 s
        assert mock.call(lambda: mock.server.counters()[1]["dropped_link_down"]) > 0
        c.close()
    with start_mock("--fault-loss-down", "0.5", "--seed", "1", speedup=1.0) as mock:
        c = mock.client()
        c.wait("HOME_POSITION", 5.0)
        msgs = []
        for _ in range(40):  # until ~150 datagrams went out (a loaded machine runs the sim slowly)
            msgs += c.collect(0.5)
            counters = mock.call(lambda: mock.server.counters()[1])
            sent, lost = counters["datagrams_out"], counters["dropped_down_loss"]
            if sent + lost >= 150:
                break
        assert sent + lost >= 150 and 0.35 < lost / (sent + lost) < 0.65  # about half is dropped
        # What arrives is a thinned stream: gaps in the per-message sequence numbers.
        seqs = [m.get_seq() for m in msgs]
        gaps = sum(1 for a, b in zip(seqs, seqs[1:]) if (b - a) % 256 != 1)
        assert gaps >= 10  # each lost datagram leaves a gap
        c.close()


def test_latency_fault_delays_replies():
    import time as _time

    def rtt(mock_args):
        with start_mock(*mock_args, speedup=1.0) as mock:
            c = mock.client()
            c.wait("HEARTBEAT", 3.0)
            samples = []
            for seq in range(5):
                t0 = _time.monotonic()
                c.send(mavlink2.MAVLink_ping_message(seq, seq, 0, 0))
                c.wait(lambda m: m.get_type() == "PING" and m.seq == seq, 3.0)
                samples.append(_time.monotonic() - t0)
            c.close()
            return sorted(samples)[len(samples) // 2]

    assert rtt(["--fault-latency-ms", "150"]) >= 0.29  # 150 ms each way
    assert rtt([]) < 0.25


def test_signing_key_refuses_unsigned_and_serves_signed(tmp_path):
    from agent.fc.signing import enable_signing

    key = bytes(range(32))
    key_file = tmp_path / "key"
    key_file.write_text(key.hex())
    key_file.chmod(0o600)
    with start_mock("--signing-key-file", str(key_file), speedup=2.0) as mock:
        plain = mock.client()
        plain.command_long(1, 512, 148)
        signed = mock.client()
        enable_signing(signed.mav, key, link_id=1)
        signed.heartbeat()
        assert signed.ack(1, 512, 148).result == ACCEPTED
        frame = signed.wait("AUTOPILOT_VERSION", 2.0)
        assert frame is not None
        counters = mock.call(lambda: mock.server.counters()[1])
        assert counters["unsigned_rejected"] >= 2 and counters["good_signed"] >= 2
        assert counters["commands_in"] == 1  # only the signed one reached the autopilot
        plain.close()
        signed.close()
