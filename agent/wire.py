"""The swarm bus wire format: the ONLY code that encodes or decodes Zenoh payloads.

Why a hand-rolled binary format: a drone publishes its state and predicted plan at up to 200 Hz
to every neighbour, over radios of a few hundred kbit/s; a fixed little-endian `struct` layout is
compact (119 bytes for a state with a 1 s plan in 10 knots), costs microseconds to pack and
unpack, has no schema compiler, and is easy to validate completely. Every message starts with
the same 22-byte header:

    offset size type  field
    0      2    bytes magic  b"SW"
    2      1    u8    version (WIRE_VERSION)
    3      1    u8    message type (MsgType)
    4      2    u16   sender id (drone id; 0 = coordinator)
    6      4    u32   boot id (random per process: distinguishes a restart from a replay)
    10     4    u32   sequence number (per sender and message type, starts at 1)
    14     8    f64   sender stamp (s, the SENDER's monotonic clock)

Receivers judge a state's age on its stamp, corrected by the sender's clock offset they estimate
(agent.clock_offset), so the age includes transit and queueing, and a skewed clock cannot make
stale data look fresh. The body layouts are in docs/swarm_bus.md.

`decode()` validates everything (magic, version, type, exact length, finiteness, ranges, codes,
the sender id against the key expression and the swarm) and raises only `WireError(reason)`
with a reason from `REASONS`. Replays are caught by `SequenceGuard` (pure, per stream).
A state is compact: position and goal float32, velocity int16 cm/s, and the plan decimated to
knots every `knot_spacing_s` as int16 cm offsets from the position (`quantise_state` is exactly
what a receiver decodes). Everything else is float64 and exact. Pure: no I/O, no clock.
"""

from __future__ import annotations

import functools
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
    "decode_state",
    "check_frame",
    "quantise_state",
    "quantise_plan",
    "PLAN_KNOT_SPACING_S",
    "SequenceGuard",
    "Receiver",
    "new_boot_id",
]

MAGIC = b"SW"
#: 2: ReferenceMsg carries slot_of; 3: ControlMode.PROBE; 4: StateMsg goal + JAMMED;
#: 5: compact StateMsg (float32 position and goal, int16 velocity and decimated plan knots).
WIRE_VERSION = 5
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
    "unauthenticated",  # without a valid tag: the command key, or the sender's state key (agent.msg_auth)
    "stale_command",  # an authenticated command stamped too far from the receiver's clock (a replay)
    "stale_state",  # an authenticated state or health stamped too far from the receiver's clock (a replay)
    "contested",  # without state keys: a second stream for one drone id (agent.stream_guard); untrusted meanwhile
)

MAX_ABS_POS_M = 1.0e5  # 100 km from the shared origin
MAX_SPEED_M_S = 100.0
MAX_PLAN_DT_S = 10.0
MAX_POINTS = 255
#: Plan knot spacing a sender decimates its plan to (s): 10 knots for the MPC's 1 s horizon.
#: Linear interpolation between knots errs by at most max_accel * spacing^2 / 8 (4 mm at 3 m/s^2).
PLAN_KNOT_SPACING_S = 0.1
#: Velocity (cm/s) and plan offsets (cm) travel as int16 in these units per metre.
_CM = 100.0
_I16 = 32767
#: A plan offset beyond this (m) cannot travel: the plan is cut before that knot.
MAX_PLAN_OFFSET_M = _I16 / _CM
MAX_KNOTS = 255
#: Knots of a state whose position is within this of the origin are within range by construction.
_SAFE_POS = MAX_ABS_POS_M - MAX_PLAN_OFFSET_M - 1.0
MAX_CMD_BODY_BYTES = 4096
MAX_HEARD = 255  # heard ids a health message carries (u8 count)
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

    plan_pos_ned_m: (H, 3) positions at t = stamp + (k+1) * plan_dt_s, k = 0..H-1. The sender
    hands its MPC plan (e.g. 20 steps of 0.05 s); on the wire it is decimated to knots every
    `knot_spacing_s` (a receiver decodes K knots and their spacing as plan_pos_ned_m, plan_dt_s).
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
    #: The graph neighbours this drone hears now (sorted): with everyone's, each drone certifies
    #: the whole swarm's graph as heard (agent.control.graph.certify_heard), so both sides of a
    #: network split see lambda_2 = 0.
    heard_ids: tuple[int, ...] = ()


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
#: Header + the state's fixed body, unpacked in one call: pos 3f, vel 3h (cm/s), goal 3f,
#: knot spacing H (ms), phase B, mode B, flags H, K B; then K x 3 x h knots (cm from pos).
_STATE = struct.Struct("<2sBBHIId3f3h3fHBBHB")
_HEALTH = struct.Struct("<dddHdBBBBHHIId3d3d")
_REFERENCE = struct.Struct("<Q2dddddBH")
_POINT = struct.Struct("<3d")
_CMD_LEN = struct.Struct("<H")
HEADER_SIZE = _HEADER.size
STATE_FIXED_SIZE = _STATE.size
_KNOT_BYTES = 6
_MSG_TYPES = {int(t): t for t in MsgType}
#: The plan of a state without one (shared: decoded plans are read-only).
_NO_PLAN = np.zeros((0, 3))
_NO_PLAN.flags.writeable = False
_NO_KNOTS = np.zeros((0, 3), dtype="<i2")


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


