"""The agent's CPU floor: its loop and I/O with no control work; prints ONE JSON object.

What does an agent cost at 100 Hz before any MPC, filter, mission or flight log? This bench
runs the agent's own pieces, real, with a handler that computes nothing:

* ``loop``: `agent.runtime.loop.ControlLoop` as the agent ships it (`--runner inline`: the
  compute on the event loop, no worker): absolute deadlines, the solve one tick in
  `--mpc-every` (as the agent solves its MPC; default the shipped config's: 1, every tick; 5
  at 100 Hz with `control.mpc_every_ticks: null`), the ticks between, a zero command
  (`--runner thread`: the solving ticks hand off to one worker thread, `thread_runner`, for
  the comparison);
* ``loop+fc``: the same plus a real `FlightController` against a real `sitl-mock` vehicle over
  loopback UDP (its telemetry streams at `fc.telemetry_rate_hz` 50, its heartbeat): every tick
  reads the own state and sends the velocity setpoint (SET_POSITION_TARGET_LOCAL_NED);
* ``loop+fc+bus``: the same plus a real `SwarmBus` (Zenoh peer on loopback, multicast off) that
  subscribes to 4 neighbours publishing state + 20-point plans at 50 Hz from another process,
  snapshots them every tick and publishes its own state every 2nd tick (publish_divisor 2).

CPU: user + system time of this process (all its threads: event loop, the worker with `--runner thread`, pymavlink,
Zenoh's Rust and Python callback threads) over the measured window, as a share of one core,
and per thread, from /proc as bench/loop.py reads it (agent.sim.procstat). The mock and the neighbour publishers run in other
processes and are not counted. bench/loop.py's figure for a whole agent in the same 5x100
formation (event loop, flight log, Zenoh) is the comparison.
`stages_us_per_tick`: the loop's own stage times over the window (agent.runtime.stage_costs: plan,
send, publish) and the MAVLink reception: the reader's callbacks (`link_rx`) and, inside `plan`,
what `fc.state()` polls (`link_rx_polled`); wall time per tick.

    .venv/bin/python bench/io_floor.py [--seconds 15] [--rate-hz 100] [--cases loop,loop+fc,loop+fc+bus]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # as the agent runs

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))  # bench/fc_link.py's mock launcher

from agent.runtime.clock import MonotonicClock  # noqa: E402
from agent.runtime.control_step import StepInput, StepOutput, hold_output  # noqa: E402
from agent.runtime.loop import ControlLoop, TickPlan, thread_runner  # noqa: E402
from agent.sim.procstat import read_process, window_cpu  # noqa: E402
from fc_link import start_mock_vehicle  # noqa: E402

NEIGHBOURS = 4
HORIZON = 20
CLK_TCK = os.sysconf("SC_CLK_TCK")


class FloorHandler:
    """A tick handler doing the agent's I/O and nothing else: reads, a zero command, publishes."""

    def __init__(self, fc: Any | None, bus: Any | None, solve_every: int = 1) -> None:
        self.fc, self.bus = fc, bus
        self.solve_every = solve_every
        self._ref = np.zeros((HORIZON, 3))
        self._offsets = np.zeros((0, 3))
        self._zero_plan = np.zeros((HORIZON, 3))
        self.ticks = 0
        self.states_seen = 0
        self.neighbours_seen = 0

    def plan(self, now_s: float, lateness_s: float = 0.0) -> TickPlan:
        pos, vel = np.zeros(3), np.zeros(3)
        if self.fc is not None:
            own = self.fc.state()
            if own is not None:
                pos, vel = np.asarray(own.pos_ned_m, dtype=float), np.asarray(own.vel_ned_m_s, dtype=float)
                self.states_seen += 1
        if self.bus is not None:
            snap = self.bus.snapshot(now_s)
            self.neighbours_seen += sum(1 for nb in snap.neighbours.values() if nb.state is not None)
        solve = self.ticks % self.solve_every == 0
        return TickPlan("control", StepInput(now_s, pos, vel, self._ref, self._offsets, ()), solve)

    def between(self, inp: StepInput) -> StepOutput:
        return hold_output()

    def compute(self, inp: StepInput) -> StepOutput:
        return hold_output()

    def fallback(self, inp: StepInput) -> StepOutput:
        return hold_output()

    def hold_output(self) -> StepOutput:
        return hold_output()

    def send(self, out: StepOutput, now_s: float) -> None:
        self.ticks += 1
        if self.fc is not None:
            self.fc.send_velocity_ned(out.command_vel_ned_m_s)

    def publish(self, out: StepOutput | None, now_s: float, tick: int) -> None:
        if self.bus is None or tick % 2:
            return
        from agent.wire import ControlMode, StateMsg, WirePhase

        self.bus.publish_state(StateMsg(0, 0, now_s, (0.0, 0.0, -5.0), (0.0, 0.0, 0.0), 0.05, self._zero_plan,
                                        WirePhase.FLY, ControlMode.MPC, 3, 7))


