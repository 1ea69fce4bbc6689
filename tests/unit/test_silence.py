"""The silent-neighbour rules (agent.control.silence): plain cases and properties."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings, strategies as st

from agent.control.silence import Heard, Silence, SilenceConfig, judge, lone_reach_m

CFG = SilenceConfig(top_speed_m_s=5.0, group_window_s=1.0, run_on_s=3.0, brake_accel_m_s2=3.0, lost_floor_age_s=0.3)


def test_a_hovering_drone_that_fell_silent_alone_is_a_still_obstacle():
    v = judge([Heard(2, 4.0, True, speed_m_s=0.0), Heard(3, 0.02, False)], CFG)
    assert v.kind == {2: Silence.LONE, 3: Silence.HEARD}
    assert v.obstacle_age_s == {2: pytest.approx(0.3)}
    assert not v.alone


def test_a_moving_drone_that_fell_silent_alone_grows_until_it_must_have_stopped():
    reach = lone_reach_m(2.0, CFG)
    assert reach == pytest.approx(2.0 * 3.0 + 4.0 / 6.0)
    early = judge([Heard(2, 0.5, True, speed_m_s=2.0), Heard(3, 0.0, False)], CFG).obstacle_age_s[2]
    late = judge([Heard(2, 30.0, True, speed_m_s=2.0), Heard(3, 0.0, False)], CFG).obstacle_age_s[2]
    assert early == pytest.approx(0.5)  # still growing at top speed
    assert late * CFG.top_speed_m_s == pytest.approx(reach)  # capped at run-on + braking


def test_neighbours_that_fell_silent_together_are_a_partition_and_grow_without_bound():
    nbs = [Heard(3, 20.0, True, 2.0), Heard(4, 20.4, True, 2.0), Heard(5, 19.9, True, 0.0), Heard(2, 0.01, False)]
    v = judge(nbs, CFG)
    assert v.shared == (3, 4, 5)
    assert v.obstacle_age_s == {3: 20.0, 4: 20.4, 5: 19.9}
    assert not v.alone


def test_silences_far_apart_are_two_lone_silences():
    v = judge([Heard(3, 40.0, True), Heard(4, 5.0, True), Heard(2, 0.0, False)], CFG)
    assert v.kind[3] is Silence.LONE and v.kind[4] is Silence.LONE


def test_a_drone_that_hears_nobody_any_more_is_alone():
    assert judge([Heard(2, 1.2, True), Heard(3, 1.2, True)], CFG).alone
    assert judge([Heard(2, 1.2, True)], CFG).alone  # a swarm of two: its only neighbour
    assert not judge([Heard(2, 1.2, True), Heard(3, 0.1, False)], CFG).alone
    assert not judge([], CFG).alone  # nobody heard yet: nothing was lost


def test_silent_drones_on_the_ground_do_not_make_a_drone_alone_or_a_partition():
    v = judge([Heard(2, 3.0, True, landed=True), Heard(3, 3.1, True, landed=True)], CFG)
    assert not v.alone
    assert v.kind == {2: Silence.LONE, 3: Silence.LONE}
    assert v.obstacle_age_s[2] == pytest.approx(0.3)


def test_a_neighbour_never_heard_is_not_judged():
    v = judge([Heard(2, math.inf, True), Heard(3, 0.0, False)], CFG)
    assert 2 not in v.kind and not v.alone


def test_bad_config_is_refused():
    with pytest.raises(ValueError, match="top_speed_m_s"):
        SilenceConfig(top_speed_m_s=0.0)
    with pytest.raises(ValueError, match="run_on_s"):
        SilenceConfig(run_on_s=-1.0)


_heard = st.builds(
    Heard,
    drone_id=st.integers(1, 40),
    age_s=st.floats(0.0, 600.0),
    silent=st.booleans(),
    speed_m_s=st.floats(0.0, 20.0),
    landed=st.booleans(),
)


@settings(max_examples=300, deadline=None)
@given(st.lists(_heard, max_size=12, unique_by=lambda h: h.drone_id))
def test_a_silent_disc_is_never_grown_by_more_than_its_true_age_and_covers_what_the_rules_promise(nbs):
    v = judge(nbs, CFG)
    for n in nbs:
        if not n.silent:
            assert n.drone_id not in v.obstacle_age_s
            continue
        age = v.obstacle_age_s[n.drone_id]
        assert 0.0 <= age <= n.age_s
        if v.kind[n.drone_id] is Silence.SHARED:
            assert age == n.age_s
        else:  # lone: grown at top speed until it covers the run-on, never below the floor
            reach = 0.0 if n.landed else lone_reach_m(n.speed_m_s, CFG)
            assert age * CFG.top_speed_m_s >= min(n.age_s * CFG.top_speed_m_s, reach) - 1e-9
            assert age >= min(n.age_s, CFG.lost_floor_age_s)


@settings(max_examples=200, deadline=None)
@given(st.floats(0.0, 20.0), st.floats(0.0, 100.0), st.floats(0.0, 100.0))
def test_a_lone_silence_never_shrinks_as_it_goes_on(speed, a, b):
    early, late = sorted((a, b))
    at = lambda age: judge([Heard(2, age, True, speed), Heard(3, 0.0, False)], CFG).obstacle_age_s[2]
    assert at(late) >= at(early)
