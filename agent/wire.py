"""The swarm bus wire format: the ONLY code that encodes or decodes Zenoh payloads.

Why a hand-rolled binary format: a drone publishes its state and predicted plan at up to 200 Hz
to every neighbour; a fixed little-endian `struct` layout is compact (~300 bytes for a 20-step
plan), costs microseconds to pack and unpack, has no schema compiler, and is easy to validate
completely. Every message starts with the same 22-byte header:

    offset size type  field
    0      2    bytes magic  b"SW"
    2      1    u8    version (WIRE_VERSION)
    3      1    u8    message type (MsgType)
    4      2    u16   sender id (drone id; 0 = coordinator)
    6      4    u32   boot id (random per process: distinguishes a restart from a replay)
    10     4    u32   sequence number (per sender and message type, starts at 1)
    14     8    f64   sender stamp (s, the SENDER's clock: informational only)

Freshness is judged on the receiver's clock at receipt, never on the sender's stamp, so a skewed
clock cannot make stale data look fresh. The body layouts are in docs/swarm_bus.md.

`decode()` validates everything (magic, version, type, exact length, finiteness, ranges, codes,
the sender id against the key expression and the swarm) and raises only `WireError(reason)`
with a reason from `REASONS`. Replays are caught by `SequenceGuard` (pure, per stream).
Plans travel as float32 (0.1 mm resolution at 1 km); everything else is float64 and exact.
Pure: no I/O, no clock.
"""

from __future__ import annotations

import json
import math
import secrets
import struct
import threading
from collections import deque
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any, Collection, Hashable, Sequence, Union

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "WIRE_VERSION",
    "MAGIC",
    "COORDINATOR_ID",
    "REASONS",
    "WireError",
    "MsgType",
    "WirePhase",
    "ControlMode",
    "StateFlag",
    "StateMsg",
    "HealthMsg",
    "ReferenceMsg",
    "MissionCmdMsg",
    "Msg",
    "MISSION_CMDS",
    "SHAPE_CODES",
    "encode",
    "decode",
    "SequenceGuard",
    "Receiver",
    "new_boot_id",
]

MAGIC = b"SW"
WIRE_VERSION = 4  # 2: ReferenceMsg carries slot_of; 3: ControlMode.PROBE; 4: StateMsg goal + JAMMED
#: Sender id of a coordinator (`swarmctl`); drone ids are 1..255.
COORDINATOR_ID = 0

#: Every reason a payload can be refused (the bus counts drops per reason).
REASONS = (
    "bad_magic",  # not our format
    "bad_version",  # our format, another version
    "bad_type",  # unknown message type
    "wrong_type",  # a valid message of a type this key does not carry
    "truncated",  # shorter than its layout says
    "trailing_bytes",  # longer than its layout says
    "non_finite",  # NaN or inf anywhere
    "out_of_range",  # a value outside its physical/protocol range, or an unknown code
    "bad_body",  # mission command JSON body malformed
    "id_mismatch",  # payload sender id differs from the id in the key expression (spoofing)
    "unknown_id",  # sender id not in the swarm
    "replayed",  # sequence number not newer than the last one accepted from this boot
    "old_boot",  # a message from a previous boot of this sender
)

MAX_ABS_POS_M = 1.0e5  # 100 km from the shared origin
MAX_SPEED_M_S = 100.0
MAX_PLAN_DT_S = 10.0
MAX_POINTS = 255
MAX_CMD_BODY_BYTES = 4096
_U32 = 0xFFFFFFFF


class WireError(Exception):
    """A payload was refused; `reason` is one of REASONS (for counting), `detail` is for the log."""

    def __init__(self, reason: str, detail: str = "") -> None:
        assert reason in REASONS, reason
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}" if detail else reason)


class MsgType(IntEnum):
    STATE = 1
    HEALTH = 2
    REFERENCE = 3
    MISSION_CMD = 4


class WirePhase(IntEnum):
    """Mission phase codes; names match agent.runtime.mission.Phase (`WirePhase[phase.name]`)."""

    UNKNOWN = 0
    CONNECT = 1
    WAIT_READY = 2
    WAIT_START = 3
    TAKEOFF = 4
    FLY = 5
    HOLD = 6
    LANDING = 7
    LANDED = 8
    ARMING = 9
    FAILSAFE = 10


