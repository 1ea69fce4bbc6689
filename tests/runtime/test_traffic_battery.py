"""The traffic battery's quick subset (issue 10): real agents, formation coupling off, each drone
to its own goal, in the virtual swarm (agent.sim.virtual, agent.sim.traffic; the whole battery is
bench/traffic.py). Judged on the vehicle models' true positions by the issue's criterion: every
drone within 0.3 m of its goal by T = 20 s + 2 x longest trip / cruise speed, and no sample
below the safety distance. Plus the pieces the battery's verdicts rest on: the scenario
geometry, the jam detector, and how the virtual bus loses a drone.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent import wire
from agent.runtime.clock import VirtualClock
from agent.sim import traffic
from agent.sim.virtual import Network, VirtualBus, health_tick, mission_tick
from agent.swarm_bus import LIVELINESS_GRACE_S, NeighbourStatus

QUICK = {
    "headon_pair_held": lambda: traffic.head_on(1),
    "circle_4_held": lambda: traffic.circle_swap(4),
    "cross_2x3_held": lambda: traffic.crossing(3),
    "shuffle_8_s0_held": lambda: traffic.shuffle(8, 0),
}


@pytest.mark.parametrize("name", sorted(QUICK))
def test_every_drone_arrives_by_the_deadline_without_losing_separation(name: str) -> None:
    sc = QUICK[name]()
    assert sc.name == name
    r = traffic.run(sc)
    assert r["min_separation_m"] >= r["safety_distance_m"], r["min_separation_m"]
    assert r["samples_below_safety"] == 0
    stuck = [(s["drone"], s["distance_to_goal_m"]) for s in r["not_arrived"]]
    assert r["arrived_share"] == 1.0, (stuck, r["jam_episodes"])
    assert r["last_arrival_s"] is not None and r["last_arrival_s"] <= r["deadline_s"]
    assert r["pass"], r["failure_reasons"]


def test_the_scenarios_are_what_the_issue_asks_for() -> None:
    scenarios = {s.name: s for s in traffic.battery()}
    for n in (2, 4, 8, 12, 16, 20, 24, 32):
        for mode in ("held", "line"):
            assert f"circle_{n}_{mode}" in scenarios
    for s in scenarios.values():
        for pts in (s.starts, s.goals):
            d = np.linalg.norm(pts[:, None] - pts[None], axis=2) + np.eye(s.n) * 1e9
            assert d.min() >= traffic.MIN_SPACING_M - 1e-9, s.name
    for n in (8, 16, 24):
        for seed in (0, 1, 2):
            s = scenarios[f"shuffle_{n}_s{seed}_held"]
            box = np.ptp(np.vstack([s.starts, s.goals])[:, :2], axis=0)
            assert np.prod(box) <= 9.0 * n + 1e-6  # at least one drone per 9 m^2
    assert any(s.family in ("crossing_3d", "swap_3d") and np.ptp(s.starts[:, 2]) > 0 for s in scenarios.values())
    assert sum(s.loss is not None for s in scenarios.values()) >= 1
    # deterministic: the same scenario twice is the same scenario
    assert np.array_equal(traffic.shuffle(16, 1).goals, traffic.shuffle(16, 1).goals)


def test_the_deadline_follows_the_cruise_speed() -> None:
    held, line = traffic.head_on(1, "held"), traffic.head_on(1, "line")
    cfg = traffic.scenario_config(held)
    assert traffic.deadline_s(held, cfg) == pytest.approx(20.0 + 2 * 20.0 / cfg.control.max_speed_xy_m_s)
    assert traffic.deadline_s(line, cfg) == pytest.approx(20.0 + 2 * 20.0 / traffic.LINE_SPEED_M_S)
    # line goals move at the line speed and stop at the goal
    g = traffic.goals_at(line, 2.5)
    assert np.linalg.norm(g[0] - line.starts[0]) == pytest.approx(2.5 * traffic.LINE_SPEED_M_S)
    assert np.allclose(traffic.goals_at(line, 100.0), line.goals)


def test_a_perturbed_copy_moves_only_the_starts_within_the_jitter_and_is_reproducible() -> None:
    base = traffic.circle_swap(8)
    one, again, two = traffic.perturbed(base, 1), traffic.perturbed(base, 1), traffic.perturbed(base, 2)
    assert one.name == "circle_8_held~p1" and two.name == "circle_8_held~p2"
    assert np.array_equal(one.starts, again.starts) and not np.array_equal(one.starts, two.starts)
    moved = one.starts - base.starts
    assert np.all(np.hypot(moved[:, 0], moved[:, 1]) <= traffic.PERTURB_JITTER_M + 1e-12)
    assert np.all(moved[:, 2] == 0.0) and np.any(moved[:, :2] != 0.0)
    assert np.array_equal(one.goals, base.goals) and one.mode == base.mode and one.loss == base.loss
    for bad_copy, bad_jitter in ((0, 0.1), (1, 0.0), (1, math.nan)):
        with pytest.raises(ValueError):
            traffic.perturbed(base, bad_copy, bad_jitter)


def test_a_drone_that_stops_making_progress_is_one_jam_episode() -> None:
    t = np.arange(1, 301) * traffic.SAMPLE_PERIOD_S  # 30 s
    dist = np.maximum(10.0 - 1.0 * t, 4.0)  # 1 m/s until 4 m short (t = 6 s), then still
    dist[t >= 15.0] = np.maximum(4.0 - 2.0 * (t[t >= 15.0] - 15.0), 0.0)  # moves on at 15 s, arrives
    eps = traffic.jam_episodes(t, dist, 0.0, 30.0)
    assert len(eps) == 1, eps
    assert eps[0]["start_s"] == pytest.approx(6.0 + traffic.JAM_WINDOW_S, abs=0.25)
    assert eps[0]["ended"] == "moved on" and eps[0]["end_s"] == pytest.approx(15.1, abs=0.11)
    stuck = np.maximum(10.0 - t, 4.0)
    assert traffic.jam_episodes(t, stuck, 0.0, 30.0)[-1]["ended"] == "unresolved at end"
    # a drone whose goal is still moving (line goals) is never jammed
    assert traffic.jam_episodes(t, stuck, 40.0, 30.0) == []
    # steady progress, or sitting on the goal, is no jam
    assert traffic.jam_episodes(t, np.maximum(20.0 - 0.5 * t, 0.1), 0.0, 30.0) == []


def test_when_the_goals_are_given_every_drone_near_another_still_hears_it() -> None:
    """The goals move the slots far apart; subscriptions follow the slots and the health positions
    (Neighbourhood.update): a drone must not drop a neighbour that is near it now. (Without the
    health a hovering swarm has exchanged, the first re-subscription dropped them, and two drones
    4.3 m apart flew at each other unseen for a second, to 1.15 m.)"""
    sc = traffic.shuffle(16, 2)
    cfg, agents, fcs, net, clock = traffic.setup(sc)
    mission_tick(agents, 0.0)
    health_tick(agents, 0.0)
    pos = {i: np.asarray(fcs[i].vehicle.pos_ned_m) for i in sc.ids}
    moved = 0
    for i, agent in agents.items():
        slot = agent.geometry.slots_ned_m(agent.view.reference)[agent.geometry.index_of(i)]
        moved += np.linalg.norm(slot - pos[i]) > 1.0
        for j in sc.ids:
            if j != i and np.linalg.norm(pos[i] - pos[j]) <= cfg.neighbours.proximity_radius_m:
                assert j in agent.bus.subscribed, (i, j)
    assert moved == sc.n  # the goals were taken


@pytest.mark.parametrize("liveliness", ["silent", "token gone"])
def test_the_virtual_bus_loses_a_silent_drone_like_the_swarm_bus(liveliness: str) -> None:
    """Stale after stale_after_s, lost after lost_after_s; stale at once and lost
    LIVELINESS_GRACE_S later when its liveliness token goes after its last message
    (agent.swarm_bus.SwarmBus.snapshot)."""
    clock = VirtualClock(start_s=0.0)
    net = Network()
    ids = (1, 2)
    buses = {i: VirtualBus(i, ids, net, stale_after_s=0.15, lost_after_s=1.0) for i in ids}
    net.buses.update(buses)
    buses[1].subscribe_neighbours([2])
    msg = wire.StateMsg(2, 0, 0.0, (1.0, 2.0, -5.0), (0.0, 0.0, 0.0), 0.05, np.zeros((20, 3)))
    buses[2].publish_state(msg)
    net.now_s = clock._now_s = 0.01
    net.deliver_due(0.01)
    status = lambda t: buses[1].snapshot(t).neighbours[2].status  # noqa: E731
    assert status(0.1) == NeighbourStatus.FRESH
    if liveliness == "token gone":
        net.drop_liveliness(2, 0.3)
        assert status(0.3) == NeighbourStatus.STALE
        assert status(0.3 + LIVELINESS_GRACE_S) == NeighbourStatus.LOST
        return
    assert status(0.5) == NeighbourStatus.STALE
    assert status(1.02) == NeighbourStatus.LOST
    view = buses[1].snapshot(1.02).neighbours[2]
    assert view.state is not None and math.isclose(view.state.pos_ned_m[1], 2.0)  # still an obstacle
    buses[1].subscribe_neighbours([])
    buses[1].subscribe_neighbours([2])
    assert buses[1].snapshot(1.1).neighbours[2].state is None  # unsubscribing dropped the slot
