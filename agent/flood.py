"""A per-source message budget: what a flood costs is bounded before anything is decoded. Pure.

A rogue host can send 10 000 messages a second at a drone. Whatever each one costs after it
is read (a tag verify, a decode, a ring slot) must not be spent on the excess. `SourceBudget`
is a token bucket per source (a UDP source address, a Zenoh key): `rate_hz` on average, up to
`burst` at once; a message over budget is dropped at the cost of one dict lookup and a few
float operations. Sources are bounded (`max_sources`): beyond them, new sources share one
bucket, so a rogue that changes its address per message gets no more than one source does.

Episodes, for a log that says what happened once, not once per message: a source's first drop
begins one; `FloodEpisode` events are queued in `events` (the caller logs and clears them)
when it has lasted `report_after_s` (with the rate measured over that time) and when it ends
(no drop for `end_after_s`, noticed at the source's next message).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Hashable

__all__ = ["SourceBudget", "FloodEpisode", "OVERFLOW_SOURCE"]

#: The source that every source beyond `max_sources` is counted as.
OVERFLOW_SOURCE = "(other sources)"


@dataclass(frozen=True, slots=True)
class FloodEpisode:
    """A flood from one source: `ended` False when it is first reported, True when it is over."""

    source: Hashable
    ended: bool
    #: Messages per second from this source over the episode so far (all of them, passed or not).
    rate_hz: float
    dropped: int
    duration_s: float


# per-source state, a list for speed: tokens, last_s, seen, dropped, episode start (or None),
# seen at episode start, reported, last drop
_TOKENS, _LAST, _SEEN, _DROPPED, _EP_START, _EP_SEEN0, _EP_REPORTED, _LAST_DROP = range(8)


class SourceBudget:
    def __init__(self, rate_hz: float, burst: float, *, max_sources: int = 64, report_after_s: float = 1.0,
                 end_after_s: float = 5.0) -> None:
        if not (rate_hz > 0.0 and burst >= 1.0 and max_sources >= 1 and report_after_s >= 0.0 and end_after_s > 0.0):
            raise ValueError("rate_hz > 0, burst >= 1, max_sources >= 1, report_after_s >= 0, end_after_s > 0")
        self.rate_hz, self.burst = rate_hz, float(burst)
        self.max_sources = max_sources
        self.report_after_s, self.end_after_s = report_after_s, end_after_s
        self._sources: dict[Hashable, list] = {}
        #: Episodes begun (after report_after_s) or ended since the caller last cleared it.
        self.events: list[FloodEpisode] = []
        #: Messages dropped so far, all sources.
        self.dropped = 0

    def admit(self, source: Hashable, now_s: float) -> bool:
        """True: within budget (spend it); False: drop it (counted)."""
        s = self._sources.get(source)
        if s is None:
            if len(self._sources) >= self.max_sources:
                source = OVERFLOW_SOURCE
                s = self._sources.get(source)
            if s is None:
                s = self._sources[source] = [self.burst, now_s, 0, 0, None, 0, False, now_s]
        s[_SEEN] += 1
        tokens = s[_TOKENS] + (now_s - s[_LAST]) * self.rate_hz
        s[_LAST] = now_s
        if tokens > self.burst:
            tokens = self.burst
        if tokens >= 1.0:
            s[_TOKENS] = tokens - 1.0
            if s[_EP_START] is not None and now_s - s[_LAST_DROP] >= self.end_after_s:
                self._end(source, s, now_s)
            return True
        s[_TOKENS] = tokens
        s[_DROPPED] += 1
        s[_LAST_DROP] = now_s
        self.dropped += 1
        start = s[_EP_START]
        if start is None:
            s[_EP_START], s[_EP_SEEN0], s[_EP_REPORTED], s[_DROPPED] = now_s, s[_SEEN] - 1, False, 1
        elif not s[_EP_REPORTED] and now_s - start >= self.report_after_s:
            s[_EP_REPORTED] = True
            self.events.append(self._episode(source, s, now_s, False))
        return False

    def _episode(self, source: Hashable, s: list, now_s: float, ended: bool) -> FloodEpisode:
        duration = max(now_s - s[_EP_START], 1e-9)
        return FloodEpisode(source, ended, (s[_SEEN] - s[_EP_SEEN0]) / duration, s[_DROPPED], duration)

    def _end(self, source: Hashable, s: list, now_s: float) -> None:
        if s[_EP_REPORTED]:  # one never reported was a burst too short to speak of
            self.events.append(self._episode(source, s, s[_LAST_DROP], True))
        s[_EP_START] = None

    def reported(self, source: Hashable) -> bool:
        """True while `source` is in an episode already reported (a flood, not a burst)."""
        s = self._sources.get(source)
        return s is not None and s[_EP_START] is not None and s[_EP_REPORTED]

    def flooding(self, now_s: float) -> list[Hashable]:
        """Sources whose episode is open (a drop within end_after_s)."""
        return [k for k, s in self._sources.items() if s[_EP_START] is not None and now_s - s[_LAST_DROP] < self.end_after_s]
