"""sd_notify over a real AF_UNIX datagram socket, and the watchdog gate under an injected clock."""

from __future__ import annotations

import os
import socket
import uuid

import pytest
from hypothesis import given, settings, strategies as st

from agent.sd_notify import (
    Notifier,
    WatchdogGate,
    WatchdogPolicy,
    notify_socket_address,
    watchdog_interval_s,
)


def _recv_all(sock: socket.socket) -> list[dict[str, str]]:
    out = []
    sock.setblocking(False)
    while True:
        try:
            data = sock.recv(4096)
        except BlockingIOError:
            return out
        out.append(dict(line.split("=", 1) for line in data.decode().split("\n")))


@pytest.fixture
def path_socket(tmp_path):
    path = str(tmp_path / "notify.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(path)
    yield path, s
    s.close()


def test_ready_status_stopping_watchdog_arrive_in_order(path_socket):
    path, server = path_socket
    n = Notifier({"NOTIFY_SOCKET": path})
    assert n.enabled
    assert n.ready(status="fc link up, zenoh up")
    assert n.status("mode=hold neighbours=4")
    assert n.watchdog()
    assert n.extend_timeout(30.0)
    assert n.stopping()
    msgs = _recv_all(server)
    assert msgs[0]["READY"] == "1" and msgs[0]["MAINPID"] == str(os.getpid())
    assert msgs[0]["STATUS"] == "fc link up, zenoh up"
    assert msgs[1] == {"STATUS": "mode=hold neighbours=4"}
    assert msgs[2] == {"WATCHDOG": "1"}
    assert msgs[3] == {"EXTEND_TIMEOUT_USEC": "30000000"}
    assert msgs[4] == {"STOPPING": "1"}
    assert n.sent_count == 5 and n.error_count == 0
    n.close()


def test_abstract_namespace_socket():
    name = f"swarm-test-{uuid.uuid4().hex}"
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(b"\0" + name.encode())
    try:
        n = Notifier({"NOTIFY_SOCKET": "@" + name})
        assert n.watchdog()
        assert _recv_all(server) == [{"WATCHDOG": "1"}]
    finally:
        server.close()


def test_newline_in_status_cannot_inject_a_field(path_socket):
    path, server = path_socket
    Notifier({"NOTIFY_SOCKET": path}).status("bad\nREADY=1")
    (msg,) = _recv_all(server)
    assert msg == {"STATUS": "bad READY=1"}


def test_unset_socket_is_a_noop():
    n = Notifier({})
    assert not n.enabled
    assert n.ready() is False and n.watchdog() is False
    assert n.sent_count == 0 and n.error_count == 0


def test_missing_socket_is_counted_not_raised(tmp_path):
    n = Notifier({"NOTIFY_SOCKET": str(tmp_path / "nobody-listens")})
    assert n.ready() is False
    assert n.error_count == 1 and "FileNotFoundError" in (n.last_error or "")


@pytest.mark.parametrize("value,expected", [(None, None), ("", None), ("rel/path", None),
                                            ("/run/x", "/run/x"), ("@abc", b"\0abc")])
def test_notify_socket_address(value, expected):
    assert notify_socket_address(value) == expected


def test_watchdog_interval_from_env():
    assert watchdog_interval_s({}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "2000000"}) == 2.0
    assert watchdog_interval_s({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "123"}, pid=123) == 2.0
    assert watchdog_interval_s({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "124"}, pid=123) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "junk"}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "0"}) is None


# ---- WatchdogGate: deterministic, injected time -------------------------------------------------

PERIOD = 0.01  # 100 Hz loop


def _policy() -> WatchdogPolicy:
    return WatchdogPolicy.for_watchdog(watchdog_s=2.0, tick_period_s=PERIOD)


def test_policy_defaults_from_watchdog_sec():
    p = _policy()
    assert p.ping_interval_s == 1.0
    assert p.stall_after_s == pytest.approx(0.2)
    assert p.window_ticks == 100


def test_gate_pings_at_half_the_watchdog_while_healthy():
    gate = WatchdogGate(_policy())
    pings = [i * PERIOD for i in range(500) if gate.feed(i * PERIOD, on_time=True)]
    assert pings == pytest.approx([0.0, 1.0, 2.0, 3.0, 4.0])


def test_gate_stops_when_loop_stalls_and_resumes_after():
    gate = WatchdogGate(_policy())
    t = 0.0
    for _ in range(150):
        gate.feed(t, True)
        t += PERIOD
    # the loop hangs: a side task polls, and must not cover for it
    stall_start = t
    polled = [gate.poll(stall_start + k * 0.1) for k in range(1, 40)]
    assert not any(p for k, p in enumerate(polled, 1) if k * 0.1 > 0.2)
    assert gate.withheld > 0
    # the loop comes back: pings resume at once
    assert gate.feed(stall_start + 5.0, True) is True


