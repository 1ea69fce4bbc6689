"""Jam detection and the give-way rule (agent.control.traffic): plain and property-based tests."""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from agent.control.traffic import JamConfig, JamDetector, Peer, give_way, in_path, level, outranks, under_path

RADIUS_M = 2.3
WIDTH_M = 3.0
#: Down coordinates with no room to climb or sink WIDTH_M from -5 m: giving way is sideways.
NO_ROOM_D_M = (-6.0, -4.0)


def _target(own_id, own_jammed, own_pos, peers, own_goal=None, band_d_m=NO_ROOM_D_M):
    gw = give_way(own_id, own_jammed, own_pos, peers, RADIUS_M, WIDTH_M, own_goal, band_d_m)
    return None if gw is None else gw.target_ned_m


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


def test_a_parked_drone_in_a_level_path_climbs_clear_and_stays_up_until_the_path_is_clear() -> None:
    jammed = Peer(5, (0.0, 0.0, -5.0), (10.0, 0.0, -5.0), True)
    parked = (5.0, 0.4, -5.0)  # on its own goal, 0.4 m right of the path
    gw = give_way(1, False, parked, [jammed], RADIUS_M, WIDTH_M, parked)
    assert gw is not None and gw.to_id == 5
    assert gw.target_ned_m == (5.0, 0.4, -5.0 - WIDTH_M)  # straight up, where it is
    assert not in_path(gw.target_ned_m, jammed, RADIUS_M)  # clear of the jammed drone's path
    # Up there it still gives way (it does not drop back in), and once the jammed drone has
    # passed (the point is behind it), it does not.
    assert give_way(1, False, gw.target_ned_m, [jammed], RADIUS_M, WIDTH_M, parked) is not None
    passed = Peer(5, (7.0, 0.0, -5.0), (10.0, 0.0, -5.0), True)
    assert give_way(1, False, gw.target_ned_m, [passed], RADIUS_M, WIDTH_M, None) is None
    # Far above or below the path, beside it, or behind the jammed drone: not in its way.
    for pos in ((5.0, 0.0, -5.0 - 2.0 * WIDTH_M), (5.0, 0.0, -5.0 + 2.0 * WIDTH_M), (5.0, 2.5, -5.0),
                (-2.0, 0.0, -5.0)):
        assert give_way(1, False, pos, [jammed], RADIUS_M, WIDTH_M) is None


def test_with_no_room_above_a_drone_gives_way_below_and_with_none_beside() -> None:
    jammed = Peer(5, (0.0, 0.0, -5.0), (10.0, 0.0, -5.0), True)
    here = (5.0, 0.4, -5.0)
    below = _target(1, False, here, [jammed], band_d_m=(-7.0, -1.0))  # ceiling 7 m: 8 m is too high
    assert below == (5.0, 0.4, -5.0 + WIDTH_M)
    beside = _target(1, False, here, [jammed])
    assert beside is not None and beside[2] == -5.0 and math.isclose(beside[1], WIDTH_M)


def test_the_band_a_drone_may_climb_or_sink_to_lies_inside_the_altitude_limits_and_the_geofence() -> None:
    from types import SimpleNamespace

    from agent.runtime.models import give_way_band_d_m

    limits = SimpleNamespace(min_altitude_m=1.0, max_altitude_m=60.0, geofence_ned_m=None)
    assert give_way_band_d_m(limits) == (-59.5, -1.5)  # 0.5 m inside, in down coordinates
    fenced = SimpleNamespace(min_altitude_m=1.0, max_altitude_m=60.0,
                             geofence_ned_m=((-50.0, 50.0), (-50.0, 50.0), (-20.0, -2.0)))
    assert give_way_band_d_m(fenced) == (-19.5, -2.5)


def test_a_steep_path_is_given_way_to_sideways() -> None:
    climbing = Peer(5, (0.0, 0.0, -2.0), (1.0, 0.0, -12.0), True)
    assert not level(climbing) and level(Peer(5, (0.0, 0.0, -2.0), (10.0, 0.0, -4.0), True))
    target = _target(1, False, (0.5, 0.2, -7.0), [climbing], band_d_m=(-60.0, -1.0))
    assert target is not None and target[2] == -7.0 and not in_path(target, climbing, RADIUS_M)


