"""Partitions and a drone gone dark, flown by five real Agent tick paths in virtual time.

The virtual swarm (agent.sim.virtual) with its network cutting deliveries: during a move,
{1,2} cannot hear {3,4,5} (and back) for 8 s; or drone 3 hears nobody and nobody hears it.
Judged on the vehicle models' true positions: never below the safety distance, and the
formation complete after the heal.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from agent import wire
from agent.config import load_config
from agent.runtime.clock import VirtualClock
from agent.sim.virtual import flying_swarm, mission_tick, swarm_tick, true_min_separation

REPO = Path(__file__).resolve().parents[2]


def _fly_move(cut, duration_s: float = 26.0, reshape_at_s: float | None = None):
    cfg = load_config(REPO / "config" / "swarm.yaml")
    ids = tuple(sorted(cfg.swarm.ids))
    clock = VirtualClock(start_s=0.0)
    agents, fcs, net = flying_swarm(cfg, clock, lambda slot: (slot[0], slot[1]), probe=False, deterministic=True)
    ref = agents[ids[0]].view.reference
    net.publish_reference(wire.ReferenceMsg(0, 0, 0.0, 1, (20.0, 0.0), ref.altitude_m, math.degrees(ref.heading_rad), ref.shape,
                                            ref.spacing_m, 2.0), at_once=True)
    period = agents[ids[0]].period_s
    net.cut = cut
    min_sep, held = math.inf, {i: 0 for i in ids}
    for tick in range(int(duration_s / period)):
        t = tick * period
        if reshape_at_s is not None and tick == int(round(reshape_at_s / period)):
            centre = tuple(float(x) for x in agents[1].view.reference.centre_at(t))
            line = wire.ReferenceMsg(0, 0, t, 2, centre, ref.altitude_m, 90.0, "line", ref.spacing_m, 2.0)
        if reshape_at_s is not None and t >= reshape_at_s and tick % int(round(1.0 / period)) == 0:
            net.publish_reference(line)  # the coordinator republishes its reference at 1 Hz
        if tick % int(round(0.1 / period)) == 0:
            mission_tick(agents, t)
        for i, out in swarm_tick(agents, fcs, net, clock, tick).items():
            held[i] += out.source == "hold"
        min_sep = min(min_sep, true_min_separation(fcs))
    first = agents[ids[0]]
    truth = {i: np.asarray(fcs[i].vehicle.pos_ned_m) for i in ids}
    error = first.geometry.formation_error_m(first.view.reference, truth, duration_s)
    return cfg, agents, min_sep, error, held


def test_a_partition_during_a_move_stops_both_sides_short_of_each_other_and_heals():
    side = {1: 0, 2: 0, 3: 1, 4: 1, 5: 1}
    cut = lambda sender, receiver, t: 3.0 <= t < 11.0 and side.get(sender, -1) != side.get(receiver, -1)
    cfg, agents, min_sep, error, _ = _fly_move(cut)
    assert min_sep >= cfg.safety.safety_distance_m, min_sep
    for i, agent in agents.items():
        assert agent.stats.silence_events.get("shared", 0) >= 1, (i, dict(agent.stats.silence_events))
        assert not agent.stats.silence_events.get("alone")
    assert error < 0.3, error  # rejoined and flew the rest of the move


def test_a_partition_where_only_one_side_hears_a_formation_change_stays_safe():
    """The coordinator is on side {1,2}: only that side turns into a line across the move's
    path while {3,4,5} fly on north; without the shared-silence rule they meet."""
    side = {0: 0, 1: 0, 2: 0, 3: 1, 4: 1, 5: 1}
    cut = lambda sender, receiver, t: 3.0 <= t < 18.0 and side.get(sender, -1) != side.get(receiver, -1)
    cfg, agents, min_sep, error, _ = _fly_move(cut, duration_s=34.0, reshape_at_s=4.0)
    assert min_sep >= cfg.safety.safety_distance_m, min_sep
    assert all(agent.stats.silence_events.get("shared", 0) >= 1 for agent in agents.values())
    assert error < 0.3, error  # after the heal everyone follows the line


def test_a_drone_gone_dark_holds_alone_and_the_others_fly_round_it():
    cut = lambda sender, receiver, t: 3.0 <= t < 9.0 and 3 in (sender, receiver)
    cfg, agents, min_sep, error, held = _fly_move(cut)
    assert min_sep >= cfg.safety.safety_distance_m, min_sep
    assert agents[3].stats.silence_events.get("alone") == 1
    assert held[3] > 0.8 * (6.0 - cfg.neighbours.lost_after_s) * cfg.control.rate_hz, held
    assert all(held[i] == 0 for i in (1, 2, 4, 5)), held
    assert all(not agents[i].stats.silence_events.get("shared") for i in (1, 2, 4, 5))
    assert error < 0.3, error