def _check_state(pos: Sequence[float], vel: Sequence[float], plan_dt_s: float, plan_len: int,
                 phase: int, mode: int, flags: int, goal: Sequence[float]) -> None:
    """A state's scalars (its plan knots are checked as they are made: `_plan_offsets`)."""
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
    if plan_len and not 0.0 < plan_dt_s <= MAX_PLAN_DT_S:
        raise WireError("out_of_range", f"plan_dt_s {plan_dt_s!r}")
    if not 0.0 <= plan_dt_s <= MAX_PLAN_DT_S:
        raise WireError("out_of_range", f"plan_dt_s {plan_dt_s!r}")
    _check_codes(phase, mode, flags)


def _check_codes(phase: int, mode: int, flags: int) -> None:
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
    if len(m.heard_ids) > MAX_HEARD or not all(type(i) is int and 0 < i <= 0xFFFF for i in m.heard_ids):
        raise WireError("out_of_range", "heard_ids")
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


# ----------------------------------------------------------------------------- state quantisation


_F32X3 = struct.Struct("<3f")


def _f32x3(v: tuple[float, float, float]) -> tuple[float, float, float]:
    """The float32s nearest to v, as Python floats (what `struct` 'f' packs and unpacks)."""
    return _F32X3.unpack(_F32X3.pack(*v))  # type: ignore[return-value]


@functools.lru_cache(maxsize=64)
def _knot_grid(plan_dt_s: float, knot_spacing_s: float) -> tuple[int, int]:
    """(stride, spacing_ms): knots are every stride-th plan point when that is a whole number
    of milliseconds apart (the MPC's 0.05 s steps, 0.1 s knots: every 2nd); stride 0: resample."""
    target_s = max(knot_spacing_s, plan_dt_s)
    stride = max(1, int(round(target_s / plan_dt_s)))
    if stride > 1 and stride * plan_dt_s > MAX_PLAN_DT_S:
        # never knots further apart than the wire allows (a 1.5 s plan step rounded to 10.5 s for
        # 10 s knots, and encode refused a valid state); plan_dt_s > 10 / stride here, no overflow
        stride = max(1, int(MAX_PLAN_DT_S / plan_dt_s + 1e-9))
    step_ms = stride * plan_dt_s * 1000.0
    if abs(step_ms - round(step_ms)) <= 1e-6 and round(step_ms) >= 1:
        return stride, int(round(step_ms))
    return 0, max(1, int(round(target_s * 1000.0)))


