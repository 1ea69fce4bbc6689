"""The rogue host's payloads (agent.sim.rogue_mutator): every mutation is produced, the same seed
gives the same bytes, and each shot's expected reason is what the swarm's own decoder says."""

from __future__ import annotations

import random

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent import wire
from agent.sim import rogue_mutator as rm
from agent.wire import MsgType

IDS = (1, 2, 3)


def _state(sender: int, seq: int, pos=(1.0, 2.0, -5.0), vel=(1.0, 0.0, 0.0), boot: int = 77) -> bytes:
    plan = np.array(pos) + np.array([[0.1 * (k + 1), 0.0, 0.0] for k in range(10)])
    return wire.encode(wire.StateMsg(sender, seq, 10.0 + seq, pos, vel, 0.1, plan, phase=wire.WirePhase.FLY,
                                     mode=wire.ControlMode.MPC, flags=3, boot_id=boot))


def _corpus() -> list[rm.Sample]:
    t = rm.template_payloads(IDS)
    out = [rm.Sample(rm.DEST_GROUP, _state(i, 5)) for i in IDS]
    out += [rm.Sample(rm.DEST_GROUP, t[MsgType.HEALTH]), rm.Sample(rm.DEST_STATE.format(id=2), _state(2, 9)),
            rm.Sample(rm.DEST_REFERENCE, t[MsgType.REFERENCE]), rm.Sample(rm.DEST_MISSION, t[MsgType.MISSION_CMD])]
    return out


def _decode_reason(shot: rm.Shot) -> str | None:
    """What agent.wire says of the shot on its destination (None: it decodes)."""
    if shot.dest == rm.DEST_GROUP:
        key_id = shot.payload[4] | shot.payload[5] << 8 if len(shot.payload) >= 6 else None
        allowed, expect = IDS, None
    elif shot.dest in (rm.DEST_REFERENCE, rm.DEST_MISSION):
        key_id, allowed, expect = None, (wire.COORDINATOR_ID,), rm.dest_type(shot.dest)
    else:
        key_id, allowed, expect = int(shot.dest.split("/")[1]), IDS, rm.dest_type(shot.dest)
    try:
        wire.decode(key_id, shot.payload, allowed, expect=expect)
    except wire.WireError as e:
        return e.reason
    return None


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), group=st.booleans())
def test_every_mutation_is_produced_on_every_destination(seed: int, group: bool) -> None:
    dests = rm.fuzz_dests([1, 2], group)
    fz = rm.Fuzzer(_corpus(), dests, IDS, seed)
    seen = {(s.dest, s.kind) for s in fz.shots(len(dests) * len(rm.MUTATIONS))}
    assert seen == {(d, k) for d in dests for k in rm.MUTATIONS}


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_the_same_seed_gives_the_same_shots(seed: int) -> None:
    dests = rm.fuzz_dests([1, 2, 3], True)
    a = [(s.dest, s.kind, s.payload) for s in rm.Fuzzer(_corpus(), dests, IDS, seed).shots(400)]
    b = [(s.dest, s.kind, s.payload) for s in rm.Fuzzer(_corpus(), dests, IDS, seed).shots(400)]
    c = [(s.dest, s.kind, s.payload) for s in rm.Fuzzer(_corpus(), dests, IDS, seed + 1).shots(400)]
    assert a == b
    assert a != c


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_an_expected_reason_is_the_one_the_decoder_gives(seed: int) -> None:
    dests = rm.fuzz_dests([1, 2], True)
    for shot in rm.Fuzzer(_corpus(), dests, IDS, seed).shots(len(dests) * len(rm.MUTATIONS) * 2):
        if shot.dest == rm.DEST_SEEN:
            assert shot.expect is None  # a query's payload is never decoded
            continue
        got = _decode_reason(shot)
        if shot.expect is not None:
            assert got == shot.expect, (shot.dest, shot.kind, shot.payload.hex())
        if shot.frame:  # refused on the frame: the cheap check finds it too
            assert got is not None and got in rm.FRAME_REASONS | {"out_of_range"}, (shot.kind, got)


def test_with_a_command_key_every_command_shot_is_expected_unauthenticated() -> None:
    dests = [rm.DEST_REFERENCE, rm.DEST_MISSION]
    shots = list(rm.Fuzzer(_corpus(), dests, IDS, 3, commands_tagged=True).shots(2 * len(rm.MUTATIONS)))
    assert {s.expect for s in shots} == {"unauthenticated"}
    assert {s.kind for s in shots} == set(rm.MUTATIONS)


@given(payload=st.binary(min_size=22, max_size=300), kind=st.sampled_from(rm.MUTATIONS), seed=st.integers(0, 99))
def test_any_payload_can_be_mutated_and_the_decoder_only_raises_wire_errors(payload: bytes, kind: str,
                                                                            seed: int) -> None:
    out = rm.mutate(payload, kind, random.Random(seed), IDS)
    assert isinstance(out, bytes)
    try:
        wire.decode(None, out, IDS)
    except wire.WireError:
        pass
    if kind == "zero_length":
        assert out == b""
    if kind in ("trailing", "huge"):
        assert len(out) > len(payload)


