"""Without keys, a second source for one drone id cannot take its stream over (agent.stream_guard)."""

from __future__ import annotations

from hypothesis import given, settings, strategies as st

from agent.stream_guard import StreamGuard

REAL_BOOT = 0xA1
PERIOD_S = 0.02  # the real drone publishes at 50 Hz


def _real(g: StreamGuard, seq: int, t: float, boot: int = REAL_BOOT) -> str | None:
    return g.admit("s", boot, seq, t).reason


def test_a_stream_in_order_and_one_that_lost_messages_are_accepted() -> None:
    g = StreamGuard()
    assert all(_real(g, k, k * PERIOD_S) is None for k in range(1, 100))
    assert _real(g, 99 + 250, 99 * PERIOD_S + 5.0) is None  # a 5 s radio gap at 50 Hz: 250 lost, a continuation


def test_a_restart_is_accepted_at_its_first_message_and_its_old_life_is_refused() -> None:
    g = StreamGuard()
    for k in range(1, 50):
        assert _real(g, k, k * PERIOD_S) is None
    t = 49 * PERIOD_S + 2.0  # an agent restarts in seconds: its old stream went quiet first
    assert _real(g, 1, t, boot=0xB2) is None and _real(g, 2, t + PERIOD_S, boot=0xB2) is None
    v = g.admit("s", REAL_BOOT, 50, t + 2 * PERIOD_S)  # the old boot, one in flight
    assert v.reason == "old_boot" and not v.episode  # one stray: not yet a contest
    assert _real(g, 3, t + 3 * PERIOD_S, boot=0xB2) is None


def test_a_new_boot_while_the_real_stream_speaks_contests_the_id_until_it_is_alone_again() -> None:
    g = StreamGuard(clear_s=1.0)
    for k in range(1, 50):
        assert _real(g, k, k * PERIOD_S) is None
    t = 50 * PERIOD_S
    v = g.admit("s", 0xBAD, 1000, t)
    assert v.reason == "contested" and v.episode and "new boot" in v.detail  # episode: log it
    assert g.admit("s", 0xBAD, 1001, t + 0.005).episode is False  # once per episode
    # meanwhile the real drone is not trusted either (nobody's data for that id), but followed
    k, t = 50, t + 0.01
    while t < 50 * PERIOD_S + 2.0:  # the rogue sends for 2 s at 50 Hz, interleaved
        assert _real(g, k, t) == "contested"
        assert g.admit("s", 0xBAD, 1000 + k, t + 0.01).reason == "contested"
        k, t = k + 1, t + PERIOD_S
    stopped = t  # the rogue stops: the real stream is alone, and trusted again clear_s later
    while _real(g, k, t) == "contested":
        k, t = k + 1, t + PERIOD_S
    assert stopped + 0.9 <= t <= stopped + 1.0 + PERIOD_S and not g.contested("s", t)
    assert _real(g, k + 1, t + PERIOD_S) is None


def test_a_seq_jump_while_the_stream_speaks_is_a_challenger() -> None:
    g = StreamGuard()
    for k in range(1, 10):
        _real(g, k, k * PERIOD_S)
    v = g.admit("s", REAL_BOOT, 5000, 10 * PERIOD_S)
    assert v.reason == "contested" and v.episode and "jumps" in v.detail


def test_interleaved_replays_contest_the_id() -> None:
    """A rogue that copies the real boot id and stays one seq ahead: the real drone's messages
    are refused as replays, which one source in order never makes: contested after two."""
    g = StreamGuard(replays_to_contest=2)
    for k in range(1, 10):
        _real(g, k, k * PERIOD_S)
    t = 10 * PERIOD_S
    assert g.admit("s", REAL_BOOT, 11, t).reason is None  # the rogue's first: a plausible continuation
    assert _real(g, 10, t + 0.005) == "replayed"
    assert g.admit("s", REAL_BOOT, 12, t + 0.01).reason is None
    v = g.admit("s", REAL_BOOT, 11, t + 0.015)
    assert v.reason == "replayed" and v.episode and g.contested("s", t + 0.015)
    assert g.admit("s", REAL_BOOT, 13, t + 0.02).reason == "contested"  # the phantom's no longer taken


@settings(max_examples=150, deadline=None)
@given(rogue=st.lists(st.tuples(st.floats(0.0, 3.0), st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 1)),
                      min_size=1, max_size=60),
       same_boot=st.booleans())
def test_whatever_a_rogue_sends_the_real_drone_is_trusted_again_soon_after_it_stops(rogue, same_boot) -> None:
    """A real stream at 50 Hz for 6 s; a rogue sends arbitrary (time, boot, seq) within its first
    3 s (with the real boot id, or any). A rogue message with another boot id is never taken; once
    the rogue stops, every real message from takeover_s + clear_s later on is accepted."""
    g = StreamGuard()
    events = [(k * PERIOD_S, 0, REAL_BOOT, k) for k in range(1, 300)]
    events += [(0.1 + t, 1, REAL_BOOT if same_boot else (b if b != REAL_BOOT else b + 1), q) for t, b, q in rogue]
    events.sort()
    last_rogue = max(e[0] for e in events if e[1] == 1)
    for t, who, boot, seq in events:
        reason = g.admit("s", boot, seq, t).reason
        if who == 1 and not same_boot:
            assert reason is not None, "a phantom was taken"
        if who == 0 and t > last_rogue + g.takeover_s + g.clear_s + PERIOD_S:
            assert reason is None, f"the real drone is still locked out at {t:.2f} s (rogue stopped {last_rogue:.2f})"