def _plan_offsets(pos32: tuple[float, float, float], plan: NDArray[np.float64], plan_dt_s: float,
                  knot_spacing_s: float) -> tuple[int, NDArray[np.int16]]:
    """(spacing_ms, (K, 3) int16 cm offsets from pos32): the plan decimated to knots every
    spacing, K <= MAX_KNOTS; cut before the first knot further than MAX_PLAN_OFFSET_M. Only the
    knots are validated (they are all that travels): non-finite raises WireError."""
    h = plan.shape[0]
    if h == 0:
        return 0, _NO_KNOTS
    stride, spacing_ms = _knot_grid(plan_dt_s, knot_spacing_s)
    if stride:
        knots = plan[stride - 1::stride]
    else:  # linear resampling of the polyline from the position (t = 0) through the plan points
        spacing_s = spacing_ms / 1000.0
        n = int(math.floor(h * plan_dt_s / spacing_s + 1e-9))
        t = spacing_s * np.arange(1, n + 1)
        tp = plan_dt_s * np.arange(0, h + 1)
        full = np.vstack((np.asarray(pos32), plan))
        knots = np.stack([np.interp(t, tp, full[:, a]) for a in range(3)], axis=1)
    if knots.shape[0] == 0:
        return 0, _NO_KNOTS
    off = knots[:MAX_KNOTS] - pos32
    off *= _CM
    np.rint(off, out=off)
    if not (off.max() <= _I16 and off.min() >= -_I16):  # False for NaN too
        if not np.isfinite(off).all():
            raise WireError("non_finite", "plan_pos_ned_m")
        k = int(np.argmin((np.abs(off) <= _I16).all(axis=1)))  # the first knot too far: the plan ends before it
        if k == 0:
            return 0, _NO_KNOTS
        off = off[:k]
    if not (-_SAFE_POS <= pos32[0] <= _SAFE_POS and -_SAFE_POS <= pos32[1] <= _SAFE_POS
            and -_SAFE_POS <= pos32[2] <= _SAFE_POS) and float(np.abs(_knots_from_offsets(
                off.astype("<i2"), pos32)).max()) > MAX_ABS_POS_M:
        raise WireError("out_of_range", "plan_pos_ned_m")
    return spacing_ms, off.astype("<i2")


#: A plan offset (cm) that surely rounds to within int16 (np.rint(32767.5) is 32768).
_I16_OPEN = _I16 + 0.5


def _knot_ints(pos32: tuple[float, float, float], plan: NDArray[np.float64], plan_dt_s: float,
               knot_spacing_s: float) -> tuple[int, list[int]]:
    """`_plan_offsets` as (spacing_ms, the K x 3 offsets flattened, as ints): what encode packs.
    Where the knots are whole plan points and every offset is in range (a plan as the MPC makes
    it), plain float arithmetic: the same IEEE operations as the numpy path (a subtraction, a
    product, round half to even), so the same bytes, in a third of the calls. Anything else
    (resampling, a plan cut short, non-finite, near the range's edge) takes the numpy path."""
    h = plan.shape[0]
    if h == 0:
        return 0, []
    stride, spacing_ms = _knot_grid(plan_dt_s, knot_spacing_s)
    p0, p1, p2 = pos32
    if stride and -_SAFE_POS <= p0 <= _SAFE_POS and -_SAFE_POS <= p1 <= _SAFE_POS and -_SAFE_POS <= p2 <= _SAFE_POS:
        rows = plan.tolist()[stride - 1::stride][:MAX_KNOTS]
        out: list[int] = []
        lim = _I16_OPEN
        for x, y, z in rows:
            a, b, c = (x - p0) * _CM, (y - p1) * _CM, (z - p2) * _CM
            if not (-lim < a < lim and -lim < b < lim and -lim < c < lim):  # False for NaN too
                break
            out += (round(a), round(b), round(c))
        else:
            return (spacing_ms, out) if out else (0, out)
    spacing_ms, off = _plan_offsets(pos32, plan, plan_dt_s, knot_spacing_s)
    return spacing_ms, off.ravel().tolist()


def _knots_from_offsets(offsets: NDArray[np.int16], pos32: tuple[float, float, float]) -> NDArray[np.float64]:
    """Absolute knots from int16 cm offsets: THE arithmetic of both quantise_state and decode."""
    knots = offsets / _CM
    knots += pos32
    knots.flags.writeable = False
    return knots


def quantise_plan(pos_ned_m: Sequence[float], plan_pos_ned_m: ArrayLike, plan_dt_s: float,
                  knot_spacing_s: float = PLAN_KNOT_SPACING_S) -> tuple[float, NDArray[np.float64]]:
    """(plan_dt_s, (K, 3) knots) exactly as a receiver decodes this plan (read-only float64)."""
    pos32 = _f32x3(_vec3(pos_ned_m))
    plan = np.asarray(plan_pos_ned_m, dtype=np.float64).reshape(-1, 3)
    if plan.shape[0] and not plan_dt_s > 0.0:
        raise ValueError(f"plan_dt_s must be > 0 for a plan, got {plan_dt_s!r}")
    spacing_ms, off = _plan_offsets(pos32, plan, float(plan_dt_s), knot_spacing_s)  # type: ignore[arg-type]
    if not spacing_ms:
        return 0.0, _NO_PLAN
    return spacing_ms / 1000.0, _knots_from_offsets(off, pos32)  # type: ignore[arg-type]