class ControlMode(IntEnum):
    """Which rung of the fallback ladder produced the command."""

    NONE = 0
    MPC = 1
    SHIFTED = 2
    CONSENSUS = 3
    HOLD = 4
    PROBE = 5  # the vehicle-response identification manoeuvre (filtered like every command)


class StateFlag(IntEnum):
    ARMED = 1
    IN_AIR = 2
    FC_LINK_UP = 4
    PLAN_VALID = 8
    LANDED = 16
    #: No progress towards a goal that stands still (agent.control.traffic): drones it outranks
    #: give way; `goal_ned_m` says where it is going.
    JAMMED = 32


_ALL_FLAGS = sum(int(f) for f in StateFlag)
_PHASES = frozenset(int(p) for p in WirePhase)
_MODES = frozenset(int(m) for m in ControlMode)
SHAPE_CODES = {"polygon": 0, "circle": 1, "line": 2, "wedge": 3, "grid": 4, "points": 5}
_SHAPE_NAMES = {v: k for k, v in SHAPE_CODES.items()}
MISSION_CMDS = ("takeoff", "land", "hold", "resume", "form", "move")
#: Parameters each mission command may carry (anything else is refused).
_CMD_PARAMS: dict[str, frozenset[str]] = {
    "takeoff": frozenset({"altitude_m"}),
    "land": frozenset(),
    "hold": frozenset(),
    "resume": frozenset(),
    "form": frozenset({"shape", "spacing_m", "heading_deg"}),
    "move": frozenset({"centre_ned_m", "speed_m_s"}),
}


def new_boot_id() -> int:
    """A random non-zero 32-bit id, drawn once per process (restart != replay)."""
    return secrets.randbits(32) or 1


# ----------------------------------------------------------------------------- messages


def _vec3(v: Sequence[float]) -> tuple[float, float, float]:
    a, b, c = v
    return (float(a), float(b), float(c))


@dataclass(frozen=True, slots=True, eq=False)
class StateMsg:
    """A drone's state and predicted plan, shared NED frame.

    plan_pos_ned_m: (H, 3) positions at t = stamp + (k+1) * plan_dt_s, k = 0..H-1; float32 on the wire.
    goal_ned_m: where the drone is going (its slot now); None encodes its position.
    """

    sender_id: int
    seq: int
    stamp_s: float
    pos_ned_m: tuple[float, float, float]
    vel_ned_m_s: tuple[float, float, float]
    plan_dt_s: float
    plan_pos_ned_m: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)))
    phase: int = WirePhase.UNKNOWN
    mode: int = ControlMode.NONE
    flags: int = 0
    boot_id: int = 0
    goal_ned_m: tuple[float, float, float] | None = None

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, StateMsg):
            return NotImplemented
        return (
            (self.sender_id, self.seq, self.stamp_s, tuple(self.pos_ned_m), tuple(self.vel_ned_m_s),
             self.plan_dt_s, self.phase, self.mode, self.flags, self.boot_id, self.goal())
            == (other.sender_id, other.seq, other.stamp_s, tuple(other.pos_ned_m), tuple(other.vel_ned_m_s),
                other.plan_dt_s, other.phase, other.mode, other.flags, other.boot_id, other.goal())
            and np.array_equal(np.asarray(self.plan_pos_ned_m), np.asarray(other.plan_pos_ned_m))
        )

    __hash__ = None  # type: ignore[assignment]

    def has_flag(self, flag: StateFlag) -> bool:
        return bool(self.flags & flag)

    def goal(self) -> tuple[float, float, float]:
        """The goal as sent: the position when none was given."""
        return _vec3(self.goal_ned_m if self.goal_ned_m is not None else self.pos_ned_m)


@dataclass(frozen=True, slots=True)
class HealthMsg:
    """Loop figures at 1 Hz, for operators and monitors (never used for control)."""

    sender_id: int
    seq: int
    stamp_s: float
    tick_rate_hz: float = 0.0
    deadline_miss_ratio: float = 0.0
    tick_p99_ms: float = 0.0
    neighbours_fresh: int = 0
    lambda_2: float = 0.0
    fc_link_up: bool = False
    armed: bool = False
    mission_phase: int = WirePhase.UNKNOWN
    control_mode: int = ControlMode.NONE
    neighbours_stale: int = 0
    neighbours_lost: int = 0
    skipped_ticks: int = 0
    mpc_fallbacks: int = 0
    uptime_s: float = 0.0
    #: Coarse own position/velocity (shared NED): lets every drone find who is NEAR it at 1 Hz
    #: without subscribing to everyone's full-rate state.
    pos_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    vel_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    boot_id: int = 0


