"""Which telemetry streams to (re)request from the autopilot, and how. Pure: no I/O, no clock.

Why streams are *kept*, not requested once: a real autopilot may stream nothing until asked
(ArduCopter sends only HEARTBEAT on a port until a client requests its messages), forgets the
rates when it reboots, may refuse SET_MESSAGE_INTERVAL (an older stack) or have its rates
changed by another client on the same port. So the client asks for every message it needs as
soon as the link is up, then watches what actually arrives and asks again for whatever is
missing or far too slow, with SET_MESSAGE_INTERVAL first and REQUEST_DATA_STREAM (the stack's
stream group) where SET_MESSAGE_INTERVAL is refused or has no effect. The asyncio side
(`agent.fc.client`) only sends what `StreamKeeper.due` says and reports the answers back.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

#: A stream is judged after this long without a new request (the autopilot needs a moment).
SETTLE_S = 3.0
#: Missing: nothing received for this many intervals (and at least MIN_SILENCE_S).
MISSING_INTERVALS = 3.0
MIN_SILENCE_S = 2.0
#: Too slow: the rate seen over the last window is below this share of the rate asked for.
SLOW_FRACTION = 0.5
#: After this many unanswered SET_MESSAGE_INTERVAL requests without the message arriving, also
#: try REQUEST_DATA_STREAM for its group (ArduPilot does not reliably ACK it on serial links).
#: An ACCEPTED interval is trusted: a message that still does not come is one the stack has
#: nothing for yet (ArduCopter sends no LOCAL_POSITION_NED before its EKF has an origin), and is
#: only asked for again, less and less often.
UNANSWERED_TRIES_BEFORE_DATA_STREAM = 2
MAX_RETRY_S = 30.0
#: The rates the agent may ask for. Slowest: one message a minute, the longest interval ArduPilot
#: honours; SET_MESSAGE_INTERVAL's param2 (1e6 / rate, us) then stays far inside int32: a param2 of
#: 2^31 or more (any rate below 4.7e-4 Hz) makes ArduCopter's float->int32 cast trap, which aborts
#: its SITL (docs/sitl_mock.md). Fastest: 1 kHz, no stack streams faster, and REQUEST_DATA_STREAM's
#: rate field is a uint16.
MIN_RATE_HZ = 1.0 / 60.0
MAX_RATE_HZ = 1000.0

METHOD_INTERVAL = "interval"
METHOD_DATA_STREAM = "data_stream"


def check_rate_hz(name: str, rate_hz: float) -> float:
    """`rate_hz` as a float if the agent may ask for it (MIN_RATE_HZ..MAX_RATE_HZ), else ValueError."""
    if not MIN_RATE_HZ <= rate_hz <= MAX_RATE_HZ:  # NaN fails too
        raise ValueError(f"stream rate for {name} must be {MIN_RATE_HZ:.4g}..{MAX_RATE_HZ:g} Hz, got {rate_hz!r}")
    return float(rate_hz)


@dataclass(frozen=True, slots=True)
class StreamRequest:
    """One request to send now: SET_MESSAGE_INTERVAL for `name`, or REQUEST_DATA_STREAM `group`."""

    name: str
    rate_hz: float
    method: str
    group: int | None = None

    @property
    def interval_us(self) -> float:
        """SET_MESSAGE_INTERVAL param2: 1000 .. 60 000 000 us for any rate the keeper accepts."""
        return 1e6 / self.rate_hz


@dataclass(slots=True)
class _Stream:
    rate_hz: float
    requested_s: float | None = None
    tries: int = 0  # requests since the stream last worked
    unanswered: int = 0  # SET_MESSAGE_INTERVAL requests that got no ACK
    interval_refused: bool = False
    count_at_check: int = 0
    checked_s: float | None = None


class StreamKeeper:
    """Decides, each time it is asked, which streams need a request (see module docstring).

    `wanted`: message name -> rate (Hz). `groups`: message name -> the stack's REQUEST_DATA_STREAM
    stream id (empty for a stack without data streams, e.g. PX4).
    """

    def __init__(self, wanted: Mapping[str, float], groups: Mapping[str, int] | None = None) -> None:
        self._streams = {name: _Stream(check_rate_hz(name, hz)) for name, hz in wanted.items()}
        self._groups = dict(groups or {})
        self.requests_sent = 0

    @property
    def wanted(self) -> dict[str, float]:
        return {name: s.rate_hz for name, s in self._streams.items()}

    def link_up(self) -> None:
        """A (re)connected link: the autopilot may have rebooted and forgotten everything."""
        for s in self._streams.values():
            s.requested_s = None
            s.tries = s.unanswered = 0
            s.checked_s = None

    def on_interval_answer(self, name: str, answered: bool, refused: bool) -> None:
        """SET_MESSAGE_INTERVAL's outcome for `name`: refused means use the stack's data stream from
        now on; unanswered twice means try the data stream as well."""
        s = self._streams.get(name)
        if s is None:
            return
        if refused:
            s.interval_refused = True
        s.unanswered = 0 if answered else s.unanswered + 1

    def due(self, now_s: float, counts: Mapping[str, int], last_rx_s: Mapping[str, float]) -> list[StreamRequest]:
        """The requests to send at `now_s`, given how many of each message arrived so far and when
        the last one did. Marks them as sent."""
        out: list[StreamRequest] = []
        groups_done: set[int] = set()
        for name, s in self._streams.items():
            if not self._needs_request(s, now_s, counts.get(name, 0), last_rx_s.get(name)):
                continue
            s.requested_s = now_s
            s.checked_s = None
            s.tries += 1
            group = self._groups.get(name)
            use_stream = group is not None and (
                s.interval_refused or s.unanswered >= UNANSWERED_TRIES_BEFORE_DATA_STREAM
            )
            if not s.interval_refused:
                out.append(StreamRequest(name, s.rate_hz, METHOD_INTERVAL))
            if use_stream and group not in groups_done:
                groups_done.add(group)
                rate = max(r.rate_hz for n, r in self._streams.items() if self._groups.get(n) == group)
                out.append(StreamRequest(name, rate, METHOD_DATA_STREAM, group))
        self.requests_sent += len(out)
        return out

    def _needs_request(self, s: _Stream, now_s: float, count: int, last_rx_s: float | None) -> bool:
        if s.requested_s is None:
            return True
        since_request = now_s - s.requested_s
        if since_request < SETTLE_S:
            return False
        interval_s = 1.0 / s.rate_hz
        silence_limit = max(MIN_SILENCE_S, MISSING_INTERVALS * interval_s)
        if last_rx_s is None or now_s - last_rx_s > silence_limit:  # missing: ask again, backing off
            return since_request >= min(MAX_RETRY_S, SETTLE_S * 2.0 ** max(0, s.tries - 1))
        if s.checked_s is None:
            s.checked_s, s.count_at_check = now_s, count
            return False
        window_s = now_s - s.checked_s
        if window_s < max(SETTLE_S, 5.0 * interval_s):
            return False
        rate = (count - s.count_at_check) / window_s
        s.checked_s, s.count_at_check = now_s, count
        if rate < SLOW_FRACTION * s.rate_hz:
            return True  # arriving, but far slower than asked (another client changed it?)
        s.tries = s.unanswered = 0  # the stream works: a later problem starts afresh
        return False
