"""SET_MESSAGE_INTERVAL / GET_MESSAGE_INTERVAL as each real stack reads them. Pure: no I/O.

Why a module of its own: param2 is a float32 (up to 3.4e38) while MESSAGE_INTERVAL.interval_us is
an int32, and the two stacks read the float differently. Measured on the kit's SITL binaries
(ArduCopter 4.7-dev, PX4 main SIH; docs/sitl_mock.md has the table):

* ArduCopter casts param2 to int32 (C truncation), keeps whole milliseconds (GET reports 50000 for
  a SET of 50500), clamps anything above 60 s to 60 s, refuses intervals its 400 Hz scheduler
  cannot serve (below 3 ms) with a STATUSTEXT, treats 0 as "default" and -1 as "off", refuses
  other negatives; a param2 that does not fit int32 (>= 2^31, NaN) traps the cast and aborts the
  SITL ("Floating point exception").
* PX4 reads the float: negative stops the stream, |x| <= 1e-5 is "default", anything positive is
  taken (its replies for absurd values are undefined garbage, so the mock clamps them at 60 s too).

`decide_set` turns one request into what the mock does; every interval it stores is within
1 us .. MAX_INTERVAL_US, so GET always fits int32.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: The longest interval either stack honours (ArduPilot clamps to it; the mock clamps both).
MAX_INTERVAL_US = 60_000_000
INT32_MIN = -(1 << 31)
INT32_MAX = (1 << 31) - 1

# MAV_RESULT (the values sitl_mock.params uses)
_ACCEPTED = 0
_DENIED = 2

ACTION_SET = "set"
ACTION_DEFAULT = "default"
ACTION_OFF = "off"
ACTION_NONE = "none"  # refused: nothing changes

#: What an ArduCopter SITL does with a param2 that does not fit int32.
HAZARD_INT32_CAST = "param2 does not fit int32: ArduCopter's float->int32 cast traps (SITL aborts)"


@dataclass(frozen=True, slots=True)
class IntervalRules:
    """How one stack reads SET_MESSAGE_INTERVAL param2 (us) and answers GET_MESSAGE_INTERVAL."""

    #: param2 is C-cast to int32 (ArduPilot): truncated, and a value outside int32 traps the cast.
    int32_cast: bool
    #: |param2| at or below this means "default rate" (PX4 1e-5; ArduPilot 0 after truncation).
    default_within_us: float
    #: Negative param2 (other than -1) stops the stream (PX4) instead of being refused (ArduPilot).
    negative_disables: bool
    #: The stack keeps intervals in these units (ArduPilot whole ms: 1000), rounding down, at least one.
    resolution_us: int
    #: Shorter intervals are refused as too fast (ArduCopter at SCHED_LOOP_RATE 400: 3000 us); 0: none.
    min_interval_us: int
    #: STATUSTEXT sent with a too-fast refusal ({msg_id} is filled in); "" for none.
    too_fast_text: str
    #: GET answer for a disabled stream (ArduPilot -1 as MAVLink says; PX4 0, as for "no such stream").
    disabled_report_us: int
    #: SET of a message the stack cannot stream, or of one in `unsettable_ids`: ArduPilot DENIED, PX4 FAILED.
    result_set_unknown: int
    #: GET of a message it cannot stream: ArduPilot FAILED, PX4 ACCEPTED (both still send
    #: MESSAGE_INTERVAL with the id truncated to 16 bits and interval 0).
    result_get_unknown: int
    #: Messages whose interval SET refuses: PX4 keeps its HEARTBEAT (id 0) at 1 Hz (FAILED), while
    #: ArduCopter accepts -1 for it and stops beating.
    unsettable_ids: frozenset[int] = frozenset()


@dataclass(frozen=True, slots=True)
class IntervalDecision:
    """The mock's answer to one SET_MESSAGE_INTERVAL."""

    result: int
    action: str  # ACTION_*
    interval_us: int = 0  # for ACTION_SET: 1 .. MAX_INTERVAL_US
    clamped: bool = False  # a longer interval was clamped to MAX_INTERVAL_US
    too_fast: bool = False  # refused with rules.too_fast_text
    hazard: str | None = None  # what the real stack would do that the mock must not (crash)


def fits_int32(value: float) -> bool:
    """Whether a float converts to int32 without an invalid-conversion trap (NaN, inf, >= 2^31)."""
    return math.isfinite(value) and INT32_MIN <= value < INT32_MAX + 1


def decide_set(rules: IntervalRules, param2_us: float) -> IntervalDecision:
    """What the mock does with SET_MESSAGE_INTERVAL param2 (us), following `rules`.

    Non-finite values are refused (DENIED) on both profiles: PX4's answers to them are garbage and
    ArduCopter's cast traps, so there is no defined behaviour to copy; the hazard is reported.
    """
    hazard = HAZARD_INT32_CAST if rules.int32_cast and not fits_int32(param2_us) else None
    if not math.isfinite(param2_us):
        return IntervalDecision(_DENIED, ACTION_NONE, hazard=hazard)
    value = float(math.trunc(param2_us)) if rules.int32_cast else param2_us
    if abs(value) <= rules.default_within_us:
        return IntervalDecision(_ACCEPTED, ACTION_DEFAULT, hazard=hazard)
    if value < 0:
        if value == -1 or rules.negative_disables:
            return IntervalDecision(_ACCEPTED, ACTION_OFF, hazard=hazard)
        return IntervalDecision(_DENIED, ACTION_NONE, hazard=hazard)
    clamped = value > MAX_INTERVAL_US
    step = rules.resolution_us
    interval_us = max(step, int(min(value, MAX_INTERVAL_US)) // step * step)
    if interval_us < rules.min_interval_us:
        return IntervalDecision(_DENIED, ACTION_NONE, too_fast=True, hazard=hazard)
    return IntervalDecision(_ACCEPTED, ACTION_SET, interval_us, clamped=clamped, hazard=hazard)


def clamp_interval_s(interval_s: float) -> tuple[float, bool]:
    """(interval within 1 us .. MAX_INTERVAL_US, whether it had to be clamped) for any stored interval."""
    low, high = 1e-6, MAX_INTERVAL_US * 1e-6
    if not math.isfinite(interval_s) or interval_s > high:
        return high, True
    if interval_s < low:
        return low, True
    return interval_s, False


def report_us(interval_s: float | None, rules: IntervalRules) -> int:
    """MESSAGE_INTERVAL.interval_us for a stored interval (None: disabled). Always fits int32."""
    if interval_s is None:
        return rules.disabled_report_us
    return max(1, min(MAX_INTERVAL_US, int(round(interval_s * 1e6))))
