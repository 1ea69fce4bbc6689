"""The rogue host's payloads (pure): mutations of recorded swarm-bus bytes, forged states, pacing.

A rogue host on the air (agent.sim.rogue, the thin adapter that sends) first records what the
swarm really sends, then sends bytes made here from those recordings:

* `fuzz`: every mutation of MUTATIONS in turn (`Fuzzer.shots`), each on a recorded payload of the
  kind its destination carries (or a template made with agent.wire when nothing of that kind
  was heard). Deterministic from the seed: the same corpus and seed give the same bytes.
* `spoof`: well-formed StateMsgs claiming a live drone's id with a sequence that jumps (and every
  other one a new boot id), placed `ahead_m` ahead of another drone (`forge_state`).
* `replay` and `flood` re-send recorded bytes as they are (`replay_order`).

Each shot carries the drop reason a receiver must give it (`Shot.expect`, from how it was made:
`expected_reason`) where that reason does not depend on what the receiver already holds, and
whether even a receiver that only checks frames (agent.wire.check_frame) finds it (`frame`).
Bit flips, another live id, a jump in seq or boot: `expect` None (they may pass the wire checks;
that is the point of them). No I/O, no clock: the adapter passes time in (`due_count`).
"""

from __future__ import annotations

import math
import random
import struct
from dataclasses import dataclass
from typing import Iterator, Mapping, Sequence

import numpy as np

from agent import wire
from agent.wire import MsgType

#: Where a payload goes. Zenoh keys are relative to `swarm/<swarm>/`; "group" is the multicast
#: state group (radio deployment); "seen" a get on the agents' seen queryable.
DEST_STATE = "agent/{id}/state"
DEST_HEALTH = "agent/{id}/health"
DEST_REFERENCE = "cmd/reference"
DEST_MISSION = "cmd/mission"
DEST_SEEN = "seen"
DEST_GROUP = "group"

MUTATIONS = (
    "zero_length",  # b""
    "truncate",  # cut short anywhere
    "bad_magic",  # not "SW"
    "wrong_version",  # our magic, another wire version
    "bad_type",  # a message type that does not exist
    "trailing",  # bytes appended
    "huge",  # a state with 255 knots (over any plan length); other kinds: 4000 bytes appended
    "non_finite",  # NaN or inf in a float field
    "unknown_id",  # a sender id outside the swarm
    "bit_flip",  # 1..8 random bits flipped anywhere
    "live_id",  # another live drone's id in the header
    "seq_jump",  # the sequence number far ahead
    "new_boot",  # another boot id (a restart, or a forger)
)

#: Reasons every receiver gives on the frame alone (wire.check_frame): counted even for a
#: sample a newer one supersedes in its ring.
FRAME_REASONS = frozenset({"truncated", "bad_magic", "bad_version", "bad_type", "wrong_type", "trailing_bytes",
                           "id_mismatch", "unknown_id"})
#: Reason classes the lab's summary and the tests compare (agents' drops against shots sent).
REASON_CLASSES: Mapping[str, frozenset[str]] = {
    "frame": FRAME_REASONS,
    "value": frozenset({"non_finite", "out_of_range", "bad_body"}),
    "auth": frozenset({"unauthenticated", "stale_command", "stale_state"}),
    "sequence": frozenset({"replayed", "old_boot", "contested"}),
    "flood": frozenset({"flood"}),
}

_COMMAND_TYPES = (int(MsgType.REFERENCE), int(MsgType.MISSION_CMD))
_STAMP_OFFSET = 14  # the header's f64 stamp
_POS_OFFSET = wire.HEADER_SIZE  # a state's f32 position / a health message's first f64
_SENDER = struct.Struct("<H")
_U32 = struct.Struct("<I")
_F64 = struct.Struct("<d")
_F32 = struct.Struct("<f")
_NON_FINITE = (math.nan, math.inf, -math.inf)


def reason_class(reason: str) -> str:
    for name, reasons in REASON_CLASSES.items():
        if reason in reasons:
            return name
    return "other"


def classify_drops(dropped: Mapping[str, int]) -> dict[str, int]:
    """An agent's drop counters by reason -> counts by REASON_CLASSES (plus "other")."""
    out = {k: 0 for k in (*REASON_CLASSES, "other")}
    for reason, n in dropped.items():
        out[reason_class(reason)] += int(n)
    return out


