"""Hostile input never crashes the mock or changes a vehicle's state it should not (hypothesis)."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import HealthCheck, example, given, settings, strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from agent.fc import profiles as pf
from autopilot_harness import Harness
from sitl_mock.server import decode_datagram

FLOATS = st.floats(allow_nan=True, allow_infinity=True, width=32)
SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _codec():
    c = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    c.robust_parsing = True
    return c


@SETTINGS
@given(st.binary(max_size=600))
def test_arbitrary_bytes_never_raise_and_leave_no_fragment(data):
    codec = _codec()
    decoded = decode_datagram(codec, data)
    assert decoded.bad_frames >= 0 and decoded.truncated_frames in (0, 1)
    assert codec.buf_len() == 0  # nothing carried over into the next datagram
    # a valid frame after garbage still decodes
    frame = mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(mavlink2.MAVLink(None, 255, 190))
    assert [m.get_type() for m in decode_datagram(codec, frame).messages] == ["HEARTBEAT"]


@SETTINGS
@given(st.binary(min_size=1, max_size=200), st.integers(min_value=0, max_value=300))
def test_corrupted_valid_frames_never_raise(noise, position):
    frame = bytearray(mavlink2.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
                      .pack(mavlink2.MAVLink(None, 255, 190)))
    pos = position % len(frame)
    frame[pos:pos + len(noise)] = noise
    decode_datagram(_codec(), bytes(frame))


_H = Harness(startup_delay_s=1000.0)  # never ready: nothing may arm it or fly it


# Issue 24, pinned so every run tries it first: SET_MESSAGE_INTERVAL at float32's maximum, then
# GET (examples run in this order, on the shared _H). Message 0 is the falsifying run's (PX4 now
# refuses to change its HEARTBEAT); 33, GLOBAL_POSITION_INT, takes the interval, clamped to 60 s.
@SETTINGS
@example(511, [0.0, float(np.finfo(np.float32).max), 0.0, 0.0, 0.0, 0.0, 0.0], 0)
@example(510, [0.0] * 7, 0)
@example(511, [33.0, float(np.finfo(np.float32).max), 0.0, 0.0, 0.0, 0.0, 0.0], 0)
@example(510, [33.0] + [0.0] * 6, 0)
@given(st.sampled_from([400, 22, 21, 20, 176, 178, 192, 246, 410, 510, 511, 512, 520, 31000]),
       st.lists(FLOATS, min_size=7, max_size=7), st.integers(min_value=0, max_value=255))
def test_random_commands_get_exactly_one_ack_and_never_arm_an_unready_vehicle(command, params, confirmation):
    if command == 400 and params[1] == 21196.0:
        params[1] = 0.0  # force-arm is allowed by design; everything else must be refused
    replies = _H.command(command, *params, confirmation=confirmation)
    acks = [m for m in replies if m.get_type() == "COMMAND_ACK"]
    assert len(acks) == 1 and acks[0].command == command and acks[0].result in (0, 1, 2, 3, 4, 5)
    if command == 246 and acks[0].result == 0 and int(params[0]) == 1:
        _H.run(1.1)  # let the reboot finish
    assert not _H.ap.armed and not _H.vehicle.armed


_F = Harness(pf.ARDUPILOT, startup_delay_s=0.0)
_F.run(0.1)
_F.ack(176, *pf.ARDUPILOT.set_mode_params("GUIDED"))
_F.ack(400, 1)
_F.ack(22, 0, 0, 0, 0, 0, 0, 3.0)
_F.run(6.0)


@SETTINGS
@given(st.integers(min_value=0, max_value=21), st.integers(min_value=0, max_value=0xFFFF),
       st.lists(FLOATS, min_size=11, max_size=11))
def test_random_setpoints_never_make_the_model_non_finite(frame, mask, fields):
    _F.send(mavlink2.MAVLink_set_position_target_local_ned_message(0, 1, 1, frame, mask, *fields))
    _F.run(0.02)
    v = _F.vehicle
    assert np.all(np.isfinite(v.pos_ned_m)) and np.all(np.isfinite(v.vel_ned_m_s))
    assert all(math.isfinite(x) for x in (v.roll_rad, v.pitch_rad, v.yaw_rad))
    assert _F.ap.mode == "GUIDED" and _F.ap.armed
