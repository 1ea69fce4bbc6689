"""SET/GET_MESSAGE_INTERVAL against what the real stacks answered (issue 24), through the codec.

The harness packs every reply with the real MAVLink 2 codec, so an interval that does not fit
MESSAGE_INTERVAL's int32 raises here exactly as it did in the property test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.fc import profiles as pf
from autopilot_harness import Harness
from sitl_mock.intervals import MAX_INTERVAL_US, fits_int32
from sitl_mock.telemetry import build_statustext

ACCEPTED, DENIED, FAILED = 0, 2, 4
GPI = 33  # GLOBAL_POSITION_INT, the message the probe used
F32_MAX = float(np.finfo(np.float32).max)


def _one_ack(replies, command):
    acks = [m for m in replies if m.get_type() == "COMMAND_ACK"]
    assert len(acks) == 1 and acks[0].command == command, replies
    return acks[0].result


def _get(h: Harness, msg_id: float) -> tuple[int, list]:
    replies = h.command(510, msg_id)
    return _one_ack(replies, 510), [m for m in replies if m.get_type() == "MESSAGE_INTERVAL"]


@pytest.mark.parametrize("profile", [pf.PX4, pf.ARDUPILOT], ids=["px4", "ardupilot"])
def test_set_float32_max_then_get_reports_60_s_for_both_profiles(profile):
    h = Harness(profile, startup_delay_s=1000.0)
    assert _one_ack(h.command(511, GPI, F32_MAX), 511) == ACCEPTED
    result, intervals = _get(h, GPI)
    assert result == ACCEPTED and len(intervals) == 1
    assert (intervals[0].message_id, intervals[0].interval_us) == (GPI, MAX_INTERVAL_US)
    assert h.ap.counters.intervals_clamped == 1
    # ArduCopter SITL aborts on this request; the mock answers it and counts the hazard.
    assert h.ap.counters.crash_hazards == (1 if profile is pf.ARDUPILOT else 0)


def test_the_falsifying_sequence_of_issue_24():
    """The property test's run: a huge SET for message 0 (HEARTBEAT), then GET with all params 0.
    ArduCopter takes a HEARTBEAT interval (and -1 stops it); PX4 refuses it, measured."""
    h = Harness(pf.ARDUPILOT, startup_delay_s=1000.0)
    assert _one_ack(h.command(511, 0.0, F32_MAX), 511) == ACCEPTED
    result, intervals = _get(h, 0.0)
    assert result == ACCEPTED and [m.interval_us for m in intervals] == [MAX_INTERVAL_US]


def test_px4_keeps_its_heartbeat_whatever_set_message_interval_asks():
    h = Harness(startup_delay_s=0.0)
    for param2 in (-1, F32_MAX, 5e6):
        assert _one_ack(h.command(511, 0.0, param2), 511) == FAILED
    h.clear()
    h.run(2.5)
    assert len(h.take("HEARTBEAT")) == 3  # still 1 Hz (at 0, 1 and 2 s)


# (param2 us, SET result, GET interval_us after it): the kit's SITL binaries, GLOBAL_POSITION_INT.
ARDUCOPTER_MEASURED = [
    (2999, DENIED, -1), (3000, ACCEPTED, 3000), (3999, ACCEPTED, 3000), (4000, ACCEPTED, 4000),
    (50500, ACCEPTED, 50000), (500, DENIED, 50000), (1, DENIED, 50000), (0.5, ACCEPTED, -1),
    (60_000_001, ACCEPTED, 60_000_000), (2147483520, ACCEPTED, 60_000_000), (-1, ACCEPTED, -1),
    (-1.5, ACCEPTED, -1), (-2, DENIED, -1), (-1e9, DENIED, -1), (-2147483648, DENIED, -1),
]
PX4_MEASURED = [  # PX4's own replies above 60 s are garbage; the mock clamps there (not measured values)
    (500, ACCEPTED, 500), (1, ACCEPTED, 1), (2147483520, ACCEPTED, 60_000_000), (-5, ACCEPTED, 0),
]


@pytest.mark.parametrize("profile, table", [(pf.ARDUPILOT, ARDUCOPTER_MEASURED), (pf.PX4, PX4_MEASURED)],
                         ids=["ardupilot", "px4"])
def test_set_then_get_answers_as_the_real_stack_did(profile, table):
    h = Harness(profile, startup_delay_s=1000.0)
    seen = []
    for param2, _, _ in table:
        set_result = _one_ack(h.command(511, GPI, param2), 511)
        get_result, intervals = _get(h, GPI)
        assert get_result == ACCEPTED and len(intervals) == 1
        seen.append((param2, set_result, intervals[0].interval_us))
    assert seen == [(p, r, float(g)) for p, r, g in table]
    assert h.ap.counters.crash_hazards == 0  # none of these crashed the real ArduCopter either


def test_ardupilot_too_fast_refusal_says_why_in_full():
    h = Harness(pf.ARDUPILOT, startup_delay_s=1000.0)
    replies = h.command(511, GPI, 2000)
    assert _one_ack(replies, 511) == DENIED
    texts = [m for m in replies if m.get_type() == "STATUSTEXT"]
    assert "".join(m.text for m in texts) == "Requested rate for message ID 33 too fast. Increase SCHED_LOOP_RATE"
    assert len(texts) == 2 and {m.id for m in texts} != {0} and [m.chunk_seq for m in texts] == [0, 1]


@pytest.mark.parametrize("profile", [pf.PX4, pf.ARDUPILOT], ids=["px4", "ardupilot"])
@pytest.mark.parametrize("param2", [math.nan, math.inf, -math.inf])
def test_non_finite_interval_is_refused_and_get_still_fits(profile, param2):
    h = Harness(profile, startup_delay_s=1000.0)
    assert _one_ack(h.command(511, GPI, 100_000), 511) == ACCEPTED
    assert _one_ack(h.command(511, GPI, param2), 511) == DENIED
    _, intervals = _get(h, GPI)
    assert [m.interval_us for m in intervals] == [100_000]  # unchanged
    assert h.ap.counters.crash_hazards == (1 if profile is pf.ARDUPILOT else 0)


@pytest.mark.parametrize("profile, result", [(pf.PX4, ACCEPTED), (pf.ARDUPILOT, FAILED)], ids=["px4", "ardupilot"])
def test_get_for_an_id_beyond_uint16_answers_with_the_truncated_id(profile, result):
    h = Harness(profile, startup_delay_s=1000.0)
    for msg_id, truncated in ((1e6, 16960), (70000, 4464)):
        got, intervals = _get(h, msg_id)
        assert got == result
        assert [(m.message_id, m.interval_us) for m in intervals] == [(truncated, 0)]


def test_a_boot_rate_slower_than_60_s_is_clamped_and_counted():
    h = Harness(startup_delay_s=0.0, stream_rates_hz={"GLOBAL_POSITION_INT": 1e-12})
    assert h.ap.counters.intervals_clamped == 1
    _, intervals = _get(h, GPI)
    assert [m.interval_us for m in intervals] == [MAX_INTERVAL_US]


def test_int32_boundary_is_the_one_arducopter_traps_on():
    # Measured: 2147483520 (the largest float32 below 2^31) and -2^31 are answered; 2^31, -3e9,
    # NaN and -inf abort the SITL with "Floating point exception".
    assert fits_int32(2147483520.0) and fits_int32(-2147483648.0)
    assert not any(fits_int32(v) for v in (2.0 ** 31, -3e9, math.nan, math.inf, -math.inf))


def test_long_statustext_goes_in_chunks_that_reassemble():
    text = "x" * 100 + "tail"
    chunks = build_statustext(4, text, 7)
    assert [len(m.text) for m in chunks] == [50, 50, 4] and {m.id for m in chunks} == {7}
    assert "".join(m.text for m in chunks) == text
    exact = build_statustext(4, "y" * 100, 8)  # a multiple of 50: an empty chunk marks the end
    assert [len(m.text) for m in exact] == [50, 50, 0]
    assert [m.id for m in build_statustext(4, "short", 9)] == [0]
