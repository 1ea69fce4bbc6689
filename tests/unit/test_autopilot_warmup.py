"""The mock's start-up as each real stack shows it (sitl_mock.params.WarmUp), in hand-stepped time.

What is asserted here was seen on the real binaries of ../shared/sitl (ArduCopter 4.7-dev SITL,
PX4 SIH): ArduCopter streams nothing until asked, reports a position before its EKF uses GPS,
keeps the pre-arm bit good only in modes that need no position, and reverts a mode set before it
finished booting; PX4 sometimes loses the ACK of its first ARM.
"""

from __future__ import annotations

import pytest

from agent.fc import profiles as pf
from agent.fc.telemetry import estimator_good
from autopilot_harness import Harness
from sitl_mock import params as tbl

ACCEPTED, FAILED = 0, 4
PREARM = 0x10000000
T_S = 10.0  # the mock's start-up delay in these tests (ArduCopter's real one is ~42 s)
W = tbl.ARDUPILOT_WARMUP


def _ardupilot(**kw) -> Harness:
    h = Harness(pf.ARDUPILOT, startup_delay_s=T_S, **kw)
    for msg_id in (33, 32, 1, 24, 242, 193):  # GPI, LOCAL_POSITION_NED, SYS_STATUS, GPS_RAW_INT, HOME, EKF
        assert h.ack(511, msg_id, 100_000) == ACCEPTED  # 10 Hz
    return h


def test_ardupilot_streams_only_heartbeat_until_asked() -> None:
    h = Harness(pf.ARDUPILOT, startup_delay_s=0.5)
    h.run(3.0)
    # HOME_POSITION is announced once when the home is set (ArduCopter also sent GPS_GLOBAL_ORIGIN
    # then, unasked); nothing else streams.
    assert {m.get_type() for m in h.out} <= {"HEARTBEAT", "STATUSTEXT", "HOME_POSITION"}
    assert len(h.take("HOME_POSITION")) <= 1
    assert h.ack(511, 33, 50_000) == ACCEPTED
    h.clear()
    h.run(1.0)
    assert len(h.take("GLOBAL_POSITION_INT")) == pytest.approx(20, abs=1)


def test_ardupilot_warmup_stages_in_order() -> None:
    h = _ardupilot()
    h.run(0.5 * W.gps_fix * T_S)
    gpi = h.take("GLOBAL_POSITION_INT")[-1]
    assert (gpi.lat, gpi.lon) == (0, 0)  # streamed from boot, empty until the GPS is found
    assert h.take("GPS_RAW_INT")[-1].fix_type == 0
    assert not h.take("LOCAL_POSITION_NED") and not h.take("HOME_POSITION")
    h.run(W.gps_fix * T_S)
    assert h.take("GLOBAL_POSITION_INT")[-1].lat != 0 and h.take("GPS_RAW_INT")[-1].fix_type == 6
    assert not h.take("HOME_POSITION")
    h.clear()
    h.run((W.origin - 1.5 * W.gps_fix) * T_S + 0.2)
    assert h.take("HOME_POSITION")  # the EKF origin, and home with it
    assert not h.take("LOCAL_POSITION_NED")
    flags = h.take("EKF_STATUS_REPORT")[-1].flags
    assert flags == 0xA7 and not estimator_good(flags)  # constant-position mode, no GPS in the EKF
    h.clear()
    h.run(T_S - h.now_s + 0.2)
    assert estimator_good(h.take("EKF_STATUS_REPORT")[-1].flags)
    assert h.take("LOCAL_POSITION_NED")
    assert any("using GPS" in m.text for m in h.take("STATUSTEXT"))


def test_ardupilot_prearm_good_early_only_in_a_mode_that_needs_no_position() -> None:
    h = _ardupilot()
    h.run(W.boot_complete_s + 0.1)
    h.run((W.prearm_without_position + 0.05) * T_S - h.now_s)
    assert h.ap.mode == "STABILIZE" and h.take("SYS_STATUS")[-1].onboard_control_sensors_health & PREARM
    assert h.ack(176, *pf.ARDUPILOT.set_mode_params("GUIDED")) == ACCEPTED
    h.clear()
    h.run(0.3)
    assert not h.take("SYS_STATUS")[-1].onboard_control_sensors_health & PREARM  # GUIDED needs a position
    assert h.ack(400, 1) == FAILED
    assert any(m.text == "Arm: Need Position Estimate" for m in h.take("STATUSTEXT"))
    h.run(T_S - h.now_s + 0.2)
    assert h.take("SYS_STATUS")[-1].onboard_control_sensors_health & PREARM
    assert h.ack(400, 1) == ACCEPTED


def test_ardupilot_mode_set_before_boot_completes_is_silently_reverted() -> None:
    h = _ardupilot()
    h.run(0.5)
    assert h.ack(176, *pf.ARDUPILOT.set_mode_params("GUIDED")) == ACCEPTED
    assert h.ap.mode == "GUIDED"
    h.run(W.boot_complete_s)
    assert h.ap.mode == "STABILIZE"  # ACKed, then gone: only the HEARTBEAT tells
    assert any(m.text == "ArduPilot Ready" for m in h.take("STATUSTEXT"))
    assert h.ack(176, *pf.ARDUPILOT.set_mode_params("GUIDED")) == ACCEPTED
    h.run(2.0)
    assert h.ap.mode == "GUIDED"  # after boot it sticks


def test_px4_first_accepted_arm_ack_lost_and_the_resend_answered() -> None:
    h = Harness(pf.PX4, startup_delay_s=0.5, first_ack_loss_probability=1.0)
    h.run(0.6)
    replies = h.command(400, 1)
    assert h.ap.armed and not [m for m in replies if m.get_type() == "COMMAND_ACK"]  # done, not answered
    assert h.ack(400, 1, confirmation=1) == ACCEPTED  # the resend gets the ACK
    assert h.ap.counters.commands_retried == 1
    assert h.ack(400, 0) == ACCEPTED  # a later command is ACKed as usual