def test_a_forged_state_is_well_formed_claims_the_victim_and_sits_ahead_of_the_other() -> None:
    victim = wire.decode(2, _state(2, 500, boot=1234), IDS)
    other = wire.decode(1, _state(1, 40, pos=(10.0, 0.0, -5.0), vel=(2.0, 0.0, 0.0)), IDS)
    a = wire.decode(2, rm.forge_state(victim, other, 0), IDS)
    b = wire.decode(2, rm.forge_state(victim, other, 1), IDS)
    assert a.sender_id == b.sender_id == 2
    assert a.seq > victim.seq + 999 and b.seq == a.seq + 1
    assert a.boot_id == victim.boot_id and b.boot_id != victim.boot_id
    assert np.allclose(a.pos_ned_m, (12.0, 0.0, -5.0), atol=1e-3)  # 2 m ahead along its velocity
    assert np.allclose(a.plan_pos_ned_m[0], np.asarray(other.plan_pos_ned_m[0]) + (2.0, 0.0, 0.0), atol=0.02)
    # a guard that had the victim's real stream is taken over by it (what auth must stop)
    guard = wire.SequenceGuard()
    assert guard.admit((2, "state"), victim.boot_id, victim.seq) is None
    assert guard.admit((2, "state"), a.boot_id, a.seq) is None
    assert guard.admit((2, "state"), victim.boot_id, victim.seq + 1) == "replayed"


def test_a_still_drone_gets_its_phantom_north_of_it() -> None:
    victim = wire.decode(2, _state(2, 5), IDS)
    still = wire.decode(1, _state(1, 5, pos=(0.0, 3.0, -5.0), vel=(0.0, 0.0, 0.0)), IDS)
    got = wire.decode(2, rm.forge_state(victim, still, 0, ahead_m=2.0), IDS)
    assert np.allclose(got.pos_ned_m, (2.0, 3.0, -5.0), atol=1e-3)


@given(rate=st.floats(1.0, 20000.0), steps=st.lists(st.floats(0.0, 0.05), min_size=1, max_size=100),
       limit=st.one_of(st.none(), st.integers(1, 500)))
def test_pacing_keeps_the_rate_and_the_limit(rate: float, steps: list[float], limit: int | None) -> None:
    t, sent = 0.0, 0
    for dt in steps:
        t += dt
        n = rm.due_count(t, rate, sent, limit)
        assert n >= 0
        sent += n
        assert sent <= int(t * rate) + 1
        if limit is not None:
            assert sent <= limit
    assert sent == min(int(t * rate) + 1, limit if limit is not None else 10**12)


def test_reason_classes_cover_every_wire_reason() -> None:
    for r in wire.REASONS:
        assert rm.reason_class(r) != "other", r
    assert rm.classify_drops({"truncated": 3, "unauthenticated": 2, "replayed": 1, "bad_key": 4}) == {
        "frame": 3, "value": 0, "auth": 2, "sequence": 1, "flood": 0, "other": 4}


def test_replay_cycles_through_the_recording_in_order() -> None:
    c = _corpus()
    assert rm.replay_order(c, 2 * len(c) + 1) == c + c + c[:1]
    assert rm.replay_order([], 5) == []


@pytest.mark.parametrize("kind", ["unknown_id", "live_id"])
def test_an_id_change_on_a_key_is_an_id_mismatch(kind: str) -> None:
    shot = rm.Shot("agent/2/state", rm.mutate(_state(2, 5), kind, random.Random(1), IDS), kind, None, False)
    assert _decode_reason(shot) == "id_mismatch"
    assert rm.expected_reason(kind, shot.payload, shot.dest, IDS, False) == ("id_mismatch", True)


def test_tagged_commands_are_told_from_plain_ones() -> None:
    from agent.msg_auth import sign_command

    t = rm.template_payloads(IDS)
    plain = [rm.Sample(rm.DEST_MISSION, t[MsgType.MISSION_CMD])]
    tagged = [rm.Sample(rm.DEST_GROUP, sign_command(t[MsgType.REFERENCE], b"k" * 32, "demo", 123))]
    assert rm.commands_tagged(plain) is False
    assert rm.commands_tagged(tagged) is True
    assert rm.commands_tagged(_corpus()[:3]) is None


def test_the_latest_state_of_each_drone_is_the_last_heard() -> None:
    c = [rm.Sample(rm.DEST_GROUP, _state(1, 5)), rm.Sample(rm.DEST_GROUP, _state(1, 6)),
         rm.Sample(rm.DEST_GROUP, b"SW garbage"), rm.Sample("agent/2/state", _state(2, 9))]
    got = rm.latest_states(c, IDS)
    assert sorted(got) == [1, 2] and got[1].seq == 6 and got[2].seq == 9


def test_the_rogue_reads_the_states_of_an_authenticated_swarm_it_cannot_sign() -> None:
    """Tagged states (agent.msg_auth) are still read for their positions: the spoof forges
    from them, untagged, and the drones refuse it as `unauthenticated`."""
    from agent.msg_auth import sign_state

    plain = wire.encode(wire.StateMsg(2, 7, 5.0, (1.0, 2.0, -5.0), (0.0, 0.0, 0.0), 0.1, np.zeros((0, 3))))
    tagged = sign_state(plain, b"k" * 32, "demo", 1_000)
    states = rm.latest_states([rm.Sample("group", tagged)], (1, 2, 3))
    assert states[2].pos_ned_m == pytest.approx((1.0, 2.0, -5.0)) and states[2].seq == 7
    with pytest.raises(wire.WireError):
        rm.decode_heard(tagged[:-1], (1, 2, 3))  # a cut tag is not a message
