"""Wire format: exact round trips (states: exactly their quantisation), every refusal has its
reason, arbitrary bytes never crash decode."""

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


def _plan(h: int = 20, dt_s: float = 0.05, start: tuple[float, float, float] = (1.0, -2.0, -5.0)) -> np.ndarray:
    """An MPC-like plan: h steps of dt_s from `start` at (2, -1, 0.5) m/s."""
    return np.asarray(start) + dt_s * np.arange(1, h + 1)[:, None] * np.array([2.0, -1.0, 0.5])


def _state(**kw: object) -> StateMsg:
    base: dict[str, object] = dict(
        sender_id=2, seq=7, stamp_s=123.456, pos_ned_m=(1.0, -2.0, -5.0), vel_ned_m_s=(0.5, 0.25, -0.125),
        plan_dt_s=0.05, plan_pos_ned_m=_plan(),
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
near = st.floats(min_value=-400.0, max_value=400.0, allow_nan=False)  # offsets around the int16 cm limit


@settings(deadline=None, max_examples=300)
@given(
    sender=st.sampled_from(sorted(IDS)), seq=st.integers(0, 2**32 - 1), boot=st.integers(0, 2**32 - 1),
    stamp=st.floats(allow_nan=False, allow_infinity=False), pos=vec3,
    vel=st.tuples(*[st.floats(-100, 100)] * 3), dt=st.floats(0.001, 10.0),
    offsets=st.lists(st.tuples(near, near, near), min_size=0, max_size=40), phase=st.sampled_from(list(WirePhase)),
    mode=st.sampled_from(list(ControlMode)), flags=st.integers(0, 63), goal=st.none() | vec3,
    spacing=st.floats(0.001, 10.0),
)
def test_state_decodes_exactly_to_its_quantisation(sender, seq, boot, stamp, pos, vel, dt, offsets, phase, mode,
                                                   flags, goal, spacing) -> None:
    plan = np.asarray(pos) + np.array(offsets).reshape(-1, 3)
    msg = StateMsg(sender, seq, stamp, pos, vel, dt, plan, phase, mode, flags, boot, goal)
    payload = encode(msg, knot_spacing_s=spacing)
    out = decode(sender, payload, IDS, max_plan_len=255, expect=MsgType.STATE)
    want = W.quantise_state(msg, spacing)
    assert out == want  # bit for bit, plan included
    assert len(payload) == W.STATE_FIXED_SIZE + 6 * out.plan_pos_ned_m.shape[0]
    assert out.plan_pos_ned_m.dtype == np.float64 and out.plan_pos_ned_m.shape[1:] == (3,)
    assert out.goal_ned_m == tuple(float(np.float32(v)) for v in (goal if goal is not None else pos))
    # What quantisation costs: float32 position and goal, 5 mm/s velocity, 5 mm per knot offset.
    assert all(abs(a - b) <= 1e-3 for a, b in zip(out.pos_ned_m, pos))
    assert all(abs(a - b) <= 0.005 + 1e-9 for a, b in zip(out.vel_ned_m_s, vel))
    k = out.plan_pos_ned_m.shape[0]
    assert (k == 0) == (out.plan_dt_s == 0.0)
    assert k <= len(offsets)  # never more knots than plan points
    # No knot travels that is further than the int16 offsets reach: the plan ends before it.
    assert np.all(np.abs(out.plan_pos_ned_m - np.asarray(out.pos_ned_m)) <= W.MAX_PLAN_OFFSET_M + 1e-9)


def test_knots_never_travel_further_apart_than_the_wire_allows() -> None:
    # 10 s knots of a 1.5 s plan: the nearest stride (7) is 10.5 s apart, past MAX_PLAN_DT_S,
    # and encode refused the state (hypothesis found it in a fresh clone); 6 strides, 9 s, travel
    plan = np.zeros((7, 3))
    msg = _state(plan_pos_ned_m=plan, plan_dt_s=1.5)
    out = decode(2, encode(msg, knot_spacing_s=10.0), IDS)
    assert out.plan_dt_s == 9.0 and out.plan_pos_ned_m.shape == (1, 3)
    assert out == W.quantise_state(msg, 10.0)


def test_the_mpc_plan_travels_as_ten_knots_of_a_tenth_of_a_second_to_the_cm() -> None:
    plan = _plan() + np.array([0.0012, -0.0049, 0.0031])  # off the cm grid
    out = decode(2, encode(_state(plan_pos_ned_m=plan)), IDS)
    assert out.plan_dt_s == 0.1 and out.plan_pos_ned_m.shape == (10, 3)
    # knot k is the plan point at (k+1) * 0.1 s: every second of the MPC's 0.05 s steps, to 5 mm
    assert np.abs(out.plan_pos_ned_m - plan[1::2]).max() <= 0.005 + 1e-6
    with pytest.raises(ValueError):
        out.plan_pos_ned_m[0, 0] = 1.0  # decoded plans are read-only: slots are shared across threads


@pytest.mark.parametrize(
    "plan_dt_s, h, spacing_s, want_dt_s, want_k",
    [
        (0.05, 20, 0.1, 0.1, 10),
        (0.05, 20, 0.2, 0.2, 5),
        (0.05, 20, 0.25, 0.25, 4),
        (0.05, 20, 0.05, 0.05, 20),
        (0.05, 20, 0.01, 0.05, 20),  # never finer than the plan's own steps
        (0.05, 20, 1.0, 1.0, 1),
        (0.05, 20, 2.0, 0.0, 0),  # a spacing beyond the horizon: no knot
        (0.033, 30, 0.1, 0.099, 10),  # 3 steps of 33 ms: a whole number of ms, every 3rd point
        (0.0333, 30, 0.1, 0.1, 9),  # not a whole number of ms: resampled at 0.1 s
    ],
)
def test_knot_spacing(plan_dt_s: float, h: int, spacing_s: float, want_dt_s: float, want_k: int) -> None:
    plan = _plan(h, plan_dt_s)
    out = decode(2, encode(_state(plan_pos_ned_m=plan, plan_dt_s=plan_dt_s), knot_spacing_s=spacing_s), IDS)
    assert out.plan_dt_s == pytest.approx(want_dt_s, abs=1e-12) and out.plan_pos_ned_m.shape == (want_k, 3)
    # every knot is on the plan's path at its own time (the plan is a straight line here)
    t = out.plan_dt_s * np.arange(1, want_k + 1)
    on_path = np.array([1.0, -2.0, -5.0]) + t[:, None] * np.array([2.0, -1.0, 0.5])
    assert np.all(np.abs(out.plan_pos_ned_m - on_path) <= 0.005 + 1e-3)


def test_a_plan_beyond_the_offsets_reach_ends_before_it() -> None:
    plan = np.array([[1.0, -2.0, -5.0]] * 20) + np.arange(1, 21)[:, None] * np.array([40.0, 0.0, 0.0])
    out = decode(2, encode(_state(plan_pos_ned_m=plan)), IDS)  # knots every 80 m: 320 m fits, 400 m does not
    assert out.plan_pos_ned_m.shape == (4, 3) and out.plan_pos_ned_m[-1, 0] == pytest.approx(321.0, abs=0.01)
    far = decode(2, encode(_state(plan_pos_ned_m=plan + 400.0)), IDS)  # the first knot already out of reach
    assert far.plan_pos_ned_m.shape == (0, 3) and far.plan_dt_s == 0.0


def test_quantise_plan_is_what_the_receiver_decodes() -> None:
    msg = _state(plan_pos_ned_m=_plan() + 0.00373)
    dt, knots = W.quantise_plan(msg.pos_ned_m, msg.plan_pos_ned_m, msg.plan_dt_s)
    out = decode(2, encode(msg), IDS)
    assert dt == out.plan_dt_s and np.array_equal(knots, out.plan_pos_ned_m)


def test_state_size_is_compact() -> None:
    assert len(encode(_state())) == W.HEADER_SIZE + 37 + 10 * 6 == 119
    assert len(encode(_state(plan_pos_ned_m=np.zeros((0, 3))))) == 59


@settings(deadline=None)
@given(
    rate=st.floats(0, 1e4), miss=st.floats(0, 1), p99=st.floats(0, 1e6), fresh=st.integers(0, 65535),
    lam=st.floats(0, 1e6), link=st.booleans(), armed=st.booleans(), counts=st.integers(0, 2**32 - 1),
    heard=st.lists(st.integers(1, 65535), max_size=255, unique=True).map(lambda x: tuple(sorted(x))),
)
def test_health_round_trip_is_exact(rate, miss, p99, fresh, lam, link, armed, counts, heard) -> None:
    msg = HealthMsg(3, 9, 1.5, rate, miss, p99, fresh, lam, link, armed, WirePhase.HOLD, ControlMode.CONSENSUS,
                    neighbours_stale=2, neighbours_lost=1, skipped_ticks=counts, mpc_fallbacks=counts,
                    uptime_s=12.5, pos_ned_m=(1.0, 2.0, -5.0), vel_ned_m_s=(0.1, 0.0, -0.5), boot_id=5,
                    heard_ids=heard)
    payload = encode(msg)
    assert len(payload) == W.HEADER_SIZE + 107 + 2 * len(heard)
    assert decode(3, payload, IDS) == msg


def test_health_heard_ids_refusals() -> None:
    with pytest.raises(WireError):
        encode(HealthMsg(1, 1, 0.0, heard_ids=(0,)))
    with pytest.raises(WireError):
        encode(HealthMsg(1, 1, 0.0, heard_ids=tuple(range(1, 257))))
    good = encode(HealthMsg(1, 1, 0.0, heard_ids=(2, 5)))
    assert _reason(1, good[:-1]) == "truncated"  # the count says two ids, one and a half follow
    assert _reason(1, good + b"\x00") == "trailing_bytes"
    assert _reason(1, good[:-5]) == "truncated"  # no count at all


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
    assert _reason(2, good[:2] + bytes([4]) + good[3:]) == "bad_version"  # version 4: float64 states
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
K = W.STATE_FIXED_SIZE  # the first knot


@pytest.mark.parametrize(
    "offset, fmt, value, reason",
    [
        (14, "<d", math.nan, "non_finite"),  # stamp
        (H + 0, "<f", math.inf, "non_finite"),  # pos n
        (H + 4, "<f", math.nan, "non_finite"),  # pos e
        (H + 8, "<f", 2e5, "out_of_range"),  # pos d beyond 100 km
        (H + 12, "<h", 15000, "out_of_range"),  # vel n 150 m/s
        (H + 16, "<h", -10001, "out_of_range"),  # vel d just beyond 100 m/s
        (H + 18, "<f", math.nan, "non_finite"),  # goal n
        (H + 26, "<f", -2e5, "out_of_range"),  # goal d beyond 100 km
        (H + 30, "<H", 0, "out_of_range"),  # zero knot spacing with knots
        (H + 30, "<H", 10001, "out_of_range"),  # knot spacing above 10 s
        (H + 32, "<B", 200, "out_of_range"),  # phase code
        (H + 33, "<B", 9, "out_of_range"),  # mode code
        (H + 34, "<H", 0x8000, "out_of_range"),  # unknown flag bit
        (H + 36, "<B", 11, "truncated"),  # says 11 knots, payload has 10
        (H + 36, "<B", 9, "trailing_bytes"),
        (H + 36, "<B", 250, "out_of_range"),  # more knots than max_plan_len: refused before allocation
    ],
)
def test_state_value_refusals(offset: int, fmt: str, value: object, reason: str) -> None:
    assert _reason(2, _patch_state(offset, fmt, value)) == reason


def test_knots_of_a_state_at_the_edge_are_range_checked() -> None:
    edge = _state(pos_ned_m=(99_990.0, 0.0, -5.0), plan_pos_ned_m=np.array([[99_995.0, 0.0, -5.0]] * 4))
    assert decode(2, encode(edge), IDS).plan_pos_ned_m[0, 0] == 99_995.0
    raw = bytearray(encode(edge))
    struct.pack_into("<h", raw, K, 2000)  # the first knot 20 m further: beyond 100 km
    assert _reason(2, bytes(raw)) == "out_of_range"
    with pytest.raises(WireError, match="out_of_range"):
        encode(_state(pos_ned_m=(99_990.0, 0.0, -5.0), plan_pos_ned_m=np.array([[100_010.0, 0.0, -5.0]] * 4)))


def test_a_state_without_knots_has_no_spacing() -> None:
    raw = bytearray(encode(_state(plan_pos_ned_m=np.zeros((0, 3)))))
    assert decode(2, bytes(raw), IDS).plan_dt_s == 0.0
    struct.pack_into("<H", raw, H + 30, 100)
    assert _reason(2, bytes(raw)) == "out_of_range"


def test_check_frame_refuses_what_it_can_see_without_decoding() -> None:
    good = encode(_state())
    assert W.check_frame(2, good, IDS, MsgType.STATE) == MsgType.STATE
    for bad, reason in [(b"", "truncated"), (b"XX" + good[2:], "bad_magic"),
                        (good[:2] + b"\x04" + good[3:], "bad_version"),
                        (good[:3] + b"\x63" + good[4:], "bad_type"), (good[:-1], "truncated"),
                        (good + b"\0", "trailing_bytes"), (encode(_state(sender_id=3)), "id_mismatch")]:
        with pytest.raises(WireError) as err:
            W.check_frame(2, bad, IDS, MsgType.STATE)
        assert err.value.reason == reason == _reason(2, bad)
    with pytest.raises(WireError, match="wrong_type"):
        W.check_frame(2, good, IDS, MsgType.HEALTH)
    nan_pos = _patch_state(H, "<f", math.nan)
    assert W.check_frame(2, nan_pos, IDS, MsgType.STATE) == MsgType.STATE  # values are decode()'s job
    assert _reason(2, nan_pos) == "non_finite"


def test_encode_refuses_what_decode_would_refuse() -> None:
    with pytest.raises(WireError, match="non_finite"):
        encode(_state(pos_ned_m=(math.nan, 0.0, 0.0)))
    with pytest.raises(WireError, match="out_of_range"):
        encode(_state(seq=2**32))
    with pytest.raises(WireError, match="out_of_range"):
        encode(_state(plan_pos_ned_m=np.zeros((4, 2))))
    with pytest.raises(WireError, match="non_finite"):
        encode(_state(plan_pos_ned_m=np.full((20, 3), math.nan)))
    with pytest.raises(WireError, match="out_of_range"):
        encode(_state(vel_ned_m_s=(100.5, 0.0, 0.0)))
    with pytest.raises(WireError, match="out_of_range"):
        encode(_state(), max_plan_len=9)  # ten knots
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
@given(st.integers(0, 118), st.integers(0, 255), st.integers(0, 4))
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


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 12).flatmap(lambda k: st.tuples(st.just(k), st.binary(min_size=36 + 6 * k, max_size=36 + 6 * k))))
def test_any_state_body_behind_a_valid_header_decodes_in_range_or_is_refused(body: tuple[int, bytes]) -> None:
    k, raw = body
    payload = W._HEADER.pack(W.MAGIC, W.WIRE_VERSION, MsgType.STATE, 2, 1, 1, 0.5) + raw[:36] + bytes([k]) + raw[36:]
    assert W.check_frame(2, payload, IDS, MsgType.STATE) == MsgType.STATE  # the frame itself is right
    try:
        out = W._decode(2, payload, IDS, 50, MsgType.STATE)
    except WireError as exc:
        assert exc.reason in ("non_finite", "out_of_range")
        return
    assert isinstance(out, StateMsg) and out.plan_pos_ned_m.shape == (k, 3)
    for v in (*out.pos_ned_m, *out.goal_ned_m):
        assert math.isfinite(v) and abs(v) <= W.MAX_ABS_POS_M
    assert all(abs(v) <= W.MAX_SPEED_M_S for v in out.vel_ned_m_s)
    assert np.all(np.abs(out.plan_pos_ned_m) <= W.MAX_ABS_POS_M) and (k == 0) == (out.plan_dt_s == 0.0)
    assert out.phase in set(WirePhase) and out.mode in set(ControlMode) and not out.flags & ~63
    # a decoded state is its own quantisation
    assert W.quantise_state(out, out.plan_dt_s or W.PLAN_KNOT_SPACING_S) == out


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=200), st.sampled_from([None, MsgType.STATE, MsgType.HEALTH]))
def test_check_frame_of_arbitrary_bytes_raises_only_wire_error(data: bytes, expect: MsgType | None) -> None:
    try:
        W.check_frame(2, data, IDS, expect)
    except WireError as exc:
        assert exc.reason in W.REASONS


