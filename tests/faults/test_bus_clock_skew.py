"""Fault: a neighbour whose clock is off, by 1 s or 1000 s (real Zenoh sessions on loopback,
multicast off).

A state's age is judged on its sender's stamp corrected by the sender's clock offset, which the
receiver estimates (the lower envelope of receipt - stamp, agent.clock_offset): a sender ahead
must not make its data look fresh for longer, a sender behind must not make fresh data look
stale, whatever the skew. The sequence number decides what is accepted: a message with an old
stamp but a new seq is accepted (and judged as old as its stamp says), and a replayed seq is
dropped (and counted) whatever its stamp says.

The sender is a raw Zenoh session writing wire-encoded StateMsg payloads itself, so the test
controls stamp, boot id and seq exactly; its clock is the receiver's injected clock plus the
skew (both advance together, as two real clocks do); the receiver is the product's `SwarmBus`
with that injected clock (receipt times and classification are then deterministic).
"""

from __future__ import annotations

import time
from typing import Callable, Iterator

import numpy as np
import pytest
import zenoh

from agent import wire as W
from agent.config import NeighboursSection
from agent.swarm_bus import NeighbourStatus, SwarmBus, state_key
from agent.wire import ControlMode, StateMsg, WirePhase
from agent.zenoh_config import build_zenoh_config, free_tcp_port, loopback_section

SWARM = "skew"
IDS = (1, 2, 3)
SENDER, RECEIVER = 1, 2
BOOT = 0x5EED
STALE_AFTER_S, LOST_AFTER_S = 0.15, 1.0

pytestmark = pytest.mark.timeout(60)


class InjectedClock:
    """The receiver's clock: a settable monotonic time (receipt stamps come from here)."""

    def __init__(self, t: float) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def wait_for(pred: Callable[[], object], timeout_s: float = 10.0) -> object:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = pred()
        if got:
            return got
        time.sleep(0.005)
    raise AssertionError(f"condition not met within {timeout_s} s")


def _state(x: float, stamp_s: float) -> StateMsg:
    return StateMsg(
        sender_id=SENDER, seq=0, stamp_s=stamp_s, pos_ned_m=(x, 0.0, -5.0), vel_ned_m_s=(0.0, 0.0, 0.0),
        plan_dt_s=0.05, plan_pos_ned_m=np.full((5, 3), x), phase=WirePhase.FLY,
        mode=ControlMode.MPC,
    )


@pytest.fixture
def link() -> Iterator[tuple[zenoh.Session, SwarmBus, InjectedClock]]:
    rx_port, tx_port = free_tcp_port(), free_tcp_port()
    clock = InjectedClock(1000.0)
    bus = SwarmBus(loopback_section(rx_port), SWARM, RECEIVER, IDS, clock,
                   neighbours=NeighboursSection(stale_after_s=STALE_AFTER_S, lost_after_s=LOST_AFTER_S))
    raw = zenoh.open(build_zenoh_config(loopback_section(tx_port, [rx_port])))
    token = raw.liveliness().declare_token(f"swarm/{SWARM}/agent/{SENDER}/alive")
    try:
        bus.subscribe_neighbours([SENDER])
        wait_for(lambda: SENDER in bus.alive_ids())
        yield raw, bus, clock
    finally:
        token.undeclare()
        raw.close()
        bus.close()


def _put_until_seen(raw: zenoh.Session, bus: SwarmBus, payload: bytes, x: float) -> StateMsg:
    """Re-put one payload until the receiver's slot holds it (the subscription takes a moment to
    propagate; repeats of an accepted seq are themselves dropped as replays, which is fine)."""
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        raw.put(state_key(SWARM, SENDER), payload)
        v = bus.snapshot().neighbours[SENDER]
        if v.state is not None and v.state.pos_ned_m[0] == x:
            return v.state
        time.sleep(0.01)
    raise AssertionError(f"state x={x} never arrived")


@pytest.mark.parametrize("offset_s", [+1.0, -1.0, +1000.0, -1000.0],
                         ids=["sender-clock-1s-ahead", "sender-clock-1s-behind", "1000s-ahead", "1000s-behind"])
