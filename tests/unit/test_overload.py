"""The overload caution: blind distance bounded, more careful with age, never less."""

from __future__ import annotations

import math

from hypothesis import given
from hypothesis import strategies as st

from agent.control.overload import OverloadPolicy, assess, cap_speed, decayed_max

POLICY = OverloadPolicy(blind_travel_m=0.4, hold_after_s=0.3)
ages = st.floats(0.0, 0.29)
lates = st.floats(0.0, 0.29)


def test_a_quiet_loop_is_not_capped() -> None:
    c = assess(0.02, 0.001, 0.01, 3.0, POLICY)
    assert not c.overloaded and c.speed_cap_m_s == math.inf and c.reason == ""
    assert c.extra_age_s == 0.02  # the own state's age still widens the filter's margin


def test_a_stale_own_state_caps_the_speed_to_the_blind_travel() -> None:
    c = assess(0.2, 0.0, 0.01, 3.0, POLICY)
    assert c.overloaded and not c.hold
    assert math.isclose(c.speed_cap_m_s * c.blind_s, 0.4)
    assert "capped" in c.reason


def test_past_the_bound_it_holds_and_says_why() -> None:
    assert assess(0.31, 0.0, 0.01, 3.0, POLICY).hold
    late = assess(0.02, 0.35, 0.01, 3.0, POLICY)
    assert late.hold and late.speed_cap_m_s == 0.0 and "late" in late.reason


@given(ages, lates, st.floats(0.0, 0.05), st.floats(0.0, 0.05))
def test_older_or_later_is_never_less_careful(age: float, late: float, more_age: float, more_late: float) -> None:
    a = assess(age, late, 0.01, 3.0, POLICY)
    b = assess(age + more_age, late + more_late, 0.01, 3.0, POLICY)
    assert b.hold or (not a.hold and b.speed_cap_m_s <= a.speed_cap_m_s and b.extra_age_s >= a.extra_age_s)


@given(st.lists(st.floats(-10, 10), min_size=3, max_size=3), st.floats(0.0, 5.0))
def test_cap_keeps_direction_and_bounds_speed(v: list[float], cap: float) -> None:
    out = cap_speed(v, cap)
    speed = math.hypot(*out)
    assert speed <= max(cap, 0.0) + 1e-9 or math.isclose(speed, math.hypot(*v))
    assert all(o * x >= -1e-12 for o, x in zip(out, v))  # same direction, never reversed


def test_decayed_max_remembers_a_stall_then_forgets_it() -> None:
    r = decayed_max(0.0, 0.01, 0.4)
    assert r == 0.4
    r = decayed_max(r, 0.5, 0.0)
    assert 0.2 < r < 0.3  # 0.4 e^-0.5
    assert decayed_max(r, 0.01, 0.5) == 0.5

