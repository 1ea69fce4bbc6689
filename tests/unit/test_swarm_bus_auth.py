"""Authenticated states, contested ids and floods on REAL Zenoh sessions on loopback (free
ports, multicast scouting off) and on the state channel over loopback sockets."""

from __future__ import annotations

import logging
import socket
import threading
import time

import pytest

from agent import wire as W
from agent.msg_auth import sign_state
from agent.swarm_bus import state_key
from test_swarm_bus import IDS, SWARM, Net, _Group, _dropped, _state, net, wait_for  # noqa: F401 (fixture)

pytestmark = pytest.mark.timeout(60)

KEYS = {i: bytes([0x40 + i]) * 32 for i in IDS}


def _now_ms() -> int:
    return time.time_ns() // 1_000_000


class _Publisher:
    """Drone `bus` publishing its state at x every period_s on a thread of its own, as a loop does."""

    def __init__(self, bus, x: float, period_s: float = 0.02) -> None:  # type: ignore[no-untyped-def]
        self.bus, self.x, self.period_s = bus, x, period_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.bus.publish_state(_state(self.x))
            time.sleep(self.period_s)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)


def _watch(bus, drone_id: int, seconds: float) -> list[float]:  # type: ignore[no-untyped-def]
    """The x of every state the loop would see for drone_id, a tick every 10 ms for `seconds`."""
    xs, deadline = [], time.monotonic() + seconds
    while time.monotonic() < deadline:
        v = bus.snapshot().neighbours[drone_id]
        if v.state is not None:
            xs.append(float(v.state.pos_ned_m[0]))
        time.sleep(0.01)
    return xs


def test_with_state_keys_a_forged_seq_or_boot_never_reaches_the_guard_and_the_real_drone_flies_on(net: Net) -> None:
    a, b = net.bus(1, state_keys=KEYS), net.bus(2, state_keys=KEYS, watch_health=True)
    raw = net.raw()
    b.subscribe_neighbours([1])
    real = _Publisher(a, 1.0)
    try:
        wait_for(lambda: any(x == 1.0 for x in _watch(b, 1, 0.05)))
        phantom = _state(9.0)  # 2 m ahead of nobody in particular: it must never be flown around
        forged = [
            W.encode(phantom, sender_id=1, boot_id=a.boot_id, seq=2**31),  # untagged, a seq far ahead
            sign_state(W.encode(phantom, sender_id=1, boot_id=0xBAD, seq=1), bytes(32), SWARM, _now_ms()),  # a key
            sign_state(W.encode(phantom, sender_id=1, boot_id=0xBAD, seq=1), KEYS[3], SWARM, _now_ms()),  # 3's key
            # a recording of drone 1 (its key), replayed 5 s later: outside the window
            sign_state(W.encode(phantom, sender_id=1, boot_id=0xBAD, seq=5), KEYS[1], SWARM, _now_ms() - 5000),
        ]
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            for f in forged:
                raw.put(state_key(SWARM, 1), f)
            time.sleep(0.005)
        seen = _watch(b, 1, 0.3)
        d = _dropped(b)
        assert d.get("unauthenticated", 0) >= 3 and d.get("stale_state", 0) >= 1
        assert 9.0 not in seen and seen and set(seen) == {1.0}  # only ever the real drone
        assert d.get("replayed", 0) == 0 and d.get("old_boot", 0) == 0  # the guard never moved
        real.x = 3.0
        wait_for(lambda: b.snapshot().neighbours[1].state.pos_ned_m[0] == 3.0)  # not locked out
        assert a.publish_health(W.HealthMsg(0, 0, 0.0, tick_rate_hz=50.0))  # health: tagged and verified too
        wait_for(lambda: 1 in b.latest_health())
        assert a.traffic()["tx"]["state"]["bytes"] == a.traffic()["tx"]["state"]["messages"] * (119 + 24)
    finally:
        real.stop()


def test_without_keys_a_second_source_contests_the_id_no_phantom_is_flown_and_the_real_one_returns(
        net: Net, caplog: pytest.LogCaptureFixture) -> None:
    a, b = net.bus(1), net.bus(2)
    raw = net.raw()
    b.subscribe_neighbours([1])
    real = _Publisher(a, 1.0)
    try:
        wait_for(lambda: any(x == 1.0 for x in _watch(b, 1, 0.05)))
        caplog.set_level(logging.WARNING, logger="agent.state_intake")
        seen: list[float] = []
        for k in range(50):  # a rogue's states, 1 s at 50 Hz: a new boot, a higher seq, 2 m off
            raw.put(state_key(SWARM, 1), W.encode(_state(9.0), sender_id=1, boot_id=0xBAD, seq=10_000 + k))
            seen += _watch(b, 1, 0.02)
        assert 9.0 not in seen  # never a phantom
        assert _dropped(b).get("contested", 0) >= 10
        spoofing = [r for r in caplog.records if r.getMessage().startswith("SPOOFING: drone 1")]
        assert len(spoofing) == 1  # once per episode
        # the rogue is gone: the real drone's states are trusted again within clear_s (1 s)
        t0 = time.monotonic()
        newest = a._seq[W.MsgType.STATE]
        wait_for(lambda: b.snapshot().neighbours[1].state.seq > newest + 5, timeout_s=3.0)
        assert time.monotonic() - t0 < 2.0 and b.snapshot().neighbours[1].state.pos_ned_m[0] == 1.0
    finally:
        real.stop()