def quantise_state(msg: StateMsg, knot_spacing_s: float = PLAN_KNOT_SPACING_S) -> StateMsg:
    """The StateMsg a receiver decodes from `encode(msg, knot_spacing_s=...)`: position and goal
    through float32, velocity to the cm/s, the plan decimated and to the cm (exact, bit for bit)."""
    pos32 = _f32x3(_vec3(msg.pos_ned_m))
    plan_dt_s, knots = quantise_plan(pos32, msg.plan_pos_ned_m, msg.plan_dt_s, knot_spacing_s)
    return StateMsg(msg.sender_id, msg.seq, float(msg.stamp_s), pos32,  # type: ignore[arg-type]
                    tuple(round(float(v) * _CM) / _CM for v in msg.vel_ned_m_s),  # type: ignore[arg-type]
                    plan_dt_s, knots, int(msg.phase), int(msg.mode), int(msg.flags), msg.boot_id,
                    _f32x3(msg.goal()))


# ----------------------------------------------------------------------------- encode


def encode(msg: Msg, *, sender_id: int | None = None, boot_id: int | None = None, seq: int | None = None,
           max_plan_len: int = 1000, knot_spacing_s: float = PLAN_KNOT_SPACING_S) -> bytes:
    """Encode a message; sender_id/boot_id/seq, if given, replace the message's own (the bus owns them).

    Validates like decode() (raising WireError), so a bug can never put garbage on the bus. A
    state's plan is decimated to knots every `knot_spacing_s` (never finer than its own steps);
    max_plan_len bounds the knots sent. One `struct` pack: no intermediate buffers to join.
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
        plan_dt_s, stamp_s = float(msg.plan_dt_s), float(msg.stamp_s)
        phase, mode, flags = int(msg.phase), int(msg.mode), int(msg.flags)
        (p0, p1, p2), (v0, v1, v2), (g0, g1, g2) = pos, vel, goal
        lim, vlim = MAX_ABS_POS_M, MAX_SPEED_M_S
        # what _check_state and _check_header accept, in one expression (False for NaN too); they
        # run only to name what is wrong
        if not (-lim <= p0 <= lim and -lim <= p1 <= lim and -lim <= p2 <= lim and -lim <= g0 <= lim
                and -lim <= g1 <= lim and -lim <= g2 <= lim and -vlim <= v0 <= vlim and -vlim <= v1 <= vlim
                and -vlim <= v2 <= vlim and (0.0 < plan_dt_s <= MAX_PLAN_DT_S or (plan_dt_s == 0.0 and not plan.size))
                and phase in _PHASES and mode in _MODES and not flags & ~_ALL_FLAGS and 0 <= sid <= 0xFFFF
                and 0 <= bid <= _U32 and 0 <= sq <= _U32 and -math.inf < stamp_s < math.inf):
            _check_state(pos, vel, plan_dt_s, plan.shape[0], phase, mode, flags, goal)
            _check_header(sid, bid, sq, stamp_s)
        if not 0.0 < knot_spacing_s <= MAX_PLAN_DT_S:
            raise WireError("out_of_range", f"knot_spacing_s {knot_spacing_s!r}")
        pos32 = _f32x3(pos)
        spacing_ms, off = _knot_ints(pos32, plan, plan_dt_s, knot_spacing_s)
        k = len(off) // 3
        if k > max_plan_len:
            raise WireError("out_of_range", f"plan of {k} knots > {max_plan_len}")
        if spacing_ms > MAX_PLAN_DT_S * 1000.0:
            raise WireError("out_of_range", f"knot spacing {spacing_ms} ms")
        return _state_struct(k).pack(
            MAGIC, WIRE_VERSION, MsgType.STATE, sid, bid, sq, stamp_s, *pos32,
            round(v0 * _CM), round(v1 * _CM), round(v2 * _CM), g0, g1, g2, spacing_ms, phase, mode, flags, k, *off)
    if isinstance(msg, HealthMsg):
        _check_health(msg)
        return _header(MsgType.HEALTH, sid, bid, sq, float(msg.stamp_s)) + _HEALTH.pack(
            msg.tick_rate_hz, msg.deadline_miss_ratio, msg.tick_p99_ms, msg.neighbours_fresh, msg.lambda_2,
            bool(msg.fc_link_up), bool(msg.armed), int(msg.mission_phase), int(msg.control_mode),
            msg.neighbours_stale, msg.neighbours_lost, msg.skipped_ticks, msg.mpc_fallbacks, msg.uptime_s,
            *_vec3(msg.pos_ned_m), *_vec3(msg.vel_ned_m_s)) + _heard_struct(len(msg.heard_ids)).pack(
            len(msg.heard_ids), *msg.heard_ids)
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


_STATE_STRUCTS: dict[int, struct.Struct] = {}


def _state_struct(k: int) -> struct.Struct:
    """The whole state message with k knots, as one Struct (cached: at most MAX_KNOTS + 1)."""
    st = _STATE_STRUCTS.get(k)
    if st is None:
        st = _STATE_STRUCTS[k] = struct.Struct(f"{_STATE.format}{3 * k}h")
    return st


def _heard_struct(count: int) -> struct.Struct:
    """A health message's tail: the count (u8) and that many heard ids (u16)."""
    st = _HEARD_STRUCTS.get(count)
    if st is None:
        st = _HEARD_STRUCTS[count] = struct.Struct(f"<B{count}H")
    return st


