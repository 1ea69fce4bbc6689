"""FlightController against a pymavlink fake autopilot on a real UDP socket (the unit-test boundary)."""

from __future__ import annotations

import asyncio
import logging

import numpy as np
import pytest
from _fc_fake_autopilot import FakeAutopilot, async_test, mavlink, until

from agent.fc import profiles as pf
from agent.fc.client import CommandError, CommandTimeout, FlightController, FlightControllerError, NotReadyError


async def _connect(profile=pf.PX4, **kw) -> tuple[FlightController, FakeAutopilot]:
    kw.setdefault("command_timeout_s", 0.1)
    kw.setdefault("command_retries", 3)
    kw.setdefault("ready_hold_s", 0.0)
    fc = FlightController("udpin:127.0.0.1:0", **kw)
    await fc.start()
    ap = FakeAutopilot(profile, sysid=4, hb_period_s=0.03)
    await ap.start(fc.link.transport.local_address[1])
    await fc.wait_connected(timeout_s=2.0)
    return fc, ap


async def _done(fc: FlightController, ap: FakeAutopilot) -> None:
    ap.close()
    await fc.close()


@async_test
async def test_profile_resolved_from_heartbeat() -> None:
    for profile in (pf.PX4, pf.ARDUPILOT):
        fc, ap = await _connect(profile)
        assert fc.profile is profile
        await until(lambda: fc.mode == ap.mode, what="mode decoded")
        await _done(fc, ap)


@async_test
async def test_wait_connected_times_out_with_a_clear_message_and_logs_while_waiting(caplog) -> None:
    fc = FlightController("udpin:127.0.0.1:0", wait_log_period_s=0.05)
    await fc.start()
    with caplog.at_level(logging.WARNING, logger="agent.fc.client"):
        with pytest.raises(FlightControllerError, match="no heartbeat from a flight controller at udpin"):
            await fc.wait_connected(timeout_s=0.3)
    assert any("waiting for flight controller at udpin:127.0.0.1:0" in r.getMessage() for r in caplog.records)
    await fc.close()


@async_test
async def test_command_retried_with_confirmation_counting() -> None:
    fc, ap = await _connect()
    ap.ignore_first_n[mavlink.MAV_CMD_DO_SET_HOME] = 2
    result = await fc.command_long(mavlink.MAV_CMD_DO_SET_HOME, (1,))
    assert result == mavlink.MAV_RESULT_ACCEPTED
    assert [m.confirmation for m in ap.commands(mavlink.MAV_CMD_DO_SET_HOME)] == [0, 1, 2]
    assert fc.counters["cmd_retries"] == 2
    await _done(fc, ap)


@async_test
async def test_command_without_ack_times_out_after_all_retries() -> None:
    fc, ap = await _connect(command_retries=2)
    ap.never_ack.add(mavlink.MAV_CMD_DO_SET_HOME)
    with pytest.raises(CommandTimeout, match="no ACK after 3 tries"):
        await fc.command_long(mavlink.MAV_CMD_DO_SET_HOME, (1,))
    assert len(ap.commands(mavlink.MAV_CMD_DO_SET_HOME)) == 3
    assert fc.counters["cmd_timeouts"] == 1
    await _done(fc, ap)


@async_test
async def test_in_progress_keeps_waiting_without_resending() -> None:
    # Final ACK comes 0.25 s after the first, well past the 0.1 s per-try timeout.
    fc, ap = await _connect()
    ap.in_progress_first.add(mavlink.MAV_CMD_DO_SET_HOME)
    result = await fc.command_long(mavlink.MAV_CMD_DO_SET_HOME, (1,))
    assert result == mavlink.MAV_RESULT_ACCEPTED
    assert len(ap.commands(mavlink.MAV_CMD_DO_SET_HOME)) == 1
    assert fc.counters["cmd_in_progress"] >= 2
    await _done(fc, ap)


