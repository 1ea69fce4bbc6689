"""Loop figures: stage times, lateness, deadline misses, fallbacks. Pure bookkeeping."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from agent.runtime.stage_costs import StageCosts, cost_table

STAGES = ("snapshot", "mpc", "filter", "send", "publish")


@dataclass(frozen=True, slots=True)
class TickTiming:
    index: int
    lateness_s: float  # actual start - scheduled start
    compute_s: float  # start to end of the tick's work
    stages_s: tuple[float, ...]  # per STAGES
    deadline_missed: bool


class RingBuffer:
    """Fixed-size float ring buffer: percentiles over the last `size` samples, O(1) append."""

    def __init__(self, size: int) -> None:
        self._data = np.zeros(size)
        self._count = 0

    def append(self, value: float) -> None:
        self._data[self._count % self._data.size] = value
        self._count += 1

    def extend(self, values: Sequence[float]) -> None:
        """append() each value in order (one call per tick for all the neighbours' ages)."""
        data, size, count = self._data, self._data.size, self._count
        for value in values:
            data[count % size] = value
            count += 1
        self._count = count

    def values(self) -> np.ndarray:
        return self._data[: min(self._count, self._data.size)]

    def percentile(self, q: float) -> float:
        values = self.values()
        return float(np.percentile(values, q)) if values.size else 0.0

    def max(self) -> float:
        values = self.values()
        return float(values.max()) if values.size else 0.0


class CounterWindow:
    """Running totals at the first and the latest tick: their rates over that window."""

    def __init__(self) -> None:
        self._first: tuple[float, dict[str, float]] | None = None
        self._last: tuple[float, dict[str, float]] | None = None

    def note(self, wall_s: float, totals: dict[str, float]) -> None:
        if self._first is None:
            self._first = (wall_s, dict(totals))
        self._last = (wall_s, dict(totals))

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
        self.lateness_s = RingBuffer(window)
        self.compute_s = RingBuffer(window)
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
        self.stage_s = {name: RingBuffer(window) for name in STAGES}
        self.last_timing: TickTiming | None = None
        #: Cumulative time per stage (the in-flight figures take their rates over their window).
        self.costs = StageCosts() if split_flight else None

    def record(self, timing: TickTiming, source: str) -> None:
        self.ticks += 1
        self.deadline_misses += int(timing.deadline_missed)
        self.lateness_s.append(timing.lateness_s)
        self.compute_s.append(timing.compute_s)
        for name, seconds in zip(STAGES, timing.stages_s):
            self.stage_s[name].append(seconds)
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
        self.last_timing = timing
        if self.in_flight is not None:
            if source != "off":
                self.in_flight.skipped_ticks += self.skipped_ticks - self._skipped_seen
                self.in_flight.record(timing, source)
            self._skipped_seen = self.skipped_ticks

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
            for name, seconds in self.costs.s.items():
                totals[f"stage_{name}_s"] = seconds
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
