"""Multi-rate control (control.mpc_every_ticks): which ticks solve the MPC, what a tick between
solves sends, and what happens when a solve overruns. The real Agent's tick pipeline and the
real ControlLoop under a virtual clock (deterministic, no wall time); the vehicle is the mock's
model behind the virtual swarm's FC stand-in."""

from __future__ import annotations

import asyncio
import concurrent.futures

import numpy as np
import pytest
import yaml

from agent import wire
from agent.config import config_for_drone, load_config_text
from agent.runtime.app import Agent
from agent.runtime.clock import VirtualClock
from agent.runtime.loop import inline_runner
from agent.runtime.mission import Phase
from agent.runtime.schedule import DeadlineSchedule
from agent.sim.virtual import Network, VirtualBus, VirtualFc, lift_solver_time_limit
from agent.swarm_bus import NeighbourSnapshot, NeighbourStatus, NeighbourView
from sitl_mock.vehicle import Vehicle, VehicleParams
from tests.runtime.test_virtual_swarm import REPO

START_S = 100.0


def _cfg(every: int | None):
    raw = yaml.safe_load((REPO / "config" / "swarm.yaml").read_text())
    raw["control"]["mpc_every_ticks"] = every
    return config_for_drone(load_config_text(yaml.safe_dump(raw), "test"), 1)


class PendingRunner:
    """A worker whose computes finish only when the test says so (a solve that overruns)."""

    def __init__(self, hang_on: set[int]) -> None:
        self.hang_on = hang_on
        self.calls = 0
        self.pending: list[tuple[object, object, concurrent.futures.Future]] = []

    def __call__(self, fn, inp):
        n = self.calls
        self.calls += 1
        if n not in self.hang_on:
            return inline_runner(fn, inp)
        fut: concurrent.futures.Future = concurrent.futures.Future()
        self.pending.append((fn, inp, fut))
        return fut

    def finish(self) -> None:
        for fn, inp, fut in self.pending:
            fut.set_result(fn(inp))
        self.pending.clear()


def _agent(every: int | None, runner=inline_runner, neighbour: bool = False):
    cfg = _cfg(every)
    clock = VirtualClock(start_s=START_S)
    vehicle = Vehicle(VehicleParams(), np.array([0.0, 0.0, 0.0]), seed=1)
    vehicle.set_armed(True)
    vehicle.command_takeoff(5.0)
    for _ in range(int(8.0 / 0.005)):
        vehicle.step(0.005)
    fc = VirtualFc(vehicle, clock)
    bus = VirtualBus(1, tuple(sorted(cfg.swarm.ids)), Network())
    agent = Agent(cfg, fc, bus, clock, runner)
    lift_solver_time_limit(agent)
    agent.view.phase = Phase.FLY
    agent.identification.probe = None
    return agent, fc, bus, clock


def _run(agent, fc, clock, ticks: range, sample_every: int = 2, on_tick=None):
    """Run the real ControlLoop's ticks at their slots; returns what each sent (out per tick)."""
    loop = agent.loop
    schedule = DeadlineSchedule(agent.period_s, START_S)
    outs = {}
    sent = []
    orig_send = agent.tick.send

    def send(out, now_s):
        sent.append(out)
        orig_send(out, now_s)

    agent.tick.send = send
    for i in ticks:
        slot = schedule.slot(i)
        clock._now_s = slot.start_s
        if i % sample_every == 0:
            fc.take_sample(slot.start_s)
        if on_tick is not None:
            on_tick(i)
        n = len(sent)
        asyncio.run(loop.run_tick(slot))
        outs[i] = sent[n] if len(sent) > n else None
        for k in range(int(round(agent.period_s / 0.005))):
            fc.step(slot.start_s + k * 0.005, 0.005)
    return outs