@dataclass(frozen=True, slots=True)
class ReferenceMsg:
    """The coordinator's slow reference: where the formation is and what shape it has.

    ref_version increases with every new reference (the coordinator seeds it from wall-clock
    milliseconds so it keeps increasing across swarmctl invocations).
    """

    sender_id: int
    seq: int
    stamp_s: float
    ref_version: int
    centre_ned_m: tuple[float, float]  # north, east (m), shared NED frame
    altitude_m: float
    heading_deg: float
    shape: str
    spacing_m: float
    speed_m_s: float = 0.0  # max speed of the centre towards a new position; 0: the agent's default
    points: tuple[tuple[float, float, float], ...] = ()  # shape "points": NED offsets (m)
    boot_id: int = 0
    #: slot_of[k] = slot index of the k-th drone (sorted ids): the coordinator's assignment
    #: (a permutation of 0..K-1); empty: drone k flies slot k.
    slot_of: tuple[int, ...] = ()


@dataclass(frozen=True, slots=True)
class MissionCmdMsg:
    """A mission command (takeoff|land|hold|resume|form|move); params unused by a cmd are None."""

    sender_id: int
    seq: int
    stamp_s: float
    cmd: str
    shape: str | None = None
    spacing_m: float | None = None
    heading_deg: float | None = None
    centre_ned_m: tuple[float, float] | None = None
    altitude_m: float | None = None
    speed_m_s: float | None = None
    targets: tuple[int, ...] = ()  # drone ids; empty: every drone
    boot_id: int = 0

    def applies_to(self, drone_id: int) -> bool:
        return not self.targets or drone_id in self.targets


Msg = Union[StateMsg, HealthMsg, ReferenceMsg, MissionCmdMsg]

# ----------------------------------------------------------------------------- layouts

_HEADER = struct.Struct("<2sBBHIId")
_STATE = struct.Struct("<3d3ddBBHH3d")
_HEALTH = struct.Struct("<dddHdBBBBHHIId3d3d")
_REFERENCE = struct.Struct("<Q2dddddBH")
_POINT = struct.Struct("<3d")
_CMD_LEN = struct.Struct("<H")
HEADER_SIZE = _HEADER.size
STATE_FIXED_SIZE = HEADER_SIZE + _STATE.size


def _header(mtype: MsgType, sender_id: int, boot_id: int, seq: int, stamp_s: float) -> bytes:
    _check_header(sender_id, boot_id, seq, stamp_s)
    return _HEADER.pack(MAGIC, WIRE_VERSION, mtype, sender_id, boot_id, seq, stamp_s)


def _check_header(sender_id: int, boot_id: int, seq: int, stamp_s: float) -> None:
    if not 0 <= sender_id <= 0xFFFF:
        raise WireError("out_of_range", f"sender_id {sender_id}")
    if not 0 <= boot_id <= _U32:
        raise WireError("out_of_range", f"boot_id {boot_id}")
    if not 0 <= seq <= _U32:
        raise WireError("out_of_range", f"seq {seq}")
    if not math.isfinite(stamp_s):
        raise WireError("non_finite", "stamp_s")


def _finite(name: str, *values: float) -> None:
    for v in values:
        if not math.isfinite(v):
            raise WireError("non_finite", name)


def _within(name: str, value: float, lo: float, hi: float) -> None:
    if not math.isfinite(value):
        raise WireError("non_finite", name)
    if not lo <= value <= hi:
        raise WireError("out_of_range", f"{name}={value!r} not in [{lo}, {hi}]")


