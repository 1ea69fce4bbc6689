"""Is the radio carrying what the swarm needs? Judged once a second, said once per change.

Below its need a radio still carries something: the interface refuses some of this drone's
sends (a full queue: ENOBUFS), and the neighbours' states arrive at a fraction of their rate.
The swarm stays safe (neighbour ages are judged honestly and a silent neighbour is a growing
disc), but it flies worse, and an operator must hear why. `judge_radio` is pure; `RadioWatch`
takes the bus's counters in the 1 Hz health task and logs `RADIO DEGRADED` / `radio ok again`.

A full queue also hides age: every state then waits in it, none gets through fast, and the
receivers' clock-offset estimate (a lower envelope of receipt - stamp) takes the standing
queue for clock offset (at 24 kbit/s a state 1.1 s old was judged 0.09 s old). So while the
interface refuses sends the drone publishes its state less often (`next_slowdown`: halve the
rate, at most to an eighth; back up one step after two quiet windows), which drains the queue.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, Mapping

from agent.runtime.stats import LoopStats
from agent.runtime.view import EventSink

log = logging.getLogger(__name__)

#: A share of own sends refused above this is degraded ...
MAX_REFUSED_SHARE = 0.05
#: ... and a neighbour heard at less than this share of its publish rate (20 % loss each way
#: leaves 64 %, 40 % each way 36 %: both fly safely; a quarter is a radio below its need).
MIN_HEARD_SHARE = 0.25
#: Degraded until every share is back past these (no flapping at the threshold).
CLEAR_REFUSED_SHARE = 0.02
CLEAR_HEARD_SHARE = 0.4
#: Send failures that say the radio cannot carry it: a full queue (more offered than it
#: carries), the link down or gone. Not EPERM: that is this host's own firewall.
RADIO_ERRNOS = frozenset(("ENOBUFS", "ENETDOWN", "ENETUNREACH", "ENODEV", "ENXIO"))
#: The shares are judged over this many seconds (a few health periods: not one unlucky second).
WINDOW_S = 3.0


@dataclass(frozen=True, slots=True)
class RadioCounters:
    """Cumulative counts at one time: sends tried and refused, states arrived per neighbour."""

    t_s: float
    sent: int
    refused: int
    #: Per neighbour: (states arrived, its newest state's boot id, its seq).
    arrived: Mapping[int, tuple[int, int, int]] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class RadioVerdict:
    refused_share: float
    #: Per neighbour that sent in the window (its seq advanced, same boot): the share of what
    #: it sent that arrived. One that sent nothing is silent: the silence rules' business.
    heard_share: Mapping[int, float]
    #: Past the thresholds that make a radio degraded.
    degraded: bool
    #: Back within the thresholds that end a degradation.
    clear: bool

    def describe(self) -> str:
        parts = []
        if self.refused_share > MAX_REFUSED_SHARE:
            parts.append(f"{self.refused_share:.0%} of own sends refused by the interface")
        low = {i: s for i, s in sorted(self.heard_share.items()) if s < MIN_HEARD_SHARE}
        if low:
            parts.append("hearing " + ", ".join(f"drone {i} at {s:.0%}" for i, s in low.items()) + " of its rate")
        return "; ".join(parts) or "every send taken, every neighbour heard at its rate"


def judge_radio(before: RadioCounters, after: RadioCounters) -> RadioVerdict | None:
    """The verdict between two samples; None if they are not in time order."""
    if not after.t_s > before.t_s:
        return None
    tried = after.sent + after.refused - before.sent - before.refused
    refused = after.refused - before.refused
    refused_share = min(1.0, max(0.0, refused / tried)) if tried > 0 else 0.0
    heard = {}
    for i, (n, boot, seq) in after.arrived.items():
        if i not in before.arrived or before.arrived[i][1] != boot:
            continue  # first heard, or restarted, within the window
        sent = seq - before.arrived[i][2]
        if sent > 0:
            heard[i] = min(1.0, max(0, n - before.arrived[i][0]) / sent)
    degraded = refused_share > MAX_REFUSED_SHARE or any(s < MIN_HEARD_SHARE for s in heard.values())
    clear = refused_share <= CLEAR_REFUSED_SHARE and all(s >= CLEAR_HEARD_SHARE for s in heard.values())
    return RadioVerdict(refused_share, heard, degraded, clear)


#: The publish rate is divided by at most this while the radio refuses sends.
MAX_SLOWDOWN = 8


def next_slowdown(current: int, verdict: RadioVerdict, quiet_windows: int) -> int:
    """The publish slowdown after a window: doubled while sends are refused, halved after two
    windows in a row without a refusal (`quiet_windows`), kept otherwise."""
    if verdict.refused_share > MAX_REFUSED_SHARE:
        return min(MAX_SLOWDOWN, current * 2)
    if current > 1 and quiet_windows >= 2:
        return current // 2
    return current


class RadioWatch:
    """Takes the bus's counters each health period; logs and records a change of verdict."""

    def __init__(self, publish_rate_hz: float, stats: LoopStats, events: EventSink, view: Any = None) -> None:
        self._rate_hz = publish_rate_hz
        self._stats = stats
        self._events = events
        self._view = view  # its publish_slowdown is set here (None: judge and say only)
        self._history: list[RadioCounters] = []
        self._quiet_windows = 0
        self._window_start_s = -float("inf")
        self.degraded = False
        self.last: RadioVerdict | None = None

    def note(self, counters: RadioCounters | None) -> None:
        if counters is None:
            return
        self._history.append(counters)
        while len(self._history) > 2 and counters.t_s - self._history[1].t_s >= WINDOW_S:
            self._history.pop(0)
        verdict = judge_radio(self._history[0], counters)
        if verdict is None or counters.t_s - self._history[0].t_s < WINDOW_S:
            return
        self.last = verdict
        if counters.t_s - self._window_start_s >= WINDOW_S:  # a whole new window since the last step
            self._window_start_s = counters.t_s
            self._quiet_windows = self._quiet_windows + 1 if verdict.refused_share == 0.0 else 0
            self._adapt(verdict)
        if not (verdict.degraded and not self.degraded) and not (verdict.clear and self.degraded):
            return
        self.degraded = not self.degraded
        text = verdict.describe()
        if verdict.degraded:
            log.error("RADIO DEGRADED: %s (over %.0f s): flying on stale neighbours, slower and wider", text, WINDOW_S)
            self._stats.radio_events["degraded"] += 1
        else:
            log.warning("radio ok again: %s", text)
        self._events("radio", ("degraded: " if verdict.degraded else "ok: ") + text)

    def _adapt(self, verdict: RadioVerdict) -> None:
        if self._view is None:
            return
        before = self._view.publish_slowdown
        after = next_slowdown(before, verdict, self._quiet_windows)
        if after == before:
            return
        self._view.publish_slowdown = after
        if after < before:
            self._quiet_windows = 0
        self._stats.radio_events["slowdown" if after > before else "speedup"] += 1
        text = f"own state published at 1/{after} of its rate ({self._rate_hz / after:.1f} Hz)"
        log.warning("radio: %s: %s", text, "the interface refuses sends" if after > before else "it takes them again")
        self._events("radio", text)


def bus_radio_counters(bus: Any, now_s: float) -> RadioCounters | None:
    """The counters a SwarmBus keeps (its multicast channel's sends, its per-sender arrivals);
    None for a bus that keeps none (the virtual swarm's)."""
    arrived = getattr(bus, "arrivals_by_sender", None)
    if arrived is None:
        return None
    traffic = bus.traffic()
    channel = traffic.get("multicast") or {}
    errors = channel.get("send_errors") or {}
    refused = sum(n for name, n in errors.items() if name in RADIO_ERRNOS)
    sent = int(channel.get("sent", 0)) if channel else int((traffic.get("tx") or {}).get("state", {}).get("messages", 0))
    return RadioCounters(now_s, sent, int(refused), arrived())