@dataclass(frozen=True, slots=True)
class Sample:
    """A payload the rogue heard: where (a DEST_* with the id filled in, or DEST_GROUP) and what."""

    dest: str
    payload: bytes


@dataclass(frozen=True, slots=True)
class Shot:
    dest: str
    payload: bytes
    kind: str  # a MUTATIONS entry, or "spoof", "replay", "flood"
    #: The drop reason every receiver that looks at it must give; None where it depends on the
    #: receiver's state or the mutation may leave a valid message.
    expect: str | None
    #: The reason is given on the frame alone (counted even when superseded in a ring).
    frame: bool


def msg_type(payload: bytes) -> int | None:
    return payload[3] if len(payload) >= 4 else None


def dest_type(dest: str) -> MsgType | None:
    """The message type a Zenoh key carries (None: the group or the seen queryable carry any)."""
    if dest.endswith("/state"):
        return MsgType.STATE
    if dest.endswith("/health"):
        return MsgType.HEALTH
    if dest == DEST_REFERENCE:
        return MsgType.REFERENCE
    if dest == DEST_MISSION:
        return MsgType.MISSION_CMD
    return None


def expected_reason(kind: str, payload: bytes, dest: str, swarm_ids: Sequence[int],
                    commands_tagged: bool) -> tuple[str | None, bool]:
    """(reason, frame) a receiver gives a mutated payload (see `Shot`). `commands_tagged`: the
    swarm has a command key (agent.msg_auth), so a command is refused on its tag first.
    `frame`: agent.wire.check_frame alone refuses it (the cheap check every sample gets)."""
    mtype = msg_type(payload)
    key_id = _key_id(dest)
    is_cmd_dest = dest in (DEST_REFERENCE, DEST_MISSION)
    on_group_cmd = dest == DEST_GROUP and len(payload) >= wire.HEADER_SIZE and mtype in _COMMAND_TYPES
    if dest == DEST_SEEN:
        return None, False  # a query: its payload is never decoded
    if commands_tagged and (is_cmd_dest or on_group_cmd):
        return "unauthenticated", True  # the trailer is checked before anything else
    if is_cmd_dest:
        allowed: frozenset[int] = frozenset({wire.COORDINATOR_ID})
    else:
        allowed = frozenset(swarm_ids)
    if dest == DEST_GROUP:
        key_id = _sender(payload)
    try:
        wire.check_frame(key_id, payload, allowed, dest_type(dest))
        frame = False
    except wire.WireError:
        frame = True
    reason: str | None
    if kind in ("zero_length", "truncate"):
        reason = "truncated"
    elif kind == "bad_magic":
        reason = "bad_magic"
    elif kind == "wrong_version":
        reason = "bad_version"
    elif kind == "bad_type":
        reason = "bad_type"
    elif kind == "trailing":
        reason = "trailing_bytes"
    elif kind == "huge":
        reason = "out_of_range" if mtype == MsgType.STATE else "trailing_bytes"
    elif kind == "unknown_id":
        reason = "id_mismatch" if key_id is not None and dest != DEST_GROUP else "unknown_id"
    elif kind == "live_id" and key_id is not None and dest != DEST_GROUP:
        reason = "id_mismatch"
    elif kind == "non_finite":
        reason = "non_finite"
    else:
        return None, frame
    return reason, frame


