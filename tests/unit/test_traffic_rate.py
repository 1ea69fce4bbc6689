"""agent.control.traffic_rate: which drones count as in traffic for multi-rate control."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.control.traffic_rate import TRAFFIC_MARGIN_M, TRAFFIC_WINDOW_S, closest_approach_m, in_traffic

RADIUS_M = 2.3  # the shipped avoidance radius (safety distance 1.5 + lag floor 0.5 + margin 0.3)
Z3 = np.zeros(3)


def _one(pos, vel, own_vel=Z3, **kw) -> bool:
    return in_traffic(Z3, np.asarray(own_vel, float), np.array([pos], float), np.array([vel], float),
                      np.array([RADIUS_M]), **kw)


def test_no_neighbour_is_no_traffic() -> None:
    assert not in_traffic(Z3, Z3, np.empty((0, 3)), np.empty((0, 3)), np.empty(0))


def test_a_settled_formation_at_the_shipped_spacing_is_not_traffic() -> None:
    # a triangle of side 4 m flying north together at 2 m/s, plans at the same offsets
    v = np.array([2.0, 0.0, 0.0])
    nbs = np.array([[4.0, 0.0, 0.0], [2.0, 3.464, 0.0]])
    t = 0.05 * np.arange(1, 21)[:, None]
    own_plan = t * v
    plans = nbs[:, None, :] + own_plan[None]
    assert not in_traffic(Z3, v, nbs, np.array([v, v]), np.full(2, RADIUS_M), own_plan_m=own_plan, nb_plans_m=plans)


def test_a_drone_inside_the_distance_is_traffic_at_once() -> None:
    assert _one([0.0, RADIUS_M + TRAFFIC_MARGIN_M - 0.01, 0.0], [0.0, 0.0, 0.0])
    assert not _one([0.0, RADIUS_M + TRAFFIC_MARGIN_M + 0.01, 0.0], [0.0, 0.0, 0.0])


def test_a_drone_closing_head_on_is_traffic_long_before_the_mpc_plans_round_it() -> None:
    # 15 m away, both at 3 m/s towards each other: closest approach 0 within 2.5 s
    assert _one([15.0, 0.0, 0.0], [-3.0, 0.0, 0.0], own_vel=[3.0, 0.0, 0.0])
    # the same, but farther than the window reaches (6 m/s x 3 s = 18 m, + radius + margin)
    assert not _one([25.0, 0.0, 0.0], [-3.0, 0.0, 0.0], own_vel=[3.0, 0.0, 0.0])


def test_a_drone_moving_away_is_not_traffic() -> None:
    assert not _one([5.0, 0.0, 0.0], [3.0, 0.0, 0.0])


def test_a_crossing_that_misses_wide_is_not_traffic() -> None:
    # it crosses our path 2 s after we have passed 8 m beyond
    assert not _one([0.0, 20.0, 0.0], [0.0, -3.0, 0.0], own_vel=[3.0, 0.0, 0.0])


def test_plans_that_meet_count_though_the_velocities_do_not() -> None:
    # at rest now, 6 m apart; its plan turns towards where ours goes
    t = 0.05 * np.arange(1, 21)[:, None]
    own_plan = np.zeros((20, 3))
    nb_plan = np.array([6.0, 0.0, 0.0]) + t * np.array([-4.0, 0.0, 0.0])
    assert not _one([6.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    assert _one([6.0, 0.0, 0.0], [0.0, 0.0, 0.0], own_plan_m=own_plan, nb_plans_m=nb_plan[None])


def test_closest_approach_at_rest_and_head_on() -> None:
    assert closest_approach_m((3.0, 4.0, 0.0), (0.0, 0.0, 0.0), 1.0) == 5.0
    assert closest_approach_m((10.0, 0.0, 0.0), (-5.0, 0.0, 0.0), 1.0) == 5.0
    assert closest_approach_m((10.0, 0.0, 0.0), (-5.0, 0.0, 0.0), 10.0) == 0.0


vec = st.tuples(*[st.floats(-30.0, 30.0, allow_nan=False)] * 3).map(np.array)


@settings(max_examples=300, deadline=None)
@given(p=vec, v=vec, window=st.floats(0.0, 10.0))
def test_closest_approach_is_the_minimum_over_the_window(p, v, window) -> None:
    d = closest_approach_m(p.tolist(), v.tolist(), window)
    ts = np.linspace(0.0, window, 2001)
    sampled = np.linalg.norm(p[None] + ts[:, None] * v[None], axis=1)
    assert d <= float(sampled.min()) + 1e-6  # never above any sampled distance
    assert d >= float(sampled.min()) - (float(np.linalg.norm(v)) * window / 2000 + 1e-6)  # the grid's resolution
    assert d <= float(np.linalg.norm(p)) + 1e-9  # at t = 0 at most where it is


@settings(max_examples=300, deadline=None)
@given(p=vec, v=vec, shift=vec, common=vec)
def test_the_verdict_depends_only_on_the_relative_motion(p, v, shift, common) -> None:
    """Moving both drones by the same offset and giving both the same extra velocity (a formation
    flying together) does not change the verdict."""
    a = in_traffic(Z3, Z3, p[None], v[None], np.array([RADIUS_M]))
    b = in_traffic(shift, common, (p + shift)[None], (v + common)[None], np.array([RADIUS_M]))
    d = closest_approach_m(p.tolist(), v.tolist(), TRAFFIC_WINDOW_S)
    if abs(d - RADIUS_M - TRAFFIC_MARGIN_M) > 1e-6:  # away from the boundary, float rounding aside
        assert a == b


@settings(max_examples=200, deadline=None)
@given(p=vec, v=vec, others=st.lists(st.tuples(vec, vec), max_size=4))
def test_more_neighbours_never_take_traffic_away(p, v, others) -> None:
    pos = np.array([p] + [o[0] for o in others])
    vel = np.array([v] + [o[1] for o in others])
    alone = in_traffic(Z3, Z3, pos[:1], vel[:1], np.array([RADIUS_M]))
    with_others = in_traffic(Z3, Z3, pos, vel, np.full(len(pos), RADIUS_M))
    assert with_others or not alone