@async_test
async def test_denied_result_is_returned_not_retried() -> None:
    fc, ap = await _connect()
    ap.results[mavlink.MAV_CMD_DO_SET_HOME] = mavlink.MAV_RESULT_DENIED
    assert await fc.command_long(mavlink.MAV_CMD_DO_SET_HOME, (1,)) == mavlink.MAV_RESULT_DENIED
    assert len(ap.commands(mavlink.MAV_CMD_DO_SET_HOME)) == 1
    await _done(fc, ap)


@async_test
async def test_set_mode_confirmed_from_heartbeats_and_retried_after_silent_revert() -> None:
    fc, ap = await _connect(pf.ARDUPILOT)
    ap.revert_mode_times = 1  # ACK GUIDED once but stay in STABILIZE (ArduPilot early boot)
    await fc.set_mode("GUIDED")
    assert ap.mode == "GUIDED" and fc.mode == "GUIDED"
    sent = ap.commands(mavlink.MAV_CMD_DO_SET_MODE)
    assert len(sent) == 2
    assert (sent[-1].param1, sent[-1].param2) == pf.ARDUPILOT.set_mode_params("GUIDED")[:2]
    assert fc.counters["mode_retries"] == 1
    await _done(fc, ap)


@async_test
async def test_set_mode_refused_raises_with_the_result() -> None:
    fc, ap = await _connect()
    ap.results[mavlink.MAV_CMD_DO_SET_MODE] = mavlink.MAV_RESULT_DENIED
    with pytest.raises(CommandError, match="DENIED"):
        await fc.set_mode("OFFBOARD")
    with pytest.raises(ValueError, match="unknown flight mode"):
        await fc.set_mode("GUIDED")  # not a PX4 mode
    await _done(fc, ap)


@async_test
async def test_arm_waits_for_readiness_and_is_confirmed() -> None:
    fc, ap = await _connect()
    with pytest.raises(NotReadyError, match="3D GPS fix"):
        await fc.arm()
    assert not ap.commands(mavlink.MAV_CMD_COMPONENT_ARM_DISARM)
    with pytest.raises(NotReadyError, match="not ready after"):
        await fc.wait_ready(timeout_s=0.2)
    assert ap.commands(mavlink.MAV_CMD_REQUEST_MESSAGE)  # asked for HOME_POSITION
    ap.send_telemetry()
    await fc.wait_ready(timeout_s=2.0)
    assert fc.ready
    await fc.arm()
    assert ap.armed and fc.armed
    await fc.disarm()
    assert not ap.armed and not fc.armed
    await _done(fc, ap)


