"""The only way the runtime reads time: an injected clock.

`MonotonicClock` is the real one. `VirtualClock` is for tests: `sleep_until` jumps time
forward instantly and `advance` lets an injected slow stage "take" time, so deadline
behaviour (late ticks, skipped ticks, staleness) is tested exactly and in no wall time.
"""

from __future__ import annotations

import asyncio
import time
from typing import Awaitable, Protocol, TypeVar

T = TypeVar("T")


class DeadlineExceeded(Exception):
    """The awaited work did not finish by its deadline."""


class Clock(Protocol):
    def now(self) -> float:
        """Monotonic seconds."""

    async def sleep_until(self, deadline_s: float) -> None:
        """Return at (or just after) `deadline_s`; immediately if it has passed."""

    async def wait_until(self, work: "asyncio.Future[T]", deadline_s: float) -> T:
        """The work's result, or DeadlineExceeded if it is not done by `deadline_s` (work keeps running)."""


class MonotonicClock:
    """time.monotonic with an asyncio sleep that wakes a little early and then spins briefly.

    asyncio's timer resolution and the event loop's own latency make a plain
    `asyncio.sleep(dt)` land up to about a millisecond late; at 200 Hz that is a fifth of
    the period, so the last `spin_s` before a deadline is waited by yielding to the loop.
    """

    def __init__(self, spin_s: float = 0.0005) -> None:
        self._spin_s = spin_s

    def now(self) -> float:
        return time.monotonic()

    async def sleep_until(self, deadline_s: float) -> None:
        remaining = deadline_s - time.monotonic()
        if remaining > self._spin_s:
            await asyncio.sleep(remaining - self._spin_s)
        while time.monotonic() < deadline_s:
            await asyncio.sleep(0)

    async def wait_until(self, work: "asyncio.Future[T]", deadline_s: float) -> T:
        timeout = max(0.0, deadline_s - time.monotonic())
        try:
            return await asyncio.wait_for(asyncio.shield(work), timeout)
        except asyncio.TimeoutError:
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

    async def wait_until(self, work: "asyncio.Future[T]", deadline_s: float) -> T:
        """Work that is not already done when waited on counts as running past the deadline."""
        for _ in range(3):  # let ready callbacks (e.g. an inline executor) complete
            if work.done():
                return work.result()
            await asyncio.sleep(0)
        if work.done():
            return work.result()
        self._now_s = max(self._now_s, deadline_s)
        raise DeadlineExceeded
