"""Absolute-deadline tick schedule: no drift, no catch-up burst. Pure."""

from __future__ import annotations

import math
from typing import NamedTuple


class TickSlot(NamedTuple):
    """One tick's slot (a tuple: built every tick, so it is cheap to build)."""

    index: int
    start_s: float  # scheduled start (absolute, monotonic clock)
    deadline_s: float  # the tick must be finished by then (= next scheduled start)


class DeadlineSchedule:
    """Tick k is due at t0 + k*T and must end by t0 + (k+1)*T.

    Deadlines come from the start time and the index, never from "now + T", so small
    lateness does not accumulate (no drift). After a stall the schedule jumps to the slot
    whose period contains "now" and counts the slots it skipped, instead of running a
    burst of back-to-back catch-up ticks on stale data.
    """

    def __init__(self, period_s: float, start_s: float) -> None:
        if not period_s > 0:
            raise ValueError("period_s must be > 0")
        self.period_s = period_s
        self.start_s = start_s
        self._next_index = 0
        self.skipped = 0

    def slot(self, index: int) -> TickSlot:
        start = self.start_s + index * self.period_s
        return TickSlot(index, start, start + self.period_s)

    def next_slot(self, now_s: float) -> TickSlot:
        """The slot to run next, given the time now (after the previous tick ended)."""
        index = self._next_index
        # A slot whose whole period already passed is skipped, not run late.
        latest_startable = math.floor((now_s - self.start_s) / self.period_s)
        if latest_startable > index:
            self.skipped += latest_startable - index
            index = latest_startable
        self._next_index = index + 1
        start = self.start_s + index * self.period_s
        return TickSlot(index, start, start + self.period_s)