# ----------------------------------------------------------------------------- the receiver's state path


def _state_or_reason(fn, *args, **kw):  # type: ignore[no-untyped-def]
    try:
        return fn(*args, **kw)
    except WireError as exc:
        return exc.reason


@settings(max_examples=400, deadline=None)
@given(st.integers(0, 12).flatmap(lambda k: st.tuples(st.just(k), st.binary(min_size=0, max_size=36 + 6 * k + 3))),
       st.sampled_from([None, 2, 3]), st.integers(0, 5), st.sampled_from([1, 2, 4]))
def test_decode_state_is_decode_of_a_state_whatever_the_bytes(body, key_id, cut, mtype) -> None:
    """The one-function path a tick runs refuses with decode()'s reason, in decode()'s order, and
    decodes what decode() decodes to an equal message."""
    k, raw = body
    header = W._HEADER.pack(W.MAGIC, W.WIRE_VERSION, mtype, 2, 1, 1, 0.5)
    payload = (header + raw[:36] + bytes([k]) + raw[36:])[: max(0, len(header) + len(raw) + 1 - cut)]
    want = _state_or_reason(decode, key_id, payload, IDS, max_plan_len=10, expect=MsgType.STATE)
    got = _state_or_reason(W.decode_state, key_id, payload, IDS, 10)
    assert got == want
    assert _state_or_reason(W.decode_state, key_id, bytearray(payload), IDS, 10) == want