def _check_state(pos: Sequence[float], vel: Sequence[float], plan_dt_s: float, plan: NDArray[Any],
                 phase: int, mode: int, flags: int, max_plan_len: int, goal: Sequence[float]) -> None:
    _finite("pos_ned_m", *pos)
    _finite("goal_ned_m", *goal)
    for v in goal:
        if abs(v) > MAX_ABS_POS_M:
            raise WireError("out_of_range", f"goal_ned_m component {v!r}")
    _finite("vel_ned_m_s", *vel)
    _finite("plan_dt_s", plan_dt_s)
    for v in pos:
        if abs(v) > MAX_ABS_POS_M:
            raise WireError("out_of_range", f"pos_ned_m component {v!r}")
    for v in vel:
        if abs(v) > MAX_SPEED_M_S:
            raise WireError("out_of_range", f"vel_ned_m_s component {v!r}")
    if plan.shape[0] and not 0.0 < plan_dt_s <= MAX_PLAN_DT_S:
        raise WireError("out_of_range", f"plan_dt_s {plan_dt_s!r}")
    if not 0.0 <= plan_dt_s <= MAX_PLAN_DT_S:
        raise WireError("out_of_range", f"plan_dt_s {plan_dt_s!r}")
    if plan.shape[0] > max_plan_len:
        raise WireError("out_of_range", f"plan length {plan.shape[0]} > {max_plan_len}")
    if plan.size:
        if not np.isfinite(plan).all():
            raise WireError("non_finite", "plan_pos_ned_m")
        if float(np.abs(plan).max()) > MAX_ABS_POS_M:
            raise WireError("out_of_range", "plan_pos_ned_m")
    if phase not in _PHASES:
        raise WireError("out_of_range", f"phase code {phase}")
    if mode not in _MODES:
        raise WireError("out_of_range", f"mode code {mode}")
    if flags & ~_ALL_FLAGS:
        raise WireError("out_of_range", f"unknown flag bits {flags:#x}")


def _check_health(m: HealthMsg) -> None:
    _within("tick_rate_hz", m.tick_rate_hz, 0.0, 1.0e4)
    _within("deadline_miss_ratio", m.deadline_miss_ratio, 0.0, 1.0)
    _within("tick_p99_ms", m.tick_p99_ms, 0.0, 1.0e6)
    _within("lambda_2", m.lambda_2, -1.0e-6, 1.0e6)
    _within("uptime_s", m.uptime_s, 0.0, 1.0e10)
    for v in m.pos_ned_m:
        _within("pos_ned_m", v, -MAX_ABS_POS_M, MAX_ABS_POS_M)
    for v in m.vel_ned_m_s:
        _within("vel_ned_m_s", v, -MAX_SPEED_M_S, MAX_SPEED_M_S)
    if m.mission_phase not in _PHASES:
        raise WireError("out_of_range", f"mission_phase code {m.mission_phase}")
    if m.control_mode not in _MODES:
        raise WireError("out_of_range", f"control_mode code {m.control_mode}")
    for name in ("neighbours_fresh", "neighbours_stale", "neighbours_lost"):
        if not 0 <= getattr(m, name) <= 0xFFFF:
            raise WireError("out_of_range", name)
    for name in ("skipped_ticks", "mpc_fallbacks"):
        if not 0 <= getattr(m, name) <= _U32:
            raise WireError("out_of_range", name)


def _check_reference(m: ReferenceMsg) -> None:
    if not 0 <= m.ref_version <= 0xFFFFFFFFFFFFFFFF:
        raise WireError("out_of_range", "ref_version")
    for v in m.centre_ned_m:
        _within("centre_ned_m", v, -MAX_ABS_POS_M, MAX_ABS_POS_M)
    _within("altitude_m", m.altitude_m, 0.0, 1.0e4)
    _within("heading_deg", m.heading_deg, -360.0, 360.0)
    _within("spacing_m", m.spacing_m, 0.0, 1.0e3)
    if m.spacing_m <= 0.0 and m.shape != "points":
        raise WireError("out_of_range", "spacing_m must be > 0")
    _within("speed_m_s", m.speed_m_s, 0.0, MAX_SPEED_M_S)
    if m.shape not in SHAPE_CODES:
        raise WireError("out_of_range", f"shape {m.shape!r}")
    if (m.shape == "points") != bool(m.points) or len(m.points) > MAX_POINTS:
        raise WireError("out_of_range", "points go with shape 'points' only (1..255 of them)")
    for p in m.points:
        for v in p:
            _within("points", v, -MAX_ABS_POS_M, MAX_ABS_POS_M)
    if len(m.slot_of) > MAX_POINTS or sorted(m.slot_of) != list(range(len(m.slot_of))):
        raise WireError("out_of_range", "slot_of must be a permutation of 0..K-1 (K <= 255)")


