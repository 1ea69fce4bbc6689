"""A bus snapshot -> the control step's neighbours, with the silence rules applied (agent.runtime.neighbours)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from agent.control.silence import SilenceConfig
from agent.runtime.neighbours import LOST_OBSTACLE_AGE_S, LOST_OBSTACLE_MEMORY_S, neighbour_inputs
from agent.wire import StateFlag, StateMsg

CFG = SilenceConfig(top_speed_m_s=5.0, group_window_s=1.0, run_on_s=1.0, brake_accel_m_s2=3.0)


def view(drone_id: int, status: str, age_s: float, pos=(0.0, 0.0, -5.0), vel=(0.0, 0.0, 0.0), flags=0):
    plan = np.tile(np.asarray(pos), (3, 1))
    st = StateMsg(drone_id, 1, 0.0, pos, vel, 0.1, plan, flags=flags)
    return SimpleNamespace(drone_id=drone_id, status=status, state=st, age_s=age_s)


def by_id(nbs):
    return {n.drone_id: n for n in nbs.neighbours}


def test_live_neighbours_keep_their_plan_age_and_coupling():
    nbs = neighbour_inputs([view(2, "fresh", 0.02), view(3, "stale", 0.4)], {2}, CFG)
    got = by_id(nbs)
    assert got[2].formation_neighbour and not got[3].formation_neighbour
    assert got[2].age_s == 0.02 and got[3].age_s == 0.4
    assert got[2].plan_pos_ned_m.shape == (3, 3)
    assert nbs.coupled_ids == [2] and not nbs.silence.alone


def test_a_hovering_drone_lost_alone_is_a_still_obstacle_as_before():
    nbs = neighbour_inputs([view(2, "fresh", 0.02), view(3, "lost", 5.0)], {2, 3}, CFG)
    lost = by_id(nbs)[3]
    assert lost.age_s == pytest.approx(LOST_OBSTACLE_AGE_S)
    assert not lost.formation_neighbour and lost.plan_pos_ned_m.size == 0 and not lost.vel_ned_m_s.any()
    assert nbs.coupled_ids == [2]


def test_a_moving_drone_lost_alone_is_avoided_as_far_as_it_can_have_run_on():
    nbs = neighbour_inputs([view(2, "fresh", 0.0), view(3, "lost", 5.0, vel=(2.0, 0.0, 0.0))], {2}, CFG)
    reach_m = 2.0 * 1.0 + 4.0 / 6.0
    assert by_id(nbs)[3].age_s * CFG.top_speed_m_s == pytest.approx(reach_m)


def test_drones_silent_together_grow_without_bound_and_are_never_forgotten():
    long = LOST_OBSTACLE_MEMORY_S + 100.0
    nbs = neighbour_inputs([view(2, "fresh", 0.0), view(3, "lost", long), view(4, "lost", long + 0.3)], {2, 3}, CFG)
    got = by_id(nbs)
    assert got[3].age_s == long and got[4].age_s == long + 0.3
    # a lone silence that old is forgotten (the drone landed or left long ago)
    assert 3 not in by_id(neighbour_inputs([view(2, "fresh", 0.0), view(3, "lost", long)], {2}, CFG))


def test_a_drone_that_hears_none_of_its_neighbours_is_alone():
    assert neighbour_inputs([view(2, "lost", 1.5), view(3, "lost", 1.5)], {2, 3}, CFG).silence.alone
    landed = int(StateFlag.LANDED)
    assert not neighbour_inputs([view(2, "lost", 1.5, flags=landed)], {2}, CFG).silence.alone
