"""Wire format: exact round trips, every refusal has its reason, arbitrary bytes never crash decode."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from agent import wire as W
from agent.wire import (
    COORDINATOR_ID, ControlMode, HealthMsg, MissionCmdMsg, MsgType, ReferenceMsg, SequenceGuard, StateFlag,
    StateMsg, WireError, WirePhase, decode, encode,
)

IDS = frozenset({1, 2, 3, 4, 5})


def _state(**kw: object) -> StateMsg:
    base: dict[str, object] = dict(
        sender_id=2, seq=7, stamp_s=123.456, pos_ned_m=(1.0, -2.0, -5.0), vel_ned_m_s=(0.5, 0.25, -0.125),
        plan_dt_s=0.05, plan_pos_ned_m=W.plan_from_array(np.arange(60.0).reshape(20, 3) * 0.1),
        phase=WirePhase.FLY, mode=ControlMode.MPC, flags=StateFlag.ARMED | StateFlag.IN_AIR, boot_id=0xDEADBEEF,
    )
    base.update(kw)
    return StateMsg(**base)  # type: ignore[arg-type]


def _reason(key_id: int | None, payload: bytes, **kw: object) -> str:
    with pytest.raises(WireError) as info:
        decode(key_id, payload, kw.pop("allowed", IDS), **kw)  # type: ignore[arg-type]
    return info.value.reason


# ----------------------------------------------------------------------------- round trips

finite = st.floats(min_value=-1e4, max_value=1e4, allow_nan=False)
vec3 = st.tuples(finite, finite, finite)


@settings(deadline=None)
@given(
    sender=st.sampled_from(sorted(IDS)), seq=st.integers(0, 2**32 - 1), boot=st.integers(0, 2**32 - 1),
    stamp=st.floats(allow_nan=False, allow_infinity=False), pos=vec3,
    vel=st.tuples(*[st.floats(-100, 100)] * 3), dt=st.floats(0.001, 10.0),
    plan=st.lists(vec3, min_size=0, max_size=40), phase=st.sampled_from(list(WirePhase)),
    mode=st.sampled_from(list(ControlMode)), flags=st.integers(0, 63), goal=st.none() | vec3,
)
def test_state_round_trip_is_exact(sender, seq, boot, stamp, pos, vel, dt, plan, phase, mode, flags, goal) -> None:
    msg = StateMsg(sender, seq, stamp, pos, vel, dt, W.plan_from_array(np.array(plan).reshape(-1, 3)),
                   phase, mode, flags, boot, goal)
    out = decode(sender, encode(msg), IDS, max_plan_len=40, expect=MsgType.STATE)
    assert out == msg
    assert out.goal_ned_m == (goal if goal is not None else tuple(pos))  # no goal travels as the position
    assert out.plan_pos_ned_m.shape == (len(plan), 3) and out.plan_pos_ned_m.dtype == np.float64


def test_plan_travels_as_float32() -> None:
    plan = np.array([[0.1, 1000.0001, -3.3]] * 3)
    out = decode(2, encode(_state(plan_pos_ned_m=plan)), IDS)
    assert np.array_equal(out.plan_pos_ned_m, plan.astype(np.float32).astype(np.float64))
    assert np.abs(out.plan_pos_ned_m - plan).max() < 1e-4
    with pytest.raises(ValueError):
        out.plan_pos_ned_m[0, 0] = 1.0  # decoded plans are read-only: slots are shared across threads


def test_state_size_is_compact() -> None:
    assert len(encode(_state())) == W.HEADER_SIZE + 86 + 20 * 12 == 348


@settings(deadline=None)
@given(
    rate=st.floats(0, 1e4), miss=st.floats(0, 1), p99=st.floats(0, 1e6), fresh=st.integers(0, 65535),
    lam=st.floats(0, 1e6), link=st.booleans(), armed=st.booleans(), counts=st.integers(0, 2**32 - 1),
)
def test_health_round_trip_is_exact(rate, miss, p99, fresh, lam, link, armed, counts) -> None:
    msg = HealthMsg(3, 9, 1.5, rate, miss, p99, fresh, lam, link, armed, WirePhase.HOLD, ControlMode.CONSENSUS,
                    neighbours_stale=2, neighbours_lost=1, skipped_ticks=counts, mpc_fallbacks=counts,
                    uptime_s=12.5, pos_ned_m=(1.0, 2.0, -5.0), vel_ned_m_s=(0.1, 0.0, -0.5), boot_id=5)
    assert decode(3, encode(msg), IDS) == msg


@settings(deadline=None)
@given(
    version=st.integers(0, 2**64 - 1), c=st.tuples(finite, finite), alt=st.floats(0, 1e4),
    heading=st.floats(-360, 360), spacing=st.floats(0.01, 1e3), speed=st.floats(0, 100),
    shape=st.sampled_from(["polygon", "circle", "line", "wedge", "grid"]),
)
def test_reference_round_trip_is_exact(version, c, alt, heading, spacing, speed, shape) -> None:
    msg = ReferenceMsg(COORDINATOR_ID, 1, 2.0, version, c, alt, heading, shape, spacing, speed, boot_id=77)
    assert decode(None, encode(msg), {COORDINATOR_ID}) == msg


def test_reference_with_points_round_trips() -> None:
    pts = ((0.0, 0.0, 0.0), (3.0, 0.5, -1.0), (0.0, 3.0, 0.0))
    msg = ReferenceMsg(0, 1, 2.0, 5, (1.0, 2.0), 5.0, 90.0, "points", 0.0, points=pts)
    assert decode(None, encode(msg), {0}) == msg


@given(st.integers(0, 40).flatmap(lambda k: st.permutations(range(k))))
def test_reference_slot_assignment_round_trips(perm: list[int]) -> None:
    slot_of = tuple(perm)
    msg = ReferenceMsg(0, 1, 2.0, 5, (1.0, 2.0), 5.0, 0.0, "line", 3.0, slot_of=slot_of)
    assert decode(None, encode(msg), {0}).slot_of == slot_of


@pytest.mark.parametrize("slot_of", [(0, 0), (1, 2), (0, 2, 1, 4)])
def test_reference_slot_assignment_that_is_not_a_permutation_is_refused(slot_of: tuple[int, ...]) -> None:
    with pytest.raises(WireError) as err:
        encode(ReferenceMsg(0, 1, 2.0, 5, (1.0, 2.0), 5.0, 0.0, "line", 3.0, slot_of=slot_of))
    assert err.value.reason == "out_of_range"
    raw = bytearray(encode(ReferenceMsg(0, 1, 2.0, 5, (1.0, 2.0), 5.0, 0.0, "line", 3.0, slot_of=(1, 0))))
    raw[-1] = 1  # (1, 1) on the wire
    assert _reason(None, bytes(raw), allowed={0}) == "out_of_range"
    assert _reason(None, bytes(raw[:-1]), allowed={0}) == "truncated"


@pytest.mark.parametrize(
    "msg",
    [
        MissionCmdMsg(0, 1, 0.0, "takeoff"),
        MissionCmdMsg(0, 2, 0.0, "takeoff", altitude_m=7.5),
        MissionCmdMsg(0, 3, 0.0, "land", targets=(3,)),
        MissionCmdMsg(0, 4, 0.0, "hold"),
        MissionCmdMsg(0, 5, 0.0, "resume"),
        MissionCmdMsg(0, 6, 0.0, "form", shape="line", spacing_m=3.0, heading_deg=45.0),
        MissionCmdMsg(0, 7, 0.0, "form", spacing_m=5.0),
        MissionCmdMsg(0, 8, 0.0, "move", centre_ned_m=(30.0, -2.5), speed_m_s=1.5, boot_id=99),
    ],
    ids=lambda m: m.cmd,
)
def test_mission_cmd_round_trips(msg: MissionCmdMsg) -> None:
    out = decode(None, encode(msg), {COORDINATOR_ID}, expect=MsgType.MISSION_CMD)
    assert out == msg
    assert out.applies_to(3) and (out.applies_to(2) == (not msg.targets))


# ----------------------------------------------------------------------------- refusals


def test_header_refusals_have_their_reasons() -> None:
    good = encode(_state())
    assert _reason(2, b"") == "truncated"
    assert _reason(2, b"XX" + good[2:]) == "bad_magic"
    assert _reason(2, good[:2] + bytes([1]) + good[3:]) == "bad_version"  # version 1: before slot_of
    assert _reason(2, good[:3] + bytes([99]) + good[4:]) == "bad_type"
    assert _reason(2, good, expect=MsgType.HEALTH) == "wrong_type"
    assert _reason(2, good[:10]) == "truncated"
    assert _reason(2, good[:-1]) == "truncated"
    assert _reason(2, good + b"\0") == "trailing_bytes"


def test_spoofed_and_foreign_ids_are_refused() -> None:
    spoof = encode(_state(sender_id=3))
    assert _reason(2, spoof) == "id_mismatch"  # on key .../agent/2/state, payload says 3
    assert decode(3, spoof, IDS).sender_id == 3
    assert _reason(9, encode(_state(sender_id=9))) == "unknown_id"
    assert _reason(None, encode(MissionCmdMsg(5, 1, 0.0, "land")), allowed={COORDINATOR_ID}) == "unknown_id"


def _patch_state(offset: int, fmt: str, value: object) -> bytes:
    raw = bytearray(encode(_state()))
    struct.pack_into(fmt, raw, offset, value)
    return bytes(raw)


H = W.HEADER_SIZE


@pytest.mark.parametrize(
    "offset, fmt, value, reason",
    [
        (14, "<d", math.nan, "non_finite"),  # stamp
        (H + 0, "<d", math.inf, "non_finite"),  # pos n
        (H + 32, "<d", math.nan, "non_finite"),  # vel e
        (H + 16, "<d", 2e5, "out_of_range"),  # pos d beyond 100 km
        (H + 24, "<d", 150.0, "out_of_range"),  # vel n 150 m/s
        (H + 48, "<d", -0.05, "out_of_range"),  # plan_dt_s
        (H + 48, "<d", 0.0, "out_of_range"),  # zero dt with a plan
        (H + 56, "<B", 200, "out_of_range"),  # phase code
        (H + 57, "<B", 9, "out_of_range"),  # mode code
        (H + 58, "<H", 0x8000, "out_of_range"),  # unknown flag bit
        (H + 60, "<H", 21, "truncated"),  # plan length says 21, payload has 20
        (H + 60, "<H", 60000, "out_of_range"),  # plan length above max_plan_len: refused before allocation
        (H + 62, "<d", math.nan, "non_finite"),  # goal n
        (H + 78, "<d", -2e5, "out_of_range"),  # goal d beyond 100 km
        (H + 86 + 4, "<f", math.nan, "non_finite"),  # inside the plan
        (H + 86 + 8, "<f", 3e5, "out_of_range"),
    ],
)
def test_state_value_refusals(offset: int, fmt: str, value: object, reason: str) -> None:
    assert _reason(2, _patch_state(offset, fmt, value)) == reason


def test_encode_refuses_what_decode_would_refuse() -> None:
    with pytest.raises(WireError, match="non_finite"):
        encode(_state(pos_ned_m=(math.nan, 0.0, 0.0)))
    with pytest.raises(WireError, match="out_of_range"):
        encode(_state(seq=2**32))
    with pytest.raises(WireError, match="out_of_range"):
        encode(_state(plan_pos_ned_m=np.zeros((4, 2))))
    with pytest.raises(WireError):
        encode(HealthMsg(1, 1, 0.0, deadline_miss_ratio=1.5))
    with pytest.raises(WireError):
        encode(ReferenceMsg(0, 1, 0.0, 1, (0.0, 0.0), 5.0, 0.0, "blob", 4.0))
    with pytest.raises(WireError, match="bad_body"):
        encode(MissionCmdMsg(0, 1, 0.0, "land", spacing_m=3.0))
    with pytest.raises(WireError, match="bad_body"):
        encode(MissionCmdMsg(0, 1, 0.0, "move"))


def test_encode_overrides_header_fields() -> None:
    out = decode(4, encode(_state(), sender_id=4, boot_id=11, seq=12), IDS)
    assert (out.sender_id, out.boot_id, out.seq) == (4, 11, 12)


def _cmd_payload(body: bytes) -> bytes:
    return W._header(MsgType.MISSION_CMD, 0, 1, 1, 0.0) + struct.pack("<H", len(body)) + body


@pytest.mark.parametrize(
    "body, reason",
    [
        (b"{not json", "bad_body"),
        (b"[1, 2]", "bad_body"),
        (b'{"v": 2, "cmd": "land"}', "bad_version"),
        (b'{"v": 1, "cmd": "dance"}', "out_of_range"),
        (b'{"v": 1, "cmd": "land", "extra": 1}', "bad_body"),
        (b'{"v": 1, "cmd": "form", "spacing_m": NaN}', "bad_body"),
        (b'{"v": 1, "cmd": "form", "spacing_m": -1}', "out_of_range"),
        (b'{"v": 1, "cmd": "form", "spacing_m": true}', "bad_body"),
        (b'{"v": 1, "cmd": "move", "centre_ned_m": [1]}', "bad_body"),
        (b'{"v": 1, "cmd": "move", "centre_ned_m": [1e9, 0]}', "out_of_range"),
        (b'{"v": 1, "cmd": "land", "targets": [0]}', "out_of_range"),
        (b'{"v": 1, "cmd": "land", "targets": "all"}', "bad_body"),
        (b"[" * 5000 + b"]" * 5000, "out_of_range"),  # body length cap
        (b"\xff\xfe", "bad_body"),
    ],
)
def test_mission_cmd_body_refusals(body: bytes, reason: str) -> None:
    assert _reason(None, _cmd_payload(body), allowed={0}) == reason


def test_health_and_reference_refusals() -> None:
    good = bytearray(encode(HealthMsg(1, 1, 0.0, lambda_2=1.0)))
    struct.pack_into("<d", good, H + 8, -0.1)  # deadline_miss_ratio
    assert _reason(1, bytes(good)) == "out_of_range"
    ref = bytearray(encode(ReferenceMsg(0, 1, 0.0, 1, (0.0, 0.0), 5.0, 0.0, "line", 4.0)))
    struct.pack_into("<B", ref, H + 56, 42)  # shape code
    assert _reason(None, bytes(ref), allowed={0}) == "out_of_range"


# ----------------------------------------------------------------------------- robustness


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=400))
def test_decode_of_arbitrary_bytes_raises_only_wire_error(data: bytes) -> None:
    # Call the inner decoder: the public one would turn any bug into WireError and hide it.
    try:
        W._decode(2, data, IDS, 50, None)
    except WireError as exc:
        assert exc.reason in W.REASONS


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 323), st.integers(0, 255), st.integers(0, 4))
def test_decode_of_mutated_valid_payloads_raises_only_wire_error(pos: int, byte: int, kind: int) -> None:
    raw = bytearray(encode(_state()))
    if kind == 0:
        raw[pos] = byte
        data = bytes(raw)
    elif kind == 1:
        data = bytes(raw[:pos])
    else:
        data = bytes(raw) + bytes([byte]) * kind
    try:
        out = W._decode(2, data, IDS, 50, None)
        assert isinstance(out, StateMsg)
    except WireError as exc:
        assert exc.reason in W.REASONS


@settings(max_examples=100, deadline=None)
@given(st.dictionaries(st.text(max_size=12), st.recursive(
    st.none() | st.booleans() | st.floats() | st.integers() | st.text(max_size=8),
    lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=5), c, max_size=3), max_leaves=8),
    max_size=6))
def test_decode_of_arbitrary_cmd_json_raises_only_wire_error(body: dict) -> None:
    import json
    try:
        raw = json.dumps({"v": 1, "cmd": "form", **body}).encode()
    except (ValueError, TypeError):
        return
    try:
        W._decode(None, _cmd_payload(raw), {0}, 50, None)
    except WireError as exc:
        assert exc.reason in W.REASONS


# ----------------------------------------------------------------------------- sequence guard


def test_sequence_guard_refuses_replays_and_old_sequence_numbers() -> None:
    g = SequenceGuard()
    s = (2, MsgType.STATE)
    assert g.admit(s, 100, 1) is None
    assert g.admit(s, 100, 2) is None
    assert g.admit(s, 100, 2) == "replayed"
    assert g.admit(s, 100, 1) == "replayed"
    assert g.admit(s, 100, 10) is None  # gaps are fine (loss)
    assert g.admit(s, 100, 9) == "replayed"
    assert g.admit((3, MsgType.STATE), 100, 1) is None  # streams are independent
    assert g.admit((2, MsgType.HEALTH), 100, 1) is None


def test_sequence_guard_accepts_a_restart_and_refuses_the_old_boot() -> None:
    g = SequenceGuard(remember_boots=2)
    assert g.admit(2, 100, 5000) is None
    assert g.admit(2, 200, 1) is None  # restarted: new boot id, seq from 1
    assert g.admit(2, 100, 5001) == "old_boot"  # a replay of the previous life
    assert g.admit(2, 200, 2) is None
    assert g.admit(2, 300, 1) is None
    assert g.admit(2, 400, 1) is None
    assert g.admit(2, 200, 3) == "old_boot"
    g.forget(2)
    assert g.admit(2, 100, 1) is None


@settings(deadline=None)
@given(st.lists(st.tuples(st.integers(0, 3), st.integers(0, 50)), max_size=60))
def test_sequence_guard_never_accepts_a_seq_twice_within_a_boot(events: list[tuple[int, int]]) -> None:
    g = SequenceGuard()
    accepted: dict[int, list[int]] = {}
    for boot, seq in events:
        if g.admit("s", boot, seq) is None:
            accepted.setdefault(boot, []).append(seq)
    for seqs in accepted.values():
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)


def test_boot_ids_are_random_and_nonzero() -> None:
    ids = {W.new_boot_id() for _ in range(50)}
    assert len(ids) > 45 and 0 not in ids


def test_receiver_decodes_once_and_refuses_the_replay() -> None:
    from agent.wire import Receiver

    msg = StateMsg(3, 0, 1.0, (0.0, 0.0, -5.0), (0.0, 0.0, 0.0), 0.05)
    payload = encode(msg, sender_id=3, boot_id=7, seq=1)
    rx = Receiver()
    assert rx.accept(3, payload, {1, 2, 3}, expect=MsgType.STATE).sender_id == 3
    with pytest.raises(WireError) as err:
        rx.accept(3, payload, {1, 2, 3}, expect=MsgType.STATE)
    assert err.value.reason == "replayed"
    with pytest.raises(WireError) as err:
        rx.accept(2, payload, {1, 2, 3}, expect=MsgType.STATE)
    assert err.value.reason == "id_mismatch"