def _check_cmd(m: MissionCmdMsg) -> None:
    if m.cmd not in MISSION_CMDS:
        raise WireError("out_of_range", f"cmd {m.cmd!r}")
    allowed = _CMD_PARAMS[m.cmd]
    given = {k for k in ("shape", "spacing_m", "heading_deg", "centre_ned_m", "altitude_m", "speed_m_s")
             if getattr(m, k) is not None}
    if given - allowed:
        raise WireError("bad_body", f"{m.cmd} takes no {sorted(given - allowed)}")
    if m.cmd == "form" and not given:
        raise WireError("bad_body", "form needs shape, spacing_m or heading_deg")
    if m.cmd == "move" and m.centre_ned_m is None:
        raise WireError("bad_body", "move needs centre_ned_m")
    if m.shape is not None and m.shape not in SHAPE_CODES or m.shape == "points":
        raise WireError("out_of_range", f"shape {m.shape!r} (points: use a reference)")
    if m.spacing_m is not None:
        _within("spacing_m", m.spacing_m, 1.0e-3, 1.0e3)
    if m.heading_deg is not None:
        _within("heading_deg", m.heading_deg, -360.0, 360.0)
    if m.altitude_m is not None:
        _within("altitude_m", m.altitude_m, 0.1, 1.0e4)
    if m.speed_m_s is not None:
        _within("speed_m_s", m.speed_m_s, 1.0e-3, MAX_SPEED_M_S)
    if m.centre_ned_m is not None:
        if len(m.centre_ned_m) != 2:
            raise WireError("bad_body", "centre_ned_m is [north, east]")
        for v in m.centre_ned_m:
            _within("centre_ned_m", v, -MAX_ABS_POS_M, MAX_ABS_POS_M)
    if len(m.targets) > 255 or any(not 1 <= t <= 255 for t in m.targets):
        raise WireError("out_of_range", "targets are drone ids 1..255")


# ----------------------------------------------------------------------------- encode


def encode(msg: Msg, *, sender_id: int | None = None, boot_id: int | None = None, seq: int | None = None,
           max_plan_len: int = 1000) -> bytes:
    """Encode a message; sender_id/boot_id/seq, if given, replace the message's own (the bus owns them).

    Validates like decode() (raising WireError), so a bug can never put garbage on the bus.
    """
    sid = msg.sender_id if sender_id is None else sender_id
    bid = msg.boot_id if boot_id is None else boot_id
    sq = msg.seq if seq is None else seq
    if isinstance(msg, StateMsg):
        plan = np.asarray(msg.plan_pos_ned_m, dtype=np.float64)
        if plan.size == 0:
            plan = plan.reshape(0, 3)
        if plan.ndim != 2 or plan.shape[1] != 3:
            raise WireError("out_of_range", f"plan_pos_ned_m must be (H, 3), got {plan.shape}")
        pos, vel, goal = _vec3(msg.pos_ned_m), _vec3(msg.vel_ned_m_s), msg.goal()
        _check_state(pos, vel, float(msg.plan_dt_s), plan, int(msg.phase), int(msg.mode), int(msg.flags),
                     max_plan_len, goal)
        return b"".join((
            _header(MsgType.STATE, sid, bid, sq, float(msg.stamp_s)),
            _STATE.pack(*pos, *vel, float(msg.plan_dt_s), int(msg.phase), int(msg.mode), int(msg.flags),
                        plan.shape[0], *goal),
            plan.astype("<f4").tobytes(),
        ))
    if isinstance(msg, HealthMsg):
        _check_health(msg)
        return _header(MsgType.HEALTH, sid, bid, sq, float(msg.stamp_s)) + _HEALTH.pack(
            msg.tick_rate_hz, msg.deadline_miss_ratio, msg.tick_p99_ms, msg.neighbours_fresh, msg.lambda_2,
            bool(msg.fc_link_up), bool(msg.armed), int(msg.mission_phase), int(msg.control_mode),
            msg.neighbours_stale, msg.neighbours_lost, msg.skipped_ticks, msg.mpc_fallbacks, msg.uptime_s,
            *_vec3(msg.pos_ned_m), *_vec3(msg.vel_ned_m_s))
    if isinstance(msg, ReferenceMsg):
        _check_reference(msg)
        n, e = msg.centre_ned_m
        return b"".join((
            _header(MsgType.REFERENCE, sid, bid, sq, float(msg.stamp_s)),
            _REFERENCE.pack(msg.ref_version, n, e, msg.altitude_m, msg.heading_deg, msg.spacing_m, msg.speed_m_s,
                            SHAPE_CODES[msg.shape], len(msg.points)),
            *(_POINT.pack(*p) for p in msg.points),
            bytes((len(msg.slot_of), *msg.slot_of)),
        ))
    if isinstance(msg, MissionCmdMsg):
        _check_cmd(msg)
        body: dict[str, Any] = {"v": 1, "cmd": msg.cmd}
        for key in ("shape", "spacing_m", "heading_deg", "altitude_m", "speed_m_s"):
            if getattr(msg, key) is not None:
                body[key] = getattr(msg, key)
        if msg.centre_ned_m is not None:
            body["centre_ned_m"] = list(msg.centre_ned_m)
        if msg.targets:
            body["targets"] = list(msg.targets)
        raw = json.dumps(body, separators=(",", ":"), allow_nan=False).encode()
        if len(raw) > MAX_CMD_BODY_BYTES:
            raise WireError("out_of_range", "command body too long")
        return _header(MsgType.MISSION_CMD, sid, bid, sq, float(msg.stamp_s)) + _CMD_LEN.pack(len(raw)) + raw
    raise TypeError(f"not a wire message: {type(msg).__name__}")


