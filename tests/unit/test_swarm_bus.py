"""Swarm bus over REAL Zenoh sessions on loopback (free ports, multicast scouting off)."""

from __future__ import annotations

import json
import math
import os
import signal
import struct
import subprocess
import sys
import textwrap
import time
from dataclasses import replace
from typing import Callable, Iterator

import numpy as np
import pytest
import zenoh
from hypothesis import given, settings, strategies as st

from agent import wire as W
from agent.config import NeighboursSection, ZenohSection
from agent.runtime.radio_watch import bus_radio_counters
from agent.swarm_bus import Coordinator, NeighbourStatus, SwarmBus, state_key
from agent.wire import ControlMode, HealthMsg, StateMsg, WirePhase
from agent.zenoh_config import build_zenoh_config, free_tcp_port, loopback_section

SWARM = "t"
IDS = (1, 2, 3, 4, 5)

pytestmark = pytest.mark.timeout(60)


class FakeClock:
    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def wait_for(pred: Callable[[], object], timeout_s: float = 5.0) -> object:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = pred()
        if got:
            return got
        time.sleep(0.005)
    raise AssertionError(f"condition not met within {timeout_s} s")


def _state(x: float = 1.0, **kw: object) -> StateMsg:
    base: dict[str, object] = dict(
        sender_id=0, seq=0, stamp_s=time.monotonic(), pos_ned_m=(x, 2.0, -5.0), vel_ned_m_s=(0.1, 0.0, 0.0),
        plan_dt_s=0.05, plan_pos_ned_m=np.full((20, 3), x), phase=WirePhase.FLY,
        mode=ControlMode.MPC,
    )
    base.update(kw)
    return StateMsg(**base)  # type: ignore[arg-type]


class Net:
    """Opens buses on free loopback ports; every new one connects to the first (gossip does the rest)."""

    def __init__(self) -> None:
        self.ports: list[int] = []
        self.opened: list[object] = []

    def section(self, lease_s: float = 1.0) -> ZenohSection:
        port = free_tcp_port()
        sec = loopback_section(port, self.ports[:1], lease_s=lease_s)
        self.ports.append(port)
        return sec

    def bus(self, own_id: int, clock: Callable[[], float] = time.monotonic, **kw: object) -> SwarmBus:
        b = SwarmBus(self.section(), SWARM, own_id, IDS, clock, **kw)  # type: ignore[arg-type]
        self.opened.append(b)
        return b

    def raw(self) -> zenoh.Session:
        s = zenoh.open(build_zenoh_config(self.section()))
        self.opened.append(s)
        return s

    def close(self) -> None:
        for o in reversed(self.opened):
            o.close()  # type: ignore[attr-defined]


@pytest.fixture
def net() -> Iterator[Net]:
    n = Net()
    yield n
    n.close()


def _dropped(bus: SwarmBus) -> dict[str, int]:
    """Drops so far, after a tick's snapshot: states are validated when a tick takes them."""
    bus.snapshot()
    return bus.dropped()


def _connected(a: SwarmBus, b: SwarmBus) -> None:
    wait_for(lambda: b.own_id in a.alive_ids() and a.own_id in b.alive_ids())


def _arrived(bus: SwarmBus, drone_id: int, pred: Callable[[StateMsg], bool] = lambda m: True) -> StateMsg:
    def check() -> StateMsg | None:
        v = bus.snapshot().neighbours.get(drone_id)
        return v.state if v is not None and v.state is not None and pred(v.state) else None
    return wait_for(check)  # type: ignore[return-value]


