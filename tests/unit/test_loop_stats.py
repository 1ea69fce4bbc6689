"""Loop bookkeeping: in-flight split, own-state age, overload counts, counter rates."""

from __future__ import annotations

import pytest

from agent.runtime.stats import CounterWindow, LoopStats, RingBuffer, TickTiming


def _timing(i: int) -> TickTiming:
    return TickTiming(i, 0.0005, 0.002, (0.0,) * 5, False)


def test_ring_buffer_extend_is_append_in_order_across_the_wrap() -> None:
    appended, extended = RingBuffer(5), RingBuffer(5)
    for chunk in ([1.0, 2.0], [], [3.0, 4.0, 5.0, 6.0], [7.0]):
        for v in chunk:
            appended.append(v)
        extended.extend(chunk)
    assert extended.values().tolist() == appended.values().tolist() == [6.0, 7.0, 3.0, 4.0, 5.0]


def test_ring_buffer_extend_in_numpy_writes_is_append_in_order() -> None:
    """Past 16 values extend writes slices (the loop's 100-tick flushes): the same ring as appending."""
    appended, extended = RingBuffer(25), RingBuffer(25)
    chunks = [list(map(float, range(0, 20))), list(map(float, range(20, 23))), list(map(float, range(23, 63)))]
    for chunk in chunks:
        for v in chunk:
            appended.append(v)
        extended.extend(chunk)
        assert extended.values().tolist() == appended.values().tolist()
    assert extended.max() == 62.0 and sorted(extended.values().tolist()) == list(map(float, range(38, 63)))


def test_timings_past_a_flush_and_still_pending_both_count() -> None:
    stats = LoopStats(window=1000)
    for i in range(150):  # one flush of 100, 50 pending
        stats.record(TickTiming(i, 0.0, 0.001 * (i + 1), (0.0,) * 5, False), "mpc")
    assert stats.compute_s.values().size == 150 and stats.compute_s.max() == pytest.approx(0.15)
    assert stats.summary()["in_flight"]["tick_max_ms"] == pytest.approx(150.0)


def test_counter_rates_over_the_window_and_in_flight_apart() -> None:
    stats = LoopStats(window=100)
    for i in range(11):  # 1 s on the ground, then 1 s in flight
        in_flight = i >= 5
        stats.record(_timing(i), "mpc" if in_flight else "off")
        stats.record_counters(i * 0.2, in_flight, cpu_s=i * 0.05 if i < 5 else 0.2 + (i - 4) * 0.02,
                              bus_rx_messages=i * 10.0, bus_rx_bytes=i * 3000.0)
    whole, flight = stats.summary(), stats.summary()["in_flight"]
    assert flight["cpu_share_of_core"] == pytest.approx(0.1)  # 0.02 s of CPU per 0.2 s in flight
    assert flight["bus_rx"] == {"messages_per_s": pytest.approx(50.0), "bytes_per_s": pytest.approx(15000.0)}
    assert whole["cpu_share_of_core"] == pytest.approx((0.2 + 6 * 0.02) / 2.0)


def test_own_state_age_and_overload_counts() -> None:
    stats = LoopStats(window=100)
    assert stats.summary()["own_state_age_p99_ms"] is None  # never flew: no figure, not zero
    for i, (age, over, held) in enumerate([(0.01, False, False), (0.2, True, False), (0.4, True, True)]):
        stats.record(_timing(i), "mpc")
        stats.record_own_state_age(age, over, held)
    s = stats.summary()["in_flight"]
    assert s["own_state_age_max_ms"] == pytest.approx(400.0)
    assert s["overload_ticks"] == 1 and s["overload_holds"] == 1


def test_a_window_needs_two_ticks() -> None:
    w = CounterWindow()
    assert w.rates() is None
    w.note(1.0, {"cpu_s": 0.5})
    assert w.rates() is None and w.summary()["cpu_share_of_core"] is None


def test_stage_cost_table_over_the_in_flight_window() -> None:
    """Stage totals noted with the process CPU at every tick give each stage's share of a core
    and its microseconds per tick over the in-flight window; `other` is the CPU the stages miss."""
    s = LoopStats(window=100)
    for k in range(101):  # 100 in-flight ticks over 1 s of wall time
        s.record(TickTiming(k, 0.0, 0.001, (100e-6, 0.0, 0.0, 20e-6, 30e-6), False), "mpc")
        s.costs.add("compute", 400e-6)
        s.costs.add("mpc", 250e-6)
        s.record_counters(k * 0.01, True, cpu_s=k * 0.01 * 0.1)  # 10 % of a core
    table = s.summary()["in_flight"]["stage_costs"]
    st = table["stages"]
    assert table["ticks_per_s"] == pytest.approx(100.0)
    assert st["plan"]["us_per_tick"] == pytest.approx(100.0) and st["plan"]["share_of_core"] == pytest.approx(0.01)
    assert st["compute"]["us_per_tick"] == pytest.approx(400.0) and st["mpc"]["us_per_tick"] == pytest.approx(250.0)
    # leaf stages only: plan 100 + compute 400 + send 20 + publish 30 us a tick = 5.5 % of a core
    assert table["accounted_share_of_core"] == pytest.approx(0.055)
    assert table["other"]["share_of_core"] == pytest.approx(0.045)