def _neighbours_main(listen_ports: list[int], connect_port: int, seconds: float) -> None:
    """Another process: drones 2-5 publishing state + plans at 50 Hz."""
    from agent.swarm_bus import SwarmBus
    from agent.wire import ControlMode, StateMsg, WirePhase
    from agent.zenoh_config import loopback_section

    ids = tuple(range(1, NEIGHBOURS + 2))
    bus_ids = ids[1:]
    buses = [SwarmBus(loopback_section(p, [connect_port]), "floor", i, ids, time.monotonic)
             for p, i in zip(listen_ports, bus_ids)]
    plan = np.zeros((HORIZON, 3))
    t_next, end = time.monotonic(), time.monotonic() + seconds
    while t_next < end:
        for k, b in enumerate(buses):
            b.publish_state(StateMsg(0, 0, time.monotonic(), (4.0 * (k + 1), 0.0, -5.0), (0.0, 0.0, 0.0), 0.05,
                                     plan, WirePhase.FLY, ControlMode.MPC, 3, 7))
        t_next += 0.02
        time.sleep(max(0.0, t_next - time.monotonic()))
    for b in buses:
        b.close()


def _stage_totals(loop: ControlLoop, fc: Any) -> dict[str, float]:
    """The loop's cumulative stage times (agent.runtime.stage_costs) and the link's reception time (s)."""
    totals = dict(loop.stats.costs.s)
    polled_s = fc.link.rx_polled_cost_s if fc is not None else 0.0
    totals["link_rx"] = (fc.link.rx_cost_s if fc is not None else 0.0) - polled_s  # the reader's callbacks
    totals["link_rx_polled"] = polled_s  # reception inside fc.state(), so inside `plan`
    return totals


