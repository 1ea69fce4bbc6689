"""agent.mcast_channel without a network: argument checks, counters, the send and callback guards.

A real channel joins a group on a real interface, which these tests never do (no multicast in the
root namespace): the channel's I/O loop runs over a loopback UDP socket that sends to itself
(`MulticastChannel.over_socket`), or a socket whose sendto fails the way the kernel does. The
multicast itself is tested in tests/net/test_mcast_channel_netns.py, inside namespaces.
"""

from __future__ import annotations

import errno
import logging
import re
import socket
import struct
import threading
import time
from pathlib import Path
from typing import Any, Callable

import pytest

from agent import mcast_channel as M
from agent.config import ConfigError, load_config_text
from agent.mcast_channel import MulticastChannel, check_channel_args


class FakeClock:
    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


class Inbox:
    """on_datagram that records, and can be told to raise for some payloads."""

    def __init__(self, raise_on: bytes | None = None) -> None:
        self.got: list[tuple[bytes, float]] = []
        self.raise_on = raise_on
        self.cond = threading.Condition()

    def __call__(self, payload: bytes, receipt_s: float) -> None:
        if self.raise_on is not None and payload.startswith(self.raise_on):
            raise RuntimeError("a bug in the callback")
        with self.cond:
            self.got.append((payload, receipt_s))
            self.cond.notify_all()

    def wait_for(self, n: int, timeout_s: float = 10.0) -> list[tuple[bytes, float]]:
        with self.cond:
            assert self.cond.wait_for(lambda: len(self.got) >= n, timeout_s), f"{len(self.got)} of {n} arrived"
            return list(self.got)


def _loopback_socket() -> tuple[socket.socket, tuple[str, int]]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    return sock, sock.getsockname()


def _channel(on_datagram: Callable[[bytes, float], None], clock: Callable[[], float] = time.monotonic,
             sock: Any = None, max_datagram: int = 1400) -> MulticastChannel:
    real, dest = _loopback_socket()
    return MulticastChannel.over_socket(sock(real) if sock else real, dest, on_datagram=on_datagram,
                                        clock=clock, max_datagram=max_datagram)


class FailingSocket:
    """A loopback socket whose sendto raises the errnos it is given, in order, then works."""

    def __init__(self, real: socket.socket) -> None:
        self.real = real
        self.errors: list[int] = []
        self.sendto_calls = 0
        self.errqueue_reads = 0

    def sendto(self, payload: bytes, dest: tuple[str, int]) -> int:
        self.sendto_calls += 1
        if self.errors:
            code = self.errors.pop(0)
            raise OSError(code, errno.errorcode[code])
        return self.real.sendto(payload, dest)

    def recvmsg(self, bufsize: int, ancbufsize: int, flags: int) -> Any:
        assert flags & M._MSG_ERRQUEUE
        self.errqueue_reads += 1
        return self.real.recvmsg(bufsize, ancbufsize, flags)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.real, name)


# ----------------------------------------------------------------------------- arguments


@pytest.fixture()
def no_socket(monkeypatch: pytest.MonkeyPatch) -> None:
    """Any socket the channel opens fails the test: bad arguments are refused before that."""

    def refuse(*_: object, **__: object) -> None:
        raise AssertionError("a socket was opened for refused arguments")

    monkeypatch.setattr(M.socket, "socket", refuse)


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"group": "10.0.0.1"}, "group"),
    ({"group": "240.0.0.1"}, "group"),
    ({"group": "239.1.2"}, "group"),
    ({"group": "ff02::1"}, "group"),
    ({"port": 0}, "port"),
    ({"port": 65536}, "port"),
    ({"port": True}, "port"),
    ({"ttl": 0}, "ttl"),
    ({"ttl": 256}, "ttl"),
    ({"max_datagram": 0}, "max_datagram"),
    ({"max_datagram": 70000}, "max_datagram"),
    ({"interface": ""}, "interface"),
    ({"interface": "nosuch-if0"}, "interface"),
])
def test_bad_arguments_are_refused_naming_the_field(no_socket: None, kwargs: dict[str, Any], field: str) -> None:
    args: dict[str, Any] = {"group": "224.0.0.225", "port": 7449, "interface": "nosuch-if0", "ttl": 1,
                            "max_datagram": 1400}
    if field != "interface":
        args["interface"] = "lo"  # exists everywhere; never joined, the check refuses first
    args.update(kwargs)
    with pytest.raises(ValueError, match=rf"^{field}: "):
        MulticastChannel(args.pop("group"), args.pop("port"), args.pop("interface"), **args,
                         on_datagram=lambda p, t: None, clock=time.monotonic)