@async_test
async def test_velocity_setpoint_frame_mask_and_bad_input() -> None:
    fc, ap = await _connect(pf.ARDUPILOT)
    fc.send_velocity_ned([1.0, -2.0, 0.5])
    await until(lambda: any(m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" for m in ap.received))
    sp = [m for m in ap.received if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"][-1]
    assert sp.coordinate_frame == mavlink.MAV_FRAME_LOCAL_NED
    assert sp.type_mask == pf.ARDUPILOT.velocity_type_mask
    assert (sp.vx, sp.vy, sp.vz) == (1.0, -2.0, 0.5)
    assert (sp.target_system, sp.target_component) == (4, 1)
    with pytest.raises(ValueError, match="finite"):
        fc.send_velocity_ned([np.nan, 0, 0])
    with pytest.raises(ValueError, match="3 finite"):
        fc.send_velocity_ned([1.0, 2.0])
    await _done(fc, ap)


@async_test
async def test_offboard_keepalive_sends_zero_never_the_stale_command_and_stops_after_max() -> None:
    fc, ap = await _connect(pf.PX4, offboard_prime_s=0.2, keepalive_max_s=0.6)
    await fc.start_offboard()
    assert ap.mode == "OFFBOARD"
    first = [m for m in ap.received if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    assert len(first) >= 2  # primed before the mode switch, as PX4 requires
    fc.send_velocity_ned([2.0, 0.0, 0.0])
    n_before = len(ap.received)
    await asyncio.sleep(0.3)
    later = [m for m in ap.received[n_before:] if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    # our one command, then only zero-velocity keep-alives: the 2 m/s is never repeated
    assert [(m.vx, m.vy, m.vz) for m in later[:1]] == [(2.0, 0.0, 0.0)]
    assert len(later) >= 3 and all((m.vx, m.vy, m.vz) == (0.0, 0.0, 0.0) for m in later[1:])
    await asyncio.sleep(0.6)  # past keepalive_max_s of silence: the autopilot's failsafe's turn
    n_quiet = len([m for m in ap.received if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"])
    await asyncio.sleep(0.2)
    assert len([m for m in ap.received if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]) == n_quiet
    await _done(fc, ap)


def _interval_requests(ap: FakeAutopilot) -> dict[int, float]:
    return {int(m.param1): m.param2 for m in ap.commands(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL)}


@async_test
async def test_streams_requested_as_soon_as_the_autopilot_is_known() -> None:
    # ArduCopter streams nothing until asked: the requests must not wait for readiness.
    fc, ap = await _connect(pf.ARDUPILOT, telemetry_rate_hz=40.0)
    wanted = {getattr(mavlink, f"MAVLINK_MSG_ID_{n}") for n in (
        "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "ATTITUDE", "EXTENDED_SYS_STATE", "SYS_STATUS", "GPS_RAW_INT",
        "HOME_POSITION", "EKF_STATUS_REPORT")}
    await until(lambda: wanted <= set(_interval_requests(ap)), what="every stream requested")
    assert _interval_requests(ap)[mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT] == pytest.approx(25_000)
    assert fc.counters["stream_requests"] >= len(wanted)
    await _done(fc, ap)


@async_test
async def test_refused_message_interval_falls_back_to_request_data_stream() -> None:
    fc, ap = await _connect(pf.ARDUPILOT)
    ap.results[mavlink.MAV_CMD_SET_MESSAGE_INTERVAL] = mavlink.MAV_RESULT_UNSUPPORTED
    await until(lambda: {6, 2, 10, 12} <= {m.req_stream_id for m in ap.received if m.get_type() == "REQUEST_DATA_STREAM"},
                timeout_s=10.0, what="data streams requested")
    pos = [m for m in ap.received if m.get_type() == "REQUEST_DATA_STREAM" and m.req_stream_id == 6][0]
    assert pos.start_stop == 1 and pos.req_message_rate == 50  # the group's fastest message
    await _done(fc, ap)


@async_test
async def test_stream_set_to_a_new_rate_is_requested_again() -> None:
    fc, ap = await _connect()
    await until(lambda: mavlink.MAVLINK_MSG_ID_ATTITUDE in _interval_requests(ap), what="first requests")
    fc.set_stream_rates({"ATTITUDE": 20.0})
    await until(lambda: _interval_requests(ap)[mavlink.MAVLINK_MSG_ID_ATTITUDE] == pytest.approx(50_000),
                what="new rate requested")
    with pytest.raises(ValueError, match="unknown MAVLink message"):
        fc.set_stream_rates({"NO_SUCH_MESSAGE": 1.0})
    with pytest.raises(ValueError, match="stream rate for ATTITUDE"):
        fc.set_stream_rates({"ATTITUDE": 1e-4})  # param2 1e10 us: would crash ArduCopter
    await _done(fc, ap)


def test_a_telemetry_rate_that_could_crash_arducopter_is_refused_at_construction() -> None:
    with pytest.raises(ValueError, match="telemetry_rate_hz"):
        FlightController("udpin:127.0.0.1:0", telemetry_rate_hz=1e-4)


@async_test
async def test_ready_only_after_the_checks_held_and_estimator_is_good() -> None:
    fc, ap = await _connect(pf.ARDUPILOT, ready_hold_s=0.4)
    ap.stream_telemetry(0.05)
    ap.send_ekf_status(0xA7)  # ArduCopter before its EKF uses GPS: constant-position mode
    with pytest.raises(NotReadyError, match="EKF using GPS"):
        await fc.wait_ready(timeout_s=0.5)
    ap.send_ekf_status(0x33F)
    t0 = asyncio.get_running_loop().time()
    await fc.wait_ready(timeout_s=3.0)
    assert asyncio.get_running_loop().time() - t0 >= 0.35  # held, not just seen
    ap.send_ekf_status(0xA7)
    await until(lambda: not fc.ready, what="not ready once the EKF drops GPS")
    assert fc.ready_gate.flaps >= 1
    await _done(fc, ap)


@async_test
async def test_refused_arm_is_retried_within_the_startup_window() -> None:
    fc, ap = await _connect(pf.ARDUPILOT)
    ap.stream_telemetry(0.05)
    ap.send_ekf_status(0x33F)
    await fc.wait_ready(timeout_s=3.0)
    ap.refuse_first_n[mavlink.MAV_CMD_COMPONENT_ARM_DISARM] = (1, mavlink.MAV_RESULT_FAILED)
    said: list[str] = []
    loop = asyncio.get_running_loop()
    # The fake never climbs, so each takeoff times out and is tried again until the window
    # closes; what matters is that the arm refusal was retried, not raised.
    fc.takeoff_timeout_s = 0.3
    with pytest.raises(FlightControllerError, match="not reached"):
        await fc.takeoff(5.0, retry_until_s=fc._clock() + 4.0, on_retry=said.append)
    assert len(ap.commands(mavlink.MAV_CMD_COMPONENT_ARM_DISARM)) >= 2
    assert ap.commands(mavlink.MAV_CMD_NAV_TAKEOFF)
    assert fc.counters["startup_retries"] >= 1 and "start-up window" in said[0]
    # past the window, a refusal is an error at once
    ap.armed = False
    ap.refuse_first_n[mavlink.MAV_CMD_COMPONENT_ARM_DISARM] = (10, mavlink.MAV_RESULT_FAILED)
    t0 = loop.time()
    with pytest.raises(CommandError, match="arm refused"):
        await fc.takeoff(5.0, retry_until_s=fc._clock() + 1.0)
    assert loop.time() - t0 < 1.0
    await _done(fc, ap)


@async_test
async def test_state_in_shared_frame_and_prediction_moves_forward() -> None:
    fc, ap = await _connect()
    ap.send_telemetry(rel_alt_m=5.0, vel=(1.0, 0.0, 0.0))
    await until(lambda: fc.state() is not None, what="first state")
    s = fc.state()
    # No configured origin: the home position is the origin, so the drone is 5 m up at (0, 0).
    assert np.allclose(s.pos_ned_m, [0.0, 0.0, -5.0], atol=0.02)
    p = fc.predicted_state(s.stamp_s + 0.2)
    assert p.pos_ned_m[0] == pytest.approx(s.pos_ned_m[0] + 0.2, abs=1e-9)
    assert p.horizon_s == pytest.approx(0.2)
    await _done(fc, ap)


@async_test
async def test_heartbeat_rate_independent_of_a_blocked_command() -> None:
    fc, ap = await _connect(heartbeat_period_s=0.05)
    ap.never_ack.add(mavlink.MAV_CMD_DO_SET_HOME)
    blocked = asyncio.get_running_loop().create_task(
        fc.command_long(mavlink.MAV_CMD_DO_SET_HOME, (1,), timeout_s=5.0, retries=0)
    )
    await asyncio.sleep(0.05)
    n0 = len([m for m in ap.received if m.get_type() == "HEARTBEAT"])
    t0 = asyncio.get_running_loop().time()
    await asyncio.sleep(1.0)
    elapsed = asyncio.get_running_loop().time() - t0
    n1 = len([m for m in ap.received if m.get_type() == "HEARTBEAT"])
    assert not blocked.done()  # the command is still waiting for its ACK ...
    assert n1 - n0 >= 0.6 * elapsed / 0.05  # ... and the heartbeat never paused (20 expected)
    assert fc.state() is None or fc.link_up  # reception kept running too
    assert fc.counters["autopilot_heartbeats"] > 20
    blocked.cancel()
    await _done(fc, ap)


@async_test
async def test_rates_requested_again_after_the_link_comes_back() -> None:
    fc, ap = await _connect(heartbeat_timeout_s=0.3)
    gpi = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT

    def n_gpi() -> int:
        return sum(1 for m in ap.commands(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL) if int(m.param1) == gpi)

    await until(lambda: n_gpi() == 1, what="first request")
    ap.heartbeats_on = False
    await until(lambda: not fc.link_up, what="link loss")
    assert fc.counters["link_losses"] == 1
    ap.heartbeats_on = True  # e.g. the autopilot rebooted and forgot our rates
    await until(lambda: n_gpi() == 2, what="re-request")
    assert fc.link_up
    await _done(fc, ap)


@async_test
async def test_a_stray_sender_cannot_divert_our_replies() -> None:
    fc, ap = await _connect()
    stray = FakeAutopilot(pf.PX4, sysid=200)
    stray.heartbeats_on = False
    await stray.start(fc.link.transport.local_address[1])
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    for _ in range(5):
        stray.send_raw(gcs.system_time_encode(0, 0).pack(gcs))
        await asyncio.sleep(0.01)
    n_stray = len(stray.received)
    fc.send_velocity_ned([0.0, 0.0, 0.0])
    await until(lambda: any(m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" for m in ap.received))
    await asyncio.sleep(0.1)
    assert len(stray.received) == n_stray == 0  # nothing of ours went to the stray sender
    stray.close()
    await _done(fc, ap)


@async_test
async def test_start_offboard_again_primes_again_after_the_keepalive_ran_out() -> None:
    fc, ap = await _connect(pf.PX4, offboard_prime_s=0.2, keepalive_max_s=0.3)
    await fc.start_offboard()
    await asyncio.sleep(0.5)  # keep-alive window over: silent now
    ap.mode = "AUTO.LOITER"  # e.g. the autopilot's offboard-loss failsafe
    n0 = len([m for m in ap.received if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"])
    await fc.start_offboard()
    assert ap.mode == "OFFBOARD"
    primed = [m for m in ap.received if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"][n0:]
    assert len(primed) >= 2
    await _done(fc, ap)


@async_test
async def test_autopilot_statustext_is_logged_with_its_severity(caplog) -> None:
    fc, ap = await _connect()
    with caplog.at_level(logging.INFO, logger="agent.fc.client"):
        ap.send(ap.mav.statustext_encode(mavlink.MAV_SEVERITY_CRITICAL, b"PreArm: GPS not healthy"))
        await until(lambda: any("PreArm: GPS not healthy" in r.getMessage() for r in caplog.records))
    rec = [r for r in caplog.records if "PreArm" in r.getMessage()][0]
    assert rec.levelno == logging.ERROR
    await _done(fc, ap)


@async_test
async def test_a_cancel_that_meets_an_arriving_ack_is_not_swallowed() -> None:
    # CPython 3.11's asyncio.wait_for returns the result when the awaited future completes in the
    # same step as the cancel (gh-86296): the stream keeper then ran on after close() cancelled it,
    # and close() hung. The ACK and the cancel here land in the same loop step, every time.
    fc, ap = await _connect()
    cmd = mavlink.MAV_CMD_REQUEST_MESSAGE
    ap.ignore_first_n[cmd] = 1  # the real ACK never comes: we inject it at the right moment
    for lag_steps in range(4):  # the race window is a loop step or two wide: cover each position
        task = asyncio.get_running_loop().create_task(fc.command_long(cmd, (0,), timeout_s=5.0, retries=0))
        await until(lambda: cmd in fc._ack_queues, what="command outstanding")
        ap.ignore_first_n[cmd] = 1
        ack = fc.link.mav.command_ack_encode(cmd, mavlink.MAV_RESULT_ACCEPTED)
        fc._ack_queues[cmd].put_nowait(ack)
        for _ in range(lag_steps):
            await asyncio.sleep(0)
        pending = task.cancel()  # False: it had already finished, and the result stands
        try:
            result = await task
        except asyncio.CancelledError:
            assert pending
            continue
        assert not pending, f"cancel swallowed (lag {lag_steps} steps): returned {result}"
    await _done(fc, ap)