async def _case(name: str, seconds: float, rate_hz: float, warmup_s: float, solve_every: int = 1,
                runner_kind: str = "inline") -> dict[str, Any]:
    from agent.sim.ports import free_tcp_port

    fc = bus = None
    procs: list[subprocess.Popen] = []
    try:
        if "fc" in name:
            from agent.fc.client import FlightController

            fc = FlightController("udpin:127.0.0.1:0", command_timeout_s=1.0, telemetry_rate_hz=50.0)
            await fc.start()
            procs.append(start_mock_vehicle(fc.link.transport.local_address[1]))
            await fc.wait_connected(20.0)
            await fc.wait_ready(30.0)
        if "bus" in name:
            from agent.swarm_bus import SwarmBus
            from agent.zenoh_config import loopback_section

            own_port = free_tcp_port()
            ports = [free_tcp_port() for _ in range(NEIGHBOURS)]
            bus = SwarmBus(loopback_section(own_port), "floor", 1, tuple(range(1, NEIGHBOURS + 2)), time.monotonic)
            bus.subscribe_neighbours(range(2, NEIGHBOURS + 2))
            procs.append(subprocess.Popen(
                [sys.executable, __file__, "--neighbours-only", ",".join(map(str, ports)), str(own_port),
                 str(seconds + warmup_s + 30.0)], start_new_session=True))
            # the window starts with every neighbour heard (their process takes a while to start)
            deadline = time.monotonic() + 20.0
            while time.monotonic() < deadline:
                snap = bus.snapshot(time.monotonic())
                if sum(1 for nb in snap.neighbours.values() if nb.state is not None) >= NEIGHBOURS:
                    break
                await asyncio.sleep(0.1)
        handler = FloorHandler(fc, bus, solve_every)
        runner, shutdown = thread_runner() if runner_kind == "thread" else (None, lambda: None)
        clock = MonotonicClock()
        loop = ControlLoop(handler, clock, 1.0 / rate_hz, runner)
        stop = asyncio.Event()
        task = asyncio.create_task(loop.run(stop))
        await asyncio.sleep(warmup_s)
        first, n0 = read_process(os.getpid(), threads=True), handler.ticks
        s0, nb0 = handler.states_seen, handler.neighbours_seen
        costs0 = _stage_totals(loop, fc)
        await asyncio.sleep(seconds)
        last, n1 = read_process(os.getpid(), threads=True), handler.ticks
        costs1 = _stage_totals(loop, fc)
        stop.set()
        await task
        shutdown()
        assert first is not None and last is not None  # our own process
        cpu = window_cpu([first, last], CLK_TCK)
        ticks = max(1, n1 - n0)
        return {
            "case": name,
            "rate_hz": rate_hz,
            "solve_every_ticks": solve_every,
            "runner": runner_kind,
            "window_s": cpu["window_s"],
            "ticks": n1 - n0,
            "cpu_share_of_core": cpu["cpu_share_of_core"],
            "cpu_us_per_tick": round(cpu["cpu_share_of_core"] * cpu["window_s"] / ticks * 1e6, 1),
            "own_states_per_tick": round((handler.states_seen - s0) / ticks, 3),
            "neighbours_seen_per_tick": round((handler.neighbours_seen - nb0) / ticks, 3),
            "stages_us_per_tick": {k: round((costs1[k] - costs0[k]) / ticks * 1e6, 1) for k in costs1
                                   if costs1[k] > costs0[k]},
            "threads_top": [r for r in cpu.get("threads_top", []) if r["cpu_share_of_core"] > 0.0],
            "deadline_miss_ratio": loop.stats.deadline_miss_ratio,
        }
    finally:
        if bus is not None:
            bus.close()
        if fc is not None:
            await fc.close()
        for p in procs:
            try:
                os.killpg(p.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            p.wait(10.0)


def _shipped_solve_every(rate_hz: float) -> int:
    """control.solve_every_ticks of the shipped config at this rate (the agent's hand-offs per tick)."""
    import yaml

    from agent.config import config_for_drone, load_config_text

    raw = yaml.safe_load((Path(__file__).resolve().parents[1] / "config" / "swarm.yaml").read_text())
    raw["control"]["rate_hz"] = rate_hz
    cfg = load_config_text(yaml.safe_dump(raw), "config/swarm.yaml")
    return config_for_drone(cfg, cfg.swarm.ids[0]).control.solve_every_ticks


def main() -> int:
    if len(sys.argv) == 5 and sys.argv[1] == "--neighbours-only":
        _neighbours_main([int(p) for p in sys.argv[2].split(",")], int(sys.argv[3]), float(sys.argv[4]))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--rate-hz", type=float, default=100.0)
    ap.add_argument("--warmup-s", type=float, default=3.0)
    ap.add_argument("--cases", default="loop,loop+fc,loop+fc+bus")
    ap.add_argument("--mpc-every", type=int, default=None,
                    help="solve (the compute; the worker with --runner thread) one tick in N; the ticks between run inline (the agent's "
                         "control.mpc_every_ticks; default: the shipped config's at --rate-hz)")
    ap.add_argument("--runner", choices=("inline", "thread"), default="inline",
                    help="inline: the compute on the event loop, as the agent ships; thread: one worker thread "
                         "per solving tick (the comparison)")
    a = ap.parse_args()
    if a.mpc_every is None:
        a.mpc_every = _shipped_solve_every(a.rate_hz)
    results = [asyncio.run(_case(c, a.seconds, a.rate_hz, a.warmup_s, a.mpc_every, a.runner))
               for c in a.cases.split(",")]
    load = os.getloadavg()
    print(json.dumps({"bench": "io_floor", "date": time.strftime("%Y-%m-%d %H:%M:%S"),
                      "loadavg_at_end": [round(x, 2) for x in load], "cases": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