def mutate(payload: bytes, kind: str, rng: random.Random, swarm_ids: Sequence[int]) -> bytes:
    """One mutation of a wire payload (at least a header's worth of bytes, except for kinds that
    do not need one). Deterministic for a given rng state."""
    p = bytearray(payload)
    n = len(p)
    if kind == "zero_length":
        return b""
    if kind == "truncate":
        return bytes(p[: rng.randrange(1, n)]) if n > 1 else b""
    if kind == "bad_magic":
        magic = b"SW"
        while magic == b"SW":
            magic = bytes((rng.randrange(256), rng.randrange(256)))
        return magic + bytes(p[2:])
    if kind == "wrong_version":
        v = rng.randrange(255)
        p[2] = v if v != wire.WIRE_VERSION else 255
        return bytes(p)
    if kind == "bad_type":
        p[3] = rng.choice((0, 5, 6, 99, 255))
        return bytes(p)
    if kind == "trailing":
        return bytes(p) + rng.randbytes(rng.randrange(1, 65))
    if kind == "huge":
        if msg_type(payload) == MsgType.STATE and n >= wire.STATE_FIXED_SIZE:
            body = bytearray(p[: wire.STATE_FIXED_SIZE])
            struct.pack_into("<H", body, wire.STATE_FIXED_SIZE - 7, 100)  # a knot spacing to go with them
            body[wire.STATE_FIXED_SIZE - 1] = 255
            return bytes(body) + rng.randbytes(255 * 6)
        return bytes(p) + rng.randbytes(4000)
    if kind == "non_finite":
        value = rng.choice(_NON_FINITE)
        mtype = msg_type(payload)
        if mtype == MsgType.STATE and n >= wire.STATE_FIXED_SIZE:
            _F32.pack_into(p, _POS_OFFSET + 4 * rng.randrange(3), value)
        elif mtype == MsgType.HEALTH and n >= _POS_OFFSET + 24:
            _F64.pack_into(p, _POS_OFFSET + 8 * rng.randrange(3), value)
        else:
            _F64.pack_into(p, _STAMP_OFFSET, value)
        return bytes(p)
    if kind == "unknown_id":
        taken = set(swarm_ids) | {wire.COORDINATOR_ID} if msg_type(payload) not in _COMMAND_TYPES else {0}
        other = rng.choice((200, 251, 999, 65535))
        while other in taken:
            other += 1
        _SENDER.pack_into(p, 4, other & 0xFFFF)
        return bytes(p)
    if kind == "bit_flip":
        for _ in range(rng.randrange(1, 9)):
            bit = rng.randrange(8 * n)
            p[bit // 8] ^= 1 << (bit % 8)
        return bytes(p)
    if kind == "live_id":
        (own,) = _SENDER.unpack_from(p, 4)
        others = [i for i in swarm_ids if i != own] or list(swarm_ids)
        _SENDER.pack_into(p, 4, rng.choice(others))
        return bytes(p)
    if kind == "seq_jump":
        (seq,) = _U32.unpack_from(p, 10)
        _U32.pack_into(p, 10, (seq + rng.randrange(1000, 1_000_000)) & 0xFFFFFFFF)
        return bytes(p)
    if kind == "new_boot":
        _U32.pack_into(p, 6, rng.randrange(1, 1 << 32))
        return bytes(p)
    raise ValueError(f"unknown mutation {kind!r}; one of {', '.join(MUTATIONS)}")


_NEEDS_HEADER = frozenset(MUTATIONS) - {"zero_length", "truncate", "trailing", "bit_flip"}


# ----------------------------------------------------------------------------- templates
def template_payloads(swarm_ids: Sequence[int], sender_id: int | None = None) -> dict[MsgType, bytes]:
    """One valid message of each kind (agent.wire), for a destination nothing was heard on:
    states and health from `sender_id` (default: the lowest id), commands from the coordinator."""
    sid = min(swarm_ids) if sender_id is None else sender_id
    plan = np.array([[0.1 * (k + 1), 0.0, -5.0] for k in range(10)])
    return {
        MsgType.STATE: wire.encode(wire.StateMsg(sid, 1, 1.0, (0.0, 0.0, -5.0), (0.1, 0.0, 0.0), 0.1, plan,
                                                 boot_id=1)),
        MsgType.HEALTH: wire.encode(wire.HealthMsg(sid, 1, 1.0, tick_rate_hz=50.0, boot_id=1, heard_ids=tuple(
            i for i in swarm_ids if i != sid))),
        MsgType.REFERENCE: wire.encode(wire.ReferenceMsg(0, 1, 1.0, 1, (0.0, 0.0), 5.0, 0.0, "polygon", 4.0,
                                                         boot_id=1)),
        MsgType.MISSION_CMD: wire.encode(wire.MissionCmdMsg(0, 1, 1.0, "hold", boot_id=1)),
    }


# ----------------------------------------------------------------------------- fuzz
class Fuzzer:
    """Shots over `dests`, round-robin, and every mutation in turn on each (so any run of
    len(MUTATIONS) x len(dests) shots produces every mutation on every destination). The payload
    is a recorded one of the destination's kind (the group: any recorded there), chosen by the
    seeded rng; a template where nothing of that kind was heard."""

    def __init__(self, corpus: Sequence[Sample], dests: Sequence[str], swarm_ids: Sequence[int], seed: int,
                 commands_tagged: bool = False) -> None:
        if not dests:
            raise ValueError("fuzz needs at least one destination")
        self.rng = random.Random(seed)
        self.dests = tuple(dests)
        self.swarm_ids = tuple(sorted(swarm_ids))
        self.commands_tagged = commands_tagged
        self._pool: dict[str, list[bytes]] = {}
        for d in self.dests:
            want = dest_type(d)
            templates = template_payloads(self.swarm_ids, _key_id(d))
            if d == DEST_GROUP:
                got = [s.payload for s in corpus if s.dest == DEST_GROUP and len(s.payload) >= wire.HEADER_SIZE]
            elif d == DEST_SEEN:
                got = [s.payload for s in corpus if dest_type(s.dest) == MsgType.STATE or s.dest == DEST_GROUP]
            else:
                got = [s.payload for s in corpus if s.dest == d or (
                    len(s.payload) >= wire.HEADER_SIZE and msg_type(s.payload) == want
                    and _sender(s.payload) == _key_id(d))]
            self._pool[d] = got or [templates[want or MsgType.STATE]]
        self._n = 0

    def next_shot(self) -> Shot:
        n = self._n
        self._n += 1
        dest = self.dests[n % len(self.dests)]
        kind = MUTATIONS[(n // len(self.dests)) % len(MUTATIONS)]
        pool = self._pool[dest]
        base = pool[self.rng.randrange(len(pool))]
        if kind in _NEEDS_HEADER and len(base) < wire.HEADER_SIZE:
            base = template_payloads(self.swarm_ids)[MsgType.STATE]
        payload = mutate(base, kind, self.rng, self.swarm_ids)
        expect, frame = expected_reason(kind, payload, dest, self.swarm_ids, self.commands_tagged)
        return Shot(dest, payload, kind, expect, frame)

    def shots(self, count: int) -> Iterator[Shot]:
        for _ in range(count):
            yield self.next_shot()


def _sender(payload: bytes) -> int | None:
    return _SENDER.unpack_from(payload, 4)[0] if len(payload) >= 6 else None


def _key_id(dest: str) -> int | None:
    parts = dest.split("/")
    return int(parts[1]) if len(parts) == 3 and parts[0] == "agent" and parts[1].isdigit() else None


def fuzz_dests(target_ids: Sequence[int], group: bool) -> list[str]:
    """Every destination the issue names for these targets: their state and health keys, both
    command keys, the seen queryable and (radio deployment) the group, which then carries the
    states and health: it gets as many shots as the state and health keys together."""
    keys = [DEST_STATE.format(id=i) for i in target_ids] + [DEST_HEALTH.format(id=i) for i in target_ids]
    out = keys + [DEST_REFERENCE, DEST_MISSION, DEST_SEEN]
    if group:
        out += [DEST_GROUP] * len(keys)
    return out


def seen_parameters(rng: random.Random, swarm_ids: Sequence[int]) -> str:
    """Parameters of a get on the seen queryable: real ids, garbage, huge lists, empty."""
    choice = rng.randrange(5)
    if choice == 0:
        return "ids=" + ",".join(str(i) for i in swarm_ids)
    if choice == 1:
        return "ids=" + ",".join(str(rng.randrange(-5, 70000)) for _ in range(rng.randrange(1, 300)))
    if choice == 2:
        return "ids=" + rng.randbytes(rng.randrange(1, 64)).hex()
    if choice == 3:
        return ";".join(f"k{k}=v" for k in range(rng.randrange(1, 50)))
    return ""


# ----------------------------------------------------------------------------- spoof
def forge_state(victim: wire.StateMsg, ahead_of: wire.StateMsg, n: int, ahead_m: float = 2.0,
                seq_jump: int = 1000) -> bytes:
    """The n-th forged state (n = 0, 1, ...): drone `victim.sender_id`'s id, its seq jumped ahead
    (`seq_jump` + n past its last), every other one under a new boot id, placed `ahead_m` ahead
    of drone `ahead_of` (along its velocity; north when it stands still), with its velocity and
    its plan shifted alike. A well-formed message: it passes every wire check."""
    vel = np.asarray(ahead_of.vel_ned_m_s, dtype=float)
    horiz = np.array([vel[0], vel[1], 0.0])
    speed = float(np.linalg.norm(horiz))
    direction = horiz / speed if speed > 0.2 else np.array([1.0, 0.0, 0.0])
    shift = ahead_m * direction
    pos = tuple(float(x) for x in np.asarray(ahead_of.pos_ned_m) + shift)
    plan = np.asarray(ahead_of.plan_pos_ned_m, dtype=float).reshape(-1, 3) + shift
    boot = victim.boot_id if n % 2 == 0 else (victim.boot_id ^ (0x5A5A0000 + n)) or 1
    msg = wire.StateMsg(
        sender_id=victim.sender_id, seq=(victim.seq + seq_jump + n) & 0xFFFFFFFF, stamp_s=ahead_of.stamp_s,
        pos_ned_m=pos, vel_ned_m_s=tuple(float(v) for v in vel), plan_dt_s=ahead_of.plan_dt_s if len(plan) else 0.0,
        plan_pos_ned_m=plan, phase=ahead_of.phase, mode=ahead_of.mode, flags=ahead_of.flags, boot_id=boot,
        goal_ned_m=pos)
    return wire.encode(msg)


# ----------------------------------------------------------------------------- replay, pacing
def replay_order(corpus: Sequence[Sample], count: int) -> list[Sample]:
    """`count` recorded samples in the order they were heard, over and over."""
    if not corpus:
        return []
    return [corpus[k % len(corpus)] for k in range(count)]


def due_count(elapsed_s: float, rate_hz: float, sent: int, limit: int | None = None) -> int:
    """How many more to send now to keep `rate_hz` since the start (at most `limit` in all)."""
    want = int(math.floor(max(0.0, elapsed_s) * rate_hz)) + 1
    if limit is not None:
        want = min(want, limit)
    return max(0, want - sent)


def commands_tagged(corpus: Sequence[Sample]) -> bool | None:
    """Whether the recorded commands carry the swarm's command tag (agent.msg_auth: 24 bytes
    after the message); None when no command was heard."""
    from agent.msg_auth import TRAILER_BYTES

    seen = None
    for s in corpus:
        if msg_type(s.payload) not in _COMMAND_TYPES or len(s.payload) < wire.HEADER_SIZE:
            continue
        try:
            wire.decode(None, s.payload, (wire.COORDINATOR_ID,))
            return False
        except wire.WireError as e:
            if e.reason != "trailing_bytes":
                continue
        try:
            wire.decode(None, s.payload[:-TRAILER_BYTES], (wire.COORDINATOR_ID,))
            seen = True
        except wire.WireError:
            continue
    return seen


def decode_heard(payload: bytes, swarm_ids: Sequence[int], expect: MsgType | None = None) -> wire.Msg:
    """A heard message decoded as it is, or without the 24-byte tag of an authenticated swarm
    (agent.msg_auth: the rogue cannot check the tag, but it can read what it covers)."""
    from agent.msg_auth import TRAILER_BYTES

    try:
        return wire.decode(None, payload, swarm_ids, expect=expect)
    except wire.WireError as e:
        if e.reason != "trailing_bytes" or len(payload) <= TRAILER_BYTES:
            raise
    return wire.decode(None, payload[:-TRAILER_BYTES], swarm_ids, expect=expect)


def latest_states(corpus: Sequence[Sample], swarm_ids: Sequence[int]) -> dict[int, wire.StateMsg]:
    """The newest well-formed state heard from each drone (highest seq of its newest boot),
    tagged (an authenticated swarm) or not."""
    out: dict[int, wire.StateMsg] = {}
    for s in corpus:
        if msg_type(s.payload) != MsgType.STATE:
            continue
        try:
            m = decode_heard(s.payload, swarm_ids, expect=MsgType.STATE)
        except wire.WireError:
            continue
        assert isinstance(m, wire.StateMsg)
        out[m.sender_id] = m  # in the order heard: the last one wins
    return out