def test_check_channel_args_returns_the_interface_index() -> None:
    assert check_channel_args("224.0.0.225", 7449, "lo", 1, 1400) == socket.if_nametoindex("lo")
    assert check_channel_args("239.255.0.1", 1, "lo", 255, 65507) == socket.if_nametoindex("lo")


# ----------------------------------------------------------------------------- send, receive, counters


def test_every_datagram_sent_is_received_once_with_the_clock_at_receipt() -> None:
    inbox, clock = Inbox(), FakeClock(42.5)
    ch = _channel(inbox, clock)
    try:
        payloads = [bytes([i]) * (10 + i) for i in range(20)]
        assert all(ch.send(p) for p in payloads)
        got = inbox.wait_for(20)
        assert [p for p, _ in got] == payloads
        assert {t for _, t in got} == {42.5}
        c = ch.counters()
        assert (c.sent, c.sent_bytes) == (20, sum(map(len, payloads)))
        assert (c.received, c.received_bytes) == (20, sum(map(len, payloads)))
        assert c.send_errors == {} and c.oversize_refused == 0 and c.callback_errors == 0
    finally:
        ch.close()


def test_oversize_is_refused_before_the_socket_and_counted() -> None:
    inbox = Inbox()
    ch = _channel(inbox, sock=FailingSocket, max_datagram=100)
    try:
        assert ch.send(b"x" * 101) is False
        assert ch._sock.sendto_calls == 0
        assert ch.send(b"x" * 100) is True
        inbox.wait_for(1)
        c = ch.counters()
        assert (c.oversize_refused, c.sent, c.sent_bytes, c.send_errors) == (1, 1, 100, {})
    finally:
        ch.close()


def test_send_errors_are_counted_by_errno_and_the_next_send_works(caplog: pytest.LogCaptureFixture) -> None:
    inbox, clock = Inbox(), FakeClock()
    ch = _channel(inbox, clock, sock=FailingSocket)
    try:
        ch._sock.errors = [errno.EPERM] * 3 + [errno.ENOBUFS, errno.ENETUNREACH, errno.EMSGSIZE, errno.EPERM]
        with caplog.at_level(logging.WARNING, logger="agent.mcast_channel"):
            results = [ch.send(b"state") for _ in range(8)]
        assert results == [False] * 7 + [True]
        inbox.wait_for(1)
        c = ch.counters()
        assert c.send_errors == {"EPERM": 4, "ENOBUFS": 1, "ENETUNREACH": 1, "EMSGSIZE": 1}
        assert (c.sent, c.received) == (1, 1)
        assert ch._sock.errqueue_reads >= 7  # drained after every failure (IP_RECVERR queues local errors)
        # Logged once per kind, then at most every SEND_ERROR_LOG_PERIOD_S, with the count.
        assert sum("EPERM" in r.getMessage() for r in caplog.records) == 1
        assert len(caplog.records) == 4
        caplog.clear()
        ch._sock.errors = [errno.EPERM] * 2
        with caplog.at_level(logging.WARNING, logger="agent.mcast_channel"):
            ch.send(b"a")
            clock.t += M.SEND_ERROR_LOG_PERIOD_S
            ch.send(b"b")
        assert [re.search(r"(\d+) so far", r.getMessage()).group(1) for r in caplog.records] == ["6"]  # type: ignore[union-attr]
    finally:
        ch.close()