# ----------------------------------------------------------------------------- decode


def _need(payload: bytes, size: int) -> None:
    if len(payload) < size:
        raise WireError("truncated", f"{len(payload)} < {size} bytes")


def _exact(payload: bytes, size: int) -> None:
    _need(payload, size)
    if len(payload) > size:
        raise WireError("trailing_bytes", f"{len(payload)} > {size} bytes")


def _reject_constant(name: str) -> Any:
    raise ValueError(f"non-finite constant {name}")


def _opt_float(body: dict[str, Any], key: str) -> float | None:
    v = body.get(key)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise WireError("bad_body", f"{key} must be a number")
    return float(v)


def _decode_cmd(payload: bytes, offset: int, header: tuple[Any, ...]) -> MissionCmdMsg:
    _need(payload, offset + _CMD_LEN.size)
    (n,) = _CMD_LEN.unpack_from(payload, offset)
    start = offset + _CMD_LEN.size
    if n > MAX_CMD_BODY_BYTES:
        raise WireError("out_of_range", "command body too long")
    _exact(payload, start + n)
    try:
        body = json.loads(bytes(payload[start:]).decode("utf-8"), parse_constant=_reject_constant)
    except (ValueError, RecursionError) as exc:
        raise WireError("bad_body", f"not JSON: {exc}") from None
    if not isinstance(body, dict):
        raise WireError("bad_body", "body must be a JSON object")
    known = {"v", "cmd", "shape", "spacing_m", "heading_deg", "centre_ned_m", "altitude_m", "speed_m_s", "targets"}
    if set(body) - known:
        raise WireError("bad_body", f"unknown keys {sorted(set(body) - known)}")
    if body.get("v") != 1:
        raise WireError("bad_version", f"command body version {body.get('v')!r}")
    cmd, shape = body.get("cmd"), body.get("shape")
    if not isinstance(cmd, str) or (shape is not None and not isinstance(shape, str)):
        raise WireError("bad_body", "cmd and shape must be strings")
    centre = body.get("centre_ned_m")
    if centre is not None:
        if (not isinstance(centre, list) or len(centre) != 2
                or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in centre)):
            raise WireError("bad_body", "centre_ned_m must be [north, east]")
        centre = (float(centre[0]), float(centre[1]))
    targets = body.get("targets", [])
    if not isinstance(targets, list) or any(isinstance(t, bool) or not isinstance(t, int) for t in targets):
        raise WireError("bad_body", "targets must be a list of drone ids")
    msg = MissionCmdMsg(
        sender_id=header[0], seq=header[2], stamp_s=header[3], boot_id=header[1], cmd=cmd, shape=shape,
        spacing_m=_opt_float(body, "spacing_m"), heading_deg=_opt_float(body, "heading_deg"),
        centre_ned_m=centre, altitude_m=_opt_float(body, "altitude_m"), speed_m_s=_opt_float(body, "speed_m_s"),
        targets=tuple(targets),
    )
    _check_cmd(msg)
    return msg