def _publish_until(pub_bus: SwarmBus, sub_bus: SwarmBus, msg: StateMsg, timeout_s: float = 5.0) -> StateMsg:
    """Publish repeatedly until it arrives (the subscription may take a moment to propagate)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert pub_bus.publish_state(msg)
        v = sub_bus.snapshot().neighbours.get(pub_bus.own_id)
        if v is not None and v.state is not None:
            return v.state
        time.sleep(0.01)
    raise AssertionError("state never arrived")


# ----------------------------------------------------------------------------- tests


def test_zenoh_config_is_loopback_multicast_off_with_short_lease() -> None:
    cfg = build_zenoh_config(loopback_section(7001, [7002]))
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("scouting/gossip/enabled")) is True
    assert json.loads(cfg.get_json("transport/link/tx/lease")) == 1000
    assert json.loads(cfg.get_json("transport/link/tx/keep_alive")) == 4
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7001"]
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7002"]
    # Nothing configured: listen on loopback only, never on every interface.
    bare = build_zenoh_config(ZenohSection())
    assert json.loads(bare.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]


def test_state_round_trip_between_two_sessions(net: Net) -> None:
    a, b = net.bus(1), net.bus(2)
    _connected(a, b)
    b.subscribe_neighbours([1])
    sent = _state(3.5)
    got = _publish_until(a, b, sent)
    assert got.sender_id == 1 and got.boot_id == a.boot_id and got.seq >= 1
    want = W.quantise_state(sent)  # what travels: float32 position, the plan in 10 knots of 0.1 s, to the cm
    assert got.pos_ned_m == want.pos_ned_m and np.array_equal(got.plan_pos_ned_m, want.plan_pos_ned_m)
    assert got.plan_dt_s == 0.1 and got.plan_pos_ned_m.shape == (10, 3)
    snap = b.snapshot()
    assert snap.neighbours[1].status == NeighbourStatus.FRESH and snap.neighbours[1].alive is True
    assert snap.fresh_ids == (1,) and snap.usable_ids == (1,) and snap.lost_ids == ()
    assert a.snapshot().neighbours == {}  # a subscribed to nobody


def test_only_subscribed_ids_arrive_and_the_set_updates_at_runtime(net: Net) -> None:
    a, b, c = net.bus(1), net.bus(2), net.bus(3)
    wait_for(lambda: {1, 2} <= c.alive_ids())
    c.subscribe_neighbours([1, 3, 9])  # own id and foreign ids are ignored
    assert c.subscribed_ids() == {1}
    _publish_until(a, c, _state(1.0))
    for _ in range(20):
        assert b.publish_state(_state(2.0))
        time.sleep(0.005)
    snap = c.snapshot()
    assert set(snap.neighbours) == {1}
    received_before = snap.received
    # Swap the set: 2 arrives, 1 is gone from the snapshot.
    c.subscribe_neighbours([2])
    _publish_until(b, c, _state(2.0))
    for _ in range(20):
        a.publish_state(_state(1.0))
        time.sleep(0.005)
    snap = c.snapshot()
    assert set(snap.neighbours) == {2} and snap.neighbours[2].state.pos_ned_m[0] == 2.0
    assert snap.received > received_before


def test_garbage_is_dropped_and_counted_and_valid_traffic_continues(net: Net) -> None:
    a, b = net.bus(1), net.bus(2)
    raw = net.raw()
    _connected(a, b)
    b.subscribe_neighbours([1])
    _publish_until(a, b, _state(1.0))
    key = state_key(SWARM, 1)
    good = W.encode(_state(1.0), sender_id=1, boot_id=5, seq=1)
    garbage = [b"", b"hello", b"\xff" * 400, b"SW\x07" + b"\0" * 100, good[:30], good + b"x",
               good[:3] + b"\x63" + good[4:]]
    for g in garbage:
        raw.put(key, g)
    raw.put(f"swarm/{SWARM}/cmd/nonsense", b"x")
    wait_for(lambda: sum(_dropped(b).values()) >= len(garbage) + 1)
    d = b.dropped()
    assert d.get("bad_magic", 0) >= 2 and d.get("bad_version") == 1 and d.get("truncated", 0) >= 2
    assert d.get("trailing_bytes") == 1 and d.get("bad_type") == 1 and d.get("bad_key") == 1
    got = _publish_until(a, b, _state(7.0)) and _arrived(b, 1, lambda m: m.pos_ned_m[0] == 7.0)
    assert got.pos_ned_m[0] == 7.0


def test_spoofed_sender_is_dropped_and_counted(net: Net) -> None:
    b = net.bus(2)
    raw = net.raw()
    b.subscribe_neighbours([3])
    spoof = W.encode(_state(9.0), sender_id=3, boot_id=1, seq=1)  # valid payload from "3" ...
    deadline = time.monotonic() + 5
    while _dropped(b).get("id_mismatch", 0) == 0 and time.monotonic() < deadline:
        raw.put(state_key(SWARM, 2), spoof)  # ... on drone 2's key: b does not subscribe to itself
        raw.put(state_key(SWARM, 3), W.encode(_state(9.0), sender_id=2, boot_id=1, seq=1))  # "2" on 3's key
        time.sleep(0.02)
    assert b.dropped().get("id_mismatch", 0) >= 1
    assert b.snapshot().neighbours[3].state is None  # nothing spoofed reached the slot


def test_replayed_and_old_sequence_numbers_are_dropped(net: Net) -> None:
    a, b = net.bus(1), net.bus(2)
    raw = net.raw()
    _connected(a, b)
    b.subscribe_neighbours([1])
    captured: list[bytes] = []
    sub = raw.declare_subscriber(state_key(SWARM, 1), lambda s: captured.append(s.payload.to_bytes()))
    try:
        _publish_until(a, b, _state(1.0))
        # b's subscription may match before the raw one does: publish until the raw one has one too
        wait_for(lambda: a.publish_state(_state(1.0)) and captured)
        a.publish_state(_state(2.0))
        latest = _arrived(b, 1, lambda m: m.pos_ned_m[0] == 2.0)
        old = captured[0]
        raw.put(state_key(SWARM, 1), old)  # replay an old message
        raw.put(state_key(SWARM, 1), W.encode(_state(5.0), sender_id=1, boot_id=a.boot_id, seq=latest.seq))
        wait_for(lambda: _dropped(b).get("replayed", 0) >= 2)
        assert b.snapshot().neighbours[1].state.seq == latest.seq
        assert b.snapshot().neighbours[1].state.pos_ned_m[0] == 2.0
    finally:
        sub.undeclare()


def test_closing_a_session_marks_the_neighbour_lost_via_liveliness_at_once(net: Net) -> None:
    a, b = net.bus(1), net.bus(2, neighbours=NeighboursSection(stale_after_s=30.0, lost_after_s=60.0))
    _connected(a, b)
    b.subscribe_neighbours([1])
    _publish_until(a, b, _state(1.0))
    assert b.snapshot().neighbours[1].status == NeighbourStatus.FRESH
    a.close()
    t_closed = time.monotonic()
    wait_for(lambda: b.snapshot().neighbours[1].status == NeighbourStatus.LOST, timeout_s=3.0)
    elapsed = time.monotonic() - t_closed
    # Message age is tiny and stale/lost timeouts are huge (30 s / 60 s): only liveliness can
    # have done this. Usually milliseconds; the bound leaves room for a loaded CI machine.
    assert b.snapshot().neighbours[1].alive is False and elapsed < 1.5


_HUNG_PEER = textwrap.dedent("""
    import sys, time, zenoh
    from agent.zenoh_config import build_zenoh_config, loopback_section
    s = zenoh.open(build_zenoh_config(loopback_section(int(sys.argv[1]), [int(sys.argv[2])], lease_s=1.0)))
    tok = s.liveliness().declare_token("swarm/t/agent/4/alive")
    print("ready", flush=True)
    time.sleep(60)
