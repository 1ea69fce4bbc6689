"""Clock offset estimation (agent.clock_offset): pure, plain and hypothesis tests."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings, strategies as st

from agent.clock_offset import BUCKETS, WINDOW_S, ClockOffsets, OffsetEstimator


def test_the_estimate_is_offset_plus_minimum_transit_and_a_queued_sample_looks_old() -> None:
    est = OffsetEstimator()
    skew = 1000.0  # the sender's clock is 1000 s behind ours
    for k in range(100):  # 50 Hz, 2..5 ms transit
        t = 10.0 + 0.02 * k
        est.add(t - skew, t + 0.002 + 0.003 * (k % 2))
    assert est.offset_s == pytest.approx(skew + 0.002)
    # A state stamped now, held 2 s in a queue: on arrival, judged 2 s old (its receipt age is 0).
    sent = 12.0
    arrival = sent + 2.0
    offset = est.add(sent - skew, arrival)
    assert arrival - ((sent - skew) + offset) == pytest.approx(2.0 - 0.002)


def test_early_samples_that_were_queued_are_corrected_by_the_first_fast_one() -> None:
    est = OffsetEstimator()
    for k in range(50):  # the first second came through a 1.5 s queue
        est.add(0.02 * k, 0.02 * k + 1.5)
    assert est.offset_s == pytest.approx(1.5)
    est.add(1.0, 1.004)  # the queue drained: one message in 4 ms
    assert est.offset_s == pytest.approx(0.004)


def test_the_window_forgets_and_follows_drift() -> None:
    est = OffsetEstimator(window_s=10.0, buckets=5)
    est.add(0.0, 0.001)  # an old minimum
    for k in range(1, 2000):  # then 0.01 s more transit, and the sender runs 50 ppm slow
        t = 0.01 * k
        est.add(t, t * (1 + 50e-6) + 0.011)
    # the old minimum has left the 10 s window; the estimate is within drift x window of today's
    t_end = 0.01 * 1999
    assert t_end * (1 + 50e-6) + 0.011 - t_end - 10.0 * 50e-6 - 1e-9 <= est.offset_s <= t_end * 50e-6 + 0.011
    assert len(est) <= 5


def test_a_restarted_sender_gets_a_fresh_estimate() -> None:
    offs = ClockOffsets()
    assert offs.observe(3, 0xA, 100.0, 5.0) == pytest.approx(-95.0)
    assert offs.observe(3, 0xA, 101.0, 6.5) == pytest.approx(-95.0)  # 0.5 s slower: not the minimum
    assert offs.offset_s(3, 0xB) is None
    # New boot: its clock restarted near zero, the old minimum means nothing for it.
    assert offs.observe(3, 0xB, 0.5, 7.0) == pytest.approx(6.5)
    assert offs.offset_s(3, 0xA) is None and offs.offset_s(3, 0xB) == pytest.approx(6.5)
    assert offs.observe(4, 0xA, 7.0, 7.001) == pytest.approx(0.001)  # senders are independent
    offs.forget(3)
    assert offs.offset_s(3, 0xB) is None


def test_bad_parameters_are_refused() -> None:
    for window, buckets in ((0.0, 4), (math.inf, 4), (10.0, 0)):
        with pytest.raises(ValueError):
            OffsetEstimator(window, buckets)


_samples = st.lists(
    st.tuples(st.floats(0.0, 0.05), st.floats(0.0, 2.0), st.floats(0.0, 3.0)),  # (gap, extra delay, extra queue)
    min_size=1, max_size=300)


@settings(deadline=None, max_examples=300)
@given(offset=st.floats(-1e4, 1e4), min_transit=st.floats(0.0, 0.05), samples=_samples,
       window=st.floats(0.5, 300.0), buckets=st.integers(1, 40), drop_fast=st.booleans())
def test_estimator_properties(offset: float, min_transit: float, samples: list[tuple[float, float, float]],
                              window: float, buckets: int, drop_fast: bool) -> None:
    est = OffsetEstimator(window, buckets)
    width = window / buckets
    t_send, received = 0.0, -math.inf
    seen: list[tuple[int, float]] = []
    for gap, delay, queue in samples:
        t_send += gap
        transit = min_transit + (delay if drop_fast else 0.0) + queue * (delay > 1.0)
        # one link, in order (TCP, or a queue): a message never arrives before the one sent before it
        stamp, received = t_send - offset, max(received, t_send + transit)
        got = est.add(stamp, received)
        seen.append((math.floor(received / width), received - stamp))
        newest_bucket = max(b for b, _ in seen)
        window_min = min(v for b, v in seen if b > newest_bucket - buckets)
        # exactly the minimum over the window (up to the float rounding of received - stamp)
        assert got == window_min
        # never judges the sample just taken younger than its receipt age
        assert got <= received - stamp
        # never below the true offset plus the link's minimum transit
        assert got >= offset + min_transit - 1e-9 * max(1.0, abs(offset))
        assert len(est) <= buckets
    # converges: once a sample came through at the minimum transit, that is the estimate
    fast = est.add(t_send + 0.001 - offset, t_send + 0.001 + min_transit)
    assert fast == pytest.approx(offset + min_transit, abs=1e-9 * max(1.0, abs(offset)))


def test_defaults() -> None:
    assert WINDOW_S == 120.0 and BUCKETS == 24