_HEARD_STRUCTS: dict[int, struct.Struct] = {}


def check_frame(key_id: int | None, payload: bytes, allowed_ids: Collection[int],
                expect: MsgType | None = None, max_plan_len: int = 200) -> MsgType:
    """The cheap part of decode(): magic, version, type, sender id, and (states) the knot count
    and the exact length; raises WireError like decode(). Byte reads only, no allocation: run on
    every sample that arrives, so garbage is counted even when a newer sample supersedes it."""
    n = len(payload)
    if n < 2:
        raise WireError("truncated", f"{n} bytes")
    if payload[0] != 0x53 or payload[1] != 0x57:  # b"SW"
        raise WireError("bad_magic")
    if n < 3:
        raise WireError("truncated", f"{n} bytes")
    if payload[2] != WIRE_VERSION:
        raise WireError("bad_version", f"version {payload[2]}, expected {WIRE_VERSION}")
    if n < 4:
        raise WireError("truncated", f"{n} bytes")
    mtype = _MSG_TYPES.get(payload[3])
    if mtype is None:
        raise WireError("bad_type", f"type {payload[3]}")
    if expect is not None and mtype != expect:
        raise WireError("wrong_type", f"{mtype.name} where {expect.name} expected")
    if n < HEADER_SIZE:
        raise WireError("truncated", f"{n} < {HEADER_SIZE} bytes")
    sender_id = payload[4] | payload[5] << 8
    if key_id is not None and sender_id != key_id:
        raise WireError("id_mismatch", f"key says {key_id}, payload says {sender_id}")
    if sender_id not in allowed_ids:
        raise WireError("unknown_id", f"sender {sender_id}")
    if mtype == MsgType.STATE:
        _need(payload, STATE_FIXED_SIZE)
        k = payload[STATE_FIXED_SIZE - 1]
        if k > max_plan_len:
            raise WireError("out_of_range", f"plan length {k} > {max_plan_len}")
        _exact(payload, STATE_FIXED_SIZE + _KNOT_BYTES * k)
    return mtype


def decode(key_id: int | None, payload: bytes | bytearray | memoryview, allowed_ids: Collection[int],
           max_plan_len: int = 200, expect: MsgType | None = None) -> Msg:
    """Decode and fully validate one payload. Raises only WireError (reason in REASONS).

    key_id: the sender id taken from the key expression (None where the key carries none, e.g.
    coordinator commands); it must equal the payload's sender id. allowed_ids: the ids that may
    send this (the swarm's drone ids, or {COORDINATOR_ID}). expect: the type the key carries.
    """
    try:
        return _decode(key_id, payload if type(payload) is bytes else bytes(payload), allowed_ids, max_plan_len,
                       expect)
    except WireError:
        raise
    except Exception as exc:  # noqa: BLE001 - the contract is "only WireError"; a bug here must not kill a callback
        raise WireError("bad_body", f"unexpected {type(exc).__name__}: {exc}") from None


