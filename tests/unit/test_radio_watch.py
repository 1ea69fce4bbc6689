"""The radio watch (agent.runtime.radio_watch): below its need the radio refuses sends and
neighbours arrive at a fraction of their rate; the agent says so once per change."""

from __future__ import annotations

import logging

import pytest
from hypothesis import given, strategies as st

from agent.runtime.radio_watch import WINDOW_S, RadioCounters, RadioWatch, judge_radio
from agent.runtime.stats import LoopStats


def test_a_refused_share_and_a_thin_neighbour_are_degraded_and_named() -> None:
    before = RadioCounters(0.0, 100, 0, {2: (50, 7, 50), 3: (50, 7, 50)})
    # 100 tries, 30 refused; 2 sent 100 and all arrived, 3 sent 100 and 20 arrived
    after = RadioCounters(4.0, 170, 30, {2: (150, 7, 150), 3: (70, 7, 150)})
    v = judge_radio(before, after)
    assert v is not None and v.degraded and not v.clear
    assert v.refused_share == pytest.approx(0.3) and v.heard_share == {2: 1.0, 3: pytest.approx(0.2)}
    assert v.describe() == "30% of own sends refused by the interface; hearing drone 3 at 20% of its rate"


def test_forty_percent_loss_each_way_is_not_degraded_nor_clear() -> None:
    v = judge_radio(RadioCounters(0.0, 0, 0, {2: (0, 1, 0)}), RadioCounters(3.0, 75, 0, {2: (27, 1, 75)}))  # 36 %
    assert v is not None and not v.degraded and not v.clear  # a degraded radio stays so, a good one good


def test_a_radio_that_carries_everything_is_not_degraded() -> None:
    v = judge_radio(RadioCounters(0.0, 0, 0, {2: (0, 1, 0)}), RadioCounters(3.0, 75, 1, {2: (70, 1, 75)}))
    assert v is not None and not v.degraded and v.clear  # 1 in 76 refused, 93 % heard


def test_a_neighbour_first_heard_restarted_or_silent_in_the_window_is_not_judged() -> None:
    before = RadioCounters(0.0, 0, 0, {2: (10, 1, 10), 3: (10, 1, 10)})
    after = RadioCounters(3.0, 75, 0, {2: (10, 1, 10), 3: (12, 2, 2), 4: (3, 1, 3)})
    v = judge_radio(before, after)  # 2 sent nothing (on the ground: no states), 3 restarted, 4 is new
    assert v is not None and v.heard_share == {} and not v.degraded


@given(sent=st.integers(-10, 10_000), refused=st.integers(-10, 10_000), heard=st.integers(0, 10_000),
       seq=st.integers(-10, 10_000), dt=st.floats(-1.0, 100.0))
def test_the_shares_stay_between_0_and_1(sent: int, refused: int, heard: int, seq: int, dt: float) -> None:
    v = judge_radio(RadioCounters(0.0, 0, 0, {2: (0, 1, 0)}), RadioCounters(dt, sent, refused, {2: (heard, 1, seq)}))
    if v is None:
        assert dt <= 0.0
        return
    assert 0.0 <= v.refused_share <= 1.0 and all(0.0 <= s <= 1.0 for s in v.heard_share.values())


def test_the_watch_says_it_once_per_change_over_its_window(caplog) -> None:
    caplog.set_level(logging.INFO, logger="agent.runtime.radio_watch")
    stats, events = LoopStats(), []
    watch = RadioWatch(25.0, stats, lambda kind, text: events.append((kind, text)))
    sent = heard = 0
    for t in range(0, 30):  # 1 Hz: 10 s good, 10 s with half the sends refused, 10 s good
        bad = 10 <= t < 20
        sent += 13 if bad else 25
        heard += 25
        watch.note(RadioCounters(float(t), sent, (t - 9) * 12 if bad else (120 if t >= 20 else 0), {2: (heard, 1, heard)}))
    degraded = [r for r in caplog.records if "RADIO DEGRADED" in r.getMessage()]
    assert len(degraded) == 1 and stats.radio_events["degraded"] == 1
    assert len([r for r in caplog.records if "radio ok again" in r.getMessage()]) == 1
    assert [k for k, _ in events] == ["radio", "radio"] and not watch.degraded
    assert WINDOW_S == 3.0


def test_nothing_to_watch_is_no_verdict() -> None:
    watch = RadioWatch(25.0, LoopStats(), lambda kind, text: None)
    watch.note(None)
    assert watch.last is None and not watch.degraded


def test_a_full_queue_is_the_radio_but_a_firewall_drop_is_not() -> None:
    from agent.runtime.radio_watch import bus_radio_counters

    class Bus:
        def arrivals_by_sender(self) -> dict[int, tuple[int, int, int]]:
            return {2: (40, 9, 44)}

        def traffic(self) -> dict:
            return {"multicast": {"sent": 60, "send_errors": {"ENOBUFS": 30, "EPERM": 25, "ENETUNREACH": 5}}}

    c = bus_radio_counters(Bus(), 7.0)
    assert (c.t_s, c.sent, c.refused, dict(c.arrived)) == (7.0, 60, 35, {2: (40, 9, 44)})


def test_the_publish_rate_halves_while_sends_are_refused_and_comes_back_step_by_step() -> None:
    from agent.runtime.radio_watch import MAX_SLOWDOWN, RadioVerdict, next_slowdown

    refused = RadioVerdict(0.3, {}, True, False)
    quiet = RadioVerdict(0.0, {}, False, True)
    assert [next_slowdown(s, refused, 0) for s in (1, 2, 4, 8)] == [2, 4, 8, MAX_SLOWDOWN]
    assert next_slowdown(4, quiet, 1) == 4  # one quiet window is not enough
    assert next_slowdown(4, quiet, 2) == 2 and next_slowdown(1, quiet, 5) == 1
    assert next_slowdown(4, RadioVerdict(0.01, {}, False, True), 0) == 4  # a few refusals: hold the rate


def test_a_full_queue_slows_the_publishing_until_it_drains() -> None:
    from types import SimpleNamespace

    view = SimpleNamespace(publish_slowdown=1)
    stats, events = LoopStats(), []
    watch = RadioWatch(25.0, stats, lambda kind, text: events.append(text), view)
    sent = refused = 0
    slowdowns = []
    for t in range(40):
        rate = 25.0 / view.publish_slowdown
        capacity = 8.0  # what the radio carries a second
        sent += int(min(rate, capacity))
        refused += int(max(0.0, rate - capacity))
        watch.note(RadioCounters(float(t), sent, refused, {}))
        slowdowns.append(view.publish_slowdown)
    assert max(slowdowns) == 4  # 25 -> 12.5 -> 6.25 Hz: under the 8 a second the radio carries
    assert slowdowns[-1] in (2, 4)  # probing back up, and down again when refused
    assert stats.radio_events["slowdown"] >= 2 and any("1/4 of its rate" in e for e in events)