def decode(key_id: int | None, payload: bytes | bytearray | memoryview, allowed_ids: Collection[int],
           max_plan_len: int = 200, expect: MsgType | None = None) -> Msg:
    """Decode and fully validate one payload. Raises only WireError (reason in REASONS).

    key_id: the sender id taken from the key expression (None where the key carries none, e.g.
    coordinator commands); it must equal the payload's sender id. allowed_ids: the ids that may
    send this (the swarm's drone ids, or {COORDINATOR_ID}). expect: the type the key carries.
    """
    try:
        return _decode(key_id, bytes(payload), allowed_ids, max_plan_len, expect)
    except WireError:
        raise
    except Exception as exc:  # noqa: BLE001 - the contract is "only WireError"; a bug here must not kill a callback
        raise WireError("bad_body", f"unexpected {type(exc).__name__}: {exc}") from None


def _decode(key_id: int | None, payload: bytes, allowed_ids: Collection[int], max_plan_len: int,
            expect: MsgType | None) -> Msg:
    if len(payload) < len(MAGIC):
        raise WireError("truncated", f"{len(payload)} bytes")
    if payload[:2] != MAGIC:
        raise WireError("bad_magic")
    _need(payload, 3)
    if payload[2] != WIRE_VERSION:
        raise WireError("bad_version", f"version {payload[2]}, expected {WIRE_VERSION}")
    _need(payload, 4)
    try:
        mtype = MsgType(payload[3])
    except ValueError:
        raise WireError("bad_type", f"type {payload[3]}") from None
    if expect is not None and mtype != expect:
        raise WireError("wrong_type", f"{mtype.name} where {expect.name} expected")
    _need(payload, HEADER_SIZE)
    _, _, _, sender_id, boot_id, seq, stamp_s = _HEADER.unpack_from(payload, 0)
    if key_id is not None and sender_id != key_id:
        raise WireError("id_mismatch", f"key says {key_id}, payload says {sender_id}")
    if sender_id not in allowed_ids:
        raise WireError("unknown_id", f"sender {sender_id}")
    if not math.isfinite(stamp_s):
        raise WireError("non_finite", "stamp_s")
    off = HEADER_SIZE
    if mtype == MsgType.STATE:
        _need(payload, off + _STATE.size)
        n, e, d, vn, ve, vd, plan_dt_s, phase, mode, flags, h, gn, ge, gd = _STATE.unpack_from(payload, off)
        if h > max_plan_len:
            raise WireError("out_of_range", f"plan length {h} > {max_plan_len}")
        off += _STATE.size
        _exact(payload, off + 12 * h)
        with np.errstate(invalid="ignore", over="ignore"):  # NaN/inf are refused just below
            plan = np.frombuffer(payload, dtype="<f4", count=3 * h, offset=off).astype(np.float64).reshape(h, 3)
        plan.flags.writeable = False
        _check_state((n, e, d), (vn, ve, vd), plan_dt_s, plan, phase, mode, flags, max_plan_len, (gn, ge, gd))
        return StateMsg(sender_id, seq, stamp_s, (n, e, d), (vn, ve, vd), plan_dt_s, plan, phase, mode, flags,
                        boot_id, (gn, ge, gd))
    if mtype == MsgType.HEALTH:
        _exact(payload, off + _HEALTH.size)
        (rate, miss, p99, fresh, lam, link, armed, phase, mode, stale, lost, skipped, fallbacks,
         uptime, n, e, d, vn, ve, vd) = _HEALTH.unpack_from(payload, off)
        if link > 1 or armed > 1:
            raise WireError("out_of_range", "booleans are 0 or 1")
        m = HealthMsg(sender_id, seq, stamp_s, rate, miss, p99, fresh, lam, bool(link), bool(armed), phase, mode,
                      stale, lost, skipped, fallbacks, uptime, (n, e, d), (vn, ve, vd), boot_id)
        _check_health(m)
        return m
    if mtype == MsgType.REFERENCE:
        _need(payload, off + _REFERENCE.size)
        version, n, e, alt, heading, spacing, speed, shape_code, npts = _REFERENCE.unpack_from(payload, off)
        off += _REFERENCE.size
        if npts > MAX_POINTS:
            raise WireError("out_of_range", "too many points")
        slots_off = off + _POINT.size * npts
        _need(payload, slots_off + 1)
        nslots = payload[slots_off]
        _exact(payload, slots_off + 1 + nslots)
        if shape_code not in _SHAPE_NAMES:
            raise WireError("out_of_range", f"shape code {shape_code}")
        points = tuple(_POINT.unpack_from(payload, off + _POINT.size * i) for i in range(npts))
        slot_of = tuple(payload[slots_off + 1:slots_off + 1 + nslots])
        ref = ReferenceMsg(sender_id, seq, stamp_s, version, (n, e), alt, heading, _SHAPE_NAMES[shape_code],
                           spacing, speed, points, boot_id, slot_of)
        _check_reference(ref)
        return ref
    return _decode_cmd(payload, off, (sender_id, boot_id, seq, stamp_s))


