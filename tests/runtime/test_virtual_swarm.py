"""Five real `Agent` tick paths (plan -> MPC -> filter -> send -> publish) flying five vehicle models.

Deterministic and load-independent: the virtual swarm of `agent.sim.virtual` (virtual time, the
mock's multirotor model for physics, telemetry sampled at 50 Hz and predicted forward by the FC
client's own `predict`, state messages encoded and decoded through the real wire format and
delivered with a delay). The boundary fakes are only the two transports (no UDP, no Zenoh).
Judged on the models' true positions: the pentagon is reached and the true separation never
drops below the safety distance.
"""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml

from agent import wire
from agent.config import config_for_drone, load_config, load_config_text
from agent.runtime.app import Agent
from agent.runtime.clock import VirtualClock
from agent.runtime.mission import Phase
from agent.sim.virtual import (
    PHYSICS_DT_S,
    TELEMETRY_PERIOD_S,
    Network,
    VirtualBus,
    VirtualFc,
    flying_swarm,
    swarm_tick,
    true_min_separation,
)
from agent.swarm_bus import NeighbourSnapshot, NeighbourStatus, NeighbourView
from sitl_mock.vehicle import Vehicle, VehicleParams

REPO = Path(__file__).resolve().parents[2]


def test_five_agents_reach_the_pentagon_without_losing_separation() -> None:
    cfg = load_config(REPO / "config" / "swarm.yaml")
    ids = tuple(sorted(cfg.swarm.ids))
    clock = VirtualClock(start_s=0.0)
    # each 1.5x out on its slot's ray
    agents, fcs, net = flying_swarm(cfg, clock, lambda slot: (1.5 * slot[0], 1.5 * slot[1]))
    period = agents[ids[0]].period_s
    min_sep = math.inf
    sources: dict[str, int] = {}
    t = 0.0
    for tick in range(int(14.0 / period)):
        t = tick * period
        for out in swarm_tick(agents, fcs, net, clock, tick).values():
            sources[out.source] = sources.get(out.source, 0) + 1
        min_sep = min(min_sep, true_min_separation(fcs))
    first = agents[ids[0]]
    truth = {i: np.asarray(fcs[i].vehicle.pos_ned_m) for i in ids}
    error = first.geometry.formation_error_m(first.view.reference, truth, t)
    assert min_sep >= cfg.safety.safety_distance_m, min_sep
    assert error < 0.2, (error, sources)
    assert sources.get("hold", 0) == 0, sources
    assert sources.get("mpc", 0) > 0.8 * sum(sources.values()), sources


def test_a_lost_neighbour_stays_an_obstacle_but_leaves_the_formation() -> None:
    cfg = load_config(REPO / "config" / "swarm.yaml")
    ids = tuple(sorted(cfg.swarm.ids))
    clock = VirtualClock(start_s=100.0)
    vehicle = Vehicle(VehicleParams(), np.array([0.0, 0.0, -5.0]))
    fc = VirtualFc(vehicle, clock)
    fc.take_sample(100.0)
    net = Network()
    bus = VirtualBus(1, ids, net)
    agent = Agent(config_for_drone(cfg, 1), fc, bus, clock, runner=None)
    agent.view.phase = Phase.FLY
    last = wire.StateMsg(2, 7, 90.0, (3.0, 0.0, -5.0), (2.0, 0.0, 0.0), 0.05, np.zeros((20, 3)))
    lost = NeighbourView(2, NeighbourStatus.LOST, last, 95.0, 5.0, False)
    fresh = NeighbourView(5, NeighbourStatus.FRESH, wire.StateMsg(5, 9, 99.99, (0.0, -4.0, -5.0), (0.0, 0.0, 0.0),
                                                                  0.05, np.zeros((20, 3))), 99.99, 0.01, True)
    bus.snapshot = lambda now_s: NeighbourSnapshot(now_s, {2: lost, 5: fresh}, {}, 0, frozenset({5}))
    plan = agent.tick.plan(100.0)
    assert plan.mode == "control"
    by_id = {nb.drone_id: nb for nb in plan.inp.neighbours}
    assert not by_id[2].formation_neighbour and by_id[5].formation_neighbour
    assert np.array_equal(by_id[2].vel_ned_m_s, np.zeros(3)) and np.allclose(by_id[2].pos_ned_m, [3.0, 0.0, -5.0])
    assert plan.inp.offsets_ned_m.shape == (1, 3)  # coupled to drone 5 only
    # drone 2 lost from the ring 1-2-3-4-5 leaves the path 1-5-4-3: still connected, lambda_2 smaller
    assert agent.view.alive == frozenset({5}) and not agent.view.graph_split
    assert 0 < agent.view.lambda_2 < 1.382
    # both of drone 1's graph neighbours lost: this drone can no longer certify the formation
    bus.snapshot = lambda now_s: NeighbourSnapshot(now_s, {2: lost}, {}, 0, frozenset())
    agent.tick.plan(100.01)
    assert agent.view.graph_split and agent.view.lambda_2 < 1e-9