def test_one_solve_every_mpc_step_with_null_the_ticks_between_fly_its_plan() -> None:
    agent, fc, _, clock = _agent(None)
    assert agent.step.solve_every_ticks == 5  # mpc_dt_s 0.05 at 100 Hz
    outs = _run(agent, fc, clock, range(0, 21))
    solved = [i for i, o in outs.items() if o.mpc_status != "between"]
    assert solved == [0, 5, 10, 15, 20], {i: o.mpc_status for i, o in outs.items()}
    assert all(o.source == "mpc" for o in outs.values())
    # each tick's command moves at most one tick's worth of command acceleration, solve ticks too
    step = agent.step.response.command_accel_m_s2 * agent.period_s
    cmds = np.array([outs[i].command_vel_ned_m_s for i in sorted(outs)])
    assert np.all(np.abs(np.diff(cmds, axis=0)) <= step + 1e-9)
    # the plan it publishes between solves is the latest solved one, on the wire's time base:
    # a tick later the same positions, one tick further along
    p3, p4 = outs[3].plan_pos_ned_m, outs[4].plan_pos_ned_m
    assert p3.shape == p4.shape == (agent.step._steps, 3)
    assert not np.array_equal(p3, p4)
    s = agent.stats.costs.s
    assert s["between"] > 0.0 and s["compute"] > 0.0


def test_every_tick_solves_with_mpc_every_ticks_1() -> None:
    agent, fc, _, clock = _agent(1)
    outs = _run(agent, fc, clock, range(0, 8))
    assert all(o.mpc_status != "between" for o in outs.values())
    assert agent.stats.costs.s["between"] == 0.0


def test_a_tick_between_solves_is_filtered_on_that_ticks_neighbours() -> None:
    """A drone appears right in front between two solves: the very next tick's command (no solve)
    is already filtered against it, though the plan it flies was solved without it."""
    agent, fc, bus, clock = _agent(5)
    seen = {}

    def appear(i: int) -> None:
        if i < 2:
            return
        here = np.asarray(fc.vehicle.pos_ned_m, dtype=float)
        msg = wire.StateMsg(2, i, clock.now(), tuple(here + [0.0, 1.2, 0.0]), (0.0, -2.0, 0.0), 0.05,
                            np.zeros((0, 3)))
        view = NeighbourView(2, NeighbourStatus.FRESH, msg, clock.now(), 0.0, True)
        bus.snapshot = lambda now_s: NeighbourSnapshot(now_s, {2: view}, {}, 0, frozenset({2}))
        seen[i] = True

    outs = _run(agent, fc, clock, range(0, 3), on_tick=appear)
    assert outs[2].mpc_status == "between" and seen.get(2)
    cert = outs[2].certificate
    assert cert is not None and any(a != "speed" for a in cert.active), cert
    # the requested command (the plan's) is not what the filter let through
    assert not np.allclose(outs[2].command_vel_ned_m_s, outs[2].requested_vel_ned_m_s)


def test_a_solve_that_overruns_falls_back_then_the_ticks_between_resume_on_its_plan() -> None:
    runner = PendingRunner(hang_on={1})  # the second solve (tick 5) hangs in the worker
    agent, fc, _, clock = _agent(5, runner=runner)
    outs = _run(agent, fc, clock, range(0, 8))
    assert outs[0].mpc_status != "between"  # solved
    assert [outs[i].mpc_status for i in (1, 2, 3, 4)] == ["between"] * 4
    # tick 5 solves, its worker does not come back in the tick's share: the fallback (the plan
    # of tick 0, shifted) in the same tick; while it runs, every tick falls back the same way
    assert [outs[i].source for i in (5, 6, 7)] == ["shifted"] * 3
    assert all(outs[i].mpc_status == "late" for i in (5, 6, 7))
    assert agent.loop.late_computes == 3
    runner.finish()  # the late solve completes: its plan (stamped with tick 5's input) is the latest
    outs = _run(agent, fc, clock, range(8, 11))
    assert [outs[i].mpc_status for i in (8, 9)] == ["between"] * 2
    assert outs[10].mpc_status != "between"  # the next solve, k ticks after the one that overran
    assert runner.calls == 3


def test_a_hold_forces_a_solve_on_the_next_control_tick() -> None:
    agent, fc, _, clock = _agent(5)
    outs = _run(agent, fc, clock, range(0, 3))
    assert outs[1].mpc_status == "between"
    agent.view.phase = Phase.HOLD  # the tick is off (not flying)
    _run(agent, fc, clock, range(3, 4))
    agent.view.phase = Phase.FLY
    outs = _run(agent, fc, clock, range(4, 6))
    assert outs[4].mpc_status != "between" and outs[5].mpc_status == "between"


