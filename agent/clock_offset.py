"""Each sender's clock offset, from one-way messages: the lower envelope of (receipt - stamp).

Why: a neighbour's state is only as fresh as the moment its sender stamped it. Judging it by its
receipt time alone hides transit and queueing: behind a slow radio link, states wait seconds in
socket buffers and arrive looking new. Judging it by the sender's stamp alone trusts a clock
that may be 1000 s off. Every message gives `receipt - stamp = offset + delay` with
delay >= the link's minimum transit, so the smallest value seen is `offset + minimum transit`:
with it, `now - (stamp + offset)` is the message's age including its queueing, minus only the
link's minimum transit (microseconds on a LAN, a few ms on a radio).

The minimum is taken over a sliding window of receipt time, so the estimate follows clock drift
(companion computers drift ~50 ppm: 6 ms over the 120 s default, in the safe direction when
the sender's clock runs slow, the unsafe one when it runs fast) and forgets a value that no
longer holds. A window that is long against the queues it must see through matters more than
drift: a queue that stands for longer than the window is absorbed into the offset. A sender
whose first messages were already queued looks fresher than it is until one message comes
through faster; the estimate then drops at once.

Bounded memory and O(1) amortised per sample: samples fall into `buckets` buckets of receipt
time, and a monotone deque keeps only the bucket minima that can still become the window's
minimum (at most `buckets` of them). Pure: no clock of its own, no I/O.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Hashable

__all__ = ["OffsetEstimator", "ClockOffsets", "WINDOW_S", "BUCKETS"]

#: How far back (receipt time, s) the lower envelope looks.
WINDOW_S = 120.0
#: Receipt-time buckets per window: the memory bound, and the granularity of forgetting.
BUCKETS = 24


class OffsetEstimator:
    """Sliding-window minimum of (receipt - stamp) for one sender boot.

    `offset_s` is the minimum over the samples whose receipt bucket is among the last `buckets`
    (a window between (buckets - 1) and buckets bucket widths long), or None before any sample.
    """

    __slots__ = ("_width_s", "_buckets", "_minima", "_last_bucket")

    def __init__(self, window_s: float = WINDOW_S, buckets: int = BUCKETS) -> None:
        if not (window_s > 0.0 and math.isfinite(window_s)) or buckets < 1:
            raise ValueError(f"window_s must be > 0 and buckets >= 1, got {window_s!r}, {buckets!r}")
        self._width_s = window_s / buckets
        self._buckets = buckets
        #: (bucket, minimum of receipt - stamp in it), buckets and minima both strictly increasing.
        self._minima: deque[tuple[int, float]] = deque()
        self._last_bucket: int | None = None

    def add(self, stamp_s: float, received_s: float) -> float:
        """Take one sample (finite times, receipt on the receiver's monotonic clock); the new estimate."""
        value = received_s - stamp_s
        bucket = math.floor(received_s / self._width_s)
        if self._last_bucket is not None and bucket < self._last_bucket:
            bucket = self._last_bucket  # the receiver's clock never goes back; if it does, no harm
        self._last_bucket = bucket
        minima = self._minima
        if minima and minima[-1][1] < value:
            if minima[-1][0] != bucket:
                minima.append((bucket, value))  # may become the minimum once older ones expire
        else:
            while minima and minima[-1][1] >= value:
                minima.pop()
            minima.append((bucket, value))
        oldest = bucket - self._buckets + 1
        while minima[0][0] < oldest:
            minima.popleft()
        return minima[0][1]

    @property
    def offset_s(self) -> float | None:
        return self._minima[0][1] if self._minima else None

    def __len__(self) -> int:
        """Bucket minima held (at most `buckets`)."""
        return len(self._minima)


class ClockOffsets:
    """One `OffsetEstimator` per sender, for its current boot id: a restarted sender (new boot
    id, maybe a new clock) starts afresh, and the previous boot's estimate is dropped."""

    __slots__ = ("_window_s", "_buckets", "_senders")

    def __init__(self, window_s: float = WINDOW_S, buckets: int = BUCKETS) -> None:
        OffsetEstimator(window_s, buckets)  # validate once
        self._window_s, self._buckets = window_s, buckets
        self._senders: dict[Hashable, tuple[int, OffsetEstimator]] = {}

    def observe(self, sender: Hashable, boot_id: int, stamp_s: float, received_s: float) -> float:
        """Take a validated message's (stamp, receipt); the sender's offset estimate after it."""
        held = self._senders.get(sender)
        if held is None or held[0] != boot_id:
            held = self._senders[sender] = (boot_id, OffsetEstimator(self._window_s, self._buckets))
        return held[1].add(stamp_s, received_s)

    def offset_s(self, sender: Hashable, boot_id: int) -> float | None:
        """The estimate for this sender's boot, None if this boot was never observed."""
        held = self._senders.get(sender)
        return held[1].offset_s if held is not None and held[0] == boot_id else None

    def forget(self, sender: Hashable) -> None:
        self._senders.pop(sender, None)