""")


@pytest.mark.parametrize(
    "sig, lo_s, hi_s",
    [
        (signal.SIGSTOP, 0.5, 2.0),  # hung, not dead: the socket stays open, only the 1 s lease can tell
        (signal.SIGKILL, 0.0, 1.0),  # kill -9: the OS closes the socket, the token goes at once
    ],
    ids=["hung-SIGSTOP", "killed-SIGKILL"],
)
def test_a_hung_or_killed_peer_is_lost_within_about_a_second(net: Net, sig: int, lo_s: float, hi_s: float) -> None:
    b = net.bus(2, neighbours=NeighboursSection(stale_after_s=30.0, lost_after_s=60.0))
    b.subscribe_neighbours([4])
    proc = subprocess.Popen([sys.executable, "-c", _HUNG_PEER, str(free_tcp_port()), str(net.ports[0])],
                            stdout=subprocess.PIPE, cwd=os.getcwd())
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == b"ready"
        wait_for(lambda: 4 in b.alive_ids(), timeout_s=10.0)
        t0 = time.monotonic()
        proc.send_signal(sig)
        wait_for(lambda: 4 not in b.alive_ids(), timeout_s=5.0)
        elapsed = time.monotonic() - t0
        print(f"peer lost {elapsed:.3f} s after {signal.Signals(sig).name} (lease 1.0 s)")
        assert lo_s <= elapsed < hi_s
        assert b.snapshot().neighbours[4].status == NeighbourStatus.LOST
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(5)


def test_staleness_classification_under_an_injected_clock(net: Net) -> None:
    clock = FakeClock(100.0)
    a = net.bus(1)
    b = net.bus(2, clock=clock, neighbours=NeighboursSection(stale_after_s=0.15, lost_after_s=1.0))
    _connected(a, b)
    b.subscribe_neighbours([1, 3])
    _publish_until(a, b, _state(1.0))
    snap = b.snapshot(100.0)
    assert snap.neighbours[1].received_s == 100.0  # receipt is stamped on OUR clock, not the sender's
    assert snap.neighbours[3].status == NeighbourStatus.LOST and math.isinf(snap.neighbours[3].age_s)
    assert b.snapshot(100.149).neighbours[1].status == NeighbourStatus.FRESH
    s = b.snapshot(100.5)
    assert s.neighbours[1].status == NeighbourStatus.STALE and s.neighbours[1].age_s == pytest.approx(0.5)
    assert s.usable_ids == (1,)
    s = b.snapshot(101.01)
    assert s.neighbours[1].status == NeighbourStatus.LOST and s.lost_ids == (1, 3)
    assert b.snapshot(99.0).neighbours[1].age_s == 0.0  # clock went back: age clamps, never negative
    # A sender stamp 1000 s in the future does not make old data look fresh.
    clock.t = 200.0
    a.publish_state(_state(4.0, stamp_s=time.monotonic() + 1000.0))
    _arrived(b, 1, lambda m: m.pos_ned_m[0] == 4.0)
    assert b.snapshot(201.5).neighbours[1].status == NeighbourStatus.LOST


def test_a_drone_that_went_silent_is_learnt_from_another_drones_memory_with_its_true_age(net: Net) -> None:
    """Drone 3's agent dies while its autopilot holds it in the air. Drone 4 starts later and
    subscribes to 3: it hears nothing from 3 itself, so it takes the last state drone 2 holds,
    with the age drone 2 gives (30 s here), and sees 3 lost at its last position."""
    old = FakeClock(100.0)
    keeper = net.bus(2, clock=old)
    dead = net.bus(3)
    _connected(keeper, dead)
    keeper.subscribe_neighbours([3])
    sent = _publish_until(dead, keeper, _state(7.5))
    dead.close()
    wait_for(lambda: 3 not in keeper.alive_ids())
    old.t = 130.0  # drone 2 heard from 3 thirty seconds ago
    late_clock = FakeClock(500.0)
    late = net.bus(4, clock=late_clock)
    _connected(keeper, late)
    late.subscribe_neighbours([3])
    view = _arrived(late, 3) and late.snapshot().neighbours[3]
    assert view.state.pos_ned_m == sent.pos_ned_m and view.state.sender_id == 3
    assert view.received_s == pytest.approx(470.0) and view.age_s == pytest.approx(30.0)
    assert view.status == NeighbourStatus.LOST
    # Drone 2's own view is as true after answering (which first takes what waited in its ring:
    # states of drone 3 still in flight when it closed, taken now, at 130 on its clock, but judged
    # on their stamps), and asking again changes nothing.
    mine = keeper.snapshot().neighbours[3]
    assert mine.state.pos_ned_m == sent.pos_ned_m and mine.age_s == pytest.approx(30.0, abs=0.5)
    assert mine.status == NeighbourStatus.LOST
    late.subscribe_neighbours([])
    late.subscribe_neighbours([3])
    assert _arrived(late, 3).pos_ned_m == sent.pos_ned_m
    assert late.dropped() == {}


def test_a_live_drones_own_state_is_not_replaced_by_older_memory(net: Net) -> None:
    """Drone 1 publishes; drone 2 remembers it from long ago (its clock says 60 s); drone 4
    has 1's fresh state already: what 2 answers later is older and is not taken."""
    old = FakeClock(100.0)
    a, keeper = net.bus(1), net.bus(2, clock=old)
    _connected(a, keeper)
    keeper.subscribe_neighbours([1])
    _publish_until(a, keeper, _state(1.0))
    old.t = 160.0
    b = net.bus(4)
    _connected(a, b)
    wait_for(lambda: 2 in b.alive_ids())
    b.subscribe_neighbours([1])  # may take 2's 60 s old memory first, until 1's own state comes

    def live() -> bool:
        a.publish_state(_state(2.0))
        v = b.snapshot().neighbours[1]
        return v.state is not None and v.state.pos_ned_m[0] == 2.0
    wait_for(live)
    b._ask_seen([1])  # 2's answer (a 60 s old state at x = 1) arrives now
    time.sleep(0.5)
    view = b.snapshot().neighbours[1]
    assert view.state.pos_ned_m[0] == 2.0 and view.age_s < 1.0  # still its own, not 60 s old
    assert b.dropped() == {}  # skipped as older, not a drop


@pytest.mark.parametrize("attachment", [None, b"x", struct.pack("<d", -1.0), struct.pack("<d", math.nan),
                                        struct.pack("<d", 1e9)])
def test_an_answer_with_a_bad_age_is_dropped_and_counted(net: Net, attachment: bytes | None) -> None:
    b = net.bus(4)
    liar = net.raw()
    good = W.encode(_state(9.0), sender_id=3, boot_id=7, seq=1)

    def answer(query: zenoh.Query) -> None:
        query.reply("swarm/t/agent/5/seen/3", good, attachment=attachment)

    q = liar.declare_queryable("swarm/t/agent/5/seen/*", answer)
    try:
        time.sleep(0.3)
        b.subscribe_neighbours([3])
        wait_for(lambda: b.dropped().get("bad_seen_age", 0) >= 1)
        assert b.snapshot().neighbours[3].state is None
    finally:
        q.undeclare()


def test_invalid_own_message_is_refused_not_raised(net: Net) -> None:
    a = net.bus(1)
    assert a.publish_state(_state(math.nan)) is False
    assert a.dropped().get("encode_non_finite") == 1
    assert a.publish_health(HealthMsg(0, 0, 0.0, deadline_miss_ratio=0.01)) is True
    a.close()
    assert a.publish_state(_state(1.0)) is False  # closed: refused quietly


