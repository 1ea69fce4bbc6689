"""Saying what the silence rules decided (agent.control.silence), once per change, not per tick."""

from __future__ import annotations

import logging

from agent.control.silence import SilenceVerdict
from agent.runtime.stats import LoopStats
from agent.runtime.view import EventSink

log = logging.getLogger(__name__)


class SilenceWatch:
    """Logs and records when this drone goes alone (and holds) or a shared silence begins or ends."""

    def __init__(self, stats: LoopStats, events: EventSink) -> None:
        self._stats = stats
        self._events = events
        self._alone = False
        self._shared: tuple[int, ...] = ()

    def note(self, verdict: SilenceVerdict) -> None:
        if verdict.alone != self._alone:
            self._alone = verdict.alone
            if verdict.alone:
                text = f"hearing none of its neighbours {sorted(verdict.kind)}: holding until one is heard"
                log.error("ALONE: %s", text)
                self._stats.silence_events["alone"] += 1
            else:
                text = "a neighbour is heard again: flying on"
                log.warning("alone no more: %s", text)
            self._events("silence", ("alone: " if verdict.alone else "") + text)
        shared = verdict.shared
        if shared != self._shared:
            if shared:
                text = (f"drones {list(shared)} fell silent together (a partition?): each is avoided as a disc "
                        "growing at its top speed; this drone holds where one reaches it")
                log.error("SHARED SILENCE: %s", text)
                self._stats.silence_events["shared"] += 1
            else:
                text = f"drones {list(self._shared)} heard again (or forgotten): the shared silence is over"
                log.warning("%s", text)
            self._events("silence", text)
            self._shared = shared