def test_a_decoded_plan_is_made_when_first_read_and_the_message_is_a_plain_state() -> None:
    import copy
    import dataclasses
    import pickle

    msg = _state()
    payload = encode(msg)
    out = W.decode_state(2, payload, IDS)
    assert isinstance(out, StateMsg)
    assert StateMsg.plan_pos_ned_m.__get__(out) is None  # type: ignore[attr-defined]  # not made yet
    plan = out.plan_pos_ned_m
    assert plan is out.plan_pos_ned_m  # made once, then kept
    assert not plan.flags.writeable and plan.shape == (10, 3)
    assert out == W.quantise_state(msg)
    with pytest.raises(dataclasses.FrozenInstanceError):
        out.plan_pos_ned_m = np.zeros((0, 3))  # type: ignore[misc]
    for twin in (pickle.loads(pickle.dumps(W.decode_state(2, payload, IDS))), copy.copy(W.decode_state(2, payload, IDS)),
                 copy.deepcopy(out)):
        assert twin == out and np.array_equal(twin.plan_pos_ned_m, plan)
    moved = dataclasses.replace(W.decode_state(2, payload, IDS), seq=8)
    assert moved.seq == 8 and np.array_equal(moved.plan_pos_ned_m, plan)
    again = dataclasses.replace(out, plan_pos_ned_m=np.zeros((0, 3)))
    assert again.plan_pos_ned_m.shape == (0, 3) and out.plan_pos_ned_m is plan
    assert [f.name for f in dataclasses.fields(out)] == [f.name for f in dataclasses.fields(StateMsg)]
    assert "plan_pos_ned_m=array(" in repr(W.decode_state(2, payload, IDS))


