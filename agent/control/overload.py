"""How careful to be when the agent runs behind: speed cap, safety margin, hold. Pure.

Why: a loaded companion computer flies on information that is older than it should be (its own
state, its neighbours') and its commands stay in force longer than a tick (the next tick comes
late). Both are distance flown blind. The rule bounds that distance instead of ignoring it:

* blind time = the own state's age when the tick uses it + the time the command will be in
  force (one period plus the recent worst lateness, the best guess of the next tick's; a stall
  counts by the gap between ticks beyond one period, since the loop skips the slots it missed);
* the requested speed is capped so that blind time x speed <= `blind_travel_m`;
* the own state's age is added to every neighbour's age in the safety filter, whose radius
  already grows with age at the worst-case speed: our own position is that much less certain;
* past `hold_after_s` of own-state age or recent lateness, no command is trusted: hold.

A quiet loop (own state 20 ms old, 10 ms period) is never capped at the default 0.4 m: the cap
is 13 m/s there, above any configured speed limit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class OverloadPolicy:
    blind_travel_m: float = 0.4
    hold_after_s: float = 0.3


@dataclass(frozen=True, slots=True)
class Caution:
    blind_s: float
    speed_cap_m_s: float  # inf: no cap
    extra_age_s: float  # added to each neighbour's age in the safety filter
    hold: bool
    reason: str  # "" when not overloaded

    @property
    def overloaded(self) -> bool:
        return self.hold or math.isfinite(self.speed_cap_m_s)


def assess(own_age_s: float, recent_lateness_s: float, period_s: float, max_speed_m_s: float,
           policy: OverloadPolicy) -> Caution:
    """The caution for one tick (module docstring). Ages and lateness in seconds, >= 0."""
    own_age_s = max(0.0, own_age_s)
    late_s = max(0.0, recent_lateness_s)
    blind_s = own_age_s + period_s + late_s
    if own_age_s > policy.hold_after_s:
        return Caution(blind_s, 0.0, own_age_s, True, f"own state {own_age_s * 1e3:.0f} ms old")
    if late_s > policy.hold_after_s:
        return Caution(blind_s, 0.0, own_age_s, True, f"ticks {late_s * 1e3:.0f} ms late")
    cap = policy.blind_travel_m / blind_s
    if cap >= max_speed_m_s:
        return Caution(blind_s, math.inf, own_age_s, False, "")
    return Caution(blind_s, cap, own_age_s, False,
                   f"speed capped at {cap:.2f} m/s: flying {blind_s * 1e3:.0f} ms blind")


def decayed_max(previous: float, elapsed_s: float, value: float, time_constant_s: float = 1.0) -> float:
    """A running worst case that forgets at `time_constant_s`: max(value, previous * e^(-elapsed/tc))."""
    return max(value, previous * math.exp(-max(0.0, elapsed_s) / time_constant_s))


def cap_speed(vel: tuple[float, float, float] | list[float], cap_m_s: float) -> tuple[float, float, float]:
    """`vel` scaled down to at most `cap_m_s` (direction kept)."""
    x, y, z = (float(v) for v in vel)
    speed = math.sqrt(x * x + y * y + z * z)
    if speed <= cap_m_s or speed == 0.0:
        return x, y, z
    k = cap_m_s / speed
    return x * k, y * k, z * k