def test_an_overloaded_agent_slows_down_then_holds_and_counts_it(caplog) -> None:
    """Own state 0.2 s old: the request is capped to keep within the blind travel; 0.35 s old, or
    ticks 0.35 s late lately, or a 0.35 s gap between ticks: hold. Deterministic (virtual time,
    injected lateness)."""
    caplog.set_level("INFO", logger="agent.runtime.overload_watch")
    cfg = load_config(REPO / "config" / "swarm.yaml")
    ids = tuple(sorted(cfg.swarm.ids))
    clock = VirtualClock(start_s=100.0)
    fc = VirtualFc(Vehicle(VehicleParams(), np.array([0.0, 0.0, -5.0])), clock)
    agent = Agent(config_for_drone(cfg, 1), fc, VirtualBus(1, ids, Network()), clock, runner=None)
    agent.view.phase = Phase.FLY
    period = agent.period_s

    def ticks(t0: float, t1: float, samples: bool):
        plans = []
        for t in np.arange(t0, t1 + 1e-9, period):
            if samples:
                fc.take_sample(float(t))
            plans.append(agent.tick.plan(float(t)))
        return plans

    fc.take_sample(100.0)
    fresh = agent.tick.plan(100.01)
    assert fresh.mode == "control" and fresh.inp.speed_cap_m_s == math.inf
    assert fresh.inp.extra_age_s == pytest.approx(0.01)
    stale = ticks(100.02, 100.2, samples=False)[-1]  # on time, but no telemetry for 0.2 s
    assert stale.mode == "control" and stale.inp.extra_age_s == pytest.approx(0.2)
    assert stale.inp.speed_cap_m_s == pytest.approx(cfg.safety.blind_travel_m / (0.2 + period), rel=1e-6)
    assert agent.tick.compute(stale.inp).source in ("mpc", "shifted", "consensus")
    assert ticks(100.21, 100.35, samples=False)[-1].mode == "hold"  # own state 0.35 s old
    assert all(p.mode == "control" for p in ticks(100.36, 101.5, samples=True)[1:])  # fresh again
    fc.take_sample(101.51)
    assert agent.tick.plan(101.51, lateness_s=0.35).mode == "hold"  # this tick started 350 ms late
    assert ticks(101.52, 101.6, samples=True)[-1].mode == "hold"  # it remembers a stall for a while
    assert ticks(101.61, 103.0, samples=True)[-1].mode == "control"  # and forgets it (1 s)
    fc.take_sample(103.4)  # the loop stalled 0.4 s: the next tick starts on time, the gap shows it
    assert agent.tick.plan(103.4).mode == "hold"
    s = agent.loop.stats.summary()
    assert s["overload_ticks"] > 0 and s["overload_holds"] > 0
    said = [r.getMessage() for r in caplog.records if r.getMessage().startswith("overload")]
    # said when it got worse, once each (not at every flip), and not yet over
    assert len(said) == 2 and "speed capped" in said[0] and "holding" in said[1], said
    ticks(103.41, 111.0, samples=True)
    assert "overload over" in caplog.records[-1].getMessage()