def test_a_state_near_the_range_edge_has_its_knots_checked_at_decode() -> None:
    edge = W.MAX_ABS_POS_M - 1.0
    payload = bytearray(encode(_state(pos_ned_m=(edge, 0.0, -5.0), plan_pos_ned_m=np.array([[edge, 0.0, -5.0]] * 4),
                                      goal_ned_m=(edge, 0.0, -5.0))))
    assert W.decode_state(2, bytes(payload), IDS).plan_pos_ned_m.shape == (2, 3)
    struct.pack_into("<h", payload, W.STATE_FIXED_SIZE, 32000)  # the first knot 320 m beyond the edge
    assert _state_or_reason(W.decode_state, 2, bytes(payload), IDS) == "out_of_range"


plan_value = st.floats(allow_nan=True, allow_infinity=True) | st.floats(-400.0, 400.0) | st.sampled_from(
    [327.67, -327.67, 327.675, 327.665, 327.68, 1e5, -1e5])


@settings(max_examples=400, deadline=None)
@given(pos=st.tuples(*[st.floats(-1.5e5, 1.5e5)] * 3) | st.tuples(*[st.floats(-10.0, 10.0)] * 3),
       rows=st.lists(st.tuples(plan_value, plan_value, plan_value), max_size=30),
       dt=st.sampled_from([0.05, 0.1, 0.02, 0.07, 0.3]), spacing=st.sampled_from([0.1, 0.05, 0.2, 0.15]))