# ----------------------------------------------------------------------------- replay guard


@dataclass(slots=True)
class _Stream:
    boot_id: int
    last_seq: int
    retired: deque[int]


class SequenceGuard:
    """Refuses replayed and old messages, per stream (e.g. (sender_id, MsgType)). Pure, no clock.

    Rule: within one boot id, a message is accepted only if its seq is greater than the last
    accepted one (Zenoh delivers a stream in order, so anything else is a duplicate or a replay).
    A boot id never seen before is a restart of the sender: accepted at once, and the previous
    boot id is retired; messages of a retired boot id (the last `remember_boots`) are refused.
    This stops stale and replayed traffic, not a forger who invents fresh boot ids: that is what
    Zenoh TLS + access control are for (deploy/zenoh/).
    """

    def __init__(self, remember_boots: int = 8) -> None:
        self._streams: dict[Hashable, _Stream] = {}
        self._remember = remember_boots

    def admit(self, stream: Hashable, boot_id: int, seq: int) -> str | None:
        """None if accepted (and recorded), else the reason ("replayed" or "old_boot")."""
        s = self._streams.get(stream)
        if s is None:
            self._streams[stream] = _Stream(boot_id, seq, deque(maxlen=self._remember))
            return None
        if boot_id == s.boot_id:
            if seq <= s.last_seq:
                return "replayed"
            s.last_seq = seq
            return None
        if boot_id in s.retired:
            return "old_boot"
        s.retired.append(s.boot_id)
        s.boot_id, s.last_seq = boot_id, seq
        return None

    def forget(self, stream: Hashable) -> None:
        self._streams.pop(stream, None)


class Receiver:
    """What every subscriber does with a payload: decode, validate, refuse replays. Thread-safe.

    One per receiving endpoint (a drone's bus, a coordinator, the live view, the launcher), so
    the replay rule is the same everywhere; streams are (sender id, message type).
    """

    def __init__(self, remember_boots: int = 8) -> None:
        self._guard = SequenceGuard(remember_boots)
        self._lock = threading.Lock()

    def accept(self, key_id: int | None, payload: bytes | bytearray | memoryview, allowed_ids: Collection[int],
               *, expect: "MsgType | None" = None, max_plan_len: int = 200) -> Msg:
        """The decoded message, or WireError(reason) for a malformed, foreign or replayed one."""
        msg = decode(key_id, payload, allowed_ids, max_plan_len=max_plan_len, expect=expect)
        stream = (msg.sender_id, expect if expect is not None else type(msg).__name__)
        with self._lock:
            reason = self._guard.admit(stream, msg.boot_id, msg.seq)
        if reason is not None:
            raise WireError(reason, f"sender {msg.sender_id} boot {msg.boot_id:#x} seq {msg.seq}")
        return msg


def plan_from_array(plan: ArrayLike) -> NDArray[np.float64]:
    """(H, 3) float64 copy rounded through float32, exactly what a receiver will decode."""
    return np.asarray(plan, dtype=np.float64).reshape(-1, 3).astype(np.float32).astype(np.float64)
