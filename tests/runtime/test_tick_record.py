"""The tick recorder notes the process counters one tick in COUNTER_EVERY_TICKS and at the
first tick in and out of flight, so the in-flight window starts where the flight does."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

from agent.config import config_for_drone, load_config
from agent.runtime.reference import FormationGeometry
from agent.runtime.stats import LoopStats, TickTiming
from agent.runtime.tick_record import COUNTER_EVERY_TICKS, TickRecorder
from agent.runtime.view import SharedView

REPO = Path(__file__).resolve().parents[2]


class CountingBus:
    def __init__(self) -> None:
        self.calls = 0

    def received(self) -> tuple[int, int]:
        self.calls += 1
        return 10 * self.calls, 1000 * self.calls


def test_counters_are_noted_one_tick_in_n_and_at_the_flight_edges() -> None:
    cfg = config_for_drone(load_config(REPO / "config" / "swarm.yaml"), 1)
    stats = LoopStats(window=1000)
    bus = CountingBus()
    now = [0.0]
    rec = TickRecorder(cfg, SimpleNamespace(), bus, view=SharedView(), geometry=FormationGeometry((1, 2)),
                       stats=stats, last_neighbours=dict, worker_stuck_s=lambda t: 0.0, now=lambda: now[0])
    sources = ["off"] * 13 + ["mpc"] * 24 + ["off"] * 5  # flight from tick 13 to tick 36
    for k, source in enumerate(sources):
        now[0] = k * 0.01
        timing = TickTiming(k, 0.0, 0.001, (0.0,) * 5, False)
        stats.record(timing, source)
        rec(timing, source)
    # ticks 0, 10, 13 (in flight), 20, 30, 37 (out of flight), 40
    assert bus.calls == 7
    first, last = stats.in_flight.counters._first, stats.in_flight.counters._last
    assert first is not None and last is not None
    assert first[1]["ticks"] == 14  # the first in-flight tick (index 13) is the window's start
    assert last[1]["ticks"] == 31  # the last in-flight note: tick 30
    assert COUNTER_EVERY_TICKS == 10