def _stalling_swarm(raw_cfg: dict, seed: int, seconds: float) -> tuple[float, int, int]:
    """Five agents whose loops stall at random (0.1-0.35 s, about twice a second each) while
    their paths cross the middle: the vehicle keeps flying the last setpoint meanwhile (the loop
    skips the slots). Returns the true minimum separation, capped ticks and held ticks. (Without
    the caution this scenario kept 2.2-2.5 m too: the filter's age margins carry it; the test
    guards that the caution's caps and holds never cost separation.)"""
    cfg = load_config_text(yaml.safe_dump(raw_cfg), "test")
    ids = tuple(sorted(cfg.swarm.ids))
    rng = np.random.default_rng(seed)
    clock = VirtualClock(start_s=0.0)
    # each on the far side of the pentagon: every path crosses the middle
    agents, fcs, net = flying_swarm(cfg, clock, lambda slot: (-slot[0], -slot[1]), probe=False)
    period = agents[ids[0]].period_s
    resume_at = {i: 0.0 for i in ids}

    def runs(i: int, t: float) -> bool:
        if t < resume_at[i]:
            return False  # stalled: the vehicle flies the last setpoint
        if rng.random() < 2.0 * period:
            resume_at[i] = t + float(rng.uniform(0.1, 0.35))  # after this tick, a stall
        return True

    min_sep = math.inf
    for tick in range(int(seconds / period)):
        swarm_tick(agents, fcs, net, clock, tick, runs)
        min_sep = min(min_sep, true_min_separation(fcs))
    stats = [a.loop.stats.summary() for a in agents.values()]
    return min_sep, sum(s["overload_ticks"] for s in stats), sum(s["overload_holds"] for s in stats)


@pytest.mark.parametrize("seed", [1, 2])
def test_stalling_agents_crossing_the_swarm_keep_the_safety_distance(seed: int) -> None:
    raw = yaml.safe_load((REPO / "config" / "swarm.yaml").read_text())
    min_sep, capped, held = _stalling_swarm(raw, seed, 12.0)
    assert capped > 0 and held > 0  # the caution was engaged
    assert min_sep >= raw["safety"]["safety_distance_m"], (min_sep, capped, held)


def test_stacked_drones_move_off_each_others_landing_spot_before_landing() -> None:
    """Drones 1 and 2 end a step 3 m above each other (the 3-D filter allows it); landing straight
    down, the upper one would come down on the lower. Clearing the spot first, both move apart
    horizontally, filtered, until the safety distance (plus margin) separates their spots."""
    raw = yaml.safe_load((REPO / "config" / "swarm.yaml").read_text())
    raw["swarm"]["ids"] = [1, 2]
    raw["graph"] = {"kind": "complete"}
    raw["formation"]["shape"] = "line"
    raw["mission"] = {"steps": [{"takeoff": {}}, {"form": {"shape": "line", "spacing_m": 4.0}}]}
    cfg = load_config_text(yaml.safe_dump(raw), "test")
    ids = (1, 2)
    clock = VirtualClock(start_s=0.0)
    net = Network()
    agents: dict[int, Agent] = {}
    fcs: dict[int, VirtualFc] = {}
    for i, alt in ((1, 8.0), (2, 5.0)):
        vehicle = Vehicle(VehicleParams(), np.array([0.1 * i, 0.0, 0.0]), seed=i)
        vehicle.set_armed(True)
        vehicle.command_takeoff(alt)
        fcs[i] = VirtualFc(vehicle, clock)
        net.buses[i] = bus = VirtualBus(i, ids, net)
        agents[i] = Agent(config_for_drone(cfg, i), fcs[i], bus, clock, runner=None)
        agents[i].view.phase = Phase.FLY
        agents[i].identification.probe = None
    for _ in range(int(10.0 / PHYSICS_DT_S)):
        for fc in fcs.values():
            fc.vehicle.step(PHYSICS_DT_S)
    period = agents[1].period_s
    sources: dict[str, int] = {}
    clear = {i: False for i in ids}
    at_switch_m = None
    for tick in range(int(12.0 / period)):
        t = tick * period
        if at_switch_m is None and t >= 0.05:
            at_switch_m = float(np.hypot(*(fcs[1].vehicle.pos_ned_m - fcs[2].vehicle.pos_ned_m)[:2]))
        if t >= 0.05:  # once each has heard the other: what _land()'s mission task does first
            for i, agent in agents.items():
                agent.view.spot_override_ned_m_s = agent.mission.landing_spot_velocity(t)
                clear[i] = agent.view.spot_override_ned_m_s is None
        if all(clear.values()):
            break
        for out in swarm_tick(agents, fcs, net, clock, tick).values():
            sources[out.source] = sources.get(out.source, 0) + 1
    assert all(clear.values()), sources
    assert at_switch_m is not None and at_switch_m < 1.0  # still stacked when landing was asked for
    p1, p2 = (np.asarray(fcs[i].vehicle.pos_ned_m) for i in ids)
    assert np.hypot(*(p1 - p2)[:2]) >= cfg.safety.safety_distance_m
    assert sources.get("clear_spot", 0) > 0


