"""The preallocated setpoint frame (agent.fc.setpoint) against pymavlink's own packing."""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from agent.fc.setpoint import VelocitySetpointPacker  # noqa: E402
from agent.fc.signing import enable_signing  # noqa: E402

KEY = bytes(range(32))
f32 = st.floats(allow_nan=False, allow_infinity=False, width=32)


def _codec(system: int, component: int, seq: int, signed: bool, link_id: int = 3) -> mavlink.MAVLink:
    mav = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
    mav.seq = seq
    if signed:
        enable_signing(mav, KEY, link_id, initial_timestamp=123_456_789)
    return mav


def _pymavlink_frame(mav, boot_ms, target, comp, frame, mask, v) -> bytes:
    msg = mav.set_position_target_local_ned_encode(boot_ms, target, comp, frame, mask, 0.0, 0.0, 0.0,
                                                   v[0], v[1], v[2], 0.0, 0.0, 0.0, 0.0, 0.0)
    buf = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256  # as MAVLink.send does after packing
    return buf


@settings(max_examples=300, deadline=None)
@given(
    v=st.tuples(f32, f32, f32),
    boot_ms=st.integers(0, 2**32 - 1),
    seq=st.integers(0, 255),
    system=st.integers(1, 255),
    target=st.integers(0, 255),
    comp=st.integers(0, 255),
    frame=st.sampled_from([mavlink.MAV_FRAME_LOCAL_NED, 0]),
    mask=st.integers(0, 0xFFFF),
    signed=st.booleans(),
)
def test_frame_is_byte_identical_to_pymavlink(v, boot_ms, seq, system, target, comp, frame, mask, signed):
    ours, theirs = _codec(system, 191, seq, signed), _codec(system, 191, seq, signed)
    packer = VelocitySetpointPacker(ours, target, comp, frame, mask)
    for _ in range(2):  # the second frame: sequence and signing timestamp advanced alike
        got = packer.frame(boot_ms, *v)
        want = _pymavlink_frame(theirs, boot_ms, target, comp, frame, mask, v)
        assert got == want
        assert ours.seq == theirs.seq
        assert ours.signing.timestamp == theirs.signing.timestamp


def test_signed_frame_decodes_and_verifies_at_the_receiver():
    sender = _codec(1, 191, 250, signed=True)
    receiver = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    enable_signing(receiver, KEY, 0, initial_timestamp=1)
    packer = VelocitySetpointPacker(sender, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0x0DC7)
    msgs = []
    for k in range(8):  # across the sequence wrap
        msgs += receiver.parse_buffer(packer.frame(1000 + k, 1.5, -0.25, 0.125 * k)) or []
    assert [m.get_type() for m in msgs] == ["SET_POSITION_TARGET_LOCAL_NED"] * 8
    assert [m.get_seq() for m in msgs] == [250, 251, 252, 253, 254, 255, 0, 1]
    assert receiver.signing.goodsig_count == 8 and receiver.signing.badsig_count == 0
    last = msgs[-1]
    assert (last.vx, last.vy, last.vz, last.type_mask, last.time_boot_ms) == (1.5, -0.25, 0.875, 0x0DC7, 1007)


def test_wrong_key_is_refused_by_the_receiver():
    sender = _codec(1, 191, 0, signed=True)
    receiver = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    guard = enable_signing(receiver, bytes(32), 0, initial_timestamp=1)
    receiver.robust_parsing = True
    msgs = receiver.parse_buffer(VelocitySetpointPacker(sender, 1, 1, 1, 0x0DC7).frame(0, 1.0, 0.0, 0.0)) or []
    assert [m.get_type() for m in msgs] == ["BAD_DATA"]
    assert guard.bad_signature_rejected == 1


def test_too_large_for_float32_is_refused_like_pymavlink():
    mav = _codec(1, 191, 0, signed=False)
    packer = VelocitySetpointPacker(mav, 1, 1, 1, 0)
    with pytest.raises(OverflowError):
        packer.frame(0, 1e300, 0.0, 0.0)
    with pytest.raises(OverflowError):
        _pymavlink_frame(_codec(1, 191, 0, signed=False), 0, 1, 1, 1, 0, (1e300, 0.0, 0.0))
    assert mav.seq == 0  # nothing was sent


def test_matches_tells_when_the_constants_change():
    packer = VelocitySetpointPacker(_codec(1, 191, 0, False), 1, 1, 1, 0x0DC7)
    assert packer.matches(1, 1, 1, 0x0DC7)
    assert not packer.matches(2, 1, 1, 0x0DC7)
    assert not packer.matches(1, 1, 1, 0x0DC6)


def test_float64_input_is_rounded_to_float32_like_pymavlink():
    v = tuple(np.float64(x) for x in (0.1, -1 / 3, 2.000000001))
    a, b = _codec(1, 191, 7, False), _codec(1, 191, 7, False)
    assert VelocitySetpointPacker(a, 1, 1, 1, 0).frame(5, *v) == _pymavlink_frame(b, 5, 1, 1, 1, 0, v)