_LIM_POS = MAX_ABS_POS_M
_LIM_VEL_CM = MAX_SPEED_M_S * _CM
_isfinite = math.isfinite


class _WireState(StateMsg):
    """A decoded StateMsg whose plan knots are made from its payload when first read (then
    kept): a tick that takes a state the MPC never plans against (the newest of a neighbour
    replaced before the next solve, a bench, a ground station counting states) never spends the
    numpy calls on it. Everything was validated by `decode_state` before: making the knots
    cannot fail. The fields and their values are StateMsg's exactly (`isinstance` holds)."""

    __slots__ = ("_payload",)

    @property  # type: ignore[override]
    def plan_pos_ned_m(self) -> NDArray[np.float64]:
        plan = _PLAN_GET(self)
        if plan is None:
            plan = _plan_of(_PAYLOAD_GET(self), self.pos_ned_m)
            _PLAN_SET(self, plan)
        return plan

    @plan_pos_ned_m.setter
    def plan_pos_ned_m(self, value: NDArray[np.float64]) -> None:  # dataclass __init__/__setstate__ only
        _PLAN_SET(self, value)


_PLAN_GET = StateMsg.plan_pos_ned_m.__get__  # type: ignore[attr-defined]
_PLAN_SET = StateMsg.plan_pos_ned_m.__set__  # type: ignore[attr-defined]
_PAYLOAD_GET = _WireState._payload.__get__  # type: ignore[attr-defined]
_PAYLOAD_SET = _WireState._payload.__set__  # type: ignore[attr-defined]
_new_state = _WireState.__new__
_STATE_SLOTS = tuple(getattr(StateMsg, f).__set__ for f in (
    "sender_id", "seq", "stamp_s", "pos_ned_m", "vel_ned_m_s", "plan_dt_s", "plan_pos_ned_m", "phase", "mode",
    "flags", "boot_id", "goal_ned_m"))
#: The first four bytes of every state of this version: magic, version, type.
_STATE_PREFIX = MAGIC + bytes((WIRE_VERSION, MsgType.STATE))
_STATE_MIN = STATE_FIXED_SIZE


def _plan_of(payload: bytes, pos: tuple[float, float, float]) -> NDArray[np.float64]:
    """The absolute plan knots of a state payload that decode_state accepted."""
    k = payload[STATE_FIXED_SIZE - 1]
    return _knots_from_offsets(np.frombuffer(payload, dtype="<i2", count=3 * k, offset=STATE_FIXED_SIZE)
                               .reshape(k, 3), pos)