def test_on_the_group_a_forgery_never_takes_a_ring_slot_and_a_flood_is_dropped_before_decoding(
        net: Net, caplog: pytest.LogCaptureFixture) -> None:
    group = _Group()
    a = net.bus(1, channel_factory=group.factory("a"), state_keys=KEYS)
    b = net.bus(2, channel_factory=group.factory("b"), state_keys=KEYS)
    b.subscribe_neighbours([1])
    rogue = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rogue.bind(("127.0.0.2", 0))  # another host on the air
    caplog.set_level(logging.WARNING)
    try:
        assert a.publish_state(_state(1.0))
        wait_for(lambda: b.snapshot().neighbours[1].state is not None)
        forged = W.encode(_state(9.0), sender_id=1, boot_id=0xBAD, seq=2**31)
        for _ in range(20):
            rogue.sendto(forged, group.b_addr)
        wait_for(lambda: _dropped(b).get("unauthenticated", 0) >= 20)
        assert not b._subs[1]._items  # none entered the ring
        # an authentic datagram from the rogue's address: a replay of drone 1's bytes, logged
        replay = sign_state(W.encode(_state(1.0), sender_id=1, boot_id=a.boot_id, seq=1), KEYS[1], SWARM, _now_ms())
        rogue.sendto(replay, group.b_addr)
        wait_for(lambda: _dropped(b).get("replayed", 0) >= 1)
        assert any(r.getMessage().startswith("SPOOFING: drone 1: authentic state from 127.0.0.2")
                   for r in caplog.records)
        before = _dropped(b).get("unauthenticated", 0)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.0:  # a flood from one source, as fast as this host sends
            for _ in range(50):
                rogue.sendto(forged, group.b_addr)
            time.sleep(0.001)
        sent_s = time.monotonic() - t0
        time.sleep(0.2)
        d, c = _dropped(b), b._channel.counters()
        passed = d.get("unauthenticated", 0) - before  # what the budget let through to the tag check
        assert passed <= 420 + 420 * sent_s + 10  # the burst, then 4 x 100 Hz + 20 a second
        assert c.flood == d["flood"] > 0 and c.bans == 1  # then the kernel drops that source (a socket filter)
        floods = [r.getMessage() for r in caplog.records if r.getMessage().startswith("FLOOD:")]
        assert len(floods) == 1 and "from 127.0.0.2" in floods[0] and "msg/s" in floods[0]  # once, with its rate
        assert a.publish_state(_state(4.0))  # the real drone's own address has its own budget
        wait_for(lambda: b.snapshot().neighbours[1].state.pos_ned_m[0] == 4.0)
    finally:
        rogue.close()


def test_on_the_group_without_keys_another_address_for_a_live_id_is_contested(
        net: Net, caplog: pytest.LogCaptureFixture) -> None:
    group = _Group()
    a = net.bus(1, channel_factory=group.factory("a"))
    b = net.bus(2, channel_factory=group.factory("b"))
    b.subscribe_neighbours([1])
    rogue = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rogue.bind(("127.0.0.2", 0))
    caplog.set_level(logging.WARNING, logger="agent.state_intake")
    real = _Publisher(a, 1.0)
    try:
        wait_for(lambda: any(x == 1.0 for x in _watch(b, 1, 0.05)))
        seen: list[float] = []
        for k in range(30):  # with the real drone's own boot id and the next seqs: only its address differs
            rogue.sendto(W.encode(_state(9.0), sender_id=1, boot_id=a.boot_id, seq=a._seq[W.MsgType.STATE] + 1),
                         group.b_addr)
            seen += _watch(b, 1, 0.02)
        assert 9.0 not in seen and _dropped(b).get("contested", 0) >= 30
        assert len([r for r in caplog.records if r.getMessage().startswith("SPOOFING: drone 1")]) == 1
        wait_for(lambda: b.snapshot().neighbours[1].state.seq > a._seq[W.MsgType.STATE] - 3, timeout_s=3.0)
    finally:
        real.stop()
        rogue.close()