def test_coordinator_reference_and_mission_commands(net: Net) -> None:
    a = net.bus(1, watch_health=True)
    b = net.bus(2)
    coord = Coordinator(net.section(), SWARM, IDS)
    net.opened.append(coord)
    assert coord.wait_for_agents([1, 2], timeout_s=5.0) >= {1, 2}
    coord.publish_reference((10.0, -2.0), 6.0, 90.0, "line", 3.0, speed_m_s=1.0)  # once: not lost
    wait_for(lambda: a.latest_reference() is not None)
    ref = a.latest_reference()
    assert ref is not None and ref.shape == "line" and ref.centre_ned_m == (10.0, -2.0)
    coord.publish_mission_cmd("form", shape="wedge", spacing_m=4.0)
    coord.publish_mission_cmd("land", targets=[2])
    coord.publish_mission_cmd("move", centre_ned_m=(30, 0), speed_m_s=2.0)
    wait_for(lambda: a.latest_mission_cmd() is not None and a.latest_mission_cmd().cmd == "move")
    cmds = a.pop_mission_cmds()
    assert [c.cmd for c in cmds] == ["form", "move"]  # "land" was for drone 2 only; none lost in between
    assert a.pop_mission_cmds() == []
    wait_for(lambda: b.latest_mission_cmd() is not None and b.latest_mission_cmd().cmd == "move")
    assert "land" in [c.cmd for c in b.pop_mission_cmds()]
    with pytest.raises(W.WireError):
        coord.publish_mission_cmd("dance")
    # An older reference version never overrides a newer one.
    newest = coord.publish_reference((0.0, 0.0), 5.0, 0.0, "polygon", 4.0)
    wait_for(lambda: a.latest_reference().ref_version == newest.ref_version)
    assert newest.ref_version > ref.ref_version
    # The coordinator sees the swarm; the agent watching health sees the other drone's health.
    b.publish_health(HealthMsg(0, 0, 0.0, tick_rate_hz=100.0, pos_ned_m=(1.0, 2.0, -5.0)))
    wait_for(lambda: 2 in coord.health() and 2 in a.latest_health())
    assert a.latest_health()[2].msg.pos_ned_m == (1.0, 2.0, -5.0)
    b.publish_state(_state(2.0))
    wait_for(lambda: 2 in coord.states())


def test_a_message_from_a_non_coordinator_id_is_refused(net: Net) -> None:
    a = net.bus(1)
    raw = net.raw()
    payload = W.encode(W.MissionCmdMsg(3, 1, 0.0, "land"))  # a drone id pretending to command
    deadline = time.monotonic() + 5
    while a.dropped().get("unknown_id", 0) == 0 and time.monotonic() < deadline:
        raw.put(f"swarm/{SWARM}/cmd/mission", payload)
        time.sleep(0.02)
    assert a.dropped().get("unknown_id", 0) >= 1 and a.latest_mission_cmd() is None


def test_port_in_use_is_a_clear_bus_error(net: Net) -> None:
    from agent.swarm_bus import BusError
    a = net.bus(1)
    with pytest.raises(BusError, match="cannot open the Zenoh session"):
        SwarmBus(loopback_section(net.ports[0]), SWARM, 2, IDS, time.monotonic)
    assert a.alive_ids() == frozenset()


def test_concurrent_publishing_and_snapshots_stay_consistent(net: Net) -> None:
    """Two publishers at ~500 Hz while the loop snapshots: no errors, sequence never goes back."""
    import threading
    a, c, b = net.bus(1), net.bus(3), net.bus(2)
    wait_for(lambda: {1, 3} <= b.alive_ids())
    b.subscribe_neighbours([1, 3])
    _publish_until(a, b, _state(1.0))
    _publish_until(c, b, _state(3.0))
    stop = threading.Event()
    errors: list[BaseException] = []

    def pump(bus: SwarmBus, x: float) -> None:
        try:
            while not stop.is_set():
                assert bus.publish_state(_state(x))
                time.sleep(0.002)
        except BaseException as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=pump, args=(a, 1.0)), threading.Thread(target=pump, args=(c, 3.0))]
    for t in threads:
        t.start()
    last = {1: 0, 3: 0}
    deadline = time.monotonic() + 1.5
    snaps = 0
    while time.monotonic() < deadline:
        snap = b.snapshot()
        for i in (1, 3):
            st = snap.neighbours[i].state
            assert st is not None and st.sender_id == i and st.pos_ned_m[0] == float(i)
            assert st.seq >= last[i]
            last[i] = st.seq
        snaps += 1
        time.sleep(0.001)
    stop.set()
    for t in threads:
        t.join()
    assert not errors and snaps > 100
    assert last[1] > 50 and last[3] > 50
    assert sum(b.dropped().values()) == 0


@pytest.mark.parametrize("name", ["field-multicast-wlan0.json5", "field-peers.json5"])
def test_field_zenoh_configs_parse_and_keep_the_short_lease(name: str) -> None:
    """FIELD configs are only parsed here, never opened (no session, no multicast from a test)."""
    from pathlib import Path
    path = Path(__file__).resolve().parents[2] / "config" / "zenoh" / name
    assert "FIELD CONFIG" in path.read_text().splitlines()[0]
    cfg = build_zenoh_config(ZenohSection(config_file=str(path)))
    assert json.loads(cfg.get_json("transport/link/tx/lease")) == 1000
    assert json.loads(cfg.get_json("scouting/gossip/enabled")) is True
    multicast = json.loads(cfg.get_json("scouting/multicast"))
    if multicast["enabled"]:
        assert multicast["interface"] not in (None, "auto")  # always a NAMED interface
    else:
        assert json.loads(cfg.get_json("connect/endpoints"))  # explicit peers instead


