"""Fault: a neighbour whose clock is 1 s off (real Zenoh sessions on loopback, multicast off).

Freshness must be judged on the RECEIVER's clock at receipt and on sequence numbers, never on
the sender's stamp: a sender 1 s ahead must not make its data look fresh for longer, a sender
1 s behind must not make fresh data look stale, a message with an old stamp but a new seq is
accepted, and a replayed seq is dropped (and counted) whatever its stamp says.

The sender is a raw Zenoh session writing wire-encoded StateMsg payloads itself, so the test
controls stamp, boot id and seq exactly; the receiver is the product's `SwarmBus` with an
injected clock (receipt stamps and classification are then deterministic).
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
        plan_dt_s=0.05, plan_pos_ned_m=W.plan_from_array(np.full((5, 3), x)), phase=WirePhase.FLY,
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


@pytest.mark.parametrize("offset_s", [+1.0, -1.0], ids=["sender-clock-1s-ahead", "sender-clock-1s-behind"])
def test_freshness_is_judged_on_receipt_time_not_on_a_skewed_sender_stamp(link, offset_s: float) -> None:
    raw, bus, clock = link
    sender_now = time.monotonic()  # the sender's own clock; its stamps are this + the skew
    got = _put_until_seen(raw, bus, W.encode(_state(1.0, sender_now + offset_s), sender_id=SENDER,
                                             boot_id=BOOT, seq=1), 1.0)
    assert got.stamp_s == pytest.approx(sender_now + offset_s)  # the skewed stamp really went over the wire
    snap = bus.snapshot(clock.t)
    view = snap.neighbours[SENDER]
    assert view.received_s == clock.t  # stamped on arrival with the receiver's clock
    assert view.status == NeighbourStatus.FRESH and view.age_s == 0.0
    # Ageing follows the receiver's clock only: the same thresholds whichever way the sender is off.
    assert bus.snapshot(clock.t + STALE_AFTER_S * 0.9).neighbours[SENDER].status == NeighbourStatus.FRESH
    assert bus.snapshot(clock.t + 0.5).neighbours[SENDER].status == NeighbourStatus.STALE
    assert bus.snapshot(clock.t + LOST_AFTER_S + 0.01).neighbours[SENDER].status == NeighbourStatus.LOST
    # A fresh message (new seq) with the skewed clock is fresh again at once, on the receiver's clock.
    clock.t += 5.0
    _put_until_seen(raw, bus, W.encode(_state(2.0, time.monotonic() + offset_s), sender_id=SENDER,
                                       boot_id=BOOT, seq=2), 2.0)
    v = bus.snapshot(clock.t).neighbours[SENDER]
    assert v.status == NeighbourStatus.FRESH and v.received_s == clock.t


def test_old_stamp_new_seq_is_accepted_and_a_replayed_seq_is_dropped(link) -> None:
    raw, bus, clock = link
    t = time.monotonic()
    _put_until_seen(raw, bus, W.encode(_state(1.0, t), sender_id=SENDER, boot_id=BOOT, seq=10), 1.0)
    replays_before = bus.dropped().get("replayed", 0)
    # Stamp 1 s in the past (a sender whose clock is behind) but the next seq: accepted, fresh.
    clock.t += 0.05
    got = _put_until_seen(raw, bus, W.encode(_state(2.0, t - 1.0), sender_id=SENDER, boot_id=BOOT, seq=11), 2.0)
    assert got.seq == 11 and got.stamp_s == pytest.approx(t - 1.0)
    v = bus.snapshot(clock.t).neighbours[SENDER]
    assert v.status == NeighbourStatus.FRESH and v.received_s == clock.t
    # A replayed seq with a NEWER stamp (+1 s, and different content): dropped, counted, slot unchanged.
    raw.put(state_key(SWARM, SENDER), W.encode(_state(9.0, t + 1.0), sender_id=SENDER, boot_id=BOOT, seq=11))
    raw.put(state_key(SWARM, SENDER), W.encode(_state(9.0, t + 1.0), sender_id=SENDER, boot_id=BOOT, seq=10))
    wait_for(lambda: bus.dropped().get("replayed", 0) >= replays_before + 2)
    v = bus.snapshot(clock.t).neighbours[SENDER]
    assert v.state is not None and v.state.seq == 11 and v.state.pos_ned_m[0] == 2.0
    # And the stream still flows afterwards.
    _put_until_seen(raw, bus, W.encode(_state(3.0, t - 1.0), sender_id=SENDER, boot_id=BOOT, seq=12), 3.0)
