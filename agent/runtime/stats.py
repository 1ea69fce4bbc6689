"""Loop figures: stage times, lateness, deadline misses, fallbacks. Pure bookkeeping."""

from __future__ import annotations

from collections import Counter
from typing import Mapping, NamedTuple, Sequence

import numpy as np

from agent.runtime.stage_costs import STAGES as STAGE_NAMES
from agent.runtime.stage_costs import StageCosts, cost_table

STAGES = ("snapshot", "mpc", "filter", "send", "publish")
#: Ticks whose timings wait in a list before they go into the rings in one numpy write.
FLUSH_EVERY_TICKS = 100
#: The counter name of each stage total (StageCosts.s keeps STAGE_NAMES' order).
_STAGE_KEYS = tuple(f"stage_{name}_s" for name in STAGE_NAMES)


class TickTiming(NamedTuple):
    """One tick's times (a tuple: built every tick, so it is cheap to build)."""

    index: int
    lateness_s: float  # actual start - scheduled start
    compute_s: float  # start to end of the tick's work
    stages_s: tuple[float, ...]  # per STAGES
    deadline_missed: bool


class RingBuffer:
    """Fixed-size float ring buffer: percentiles over the last `size` samples, O(1) append."""

    __slots__ = ("_data", "_size", "_count")

    def __init__(self, size: int) -> None:
        self._data = np.zeros(size)
        self._size = size
        self._count = 0

    def append(self, value: float) -> None:
        self._data[self._count % self._size] = value
        self._count += 1

    def extend(self, values: Sequence[float] | np.ndarray) -> None:
        """append() each value in order, in at most two numpy writes (one per side of the wrap)."""
        n = len(values)
        data, size = self._data, self._size
        if n <= 16 and n < size:  # a tick's few neighbour ages: item writes beat a numpy slice
            count = self._count
            for value in values:
                data[count % size] = value
                count += 1
            self._count = count
            return
        if n >= size:  # only the last `size` survive, at the places appending them would put them
            values = np.asarray(values, dtype=float)[-size:]
            self._count += n - size
            n = size
        start = self._count % size
        first = min(n, size - start)
        data[start:start + first] = values[:first]
        if first < n:
            data[:n - first] = values[first:]
        self._count += n

    def values(self) -> np.ndarray:
        return self._data[: min(self._count, self._size)]

    def percentile(self, q: float) -> float:
        values = self.values()
        return float(np.percentile(values, q)) if values.size else 0.0

    def max(self) -> float:
        values = self.values()
        return float(values.max()) if values.size else 0.0


class CounterWindow:
    """Running totals at the first and the latest tick: their rates over that window."""

    __slots__ = ("_first", "_last")

    def __init__(self) -> None:
        self._first: tuple[float, Mapping[str, float]] | None = None
        self._last: tuple[float, Mapping[str, float]] | None = None

    def note(self, wall_s: float, totals: Mapping[str, float]) -> None:
        """Keeps `totals` itself (no copy): the caller hands over a new mapping each time."""
        if self._first is None:
            self._first = (wall_s, totals)
        self._last = (wall_s, totals)

    def rates(self) -> dict[str, float] | None:
        """Per second of wall time, per counter; None before two distinct ticks."""
        if self._first is None or self._last is None or self._last[0] <= self._first[0]:
            return None
        dt = self._last[0] - self._first[0]
        return {k: (v - self._first[1].get(k, 0.0)) / dt for k, v in self._last[1].items()}

    def summary(self) -> dict[str, object]:
        """cpu_share_of_core (CPU seconds per second), bus_rx (messages/s, bytes/s in) and the
        stage cost table (agent.runtime.stage_costs), when the ticks noted their stage totals."""
        r = self.rates() or {}
        return {
            "cpu_share_of_core": r.get("cpu_s"),
            "bus_rx": {"messages_per_s": r.get("bus_rx_messages"), "bytes_per_s": r.get("bus_rx_bytes")}
            if "bus_rx_messages" in r else None,
            "stage_costs": cost_table(r, r.get("cpu_s")),
        }