@pytest.mark.parametrize("name", ["field-multicast-wlan0.json5", "field-peers.json5", "field-radio-wlan0.json5"])
def test_every_shipped_peer_config_admits_only_certified_peers_over_tls(name: str) -> None:
    """A host on the air without a certificate of the swarm's CA must be admitted to no session
    (docs/security.md): mutual TLS, and TLS links only (else a drone still dials a rogue's tcp/
    locator that scouting announced), on every endpoint the file names."""
    from pathlib import Path
    cfg = build_zenoh_config(ZenohSection(config_file=str(Path(__file__).resolve().parents[2] / "config" / "zenoh" / name)))
    assert json.loads(cfg.get_json("transport/link/protocols")) == ["tls"]
    tls = json.loads(cfg.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and tls["root_ca_certificate"]
    assert tls["listen_certificate"] == tls["connect_certificate"] and tls["connect_private_key"]
    endpoints = json.loads(cfg.get_json("listen/endpoints")) + json.loads(cfg.get_json("connect/endpoints"))
    assert endpoints and all(e.startswith("tls/") for e in endpoints), endpoints


def test_a_broken_json5_file_is_a_clear_error(tmp_path) -> None:  # type: ignore[no-untyped-def]
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'peer', lease: }")
    with pytest.raises(ValueError, match="zenoh refused the config"):
        build_zenoh_config(ZenohSection(config_file=str(bad)))


# ----------------------------------------------------------------------------- taking samples


class _Payload:
    def __init__(self, raw: bytes) -> None:
        self.raw = raw

    def to_bytes(self) -> bytes:
        return self.raw


class _Sample:
    def __init__(self, raw: bytes) -> None:
        self.payload = _Payload(raw)


class _Ring:
    """Stands in for Zenoh's RingChannel handler: samples in arrival order, taken oldest first."""

    def __init__(self, *payloads: bytes) -> None:
        self.samples = [_Sample(p) for p in payloads]

    def try_recv(self) -> _Sample | None:
        return self.samples.pop(0) if self.samples else None


def _nan_state(seq: int, boot: int) -> bytes:
    """A state that passes every byte-level check (its frame) but carries NaN: found only by decoding."""
    raw = bytearray(W.encode(_state(9.0), sender_id=1, boot_id=boot, seq=seq))
    struct.pack_into("<f", raw, W.HEADER_SIZE, math.nan)
    return bytes(raw)


def test_a_tick_takes_the_newest_good_state_and_garbage_behind_it_moves_nothing(net: Net) -> None:
    """The newest samples in a neighbour's ring are garbage: a frame-valid NaN with the highest
    sequence number possible, then bytes that are not ours. The good state before them is taken,
    both are counted, and the guard did not move: the real sender's next state is accepted."""
    b = net.bus(2)
    b.subscribe_neighbours([1])
    boot = 0xB007
    good = W.encode(_state(1.0), sender_id=1, boot_id=boot, seq=5)
    ring = _Ring(W.encode(_state(0.5), sender_id=1, boot_id=boot, seq=4), good, _nan_state(2**32 - 1, boot),
                 b"hello")
    b._take([(1, ring)])
    view = b.snapshot().neighbours[1]
    assert view.state is not None and view.state.seq == 5 and view.state.pos_ned_m[0] == 1.0
    assert b.dropped() == {"bad_magic": 1, "non_finite": 1}  # the superseded seq 4 is not a drop
    assert b.received()[0] == 2  # seq 5 taken, seq 4 superseded by it
    b._take([(1, _Ring(W.encode(_state(2.0), sender_id=1, boot_id=boot, seq=6)))])
    assert b.snapshot().neighbours[1].state.seq == 6  # the NaN's 2**32 - 1 never reached the guard
    # A ring of garbage only: the last good state stays, and every piece is counted.
    b._take([(1, _Ring(_nan_state(7, boot), b"SW\x05", b"SW\x04" + good[3:]))])
    assert b.snapshot().neighbours[1].state.seq == 6
    assert b.dropped() == {"bad_magic": 1, "non_finite": 2, "truncated": 1, "bad_version": 1}
    rx = b.traffic()["rx"]["state"]
    assert rx["messages"] == 8 and rx["bytes"] == 3 * 119 + len(_nan_state(7, boot)) * 2 + 5 + 3 + 119


def test_garbage_on_the_key_never_hides_the_last_good_state_over_zenoh(net: Net) -> None:
    a, b = net.bus(1), net.bus(2)
    raw = net.raw()
    _connected(a, b)
    b.subscribe_neighbours([1])
    first = _publish_until(a, b, _state(1.0))
    time.sleep(0.3)  # a's states still in flight: taken now, so none is newer than the garbage below
    b.snapshot()  # (a newer good state would supersede them: superseded samples are only frame-checked)
    for _ in range(5):
        raw.put(state_key(SWARM, 1), _nan_state(2**32 - 1, a.boot_id))  # newer, hostile, same boot
    wait_for(lambda: _dropped(b).get("non_finite", 0) >= 5)
    held = b.snapshot().neighbours[1].state
    assert held.pos_ned_m[0] == 1.0 and first.seq <= held.seq <= a._seq[W.MsgType.STATE]  # a real one of a's
    got = _publish_until(a, b, _state(3.0)) and _arrived(b, 1, lambda m: m.pos_ned_m[0] == 3.0)
    assert got.seq > first.seq and b.dropped().get("replayed", 0) == 0  # the real drone is not locked out


def test_bytes_and_messages_are_counted_per_kind(net: Net) -> None:
    a, b = net.bus(1), net.bus(2, watch_health=True)
    _connected(a, b)
    b.subscribe_neighbours([1])
    _publish_until(a, b, _state(1.0))
    sent_states = a.traffic()["tx"]["state"]["messages"]
    assert a.publish_health(HealthMsg(0, 0, 0.0, tick_rate_hz=50.0))
    wait_for(lambda: 1 in b.latest_health())
    t_a, t_b = a.traffic(), b.traffic()
    assert t_a["tx"]["state"] == {"messages": sent_states, "bytes": 119 * sent_states}
    assert t_a["tx"]["health"] == {"messages": 1, "bytes": 129}
    assert t_b["rx"]["health"] == {"messages": 1, "bytes": 129}
    assert 1 <= t_b["rx"]["state"]["messages"] <= sent_states and t_b["rx"]["state"]["bytes"] % 119 == 0
    assert t_b["tx"]["state"]["messages"] == 0 and t_a["window_s"] > 0.0
    assert t_b["arrival_age_ms"]["raw"]["n"] >= 1 and 0.0 <= t_b["arrival_age_ms"]["judged"]["max"] < 1e3
    # what the radio carried per sender (the radio watch's input), as many as the taken rx count
    newest = b.snapshot().neighbours[1].state  # (takes what arrived since)
    assert b.arrivals_by_sender() == {1: (b.traffic()["rx"]["state"]["messages"], a.boot_id, newest.seq)}
    counters = bus_radio_counters(a, 5.0)
    assert (counters.sent, counters.refused) == (sent_states, 0)  # Zenoh: every put taken


