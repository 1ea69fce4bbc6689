"""How careful a tick must be under overload (agent.control.overload), and saying so when it changes."""

from __future__ import annotations

import logging

from agent.control.overload import Caution, OverloadPolicy, assess, decayed_max
from agent.runtime.stats import LoopStats
from agent.runtime.view import EventSink

log = logging.getLogger(__name__)

#: An overload is said to be over once the loop stayed normal this long (s).
OVERLOAD_LOG_PERIOD_S = 5.0
_OVERLOAD_RANK = {"": 0, "cap": 1, "hold": 2}


class OverloadWatch:
    """The recent lateness of the loop and the age of the own state -> a `Caution` per tick.

    The lateness it judges is the larger of the tick's own start lateness and the gap since the
    previous tick beyond one period: a stalled loop skips slots, so the tick after a stall starts
    almost on time and only the gap shows the stall.
    """

    def __init__(self, policy: OverloadPolicy, period_s: float, max_speed_m_s: float, stats: LoopStats,
                 events: EventSink) -> None:
        self._policy = policy
        self._period_s = period_s
        self._max_speed_m_s = max_speed_m_s
        self._stats = stats
        self._events = events
        self._recent_lateness_s = 0.0
        self._lateness_at_s = 0.0
        self._last_tick_s: float | None = None
        self._tick_gap_s = period_s
        self._said = ""  # the worst overload state the log has been told of since it was over
        self._last_s = 0.0

    def note_tick(self, now_s: float) -> None:
        """Every tick, first: how long the previous command was in force."""
        self._tick_gap_s = now_s - self._last_tick_s if self._last_tick_s is not None else self._period_s
        self._last_tick_s = now_s

    def caution(self, now_s: float, own_age_s: float, lateness_s: float) -> Caution:
        """This tick's caution (recorded in the loop stats); says so when it gets worse or is over."""
        lateness_s = max(lateness_s, self._tick_gap_s - self._period_s)
        self._recent_lateness_s = decayed_max(self._recent_lateness_s, now_s - self._lateness_at_s, lateness_s)
        self._lateness_at_s = now_s
        caution = assess(own_age_s, self._recent_lateness_s, self._period_s, self._max_speed_m_s, self._policy)
        self._stats.record_own_state_age(own_age_s, caution.overloaded, caution.hold)
        kind = "hold" if caution.hold else "cap" if caution.overloaded else ""
        # An overloaded loop flips between capped and not many times a second. Say it when it gets
        # worse (capped, then holding), and that it is over once it stayed normal for
        # OVERLOAD_LOG_PERIOD_S; the tick counts are in loop_stats.
        if kind:
            self._last_s = now_s
        if _OVERLOAD_RANK[kind] > _OVERLOAD_RANK[self._said]:
            text = caution.reason + ("; holding" if caution.hold else "")
            log.warning("overload: %s", text)
            self._events("overload", text)
            self._said = kind
        elif not kind and self._said and now_s - self._last_s >= OVERLOAD_LOG_PERIOD_S:
            log.info("overload over: flying normally for %.0f s", now_s - self._last_s)
            self._events("overload", "over")
            self._said = ""
        return caution
