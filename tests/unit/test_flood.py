"""The per-source budget (agent.flood): bounded passes per source, episodes reported once."""

from __future__ import annotations

import pytest
from hypothesis import given, strategies as st

from agent.flood import OVERFLOW_SOURCE, SourceBudget


def test_a_steady_sender_within_budget_is_never_dropped() -> None:
    b = SourceBudget(rate_hz=420.0, burst=420.0)
    assert all(b.admit("10.0.0.2", i / 100.0) for i in range(10_000))  # 100 Hz for 100 s
    assert b.dropped == 0 and b.events == []


def test_a_flood_passes_its_budget_and_is_reported_once_with_its_rate_then_once_when_over() -> None:
    b = SourceBudget(rate_hz=100.0, burst=100.0, report_after_s=1.0, end_after_s=5.0)
    passed = sum(b.admit("10.0.0.66", i / 10_000.0) for i in range(30_000))  # 10 000/s for 3 s
    assert passed == pytest.approx(100 + 3 * 100, abs=2)  # the burst, then the rate
    assert b.dropped == 30_000 - passed
    assert len(b.events) == 1  # once, not per message
    e = b.events[0]
    assert e.source == "10.0.0.66" and not e.ended and e.rate_hz == pytest.approx(10_000, rel=0.02)
    b.events.clear()
    assert b.flooding(3.0) == ["10.0.0.66"]
    assert b.admit("10.0.0.66", 10.0) and len(b.events) == 1 and b.events[0].ended  # quiet 7 s: over
    assert b.flooding(10.0) == []
    assert b.admit("10.0.0.2", 10.0)  # another source has its own budget


def test_sources_beyond_the_table_share_one_bucket() -> None:
    b = SourceBudget(rate_hz=10.0, burst=10.0, max_sources=4)
    passed = sum(b.admit(f"10.1.{i // 256}.{i % 256}", 0.0) for i in range(1000))  # a new address each time
    assert passed == 4 + 10  # one each for four sources, then one shared bucket (its burst) for the rest
    assert OVERFLOW_SOURCE in b._sources and len(b._sources) == 5


@given(st.lists(st.floats(0.0, 0.01), min_size=1, max_size=2000), st.floats(1.0, 1000.0))
def test_what_passes_never_exceeds_burst_plus_rate_times_time(gaps: list[float], rate: float) -> None:
    b = SourceBudget(rate_hz=rate, burst=rate)
    t, passed = 0.0, 0
    for g in gaps:
        t += g
        passed += b.admit("x", t)
    assert passed <= rate + rate * t + 1e-6