def test_gate_withholds_when_most_ticks_miss_deadline():
    gate = WatchdogGate(_policy())
    t, sent = 0.0, []
    for i in range(400):
        on_time = i < 100 or i % 10 == 0  # from tick 100 on, 9 of 10 ticks overrun (starved)
        if gate.feed(t, on_time):
            sent.append(t)
        t += PERIOD
    assert sent[0] == 0.0
    assert all(s < 1.5 for s in sent), sent  # no ping once the window is mostly misses


def test_gate_tolerates_some_deadline_misses():
    gate = WatchdogGate(_policy())
    sent = [i * PERIOD for i in range(400) if gate.feed(i * PERIOD, on_time=i % 2 == 0)]  # half overrun
    assert sent == pytest.approx([0.0, 1.0, 2.0, 3.0])


def test_gate_no_tick_no_ping():
    gate = WatchdogGate(_policy())
    assert gate.poll(0.0) is False and gate.poll(10.0) is False


@settings(deadline=None)  # pure and fast; no wall-clock deadline on a loaded machine
@given(st.lists(st.tuples(st.floats(0.0, 0.5), st.booleans()), min_size=1, max_size=300))
def test_gate_never_pings_after_a_gap_or_faster_than_interval(steps):
    policy = WatchdogPolicy(ping_interval_s=0.3, stall_after_s=0.1, window_ticks=10, max_missed_fraction=0.5)
    gate = WatchdogGate(policy)
    t, last_ping, window = 0.0, None, []
    for dt, on_time in steps:
        t += dt
        window = (window + [on_time])[-10:]
        if gate.feed(t, on_time):
            assert last_ping is None or t - last_ping >= 0.3 - 1e-12
            assert window.count(False) <= 0.5 * len(window)
            last_ping = t
        # a poll beyond stall_after_s since the last tick is always refused
        assert gate.poll(t + 0.1 + 1e-6) is False


# ---- SystemdWatchdog: what the runtime calls once per tick ---------------------------------------

class _Timing:
    def __init__(self, missed: bool) -> None:
        self.deadline_missed = missed


def test_systemd_watchdog_sends_over_the_socket_and_stops_on_stall(path_socket):
    from agent.sd_notify import SystemdWatchdog

    path, server = path_socket
    now = [0.0]
    env = {"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())}
    wd = SystemdWatchdog.from_env(Notifier(env), clock=lambda: now[0], tick_period_s=PERIOD, environ=env)
    assert wd is not None
    sent = 0
    for i in range(300):  # 3 s of healthy ticks -> pings at 0, 1, 2 s
        now[0] = i * PERIOD
        sent += wd.tick(_Timing(False))
    assert sent == 3 and _recv_all(server) == [{"WATCHDOG": "1"}] * 3
    last_tick_s = now[0]
    for k in range(1, 30):  # the loop stalls; a side task keeps polling
        now[0] = last_tick_s + k * 0.1
        if wd.poll():
            assert now[0] - last_tick_s <= wd.gate.policy.stall_after_s  # only within the stall allowance
    assert len(_recv_all(server)) <= 1
    assert wd.gate.withheld > 0


def test_systemd_watchdog_absent_without_env():
    from agent.sd_notify import SystemdWatchdog

    assert SystemdWatchdog.from_env(Notifier({}), clock=lambda: 0.0, tick_period_s=0.01, environ={}) is None
    env = {"NOTIFY_SOCKET": "/run/x"}
    assert SystemdWatchdog.from_env(Notifier(env), clock=lambda: 0.0, tick_period_s=0.01, environ=env) is None


def test_systemd_watchdog_caller_verdict_overrides_deadline(path_socket):
    """On-time ticks that only hold because the compute worker is stuck: the caller says unhealthy."""
    from agent.sd_notify import SystemdWatchdog

    path, server = path_socket
    now = [0.0]
    env = {"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000"}
    wd = SystemdWatchdog.from_env(Notifier(env), clock=lambda: now[0], tick_period_s=PERIOD, environ=env)
    assert wd is not None
    sent = []
    for i in range(400):
        now[0] = i * PERIOD
        stuck = i >= 100  # from 1 s on, the worker never returns; ticks stay on time (holding)
        if wd.tick(_Timing(False), healthy=not stuck):
            sent.append(now[0])
    assert sent[0] == 0.0 and all(t < 2.0 for t in sent), sent  # pings stop within the window
