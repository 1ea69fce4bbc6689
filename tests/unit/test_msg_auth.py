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


# ----------------------------------------------------------------------------- states (per-drone keys)

from agent.msg_auth import STATE_MAX_SKEW_S, sign_state, state_stamp_ms, verify_state  # noqa: E402

KEYS = {i: bytes([i]) * 32 for i in (1, 2, 3)}
STATE = W.encode(W.StateMsg(0, 0, 1.0, (1.0, 2.0, -5.0), (0.0, 0.0, 0.0), 0.0), sender_id=2, boot_id=7, seq=9)


def _state_reason(payload: bytes, keys: dict = KEYS, now_ms: int = NOW_MS, swarm: str = "demo") -> str:
    with pytest.raises(WireError) as exc:
        verify_state(payload, keys, swarm, now_ms)
    return exc.value.reason


def test_a_signed_state_verifies_with_its_senders_key_only() -> None:
    signed = sign_state(STATE, KEYS[2], "demo", NOW_MS)
    assert len(signed) == len(STATE) + TRAILER_BYTES and state_stamp_ms(signed) == NOW_MS
    assert verify_state(signed, KEYS, "demo", NOW_MS + 1500) == STATE
    assert _state_reason(STATE) == "unauthenticated"  # untagged
    assert _state_reason(sign_state(STATE, KEYS[3], "demo", NOW_MS)) == "unauthenticated"  # drone 3's key: not 2's
    assert _state_reason(signed, keys={1: KEYS[1], 3: KEYS[3]}) == "unauthenticated"  # no key for drone 2
    assert _state_reason(signed, swarm="other") == "unauthenticated"
    # a command tag is no state tag, though the key is the same: the contexts differ
    assert _state_reason(sign_command(STATE, KEYS[2], "demo", NOW_MS)) == "unauthenticated"
    late = NOW_MS + int((STATE_MAX_SKEW_S + 0.5) * 1000)
    assert _state_reason(signed, now_ms=late) == "stale_state"  # a recording replayed later
    assert verify_state(signed, KEYS, "demo", late, max_skew_s=None) == STATE  # retold from memory: no window


def test_another_sender_id_in_the_header_is_refused() -> None:
    """Drone 3 holds only its own key: what it signs as itself verifies, as drone 2 never."""
    own = W.encode(W.StateMsg(0, 0, 1.0, (1.0, 2.0, -5.0), (0.0, 0.0, 0.0), 0.0), sender_id=3, boot_id=7, seq=9)
    signed = bytearray(sign_state(own, KEYS[3], "demo", NOW_MS))
    assert verify_state(bytes(signed), KEYS, "demo", NOW_MS) == own
    signed[4] = 2  # re-addressed to drone 2 after signing
    assert _state_reason(bytes(signed)) == "unauthenticated"
    assert _state_reason(sign_state(STATE, KEYS[3], "demo", NOW_MS)) == "unauthenticated"  # signed as 2 with 3's


@given(st.data())
def test_any_changed_byte_of_a_state_is_refused(data: st.DataObject) -> None:
    signed = bytearray(sign_state(STATE, KEYS[2], "demo", NOW_MS))
    i = data.draw(st.integers(0, len(signed) - 1))
    signed[i] ^= data.draw(st.integers(1, 255))
    reason = _state_reason(bytes(signed))
    # the stamp's high bytes could also put it far out of the window: refused either way
    assert reason == "unauthenticated"


@given(st.binary(max_size=300))
def test_arbitrary_bytes_never_verify_and_never_raise_anything_else(raw: bytes) -> None:
    assert _state_reason(raw) == "unauthenticated"
