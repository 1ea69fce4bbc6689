"""Jam detection and the give-way rule (agent.control.traffic): plain and property-based tests."""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from agent.control.traffic import JamConfig, JamDetector, Peer, give_way_target, in_path, outranks

RADIUS_M = 2.3
WIDTH_M = 3.0


def _feed(det: JamDetector, t0: float, t1: float, pos_at, goal=(10.0, 0.0, -5.0), dt: float = 0.01) -> bool:
    t = t0
    while t <= t1 + 1e-9:
        det.update(t, pos_at(t), goal)
        t += dt
    return det.jammed


def test_a_drone_stuck_away_from_a_still_goal_is_jammed_after_the_window() -> None:
    det = JamDetector(JamConfig(after_s=2.0, distance_m=0.5, progress_m=0.2, release_m=4.0))
    assert not _feed(det, 0.0, 1.9, lambda t: (3.0, 0.0, -5.0))
    assert _feed(det, 1.91, 2.2, lambda t: (3.0, 0.0, -5.0))
    assert det.episodes == 1


def test_progress_arrival_and_a_moving_goal_are_not_jams() -> None:
    cfg = JamConfig(after_s=2.0, distance_m=0.5, progress_m=0.2, release_m=4.0)
    moving = JamDetector(cfg)
    assert not _feed(moving, 0.0, 6.0, lambda t: (min(t * 0.5, 9.8), 0.0, -5.0))  # slow but steady
    arrived = JamDetector(cfg)
    assert not _feed(arrived, 0.0, 6.0, lambda t: (9.7, 0.0, -5.0))  # within distance_m of the goal
    follower = JamDetector(cfg)  # 2 m behind a goal that moves: following, not blocked
    t = 0.0
    while t < 6.0:
        follower.update(t, (t - 2.0, 0.0, -5.0), (t, 0.0, -5.0))
        t += 0.01
    assert not follower.jammed


def test_a_jam_holds_until_arrival_or_real_progress() -> None:
    det = JamDetector(JamConfig(after_s=2.0, distance_m=0.5, progress_m=0.2, release_m=4.0))
    assert _feed(det, 0.0, 2.5, lambda t: (0.0, 0.0, -5.0))  # 10 m from the goal
    # moving again: a metre of progress does not end it (the drone is still threading through)
    assert _feed(det, 2.51, 3.5, lambda t: ((t - 2.5), 0.0, -5.0))
    assert not _feed(det, 3.51, 7.0, lambda t: (1.0 + 1.5 * (t - 3.5), 0.0, -5.0))  # 4 m of progress
    det2 = JamDetector(JamConfig(after_s=2.0, distance_m=0.5, progress_m=0.2, release_m=40.0))
    assert _feed(det2, 0.0, 2.5, lambda t: (8.0, 0.0, -5.0))
    assert not _feed(det2, 2.51, 3.0, lambda t: (9.8, 0.0, -5.0))  # arrived
    # a new goal starts over
    det3 = JamDetector(JamConfig(after_s=2.0))
    assert _feed(det3, 0.0, 2.5, lambda t: (0.0, 0.0, -5.0))
    det3.update(2.6, (0.0, 0.0, -5.0), (-10.0, 0.0, -5.0))
    assert not det3.jammed


def test_rank_is_a_strict_total_order_jammed_first_then_lower_id() -> None:
    assert outranks(5, True, 1, False)
    assert outranks(1, True, 5, True) and not outranks(5, True, 1, True)
    assert outranks(1, False, 5, False)
    assert not outranks(3, True, 3, True)


def test_a_parked_drone_in_a_jammed_drones_path_steps_aside_on_its_side() -> None:
    jammed = Peer(5, (0.0, 0.0, -5.0), (10.0, 0.0, -5.0), True)
    parked = (5.0, 0.4, -5.0)  # on its own goal, 0.4 m right of the path
    target = give_way_target(1, False, parked, [jammed], RADIUS_M, WIDTH_M)
    assert target is not None
    assert math.isclose(target[0], 5.0) and math.isclose(target[1], WIDTH_M) and target[2] == -5.0
    assert not in_path(target, jammed, RADIUS_M)
    # behind the jammed drone, or beside its path: nothing to do
    assert give_way_target(1, False, (-2.0, 0.0, -5.0), [jammed], RADIUS_M, WIDTH_M) is None
    assert give_way_target(1, False, (5.0, 2.5, -5.0), [jammed], RADIUS_M, WIDTH_M) is None
    # exactly on the line: to the path's right (flying north, right is east)
    on_line = give_way_target(1, False, (5.0, 0.0, -5.0), [jammed], RADIUS_M, WIDTH_M)
    assert on_line is not None and on_line[1] > 0.0


def test_the_side_chosen_avoids_the_path_of_another_drone_that_outranks_it() -> None:
    a = Peer(2, (0.0, 0.0, -5.0), (10.0, 0.0, -5.0), True)
    b = Peer(3, (0.0, 3.0, -5.0), (10.0, 3.0, -5.0), True)  # a parallel path 3 m to the east
    target = give_way_target(7, False, (5.0, 0.3, -5.0), [a, b], RADIUS_M, WIDTH_M)
    assert target is not None and target[1] < 0.0  # west: east of a's path lies b's
    assert not in_path(target, a, RADIUS_M) and not in_path(target, b, RADIUS_M)


vec = st.floats(min_value=-20.0, max_value=20.0, allow_nan=False)


@settings(deadline=None, max_examples=300)
@given(ia=st.integers(1, 50), ib=st.integers(1, 50), an=vec, ae=vec, bn=vec, be=vec, gan=vec, gae=vec,
       gbn=vec, gbe=vec)
def test_two_jammed_drones_never_both_give_way_to_each_other(ia, ib, an, ae, bn, be, gan, gae, gbn, gbe) -> None:
    """Symmetry breaking: whatever the geometry, of two jammed drones at most one gives way."""
    if ia == ib:
        return
    a = Peer(ia, (an, ae, -5.0), (gan, gae, -5.0), True)
    b = Peer(ib, (bn, be, -5.0), (gbn, gbe, -5.0), True)
    a_gives = give_way_target(a.drone_id, True, a.pos_ned_m, [b], RADIUS_M, WIDTH_M) is not None
    b_gives = give_way_target(b.drone_id, True, b.pos_ned_m, [a], RADIUS_M, WIDTH_M) is not None
    assert not (a_gives and b_gives)
    if a_gives:
        assert ib < ia  # only to the higher-ranked one


@settings(deadline=None, max_examples=200)
@given(ids=st.lists(st.integers(1, 40), min_size=2, max_size=8, unique=True),
       pts=st.lists(st.tuples(vec, vec, vec, vec), min_size=8, max_size=8))
def test_the_highest_ranked_jammed_drone_gives_way_to_nobody(ids, pts) -> None:
    peers = [Peer(i, (p[0], p[1], -5.0), (p[2], p[3], -5.0), True) for i, p in zip(ids, pts)]
    top = min(peers, key=lambda p: p.drone_id)
    others = [p for p in peers if p is not top]
    assert give_way_target(top.drone_id, True, top.pos_ned_m, others, RADIUS_M, WIDTH_M) is None