def test_send_never_raises_even_on_a_bad_payload_or_a_closed_channel() -> None:
    ch = _channel(Inbox())
    assert ch.send(None) is False  # type: ignore[arg-type]
    ch.close()
    assert ch.send(b"after close") is False
    assert ch.counters().send_errors == {"TypeError": 1, "EBADF": 1}


def test_enodev_on_a_channel_without_an_interface_does_not_try_to_rejoin() -> None:
    ch = _channel(Inbox(), sock=FailingSocket)
    try:
        ch._sock.errors = [errno.ENODEV]
        assert ch.send(b"x") is False
        assert ch.counters().send_errors == {"ENODEV": 1} and ch.counters().rejoins == 0
    finally:
        ch.close()


def test_a_raising_callback_is_counted_and_the_receiver_keeps_going(caplog: pytest.LogCaptureFixture) -> None:
    inbox = Inbox(raise_on=b"bad")
    ch = _channel(inbox)
    try:
        with caplog.at_level(logging.ERROR, logger="agent.mcast_channel"):
            for p in (b"bad1", b"good1", b"bad2", b"bad3", b"good2"):
                assert ch.send(p)
            got = inbox.wait_for(2)
        assert [p for p, _ in got] == [b"good1", b"good2"]
        c = ch.counters()
        assert (c.received, c.callback_errors) == (5, 3)
        assert len(caplog.records) == 1 and "RuntimeError" in caplog.records[0].getMessage()
    finally:
        ch.close()


def test_an_empty_datagram_reaches_the_callback() -> None:
    inbox = Inbox()
    ch = _channel(inbox)
    try:
        assert ch.send(b"")
        assert inbox.wait_for(1)[0][0] == b""
    finally:
        ch.close()


def test_close_joins_the_receiver_is_idempotent_and_the_thread_is_named_for_the_kernel() -> None:
    ch = _channel(Inbox())
    deadline = time.monotonic() + 10.0
    comm = Path(f"/proc/self/task/{ch._thread.native_id}/comm")
    while ch.receiver_priority == "" and time.monotonic() < deadline:
        time.sleep(0.01)
    assert comm.read_text().strip() == "mcast-rx"
    ch.close()
    assert not ch._thread.is_alive()
    ch.close()
    assert ch._sock.fileno() == -1


def test_close_from_inside_the_callback_does_not_deadlock() -> None:
    holder: list[MulticastChannel] = []
    done = threading.Event()

    def on_datagram(payload: bytes, receipt_s: float) -> None:
        holder[0].close()
        done.set()

    ch = _channel(on_datagram)
    holder.append(ch)
    assert ch.send(b"x")
    assert done.wait(10.0)
    ch._thread.join(10.0)
    assert not ch._thread.is_alive()


# ----------------------------------------------------------------------------- config


def _cfg_error(text: str) -> str:
    with pytest.raises(ConfigError) as info:
        load_config_text(text, "cfg.yaml")
    return str(info.value)


def test_config_state_multicast_defaults_off_and_fills_its_defaults() -> None:
    assert all(d.zenoh.state_multicast is None for d in load_config_text("").resolved.values())
    cfg = load_config_text("zenoh: {state_multicast: {interface: wlan0}}\n"
                           "drones: {3: {zenoh: {state_multicast: {interface: wlan1}}}}")
    sm = {i: d.zenoh.state_multicast for i, d in cfg.resolved.items()}
    assert sm[1] is not None and (sm[1].group, sm[1].port, sm[1].ttl, sm[1].interface) == ("224.0.0.225", 7449, 1, "wlan0")
    assert sm[3] is not None and sm[3].interface == "wlan1" and sm[3].port == 7449