@pytest.mark.parametrize("every", [2, 5])
def test_the_drone_reaches_its_slot_with_multi_rate(every: int) -> None:
    agent, fc, _, clock = _agent(every)
    _run(agent, fc, clock, range(0, 800))
    ref = agent.view.reference
    slot = agent.geometry.slots_ned_m(ref)[agent.geometry.index_of(1)]
    assert float(np.linalg.norm(np.asarray(fc.vehicle.pos_ned_m) - slot)) < 0.1


def test_in_traffic_every_tick_solves_and_out_of_it_one_in_k_again() -> None:
    """A drone parked 2.5 m away: the MPC plans round it (avoidance rows), so every tick solves
    as with mpc_every_ticks 1; once it is gone, one tick in k again."""
    agent, fc, bus, clock = _agent(5)
    here = np.asarray(fc.vehicle.pos_ned_m, dtype=float)
    msg = wire.StateMsg(2, 1, START_S, tuple(here + [0.0, 2.5, 0.0]), (0.0, 0.0, 0.0), 0.05, np.zeros((0, 3)))

    def parked(now_s: float) -> NeighbourSnapshot:
        view = NeighbourView(2, NeighbourStatus.FRESH, msg, now_s, 0.0, True)
        return NeighbourSnapshot(now_s, {2: view}, {}, 0, frozenset({2}))

    bus.snapshot = parked
    outs = _run(agent, fc, clock, range(0, 8))
    assert all(o.mpc_status != "between" for o in outs.values()), {i: o.mpc_status for i, o in outs.items()}
    assert agent.step.solve_interval_ticks == 1
    bus.snapshot = lambda now_s: NeighbourSnapshot(now_s, {}, {}, 0, frozenset())
    outs = _run(agent, fc, clock, range(8, 19))
    solved = [i for i, o in outs.items() if o.mpc_status != "between"]
    assert solved == [8, 13, 18], solved


def _neighbour_3(bus, start_ned_m: np.ndarray, vel_ned_m_s: np.ndarray) -> None:
    """Drone 3 (not a graph neighbour of 1: avoided only), flying at a constant velocity from
    `start_ned_m` at START_S, its state fresh every tick."""

    def snapshot(now_s: float) -> NeighbourSnapshot:
        pos = start_ned_m + (now_s - START_S) * vel_ned_m_s
        msg = wire.StateMsg(3, 1, now_s, tuple(pos), tuple(vel_ned_m_s), 0.05, np.zeros((0, 3)))
        return NeighbourSnapshot(now_s, {3: NeighbourView(3, NeighbourStatus.FRESH, msg, now_s, 0.0, True)}, {}, 0,
                                 frozenset({3}))

    bus.snapshot = snapshot


def test_a_drone_closing_fast_makes_every_tick_solve_before_the_mpc_plans_round_it() -> None:
    """10 m away closing at 3 m/s: the MPC's 1 s plan does not come near it yet (no avoidance
    rows), but the traffic test (agent.control.traffic_rate) sees it coming: every tick solves."""
    agent, fc, bus, clock = _agent(5)
    here = np.asarray(fc.vehicle.pos_ned_m, dtype=float)
    _neighbour_3(bus, here + [10.0, 0.0, 0.0], np.array([-3.0, 0.0, 0.0]))
    rows = []
    orig_solve = agent.step._mpc.solve

    def solve(*a, **kw):
        res = orig_solve(*a, **kw)
        rows.append(res.avoid_rows)
        return res

    agent.step._mpc.solve = solve
    outs = _run(agent, fc, clock, range(0, 8))
    assert all(o.mpc_status != "between" for o in outs.values()), {i: o.mpc_status for i, o in outs.items()}
    assert rows and rows[0] == 0  # the old rule (avoidance rows) would not have switched on the first solve


def test_a_drone_at_a_steady_distance_is_not_traffic() -> None:
    """4.5 m above, at rest: farther than the radius + margin and not closing: one tick in k."""
    agent, fc, bus, clock = _agent(5)
    here = np.asarray(fc.vehicle.pos_ned_m, dtype=float)
    _neighbour_3(bus, here + [0.0, 0.0, -4.5], np.zeros(3))
    outs = _run(agent, fc, clock, range(0, 11))
    solved = [i for i, o in outs.items() if o.mpc_status != "between"]
    assert solved == [0, 5, 10], solved
