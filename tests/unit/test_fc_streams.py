"""StreamKeeper: which telemetry streams to (re)request, decided from what actually arrives."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.fc.streams import (MAX_RATE_HZ, MAX_RETRY_S, METHOD_DATA_STREAM, METHOD_INTERVAL, MIN_RATE_HZ, SETTLE_S,
                              StreamKeeper)
from sitl_mock.intervals import MAX_INTERVAL_US

GROUPS = {"GLOBAL_POSITION_INT": 6, "LOCAL_POSITION_NED": 6, "SYS_STATUS": 2}


def _names(reqs, method=METHOD_INTERVAL):
    return sorted(r.name for r in reqs if r.method == method)


def test_everything_requested_at_once_then_nothing_while_it_arrives() -> None:
    k = StreamKeeper({"GLOBAL_POSITION_INT": 50.0, "SYS_STATUS": 2.0}, GROUPS)
    assert _names(k.due(0.0, {}, {})) == ["GLOBAL_POSITION_INT", "SYS_STATUS"]
    assert k.due(1.0, {}, {}) == []  # settling
    t = 0.0
    counts = {"GLOBAL_POSITION_INT": 0, "SYS_STATUS": 0}
    while t < 30.0:  # both arrive at their rates
        t += 0.02
        counts["GLOBAL_POSITION_INT"] += 1
        if round(t / 0.02) % 25 == 0:
            counts["SYS_STATUS"] += 1
        last = {"GLOBAL_POSITION_INT": t, "SYS_STATUS": t - (t % 0.5)}
        assert k.due(t, counts, last) == []


def test_an_unanswered_missing_stream_is_asked_for_again_then_through_its_data_stream() -> None:
    k = StreamKeeper({"GLOBAL_POSITION_INT": 50.0, "LOCAL_POSITION_NED": 10.0}, GROUPS)
    for r in k.due(0.0, {}, {}):
        k.on_interval_answer(r.name, answered=False, refused=False)  # no ACK (a serial link)
    second = k.due(SETTLE_S, {}, {})  # nothing arrived: SET_MESSAGE_INTERVAL again
    assert _names(second) == ["GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"] and not _names(second, METHOD_DATA_STREAM)
    for r in second:
        k.on_interval_answer(r.name, answered=False, refused=False)
    third = k.due(3 * SETTLE_S, {}, {})  # still nothing, still no ACK: also the stack's stream group, once
    streams = [r for r in third if r.method == METHOD_DATA_STREAM]
    assert len(streams) == 1 and streams[0].group == 6 and streams[0].rate_hz == 50.0


def test_an_accepted_stream_that_does_not_come_yet_is_asked_for_less_and_less_often() -> None:
    # ArduCopter ACKs LOCAL_POSITION_NED at once but sends none before its EKF has an origin.
    k = StreamKeeper({"LOCAL_POSITION_NED": 10.0}, GROUPS)
    times = []
    t = 0.0
    while t < 120.0:
        for r in k.due(t, {}, {}):
            assert r.method == METHOD_INTERVAL  # never the data stream: the interval was accepted
            k.on_interval_answer(r.name, answered=True, refused=False)
            times.append(t)
        t += 0.5
    gaps = [b - a for a, b in zip(times, times[1:])]
    assert gaps == sorted(gaps) and gaps[0] >= SETTLE_S and max(gaps) <= MAX_RETRY_S + 0.5
    assert len(times) < 12


def test_a_stream_far_slower_than_asked_is_asked_for_again() -> None:
    k = StreamKeeper({"GLOBAL_POSITION_INT": 50.0}, GROUPS)
    k.due(0.0, {}, {})
    n = 0
    t = 0.0
    reqs = []
    while t < 20.0 and not reqs:  # arriving at 4 Hz (another client set the group rate)
        t += 0.25
        n += 1
        reqs = k.due(t, {"GLOBAL_POSITION_INT": n}, {"GLOBAL_POSITION_INT": t})
    assert _names(reqs) == ["GLOBAL_POSITION_INT"] and t < 12.0


def test_refused_interval_uses_only_the_data_stream_and_reconnect_starts_afresh() -> None:
    k = StreamKeeper({"SYS_STATUS": 2.0, "HOME_POSITION": 1.0}, GROUPS)
    k.due(0.0, {}, {})
    k.on_interval_answer("SYS_STATUS", answered=True, refused=True)
    k.on_interval_answer("HOME_POSITION", answered=True, refused=True)  # no group: nothing else to try
    reqs = k.due(SETTLE_S, {}, {})
    assert [(r.name, r.method, r.group) for r in reqs] == [("SYS_STATUS", METHOD_DATA_STREAM, 2)]
    k.link_up()
    again = k.due(SETTLE_S + 0.1, {"SYS_STATUS": 5}, {"SYS_STATUS": SETTLE_S})
    assert {r.name for r in again} == {"SYS_STATUS"}


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.floats(0.01, 5.0), st.booleans()), min_size=1, max_size=80))
def test_never_more_than_one_request_per_stream_within_the_settle_time(steps) -> None:
    k = StreamKeeper({"GLOBAL_POSITION_INT": 50.0, "SYS_STATUS": 2.0, "LOCAL_POSITION_NED": 10.0}, GROUPS)
    t = 0.0
    last_req: dict[tuple[str, str], float] = {}
    counts: dict[str, int] = {}
    last_rx: dict[str, float] = {}
    for dt, arrives in steps:
        t += dt
        if arrives:
            for name in ("GLOBAL_POSITION_INT", "SYS_STATUS"):
                counts[name] = counts.get(name, 0) + 1
                last_rx[name] = t
        for r in k.due(t, counts, last_rx):
            key = (r.name, r.method)
            assert t - last_req.get(key, -1e9) >= SETTLE_S - 1e-9
            last_req[key] = t


@pytest.mark.parametrize("rate_hz", [1e-4, 0.0, -1.0, float("nan"), float("inf"), 1e5])
def test_a_rate_whose_request_could_crash_or_overflow_is_refused(rate_hz) -> None:
    # 1e-4 Hz: SET_MESSAGE_INTERVAL param2 1e10 us, past int32: ArduCopter's cast traps and its SITL
    # aborts. 1e5 Hz: REQUEST_DATA_STREAM's uint16 rate cannot carry it. inf: param2 0 = "default".
    with pytest.raises(ValueError, match="stream rate for ATTITUDE"):
        StreamKeeper({"ATTITUDE": rate_hz})


def test_every_interval_the_keeper_can_ask_for_is_one_the_stacks_honour() -> None:
    k = StreamKeeper({"ATTITUDE": MIN_RATE_HZ, "GLOBAL_POSITION_INT": MAX_RATE_HZ}, GROUPS)
    asked = {r.name: r.interval_us for r in k.due(0.0, {}, {})}
    assert asked["ATTITUDE"] == pytest.approx(MAX_INTERVAL_US) and asked["GLOBAL_POSITION_INT"] == 1000.0
    assert all(1000.0 <= us <= MAX_INTERVAL_US for us in asked.values())