# ----------------------------------------------------------------------------- honest age


class _Sender:
    """A raw Zenoh session publishing drone 1's states with stamps from its own clock: the
    receiver's injected clock plus a skew, so the test says exactly when each state was sent."""

    def __init__(self, net: Net, clock: FakeClock, skew_s: float, boot: int = 0xA1) -> None:
        self.session, self.clock, self.skew_s, self.boot, self.seq = net.raw(), clock, skew_s, boot, 0
        self.token = self.session.liveliness().declare_token(f"swarm/{SWARM}/agent/1/alive")

    def put(self, x: float, sent_at: float | None = None) -> bytes:
        self.seq += 1
        stamp = (self.clock.t if sent_at is None else sent_at) + self.skew_s
        raw = W.encode(_state(x, stamp_s=stamp), sender_id=1, boot_id=self.boot, seq=self.seq)
        self.session.put(state_key(SWARM, 1), raw)
        return raw


def _until_taken(bus: SwarmBus, x: float, put: Callable[[], object] | None = None) -> None:
    """Wait (re-putting if asked) until the receiver's slot holds the state at x."""
    def check() -> bool:
        if put is not None:
            put()
        time.sleep(0.01)
        v = bus.snapshot(bus._clock()).neighbours[1]
        return v.state is not None and v.state.pos_ned_m[0] == x
    wait_for(check, timeout_s=10.0)


@pytest.mark.parametrize("skew_s", [0.0, 1000.0, -1000.0])
def test_a_state_held_back_in_a_queue_is_judged_by_its_stamp(net: Net, skew_s: float) -> None:
    """Sender clock 1000 s off either way: judged right. A state held 2 s (0.5 s) before it
    arrives is lost (stale) on arrival, though its receipt age is 0."""
    clock = FakeClock(100.0)
    b = net.bus(2, clock=clock, neighbours=NeighboursSection(stale_after_s=0.15, lost_after_s=1.0))
    b.subscribe_neighbours([1])
    tx = _Sender(net, clock, skew_s)
    wait_for(lambda: 1 in b.alive_ids())
    _until_taken(b, 1.0, lambda: tx.put(1.0))  # on time: fixes the offset (skew + ~0 transit)
    v = b.snapshot(clock.t).neighbours[1]
    assert v.status == NeighbourStatus.FRESH and v.age_s == 0.0 and v.raw_age_s == pytest.approx(-skew_s)
    for held_s, want in ((0.5, NeighbourStatus.STALE), (2.0, NeighbourStatus.LOST)):
        sent = clock.t
        tx.put(2.0 + held_s, sent_at=sent)
        clock.t = sent + held_s  # it comes out of the queue held_s later
        _until_taken(b, 2.0 + held_s)
        v = b.snapshot(clock.t).neighbours[1]
        assert v.receipt_age_s == 0.0 and v.received_s == clock.t
        assert v.age_s == pytest.approx(held_s, abs=1e-6) and v.status == want
        assert v.raw_age_s == pytest.approx(held_s - skew_s, abs=1e-6)
    # On time again: fresh at once (the offset did not move).
    _until_taken(b, 5.0, lambda: tx.put(5.0))
    assert b.snapshot(clock.t).neighbours[1].status == NeighbourStatus.FRESH


def test_a_restarted_sender_gets_a_fresh_offset(net: Net) -> None:
    clock = FakeClock(100.0)
    b = net.bus(2, clock=clock)
    b.subscribe_neighbours([1])
    old = _Sender(net, clock, 1000.0, boot=0xA1)
    wait_for(lambda: 1 in b.alive_ids())
    _until_taken(b, 1.0, lambda: old.put(1.0))
    # The agent restarts: a new boot id, and a clock far behind the old one (another computer).
    new = _Sender(net, clock, -5000.0, boot=0xB2)
    clock.t += 0.5
    _until_taken(b, 2.0, lambda: new.put(2.0))
    v = b.snapshot(clock.t).neighbours[1]
    assert v.state.boot_id == 0xB2 and v.status == NeighbourStatus.FRESH and v.age_s == 0.0


def test_a_token_that_flaps_while_states_arrive_is_not_a_loss_and_a_silent_one_is(net: Net) -> None:
    clock = FakeClock(100.0)
    b = net.bus(2, clock=clock, neighbours=NeighboursSection(stale_after_s=5.0, lost_after_s=10.0))
    b.subscribe_neighbours([1])
    tx = _Sender(net, clock, 3.0)
    wait_for(lambda: 1 in b.alive_ids())
    _until_taken(b, 1.0, lambda: tx.put(1.0))
    tx.token.undeclare()
    wait_for(lambda: 1 not in b.alive_ids())
    # Its token went after its last state: stale at once, lost LIVELINESS_GRACE_S later...
    assert b.snapshot(clock.t).neighbours[1].status == NeighbourStatus.STALE
    clock.t += 0.05
    assert b.snapshot(clock.t).neighbours[1].status == NeighbourStatus.STALE
    clock.t += 0.06
    assert b.snapshot(clock.t).neighbours[1].status == NeighbourStatus.LOST
    # ... unless a state it sent after its token went arrives: it lives, the token flapped.
    _until_taken(b, 2.0, lambda: tx.put(2.0))
    v = b.snapshot(clock.t).neighbours[1]
    assert v.status == NeighbourStatus.FRESH and v.alive is False
    clock.t += 1.0
    assert b.snapshot(clock.t).neighbours[1].status == NeighbourStatus.FRESH  # its data decides now


# ----------------------------------------------------------------------------- the multicast state channel


def _udp() -> tuple["socket.socket", tuple[str, int]]:
    import socket
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    return sock, sock.getsockname()


class _Group:
    """Stands in for the multicast group between two buses (no multicast in the root namespace):
    each bus's channel runs over a loopback socket that sends to the other's."""

    def __init__(self) -> None:
        self.a, self.a_addr = _udp()
        self.b, self.b_addr = _udp()

    def factory(self, which: str):  # type: ignore[no-untyped-def]
        from agent.mcast_channel import MulticastChannel
        sock, dest = (self.a, self.b_addr) if which == "a" else (self.b, self.a_addr)
        return lambda on_datagram, clock: MulticastChannel.over_socket(sock, dest, on_datagram=on_datagram, clock=clock)