@pytest.mark.parametrize("adopt_faster", [False, True])
def test_the_probe_identifies_a_vehicle_with_dead_time_and_the_agent_flies_with_it(adopt_faster: bool) -> None:
    """One agent, a vehicle whose setpoints act 0.3 s late through a 0.45 s lag: the probe after
    take-off is fitted and adopted, and the drone then holds its slot. Its prior (PX4's: tau 0.70 s,
    dead time 0.08 s) has more lag in tau and less in dead time: by default only the larger dead
    time is adopted; with response.adopt_faster the smaller tau too."""
    raw = yaml.safe_load((REPO / "config" / "swarm.yaml").read_text())
    raw["response"] = {"adopt_faster": adopt_faster}
    cfg = load_config_text(yaml.safe_dump(raw), "test")
    dcfg = config_for_drone(cfg, 1)
    clock = VirtualClock(start_s=0.0)
    slot_probe = Agent(dcfg, SimpleNamespace(), SimpleNamespace(subscribe_neighbours=lambda ids: None), clock,
                       runner=None)
    slot = slot_probe.geometry.slots_ned_m(slot_probe.view.reference)[0]
    vehicle = Vehicle(VehicleParams(tau_xy_s=0.45, tau_z_s=0.3), np.array([slot[0], slot[1], 0.0]), seed=1)
    vehicle.set_armed(True)
    vehicle.command_takeoff(-slot[2])
    for _ in range(int(8.0 / PHYSICS_DT_S)):
        vehicle.step(PHYSICS_DT_S)
    fc = VirtualFc(vehicle, clock, dead_time_s=0.3)
    fc.profile = SimpleNamespace(offboard_mode="OFFBOARD", name="px4")
    agent = Agent(dcfg, fc, VirtualBus(1, (1,), Network()), clock, runner=None)
    agent.view.phase = Phase.FLY
    prior = agent.response_model.current
    agent.identification.start_probe(0.0)
    period = agent.period_s
    steps_per_tick = int(round(period / PHYSICS_DT_S))
    sources: dict[str, int] = {}
    for tick in range(int(20.0 / period)):
        t = tick * period
        clock._now_s = t
        if tick % int(round(TELEMETRY_PERIOD_S / period)) == 0:
            fc.take_sample(t)
        out = agent.tick.compute(agent.tick.plan(t).inp)
        sources[out.source] = sources.get(out.source, 0) + 1
        agent.tick.send(out, t)
        for k in range(steps_per_tick):
            fc.step(t + k * PHYSICS_DT_S, PHYSICS_DT_S)
    model = agent.response_model
    assert sources.get("probe", 0) * period >= agent.identification.probe.duration_s - 0.05, sources
    assert model.source == "identified" and model.current != prior, model.summary()
    expected_tau = 0.45 if adopt_faster else prior.tau_xy_s
    assert model.current.tau_xy_s == pytest.approx(expected_tau, rel=0.25), model.summary()
    assert model.current.dead_time_xy_s == pytest.approx(0.3, abs=0.06), model.summary()
    assert agent.step.rebuilds >= 1
    err = float(np.linalg.norm(np.asarray(vehicle.pos_ned_m) - slot))
    assert err < 0.15, err  # back on its slot after the probe, and still
    assert float(np.linalg.norm(vehicle.vel_ned_m_s)) < 0.1
