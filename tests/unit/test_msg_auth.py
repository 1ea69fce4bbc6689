"""Authenticated coordinator commands (agent.msg_auth): a tag of the swarm's key, refused
without it, with another key, with any byte changed, or outside the time window."""

from __future__ import annotations

import pytest
from hypothesis import given, strategies as st

from agent import wire as W
from agent.msg_auth import MAX_SKEW_S, TRAILER_BYTES, sign_command, verify_command
from agent.wire import WireError

KEY = bytes(range(32))
NOW_MS = 1_798_000_000_000
LAND = W.encode(W.MissionCmdMsg(0, 1, 0.0, "land"), boot_id=7)


def _reason(payload: bytes, key: bytes = KEY, now_ms: int = NOW_MS, swarm: str = "demo") -> str:
    with pytest.raises(WireError) as exc:
        verify_command(payload, key, swarm, now_ms)
    return exc.value.reason


def test_a_signed_command_verifies_to_the_message_it_carries() -> None:
    signed = sign_command(LAND, KEY, "demo", NOW_MS)
    assert len(signed) == len(LAND) + TRAILER_BYTES
    assert verify_command(signed, KEY, "demo", NOW_MS + 1000) == LAND


def test_unsigned_other_key_other_swarm_and_stale_are_refused() -> None:
    signed = sign_command(LAND, KEY, "demo", NOW_MS)
    assert _reason(LAND) == "unauthenticated"  # no tag (a rogue host's plain command)
    assert _reason(b"\x01" * TRAILER_BYTES) == "unauthenticated"  # nothing but a trailer
    assert _reason(signed, key=bytes(32)) == "unauthenticated"
    assert _reason(signed, swarm="other") == "unauthenticated"  # one key, two swarms: no crossing
    assert _reason(signed, now_ms=NOW_MS + int((MAX_SKEW_S + 1) * 1000)) == "stale_command"  # a replay, later
    assert _reason(signed, now_ms=NOW_MS - int((MAX_SKEW_S + 1) * 1000)) == "stale_command"


@given(st.data())
def test_any_changed_bit_is_refused(data: st.DataObject) -> None:
    signed = bytearray(sign_command(LAND, KEY, "demo", NOW_MS))
    bit = data.draw(st.integers(0, 8 * len(signed) - 1))
    signed[bit // 8] ^= 1 << (bit % 8)
    assert _reason(bytes(signed)) == "unauthenticated"