def test_states_and_health_go_on_the_multicast_channel_and_liveliness_stays_on_zenoh(net: Net) -> None:
    group = _Group()
    clock = FakeClock(100.0)
    a = net.bus(1, channel_factory=group.factory("a"))
    b = net.bus(2, clock=clock, watch_health=True, channel_factory=group.factory("b"))
    _connected(a, b)  # the tokens, over Zenoh
    assert a.multicast and a._state_pub is None and a._health_pub is None  # nothing of it on Zenoh
    b.subscribe_neighbours([1])
    assert b.subscribed_ids() == {1} and not hasattr(b._subs[1], "key_expr")  # a ring of datagrams
    sent = _state(3.5)
    assert a.publish_state(sent)
    # in its ring, or already taken (answering its own `seen` query, b takes its rings first)
    wait_for(lambda: len(b._subs[1]._items) >= 1 or 1 in b._slots)
    clock.t = 100.25  # the tick that takes it comes a quarter second after it arrived
    view = b.snapshot(clock.t).neighbours[1]
    assert view.state == W.quantise_state(replace(sent, sender_id=1, seq=1, boot_id=a.boot_id))
    assert view.received_s == 100.0 and view.receipt_age_s == pytest.approx(0.25)  # its own receipt time
    assert view.age_s == pytest.approx(0.25) and view.status == NeighbourStatus.STALE
    assert a.publish_health(HealthMsg(0, 0, 0.0, tick_rate_hz=50.0, pos_ned_m=(1.0, 2.0, -5.0)))
    wait_for(lambda: 1 in b.latest_health())
    assert b.latest_health()[1].msg.pos_ned_m == (1.0, 2.0, -5.0)
    t_a, t_b = a.traffic(), b.traffic()
    assert t_a["tx"]["state"] == {"messages": 1, "bytes": 119} and t_a["tx"]["health"] == {"messages": 1, "bytes": 129}
    assert t_a["multicast"]["sent"] == 2 and t_a["multicast"]["sent_bytes"] == 248
    assert t_b["rx"]["state"] == {"messages": 1, "bytes": 119} and t_b["rx"]["health"]["messages"] == 1
    assert b.dropped() == {}
    a.close()  # its token goes over Zenoh: stale at once, lost LIVELINESS_GRACE_S later
    wait_for(lambda: 1 not in b.alive_ids())
    clock.t += 0.2
    assert b.snapshot(clock.t).neighbours[1].status == NeighbourStatus.LOST


def test_what_is_not_ours_on_the_group_is_refused_or_left_and_a_good_state_still_comes_through(net: Net) -> None:
    group = _Group()
    b = net.bus(2, channel_factory=group.factory("b"))
    b.subscribe_neighbours([1])
    import socket
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        v4 = bytearray(W.encode(_state(1.0), sender_id=1, boot_id=7, seq=1))
        v4[2] = 4
        garbage = [
            (b"hello", "bad_magic"),
            (bytes(v4), "bad_version"),  # a state of drone 1 in the old version: taken by the tick, refused
            # commands never travel on the group: a drone's reference is refused for its type ...
            (W.encode(W.ReferenceMsg(1, 1, 0.0, 5, (0.0, 0.0), 5.0, 0.0, "line", 3.0), boot_id=7), "wrong_type"),
            (W.encode(_state(1.0), sender_id=9, boot_id=7, seq=1), "unknown_id"),
        ]
        for payload, _ in garbage:
            raw.sendto(payload, group.b_addr)
        raw.sendto(W.encode(_state(3.0), sender_id=3, boot_id=7, seq=1), group.b_addr)  # not subscribed to: left
        # ... and the coordinator's (sender 0) is not a drone's
        raw.sendto(W.encode(W.MissionCmdMsg(0, 1, 0.0, "land"), boot_id=7), group.b_addr)
        wait_for(lambda: sum(_dropped(b).values()) >= len(garbage) + 1)
        assert b.dropped() == {"bad_magic": 1, "bad_version": 1, "wrong_type": 1, "unknown_id": 2}
        assert 3 not in b.snapshot().neighbours and b.received()[0] == 0
        good = W.encode(_state(2.0), sender_id=1, boot_id=7, seq=2)
        raw.sendto(good, group.b_addr)
        got = _arrived(b, 1)
        assert got.seq == 2 and got.pos_ned_m[0] == 2.0
        rx = b.traffic()["rx"]
        assert rx["other"]["messages"] == 3 and rx["state"]["messages"] == 4  # v4, 9's, 3's, the good one
    finally:
        raw.close()


def test_a_coordinator_watches_states_and_health_on_the_group_and_commands_on_zenoh(net: Net) -> None:
    group = _Group()
    a = net.bus(1, channel_factory=group.factory("a"))
    coord = Coordinator(net.section(), SWARM, IDS, channel_factory=group.factory("b"))
    net.opened.append(coord)
    assert coord.wait_for_agents([1], timeout_s=5.0) >= {1}
    assert a.publish_state(_state(4.0)) and a.publish_health(HealthMsg(0, 0, 0.0, tick_rate_hz=50.0))
    wait_for(lambda: 1 in coord.states() and 1 in coord.health())
    assert coord.states()[1].msg.pos_ned_m[0] == 4.0 and coord.traffic()["rx"]["state"]["messages"] == 1
    coord.publish_mission_cmd("hold")  # over Zenoh
    wait_for(lambda: a.latest_mission_cmd() is not None)
    assert coord.traffic()["tx"]["cmd"]["messages"] == 1 and coord.traffic()["multicast"]["sent"] == 0


