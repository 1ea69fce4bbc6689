"""The only way the runtime reads time: an injected clock.

`MonotonicClock` is the real one. `VirtualClock` is for tests: `sleep_until` jumps time
forward instantly and `advance` lets an injected slow stage "take" time, so deadline
behaviour (late ticks, skipped ticks, staleness) is tested exactly and in no wall time.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import time
from typing import Protocol, TypeVar

T = TypeVar("T")


class DeadlineExceeded(Exception):
    """The awaited work did not finish by its deadline."""


class Clock(Protocol):
    def now(self) -> float:
        """Monotonic seconds."""

    async def sleep_until(self, deadline_s: float) -> None:
        """Return at (or just after) `deadline_s`; immediately if it has passed."""

    def result_by(self, work: "concurrent.futures.Future[T]", deadline_s: float) -> T:
        """The work's result, or DeadlineExceeded if it is not done by `deadline_s` (work keeps running).

        Blocks the calling thread (the event loop) until then: the wait is bounded by the
        compute share of a tick, and a plain thread wait hands the GIL straight to the worker
        and is woken by a futex, where awaiting an asyncio future cost a self-pipe write, a
        timer and two tasks per tick and left the worker waiting for the GIL behind the
        event loop.
        """


class MonotonicClock:
    """time.monotonic, and a plain asyncio sleep to the deadline.

    No busy-wait before the deadline: spinning on `asyncio.sleep(0)` to shave the event
    loop's ~1 ms timer slack cost a fifth of an agent's CPU, and on a companion computer
    that runs several processes that CPU is worth more than a millisecond of lateness
    (which the deadline monitor measures and reports anyway).
    """

    def now(self) -> float:
        return time.monotonic()

    async def sleep_until(self, deadline_s: float) -> None:
        remaining = deadline_s - time.monotonic()
        await asyncio.sleep(remaining if remaining > 0 else 0)

    def result_by(self, work: "concurrent.futures.Future[T]", deadline_s: float) -> T:
        try:
            return work.result(timeout=max(0.0, deadline_s - time.monotonic()))
        except concurrent.futures.TimeoutError:
            raise DeadlineExceeded from None


class VirtualClock:
    """Deterministic clock: time moves only when told to (or when a sleeper needs it to)."""

    def __init__(self, start_s: float = 1000.0) -> None:
        self._now_s = start_s

    def now(self) -> float:
        return self._now_s

    def advance(self, dt_s: float) -> None:
        """Simulate work that takes `dt_s` (an injected slow stage)."""
        if dt_s < 0:
            raise ValueError("time does not run backwards")
        self._now_s += dt_s

    async def sleep_until(self, deadline_s: float) -> None:
        if deadline_s > self._now_s:
            self._now_s = deadline_s
        await asyncio.sleep(0)

    def result_by(self, work: "concurrent.futures.Future[T]", deadline_s: float) -> T:
        """Work that is not already done when waited on counts as running past the deadline."""
        if work.done():
            return work.result()
        self._now_s = max(self._now_s, deadline_s)
        raise DeadlineExceeded
