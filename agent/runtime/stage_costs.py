"""Where an agent's time goes: cumulative wall time per stage, from the agent itself.

Each stage adds the time it took (`time.perf_counter_ns` around it, or the loop's own stage
times); the loop stats note the totals with the process CPU at every tick, so their rates over
the in-flight window give a table in the same units as the CPU figure: share of one core, and
microseconds per tick. Two additions and a dict update per stage: cheap enough to leave on.

Stages (what they time, and on which thread):
  plan          the tick's plan (event loop), of which `bus_snapshot` reads the bus's slots and
                `link_rx_polled` is MAVLink reception done inside the plan's own-state read
  compute       the control step that solves (MPC + filter + glue), of which `mpc` and `filter`
  fallback      a fallback (a compute that failed or ended past its period; a thread runner's
                busy or past its share)
  between       a tick between MPC solves (the latest plan shifted, filtered; event loop), of
                which `filter_between` is the safety filter
  send          the velocity setpoint: pack + sendto (the MAVLink link's transmit side)
  publish       own state and plan: encode + Zenoh put (the bus's transmit side)
  record        after the tick: loop counters, watchdog, the flight log's row
  link_rx       MAVLink reception outside a tick (the transport's reader callbacks: frame scan,
                parse, telemetry); inside one it is `link_rx_polled`
  health        the 1 Hz health task; `mission` the 10 Hz mission task's work
The rest of the process's CPU (the event loop itself, asyncio, Zenoh's
threads, the flight-log writer, the GC, the kernel) is `other`: bench/loop.py splits it further
with the per-thread CPU from /proc.
"""

from __future__ import annotations

import time
from typing import Mapping

#: Stages whose sum is the accounted time (the sub-stages are inside one of these).
LEAF_STAGES = ("plan", "compute", "fallback", "between", "send", "publish", "record", "link_rx", "health",
               "mission")
#: Parts of a leaf stage, shown under it.
SUB_STAGES = {"bus_snapshot": "plan", "link_rx_polled": "plan", "mpc": "compute", "filter": "compute", "filter_between": "between"}
STAGES = LEAF_STAGES + tuple(SUB_STAGES)


class StageCosts:
    """Cumulative seconds per stage, each stage written by one thread only (the event loop;
    compute, mpc, filter by the worker under a thread runner)."""

    __slots__ = ("s",)

    def __init__(self) -> None:
        self.s: dict[str, float] = dict.fromkeys(STAGES, 0.0)

    def add(self, stage: str, seconds: float) -> None:
        self.s[stage] += seconds

    def add_since(self, stage: str, t0_ns: int) -> None:
        """Add the time since `t0_ns` (a `time.perf_counter_ns()` reading)."""
        self.s[stage] += (time.perf_counter_ns() - t0_ns) * 1e-9


def cost_table(rates: Mapping[str, float], cpu_share: float | None) -> dict[str, object] | None:
    """The table from the counter rates over a window (`stage_<name>_s` per second, `ticks` per
    second): per stage its share of one core and its microseconds per tick, and `other` (the
    process's CPU minus the leaf stages). None without a window."""
    tick_rate = rates.get("ticks")
    if not tick_rate:
        return None
    stages: dict[str, dict[str, float]] = {}
    accounted = 0.0
    for name in STAGES:
        share = rates.get(f"stage_{name}_s")
        if share is None:
            continue
        stages[name] = {"share_of_core": round(share, 5), "us_per_tick": round(share / tick_rate * 1e6, 1)}
        if name in LEAF_STAGES:
            accounted += share
    out: dict[str, object] = {"ticks_per_s": round(tick_rate, 2), "stages": stages,
                              "accounted_share_of_core": round(accounted, 5)}
    if cpu_share is not None:
        other = cpu_share - accounted
        out["other"] = {"share_of_core": round(other, 5), "us_per_tick": round(other / tick_rate * 1e6, 1)}
        out["process_share_of_core"] = round(cpu_share, 5)
    return out