def test_with_a_command_key_only_tagged_commands_count_and_they_also_come_on_the_group(net: Net) -> None:
    """swarm.command_key_file: the coordinator tags its commands and puts them on the group (one
    datagram, never behind a stalled TCP stream); a drone takes them from there or from Zenoh,
    and refuses an untagged, wrongly tagged, replayed or stale one (agent.msg_auth)."""
    import socket
    from agent.msg_auth import sign_command

    key = bytes(range(32))
    group = _Group()
    a = net.bus(1, channel_factory=group.factory("a"), command_key=key)
    coord = Coordinator(net.section(), SWARM, IDS, channel_factory=group.factory("b"), command_key=key)
    net.opened.append(coord)
    assert coord.wait_for_agents([1], timeout_s=5.0) >= {1}
    sent = coord.publish_mission_cmd("hold")
    wait_for(lambda: a.latest_mission_cmd() is not None)
    assert a.latest_mission_cmd().cmd == "hold" and coord.traffic()["multicast"]["sent"] == 1  # on the group
    raw_zenoh = net.raw()
    rogue = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        land = W.encode(W.MissionCmdMsg(0, 99, 0.0, "land"), boot_id=coord.boot_id)
        rogue.sendto(land, group.a_addr)  # untagged, on the group ...
        rogue.sendto(sign_command(land, bytes(32), SWARM, time.time_ns() // 1_000_000), group.a_addr)  # another key
        old = sign_command(land, key, SWARM, time.time_ns() // 1_000_000 - 120_000)  # recorded 2 minutes ago
        rogue.sendto(old, group.a_addr)
        wait_for(lambda: _dropped(a).get("unauthenticated", 0) >= 2 and _dropped(a).get("stale_command", 0) >= 1)
        # ... and on Zenoh (put until the raw session's route is up)
        wait_for(lambda: raw_zenoh.put(f"swarm/{SWARM}/cmd/mission", land) or _dropped(a).get("unauthenticated", 0) >= 3)
        # the coordinator's own datagram, replayed at once: the sequence guard refuses it
        replay = sign_command(W.encode(replace(sent, seq=0), sender_id=0, boot_id=coord.boot_id, seq=1), key, SWARM,
                              time.time_ns() // 1_000_000)
        rogue.sendto(replay, group.a_addr)
        wait_for(lambda: _dropped(a).get("replayed", 0) >= 1)
        assert a.latest_mission_cmd().cmd == "hold"  # no rogue land ever acted
        coord.publish_mission_cmd("resume")
        wait_for(lambda: a.latest_mission_cmd().cmd == "resume")  # the real coordinator still does
    finally:
        rogue.close()


def test_on_the_group_every_arrival_counts_as_heard_though_no_tick_took_it(net: Net) -> None:
    """A drone on the ground takes no states (its ticks do not plan), so a neighbour's datagrams
    overflow its ring; the radio watch must still see them as heard, not as a radio that lost
    most of them (a clean lab flight logged RADIO DEGRADED at 6-9 % at every take-off)."""
    from agent.swarm_bus import STATE_RING
    group = _Group()
    a = net.bus(1, channel_factory=group.factory("a"))
    b = net.bus(2, channel_factory=group.factory("b"))
    _connected(a, b)
    b.subscribe_neighbours([1])
    sent = 3 * STATE_RING
    for k in range(sent):
        assert a.publish_state(_state(float(k)))
    ring = b._subs[1]
    wait_for(lambda: ring._appended >= sent)  # all arrived; the ring keeps the newest STATE_RING
    assert len(ring._items) == STATE_RING
    newest = _arrived(b, 1, lambda m: m.pos_ned_m[0] == float(sent - 1))
    assert b.arrivals_by_sender()[1] == (sent, a.boot_id, newest.seq)  # all heard, as its seq says


def _datagram_ring_bus(n: Net) -> tuple[SwarmBus, object]:
    """A bus subscribed to drone 1 whose ring is fed by the test, (payload, receipt) as the state group's."""
    from agent.swarm_bus import _DatagramRing

    b = n.bus(2)
    b.subscribe_neighbours([1])
    ring = _DatagramRing()
    with b._subs_lock:
        b._subs[1].undeclare()
        b._subs[1] = ring
        b._sub_list = tuple(sorted(b._subs.items()))
    return b, ring


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(st.floats(0.001, 0.5), st.floats(0.0, 0.3), st.integers(1, 3)), min_size=1, max_size=10))
def test_a_neighbours_sent_time_is_its_stamp_plus_the_offset_estimate_after_every_take(steps) -> None:
    """What a snapshot reads from the slot (kept by the take) is what it computed every tick before:
    stamp + the sender's offset estimate as it is now, never after the receipt."""
    n = Net()
    try:
        b, ring = _datagram_ring_bus(n)
        t, seq, receipt = 100.0, 0, 0.0
        for gap, transit, burst in steps:
            for _ in range(burst):
                t += gap / burst
                seq += 1
                receipt = max(receipt, t + transit)  # a receiver's clock does not go back
                ring.append((W.encode(_state(1.0, stamp_s=t), sender_id=1, boot_id=7, seq=seq), receipt))
            b._take([(1, ring)])
            slot = b._slots[1]
            offset = b._offsets.offset_s(1, 7)
            assert slot.msg.seq == seq and slot.received_s == receipt
            assert slot.sent_s == min(slot.received_s, slot.msg.stamp_s + offset)
            view = b.snapshot(now_s=t + 1.0).neighbours[1]
            assert view.age_s == t + 1.0 - slot.sent_s and view.receipt_age_s == t + 1.0 - slot.received_s
    finally:
        n.close()


def test_an_answer_from_memory_that_stays_is_judged_with_the_offset_as_it_is_now() -> None:
    from agent.swarm_bus import _Slot

    n = Net()
    try:
        b, ring = _datagram_ring_bus(n)
        ring.append((W.encode(_state(1.0, stamp_s=10.0), sender_id=1, boot_id=7, seq=1), 10.5))
        b._take([(1, ring)])
        assert b._slots[1].sent_s == 10.5  # its own transit is the only estimate yet
        remembered = W.decode(1, W.encode(_state(3.0, stamp_s=12.0), sender_id=1, boot_id=7, seq=9), IDS)
        b._slots[1] = _Slot(remembered, 20.0, None, 12.5)  # newer than what the take brings next
        ring.append((W.encode(_state(2.0, stamp_s=11.0), sender_id=1, boot_id=7, seq=2), 11.1))
        b._take([(1, ring)])
        slot = b._slots[1]
        assert slot.msg is remembered and slot.received_s == 20.0  # the newer answer stays
        assert b._offsets.offset_s(1, 7) == pytest.approx(0.1)
        assert slot.sent_s == pytest.approx(12.1)  # 12.0 + the offset as it is now
        assert b.snapshot(now_s=21.0).neighbours[1].age_s == pytest.approx(8.9)
    finally:
        n.close()