def test_freshness_is_judged_right_whatever_the_sender_clock_skew(link, offset_s: float) -> None:
    raw, bus, clock = link
    sender = lambda: clock.t + offset_s  # noqa: E731 - the sender's own clock: ours plus the skew
    got = _put_until_seen(raw, bus, W.encode(_state(1.0, sender()), sender_id=SENDER, boot_id=BOOT, seq=1), 1.0)
    assert got.stamp_s == pytest.approx(clock.t + offset_s)  # the skewed stamp really went over the wire
    snap = bus.snapshot(clock.t)
    view = snap.neighbours[SENDER]
    assert view.received_s == clock.t  # taken with the receiver's clock
    assert view.status == NeighbourStatus.FRESH and view.age_s == 0.0
    # Ageing: the same thresholds whichever way the sender is off.
    assert bus.snapshot(clock.t + STALE_AFTER_S * 0.9).neighbours[SENDER].status == NeighbourStatus.FRESH
    assert bus.snapshot(clock.t + 0.5).neighbours[SENDER].status == NeighbourStatus.STALE
    assert bus.snapshot(clock.t + LOST_AFTER_S + 0.01).neighbours[SENDER].status == NeighbourStatus.LOST
    # 5 s later on both clocks, a new state: fresh again at once.
    clock.t += 5.0
    _put_until_seen(raw, bus, W.encode(_state(2.0, sender()), sender_id=SENDER, boot_id=BOOT, seq=2), 2.0)
    v = bus.snapshot(clock.t).neighbours[SENDER]
    assert v.status == NeighbourStatus.FRESH and v.received_s == clock.t and v.age_s == 0.0
    # A state stamped now that arrives 2 s later (it waited in a queue) is lost on arrival,
    # though it has just been received; 0.5 s late, stale.
    for late_s, want in ((0.5, NeighbourStatus.STALE), (2.0, NeighbourStatus.LOST)):
        stamp = sender()
        clock.t += late_s
        x = 3.0 + late_s
        _put_until_seen(raw, bus, W.encode(_state(x, stamp), sender_id=SENDER, boot_id=BOOT,
                                           seq=3 if late_s < 1 else 4), x)
        v = bus.snapshot(clock.t).neighbours[SENDER]
        assert v.receipt_age_s == 0.0 and v.age_s == pytest.approx(late_s) and v.status == want


def test_old_stamp_new_seq_is_accepted_and_a_replayed_seq_is_dropped(link) -> None:
    raw, bus, clock = link
    t = clock.t + 7.0  # the sender's clock is 7 s ahead
    _put_until_seen(raw, bus, W.encode(_state(1.0, t), sender_id=SENDER, boot_id=BOOT, seq=10), 1.0)
    replays_before = bus.dropped().get("replayed", 0)
    # 0.05 s later, the next seq with a stamp 1 s in the past (the sender's clock went back,
    # or the state was a second old when sent): accepted, and judged as old as its stamp says.
    clock.t += 0.05
    got = _put_until_seen(raw, bus, W.encode(_state(2.0, t - 1.0), sender_id=SENDER, boot_id=BOOT, seq=11), 2.0)
    assert got.seq == 11 and got.stamp_s == pytest.approx(t - 1.0)
    v = bus.snapshot(clock.t).neighbours[SENDER]
    assert v.received_s == clock.t and v.age_s == pytest.approx(1.05) and v.status == NeighbourStatus.LOST
    # A replayed seq with a NEWER stamp (+1 s, and different content): dropped, counted, slot unchanged.
    raw.put(state_key(SWARM, SENDER), W.encode(_state(9.0, t + 1.0), sender_id=SENDER, boot_id=BOOT, seq=11))
    raw.put(state_key(SWARM, SENDER), W.encode(_state(9.0, t + 1.0), sender_id=SENDER, boot_id=BOOT, seq=10))
    wait_for(lambda: bus.snapshot(clock.t) and bus.dropped().get("replayed", 0) >= replays_before + 2)
    v = bus.snapshot(clock.t).neighbours[SENDER]
    assert v.state is not None and v.state.seq == 11 and v.state.pos_ned_m[0] == 2.0
    # Two replays within a second are two sources for one id without state keys (agent.stream_guard):
    # the id is contested, so the next state is followed but not trusted (the slot keeps seq 11) ...
    clock.t += 0.02
    contested_before = bus.dropped().get("contested", 0)
    raw.put(state_key(SWARM, SENDER), W.encode(_state(3.0, t + 0.07), sender_id=SENDER, boot_id=BOOT, seq=12))
    wait_for(lambda: bus.snapshot(clock.t) and bus.dropped().get("contested", 0) > contested_before)
    assert bus.snapshot(clock.t).neighbours[SENDER].state.seq == 11
    # ... until a second (clear_s) passes with no replay: then the stream flows again.
    clock.t += 1.05
    _put_until_seen(raw, bus, W.encode(_state(4.0, t + 1.12), sender_id=SENDER, boot_id=BOOT, seq=13), 4.0)
    assert bus.snapshot(clock.t).neighbours[SENDER].status == NeighbourStatus.FRESH