def test_encode_knots_are_the_numpy_knots_exactly(pos, rows, dt, spacing) -> None:
    """The plain-float knots encode packs are the numpy path's, value for value (or the same error)."""
    pos32 = W._f32x3(pos)
    plan = np.asarray(pos32) + np.array(rows, dtype=float).reshape(-1, 3)

    def numpy_path():  # type: ignore[no-untyped-def]
        spacing_ms, off = W._plan_offsets(pos32, plan, dt, spacing)
        return spacing_ms, off.ravel().tolist()

    with np.errstate(all="ignore"):
        want = _state_or_reason(numpy_path)
        got = _state_or_reason(W._knot_ints, pos32, plan, dt, spacing)
    assert got == want


any_float = st.floats(allow_nan=True, allow_infinity=True) | st.floats(-200.0, 200.0)


@settings(max_examples=400, deadline=None)
@given(pos=st.tuples(any_float, any_float, any_float), vel=st.tuples(any_float, any_float, any_float),
       goal=st.none() | st.tuples(any_float, any_float, any_float), dt=any_float | st.just(0.0),
       h=st.sampled_from([0, 4]), phase=st.integers(-1, 12), mode=st.integers(-1, 6), flags=st.integers(-1, 70),
       sender=st.integers(-1, 70000), seq=st.integers(-1, 2**32), stamp=any_float)
def test_encode_refuses_a_state_exactly_as_its_checks_do(pos, vel, goal, dt, h, phase, mode, flags, sender, seq,
                                                         stamp) -> None:
    """encode's one-expression check of a state's scalars lets through what _check_state and
    _check_header let through, and names what they name."""
    plan = np.asarray(pos if all(map(math.isfinite, pos)) else (0.0, 0.0, 0.0)) + np.zeros((h, 3))
    msg = StateMsg(sender, seq, stamp, pos, vel, dt, plan, phase, mode, flags, 1, goal)

    def checks():  # type: ignore[no-untyped-def]
        W._check_state(pos, vel, dt, h, phase, mode, flags, goal if goal is not None else pos)
        W._check_header(sender, 1, seq, stamp)

    want = _state_or_reason(checks)
    got = _state_or_reason(encode, msg, max_plan_len=255)
    if want is None:
        assert isinstance(got, bytes) or got in ("non_finite", "out_of_range")  # then only the knots can fail
        if isinstance(got, str):
            assert not all(map(math.isfinite, plan.ravel())) or max(map(abs, pos)) > W._SAFE_POS
    else:
        assert got == want
