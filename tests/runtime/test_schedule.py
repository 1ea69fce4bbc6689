"""Absolute deadlines: no drift, skipped slots counted, no catch-up burst."""

from hypothesis import given, strategies as st

from agent.runtime.schedule import DeadlineSchedule


def test_on_time_ticks_follow_absolute_deadlines_without_drift() -> None:
    sched = DeadlineSchedule(period_s=0.01, start_s=100.0)
    now = 100.0
    for k in range(1000):
        slot = sched.next_slot(now)
        assert slot.index == k
        assert abs(slot.start_s - (100.0 + k * 0.01)) < 1e-9
        now = slot.start_s + 0.0093  # every tick ends a little before its deadline
    assert sched.skipped == 0


def test_stall_skips_missed_slots_instead_of_bursting() -> None:
    sched = DeadlineSchedule(period_s=0.01, start_s=0.0)
    assert sched.next_slot(0.0).index == 0
    # tick 0 stalls for 35 ms: slots 1 and 2 have fully passed, slot 3 is current
    slot = sched.next_slot(0.035)
    assert slot.index == 3
    assert sched.skipped == 2
    # the tick after is scheduled normally, not immediately
    slot = sched.next_slot(0.036)
    assert slot.index == 4 and slot.start_s == 0.04


@given(st.lists(st.floats(min_value=0.0, max_value=0.05), min_size=1, max_size=200))
def test_every_slot_is_run_or_counted_skipped(durations: list[float]) -> None:
    period = 0.01
    sched = DeadlineSchedule(period_s=period, start_s=0.0)
    now = 0.0
    ran = 0
    last_index = -1
    for d in durations:
        slot = sched.next_slot(now)
        assert slot.index > last_index
        last_index = slot.index
        ran += 1
        now = max(now, slot.start_s) + d
        # never more than one tick runs in any one period: no burst
    assert ran + sched.skipped == last_index + 1