@pytest.mark.parametrize(("text", "message"), [
    ("zenoh: {state_multicast: {interface: wlan0, group: 10.0.0.1}}",
     "zenoh.state_multicast.group: must be an IPv4 multicast address"),
    ("zenoh: {state_multicast: {interface: wlan0, group: nope}}", "zenoh.state_multicast.group: must be"),
    ("zenoh: {state_multicast: {group: 224.0.0.225}}", "zenoh.state_multicast.interface: required key is missing"),
    ("zenoh: {state_multicast: {interface: lo}}", "zenoh.state_multicast.interface: must name the radio"),
    ("zenoh: {state_multicast: {interface: wlan0, port: 0}}", "zenoh.state_multicast.port: must be >= 1"),
    ("zenoh: {state_multicast: {interface: wlan0, ttl: 256}}", "zenoh.state_multicast.ttl: must be <= 255"),
    ("zenoh: {state_multicast: {interface: wlan0, loop: true}}", "zenoh.state_multicast.loop: unknown key"),
    ("zenoh: {mode: client, connect: ['tcp/10.0.0.1:7447'], state_multicast: {interface: wlan0}}",
     "zenoh.state_multicast: mode client keeps everything on Zenoh"),
    ("zenoh: {state_multicast: {interface: wlan0}}\ndrones: {3: {zenoh: {state_multicast: {port: 7450}}}}",
     "drones.3.zenoh.state_multicast: every drone must use the same group and port"),
    ("zenoh: {state_multicast: {interface: wlan0}}\ndrones: {2: {zenoh: {state_multicast: null}}}",
     "drones.2.zenoh.state_multicast: every drone must use the same group and port, or none (drone 2: off"),
])
def test_config_state_multicast_errors_name_the_key(text: str, message: str) -> None:
    assert message in _cfg_error(text)


def test_the_shipped_radio_zenoh_config_parses_with_the_measured_lease() -> None:
    """config/zenoh/field-radio-wlan0.json5: its comments quote the idle floor measured at lease
    3000 ms / keep_alive 3; the file must say exactly that, and zenoh must take it."""
    import json

    import zenoh

    path = Path(__file__).resolve().parents[2] / "config" / "zenoh" / "field-radio-wlan0.json5"
    cfg = zenoh.Config.from_file(str(path))
    assert json.loads(cfg.get_json("transport/link/tx/lease")) == 3000
    assert json.loads(cfg.get_json("transport/link/tx/keep_alive")) == 3
    cfg_with_it = load_config_text("zenoh: {config_file: " + str(path) + ", state_multicast: {interface: wlan0}}")
    assert all(d.zenoh.state_multicast is not None for d in cfg_with_it.resolved.values())


def test_a_flooding_source_is_budgeted_then_dropped_by_the_kernel_and_the_others_still_arrive() -> None:
    """limit_sources: per source address, the excess never reaches on_datagram; once a flood is
    reported its source is handed to a socket filter (no read per datagram) for BAN_S."""
    got: list[bytes] = []
    ch = _channel(lambda p, t: got.append(p))
    ch.limit_sources(100.0, 100.0)
    rogue = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rogue.bind(("127.0.0.3", 0))
    friend = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        dest = ch._sock.getsockname()
        t0 = time.monotonic()
        while time.monotonic() - t0 < 0.6:
            for _ in range(20):
                rogue.sendto(b"flood", dest)
            time.sleep(0.001)
        deadline = time.monotonic() + 5.0
        while ch.counters().bans == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        c = ch.counters()
        assert c.bans == 1 and c.flood > 0 and got.count(b"flood") <= 100 + 100 * 0.6 + 20
        seen = c.received
        for _ in range(200):  # banned: the kernel drops it, nothing is even read
            rogue.sendto(b"flood", dest)
        friend.sendto(b"hello", dest)  # another source (127.0.0.1) still arrives
        deadline = time.monotonic() + 5.0
        while b"hello" not in got and time.monotonic() < deadline:
            time.sleep(0.01)
        assert b"hello" in got and ch.counters().received - seen <= 5
    finally:
        rogue.close()
        friend.close()
        ch.close()


def test_the_source_filter_is_one_load_a_compare_per_source_and_two_returns() -> None:
    prog = M.source_filter(["10.0.0.66", "10.0.0.67"])
    assert len(prog) == 8 * (1 + 2 + 2)
    code, jt, jf, k = struct.unpack_from("=HBBI", prog, 8)
    assert (code, jt, jf, k) == (0x15, 2, 0, 0x0A000042)  # jeq 10.0.0.66 -> the drop at the end