def decode_state(key_id: int | None, payload: bytes | bytearray | memoryview, allowed_ids: Collection[int],
                 max_plan_len: int = 200) -> StateMsg:
    """`decode(key_id, payload, allowed_ids, max_plan_len, expect=MsgType.STATE)` in one function
    (what a receiver runs on every state it takes): the same checks, in the same order, the same
    reasons; the plan knots are made when first read (`_WireState`). Raises only WireError."""
    if type(payload) is not bytes:
        payload = bytes(payload)
    try:
        size = len(payload)
        if size < _STATE_MIN or not payload.startswith(_STATE_PREFIX):
            check_frame(key_id, payload, allowed_ids, MsgType.STATE, max_plan_len)  # raises its reason
            raise WireError("truncated", f"{size} bytes")  # not reached: check_frame refused it
        (_, _, _, sender_id, boot_id, seq, stamp_s, n, e, d, vn, ve, vd, gn, ge, gd, spacing_ms, phase, mode, flags,
         k) = _STATE.unpack_from(payload, 0)
        if key_id is not None and sender_id != key_id:
            raise WireError("id_mismatch", f"key says {key_id}, payload says {sender_id}")
        if sender_id not in allowed_ids:
            raise WireError("unknown_id", f"sender {sender_id}")
        if k > max_plan_len:
            raise WireError("out_of_range", f"plan length {k} > {max_plan_len}")
        if size != _STATE_MIN + _KNOT_BYTES * k:
            _exact(payload, _STATE_MIN + _KNOT_BYTES * k)
        if not (_isfinite(stamp_s) and _isfinite(n) and _isfinite(e) and _isfinite(d)):
            raise WireError("non_finite", "stamp_s or pos_ned_m")
        if not (_isfinite(gn) and _isfinite(ge) and _isfinite(gd)):
            raise WireError("non_finite", "goal_ned_m")
        if not (-_LIM_POS <= n <= _LIM_POS and -_LIM_POS <= e <= _LIM_POS and -_LIM_POS <= d <= _LIM_POS):
            raise WireError("out_of_range", f"pos_ned_m {(n, e, d)!r}")
        if not (-_LIM_POS <= gn <= _LIM_POS and -_LIM_POS <= ge <= _LIM_POS and -_LIM_POS <= gd <= _LIM_POS):
            raise WireError("out_of_range", f"goal_ned_m {(gn, ge, gd)!r}")
        if not (-_LIM_VEL_CM <= vn <= _LIM_VEL_CM and -_LIM_VEL_CM <= ve <= _LIM_VEL_CM
                and -_LIM_VEL_CM <= vd <= _LIM_VEL_CM):
            raise WireError("out_of_range", f"vel_ned_m_s {(vn, ve, vd)!r} cm/s")
        if (spacing_ms == 0) != (k == 0) or spacing_ms > MAX_PLAN_DT_S * 1000.0:
            raise WireError("out_of_range", f"knot spacing {spacing_ms} ms with {k} knots")
        if phase not in _PHASES or mode not in _MODES or flags & ~_ALL_FLAGS:
            _check_codes(phase, mode, flags)
        pos = (n, e, d)
        plan = None if k else _NO_PLAN
        if k and not (-_SAFE_POS <= n <= _SAFE_POS and -_SAFE_POS <= e <= _SAFE_POS and -_SAFE_POS <= d <= _SAFE_POS):
            # within a knot's reach of the range's edge: the knots themselves must be checked
            plan = _plan_of(payload, pos)
            if float(np.abs(plan).max()) > MAX_ABS_POS_M:
                raise WireError("out_of_range", "plan_pos_ned_m")
        # A frozen dataclass's __init__ sets each field through object.__setattr__ (~2 us for
        # twelve); the slots' own setters do the same in a tenth of the time. Immutable after.
        msg = _new_state(_WireState)
        s = _STATE_SLOTS
        s[0](msg, sender_id); s[1](msg, seq); s[2](msg, stamp_s); s[3](msg, pos)  # noqa: E702
        s[4](msg, (vn / _CM, ve / _CM, vd / _CM)); s[5](msg, spacing_ms / 1000.0); s[6](msg, plan)  # noqa: E702
        s[7](msg, phase); s[8](msg, mode); s[9](msg, flags); s[10](msg, boot_id); s[11](msg, (gn, ge, gd))  # noqa: E702
        _PAYLOAD_SET(msg, payload)
        return msg
    except WireError:
        raise
    except Exception as exc:  # noqa: BLE001 - the contract is "only WireError", as decode()'s
        raise WireError("bad_body", f"unexpected {type(exc).__name__}: {exc}") from None


def _decode(key_id: int | None, payload: bytes, allowed_ids: Collection[int], max_plan_len: int,
            expect: MsgType | None) -> Msg:
    if expect in (None, MsgType.STATE) and payload.startswith(_STATE_PREFIX):
        return decode_state(key_id, payload, allowed_ids, max_plan_len)
    mtype = check_frame(key_id, payload, allowed_ids, expect, max_plan_len)
    _, _, _, sender_id, boot_id, seq, stamp_s = _HEADER.unpack_from(payload, 0)
    if not math.isfinite(stamp_s):
        raise WireError("non_finite", "stamp_s")
    off = HEADER_SIZE
    if mtype == MsgType.HEALTH:
        _need(payload, off + _HEALTH.size + 1)
        (rate, miss, p99, fresh, lam, link, armed, phase, mode, stale, lost, skipped, fallbacks,
         uptime, n, e, d, vn, ve, vd) = _HEALTH.unpack_from(payload, off)
        off += _HEALTH.size
        heard = _heard_struct(payload[off])
        _exact(payload, off + heard.size)
        if link > 1 or armed > 1:
            raise WireError("out_of_range", "booleans are 0 or 1")
        m = HealthMsg(sender_id, seq, stamp_s, rate, miss, p99, fresh, lam, bool(link), bool(armed), phase, mode,
                      stale, lost, skipped, fallbacks, uptime, (n, e, d), (vn, ve, vd), boot_id,
                      heard.unpack_from(payload, off)[1:])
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