class LoopStats:
    """Figures over every tick, and (`in_flight`) over the ticks that computed a command: the
    ones that matter, not diluted by ground time. A skipped tick is counted in flight when the
    tick after it is."""

    def __init__(self, window: int = 60_000, *, split_flight: bool = True) -> None:
        self.in_flight: LoopStats | None = LoopStats(window, split_flight=False) if split_flight else None
        self._skipped_seen = 0
        self.ticks = 0
        self.deadline_misses = 0
        self.skipped_ticks = 0
        self.holds = 0
        self.fallbacks: Counter[str] = Counter()
        self._lateness_s = RingBuffer(window)
        self._compute_s = RingBuffer(window)
        self.neighbour_age_s = RingBuffer(window)
        #: Age of the own state (its telemetry sample's arrival) when a tick used it.
        self.own_state_age_s = RingBuffer(window)
        #: Ticks flown with an overload caution (speed capped), and ticks it made the drone hold.
        self.overload_ticks = 0
        self.overload_holds = 0
        #: Times this drone went alone (and held), times a shared silence began (agent.control.silence).
        self.silence_events: Counter[str] = Counter()
        self.radio_events: Counter[str] = Counter()
        #: Process counters (CPU time, bus messages and bytes received) over the recorded ticks.
        self.counters = CounterWindow()
        self._stage_s = {name: RingBuffer(window) for name in STAGES}
        #: Timings not yet in the rings (written FLUSH_EVERY_TICKS at a time: one numpy write per
        #: ring instead of seven item writes a tick).
        self._pending: list[TickTiming] = []
        #: Cumulative time per stage (the in-flight figures take their rates over their window).
        self.costs = StageCosts() if split_flight else None

    def record(self, timing: TickTiming, source: str) -> None:
        self.ticks += 1
        if timing.deadline_missed:
            self.deadline_misses += 1
        pending = self._pending
        pending.append(timing)
        if len(pending) >= FLUSH_EVERY_TICKS:
            self._flush()
        costs = self.costs
        if costs is not None:
            c = costs.s
            plan_s, _, _, send_s, publish_s = timing.stages_s  # mpc, filter: by the path that ran them
            c["plan"] += plan_s
            c["send"] += send_s
            c["publish"] += publish_s
        self.fallbacks[source] += 1
        if source == "hold":
            self.holds += 1
        flight = self.in_flight
        if flight is not None:
            if source != "off":
                flight.skipped_ticks += self.skipped_ticks - self._skipped_seen
                flight.record(timing, source)
            self._skipped_seen = self.skipped_ticks

    def _flush(self) -> None:
        pending = self._pending
        if not pending:
            return
        rows = np.array([(t.lateness_s, t.compute_s, *t.stages_s) for t in pending], dtype=float)
        pending.clear()
        self._lateness_s.extend(rows[:, 0])
        self._compute_s.extend(rows[:, 1])
        for k, ring in enumerate(self._stage_s.values()):
            ring.extend(rows[:, 2 + k])

    @property
    def lateness_s(self) -> RingBuffer:
        self._flush()
        return self._lateness_s

    @property
    def compute_s(self) -> RingBuffer:
        self._flush()
        return self._compute_s

    @property
    def stage_s(self) -> dict[str, RingBuffer]:
        self._flush()
        return self._stage_s

    def record_own_state_age(self, age_s: float, overloaded: bool, held: bool) -> None:
        for target in (self, self.in_flight):
            if target is not None:
                target.own_state_age_s.append(age_s)
                target.overload_ticks += int(overloaded and not held)
                target.overload_holds += int(held)

    def record_counters(self, wall_s: float, in_flight: bool, **totals: float) -> None:
        """Running totals at a tick (CPU seconds, messages, bytes; the stage totals and the tick
        count are added here): rates over the ticks recorded."""
        if self.costs is not None:
            totals["ticks"] = self.ticks
            totals.update(zip(_STAGE_KEYS, self.costs.s.values()))
        self.counters.note(wall_s, totals)
        if in_flight and self.in_flight is not None:
            self.in_flight.counters.note(wall_s, totals)

    def record_neighbour_ages(self, ages_s: Sequence[float]) -> None:
        self.neighbour_age_s.extend(ages_s)
        if self.in_flight is not None:
            self.in_flight.neighbour_age_s.extend(ages_s)

    @property
    def deadline_miss_ratio(self) -> float:
        scheduled = self.ticks + self.skipped_ticks
        return (self.deadline_misses + self.skipped_ticks) / scheduled if scheduled else 0.0

    def summary(self) -> dict[str, object]:
        ms = 1e3
        return {
            "ticks": self.ticks,
            "deadline_misses": self.deadline_misses,
            "skipped_ticks": self.skipped_ticks,
            "deadline_miss_ratio": self.deadline_miss_ratio,
            "holds": self.holds,
            "fallbacks": dict(self.fallbacks),
            "tick_p50_ms": self.compute_s.percentile(50) * ms,
            "tick_p99_ms": self.compute_s.percentile(99) * ms,
            "tick_max_ms": self.compute_s.max() * ms,
            "lateness_p50_ms": self.lateness_s.percentile(50) * ms,
            "lateness_p99_ms": self.lateness_s.percentile(99) * ms,
            "lateness_max_ms": self.lateness_s.max() * ms,
            "neighbour_age_p50_ms": self.neighbour_age_s.percentile(50) * ms,
            "neighbour_age_p99_ms": self.neighbour_age_s.percentile(99) * ms,
            "own_state_age_p50_ms": self.own_state_age_s.percentile(50) * ms if self.own_state_age_s.values().size else None,
            "own_state_age_p99_ms": self.own_state_age_s.percentile(99) * ms if self.own_state_age_s.values().size else None,
            "own_state_age_max_ms": self.own_state_age_s.max() * ms if self.own_state_age_s.values().size else None,
            "overload_ticks": self.overload_ticks,
            "overload_holds": self.overload_holds,
            "silence_events": dict(self.silence_events),
            "radio_events": dict(self.radio_events),
            **self.counters.summary(),
            "stage_p99_ms": {name: buf.percentile(99) * ms for name, buf in self.stage_s.items()},
            **({"in_flight": self.in_flight.summary()} if self.in_flight is not None else {}),
        }