def test_the_hold_point_above_avoids_the_way_of_another_drone_that_outranks_it() -> None:
    a = Peer(2, (0.0, 0.0, -5.0), (10.0, 0.0, -5.0), True)
    b = Peer(3, (0.0, 0.0, -8.0), (10.0, 0.0, -8.0), True)  # the same line, 3 m higher
    gw = give_way(7, False, (5.0, 0.3, -5.0), [a, b], RADIUS_M, WIDTH_M, None, (-60.0, -1.0))
    assert gw is not None and gw.to_id == 2 and gw.target_ned_m[2] == -5.0 + WIDTH_M  # below a, not into b


def test_a_parked_drone_beside_a_path_with_no_room_to_climb_steps_aside_on_its_side() -> None:
    jammed = Peer(5, (0.0, 0.0, -5.0), (10.0, 0.0, -5.0), True)
    parked = (5.0, 0.4, -5.0)  # on its own goal, 0.4 m right of the path
    target = _target(1, False, parked, [jammed])
    assert target is not None
    assert math.isclose(target[0], 5.0) and math.isclose(target[1], WIDTH_M) and target[2] == -5.0
    assert not in_path(target, jammed, RADIUS_M)
    # behind the jammed drone, or beside its path: nothing to do
    assert _target(1, False, (-2.0, 0.0, -5.0), [jammed]) is None
    assert _target(1, False, (5.0, 2.5, -5.0), [jammed]) is None
    # exactly on the line: to the path's right (flying north, right is east)
    on_line = _target(1, False, (5.0, 0.0, -5.0), [jammed])
    assert on_line is not None and on_line[1] > 0.0


def test_the_side_chosen_avoids_the_path_of_another_drone_that_outranks_it() -> None:
    a = Peer(2, (0.0, 0.0, -5.0), (10.0, 0.0, -5.0), True)
    b = Peer(3, (0.0, 3.0, -5.0), (10.0, 3.0, -5.0), True)  # a parallel path 3 m to the east
    target = _target(7, False, (5.0, 0.3, -5.0), [a, b])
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
    a_gives = give_way(a.drone_id, True, a.pos_ned_m, [b], RADIUS_M, WIDTH_M) is not None
    b_gives = give_way(b.drone_id, True, b.pos_ned_m, [a], RADIUS_M, WIDTH_M) is not None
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
    assert give_way(top.drone_id, True, top.pos_ned_m, others, RADIUS_M, WIDTH_M) is None


@settings(deadline=None, max_examples=300)
@given(pn=vec, pe=vec, pd=st.floats(-12.0, -2.0), jn=vec, je=vec, gn=vec, ge=vec, gd=st.floats(-1.0, 1.0),
       own_jammed=st.booleans())
def test_a_drone_at_its_hold_point_keeps_giving_way_until_the_drone_passes(pn, pe, pd, jn, je, gn, ge, gd,
                                                                          own_jammed) -> None:
    """No flapping: re-judged at the point it holds, a drone still gives way to the same drone,
    and that point is out of the jammed drone's way (more than the radius from its path)."""
    jammed = Peer(1, (jn, je, -5.0), (gn, ge, -5.0 + gd), True)
    gw = give_way(9, own_jammed, (pn, pe, pd), [jammed], RADIUS_M, WIDTH_M, None, (-60.0, -1.0))
    if gw is None:
        return
    again = give_way(9, own_jammed, gw.target_ned_m, [jammed], RADIUS_M, WIDTH_M, None, (-60.0, -1.0))
    if level(jammed):
        assert again is not None and again.to_id == 1 and again.target_ned_m == gw.target_ned_m
        assert not in_path(gw.target_ned_m, jammed, WIDTH_M - 1e-6)
    assert not under_path(gw.target_ned_m, jammed, RADIUS_M, RADIUS_M) or not level(jammed)
