"""A thin UDP multicast channel for the high-rate state stream: bytes out, bytes in, counters.

Why it exists: on a shared radio each drone may send at most 96 kbit/s at 10 drones. Zenoh's TCP
peer mesh sends one copy per subscriber (59 kbit/s idle, 241 kbit/s at 10 Hz x 150 B, measured on
2026-12-25 with zenoh 1.10.2); zenoh's own UDP multicast transport puts one copy on the air but is
broken in 1.10.2 (a subscriber-declaration storm, no tokens or queryables across it, permanent
death on the first send error, stalls under congestion). This socket puts each datagram on the air
once and survives every send error: a failed `send()` is counted by errno and the next one is
tried as if nothing happened. See docs/swarm_bus.md ("The state stream on a shared radio").

No protocol logic: a datagram is one wire payload (agent.wire), validated by the receiver exactly
like a Zenoh sample. Linux only (ip_mreqn, IP_MTU_DISCOVER, SIOCGIFINDEX by name).

Loopback (`IP_MULTICAST_LOOP`) is a property of the SENDING socket and applies to every socket on
the host that joined the group, the sender's own included: off (an agent), no process on this
host hears what this socket sends; on (a monitor that also sends, or a test), every local member
hears it, the sender too. A member socket always hears the other hosts. Several processes on one
host share the group/port through SO_REUSEADDR, and each one gets its own copy of every datagram.
"""

from __future__ import annotations

import errno
import ipaddress
import logging
import socket
import struct
import threading
import time
from dataclasses import dataclass
from typing import Callable, Mapping

from agent.flood import SourceBudget
from agent.threads import name_os_thread, run_background_thread

__all__ = ["MulticastChannel", "ChannelCounters", "check_channel_args"]

log = logging.getLogger("agent.mcast_channel")

#: After a send error is logged, the same errno is logged again at most this often (s, channel clock).
SEND_ERROR_LOG_PERIOD_S = 5.0
#: After ENODEV (the interface is gone), send() looks for it again at most this often (s).
REJOIN_PERIOD_S = 1.0
#: Linux values (socket does not export them all on 3.11).
_IP_MTU_DISCOVER = getattr(socket, "IP_MTU_DISCOVER", 10)
_IP_PMTUDISC_DO = getattr(socket, "IP_PMTUDISC_DO", 2)
_IP_MULTICAST_ALL = getattr(socket, "IP_MULTICAST_ALL", 49)
_IP_RECVERR = getattr(socket, "IP_RECVERR", 11)
_MSG_ERRQUEUE = getattr(socket, "MSG_ERRQUEUE", 0x2000)
_RECV_BUFFER_BYTES = 65536
_SO_ATTACH_FILTER = getattr(socket, "SO_ATTACH_FILTER", 26)
_SO_DETACH_FILTER = getattr(socket, "SO_DETACH_FILTER", 27)
#: A flooding source (its episode reported) is dropped by the kernel for this long (s), then
#: budgeted again: reading 10 000 datagrams a second costs ~4 % of a core even to drop them.
BAN_S = 4.0
#: Sources the kernel filter drops at once at most (the rest are budgeted in user space).
MAX_BANNED = 8
_MCAST_NET = ipaddress.IPv4Network("224.0.0.0/4")


@dataclass(frozen=True, slots=True)
class ChannelCounters:
    """A snapshot of a channel's counters (everything since it was opened; the dicts are copies).

    `dataclasses.asdict()` gives the plain dict a loop_stats or a run summary wants."""

    sent: int
    sent_bytes: int
    received: int
    received_bytes: int
    #: Failed sends by errno name (EPERM: an nft/iptables drop in this host's output; ENOBUFS: a full
    #: qdisc; ENETUNREACH/ENETDOWN: link down; ENODEV: interface gone; EMSGSIZE: over the link MTU).
    send_errors: Mapping[str, int]
    #: Payloads over max_datagram, refused before the socket saw them.
    oversize_refused: int
    #: Exceptions raised by on_datagram (caught, counted, logged once per type).
    callback_errors: int
    #: recv() failures by errno name (the receiver keeps going).
    recv_errors: Mapping[str, int]
    #: Times the group was joined again on a re-created interface (ENODEV on send).
    rejoins: int
    #: Datagrams over their source's budget (`limit_sources`), dropped before on_datagram (the
    #: ones the kernel filter dropped meanwhile are not counted: nothing read them).
    flood: int = 0
    #: Times a flooding source was handed to the kernel filter (BAN_S each).
    bans: int = 0


def check_channel_args(group: str, port: int, interface: str, ttl: int, max_datagram: int) -> int:
    """Validate the arguments; return the interface index. ValueError names the bad field."""
    try:
        addr = ipaddress.IPv4Address(group)
    except ValueError:
        raise ValueError(f"group: not an IPv4 address: {group!r}") from None
    if addr not in _MCAST_NET:
        raise ValueError(f"group: {group} is not a multicast address (224.0.0.0/4)")
    if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
        raise ValueError(f"port: must be an integer in 1..65535 (got {port!r})")
    if isinstance(ttl, bool) or not isinstance(ttl, int) or not 1 <= ttl <= 255:
        raise ValueError(f"ttl: must be an integer in 1..255 (got {ttl!r})")
    if isinstance(max_datagram, bool) or not isinstance(max_datagram, int) or not 1 <= max_datagram <= 65507:
        raise ValueError(f"max_datagram: must be an integer in 1..65507 (got {max_datagram!r})")
    if not interface:
        raise ValueError("interface: must name a network interface")
    try:
        return socket.if_nametoindex(interface)
    except OSError:
        raise ValueError(f"interface: no such network interface {interface!r}") from None


def source_filter(banned: list[str]) -> bytes:
    """A classic BPF program for a UDP socket that drops datagrams from these IPv4 sources (the
    source address at SKF_NET_OFF + 12) and accepts the rest: the struct sock_filter array."""
    n = len(banned)
    ins = [struct.pack("=HBBI", 0x20, 0, 0, (-0x100000 + 12) & 0xFFFFFFFF)]  # ld [net + 12]: source IP
    for i, ip in enumerate(banned):  # jeq ip -> drop
        ins.append(struct.pack("=HBBI", 0x15, n - i, 0, int(ipaddress.IPv4Address(ip))))
    ins.append(struct.pack("=HBBI", 0x06, 0, 0, 0xFFFFFFFF))  # ret accept
    ins.append(struct.pack("=HBBI", 0x06, 0, 0, 0))  # ret drop
    return b"".join(ins)


def _attach_filter(sock: socket.socket, program: bytes) -> None:
    import ctypes

    buf = ctypes.create_string_buffer(program)
    fprog = struct.pack("@HP", len(program) // 8, ctypes.addressof(buf))
    sock.setsockopt(socket.SOL_SOCKET, _SO_ATTACH_FILTER, fprog)  # the kernel copies the program


def _mreqn(group: str, ifindex: int) -> bytes:
    """struct ip_mreqn: the group, no local address, the interface by index."""
    return struct.pack("=4s4si", socket.inet_aton(group), bytes(4), ifindex)


def _open_socket(group: str, port: int, ifindex: int, ttl: int, loop: bool) -> socket.socket:
    """A UDP socket bound to group:port, a member of the group on ONE interface, sending out of it."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # an agent and a monitor on one host
        sock.bind((group, port))  # the group address: no unicast or other groups on this port reach us
        mreqn = _mreqn(group, ifindex)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreqn)
        # Only groups THIS socket joined (Linux delivers every joined group by default).
        sock.setsockopt(socket.IPPROTO_IP, _IP_MULTICAST_ALL, 0)
        # By index, not address: sends name the link themselves, whatever the routing table says
        # (the 224.0.0.0/4 route goes away when the link goes down and is not put back).
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, mreqn)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, ttl)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1 if loop else 0)
        # Never fragment: one lost fragment loses the whole datagram on a lossy radio, so a datagram
        # over the link MTU is refused with EMSGSIZE (counted) instead.
        sock.setsockopt(socket.IPPROTO_IP, _IP_MTU_DISCOVER, _IP_PMTUDISC_DO)
        # Report a datagram the qdisc dropped (ENOBUFS) to send() instead of swallowing it (Linux
        # otherwise only counts it in /proc/net/snmp Udp SndbufErrors). The price: local errors
        # (EMSGSIZE) are also queued on the socket's error queue, which send() drains at once.
        sock.setsockopt(socket.IPPROTO_IP, _IP_RECVERR, 1)
    except BaseException:
        sock.close()
        raise
    return sock


class MulticastChannel:
    """One multicast group on one interface: `send(payload)` and a receiver thread.

    on_datagram(payload, receipt_s) runs on the receiver thread for every datagram that arrives
    (receipt_s from `clock`, read right after recv), within its source's budget where
    `limit_sources` set one; `last_source` is then its source IP. Keep it short: decode,
    validate, swap a slot.
    """

    def __init__(self, group: str, port: int, interface: str, *, ttl: int = 1, loop: bool = False,
                 on_datagram: Callable[[bytes, float], None], clock: Callable[[], float],
                 max_datagram: int = 1400) -> None:
        ifindex = check_channel_args(group, port, interface, ttl, max_datagram)
        sock = _open_socket(group, port, ifindex, ttl, loop)
        self._start(sock, (group, port), on_datagram, clock, max_datagram, f"{group}:{port}%{interface}")
        self._interface = interface

    @classmethod
    def over_socket(cls, sock: socket.socket, dest: tuple[str, int], *,
                    on_datagram: Callable[[bytes, float], None], clock: Callable[[], float],
                    max_datagram: int = 1400) -> "MulticastChannel":
        """The same channel over a UDP socket set up by the caller: the boundary a unit test isolates
        (a loopback socket that sends to itself), with no multicast at all."""
        self = cls.__new__(cls)
        self._start(sock, dest, on_datagram, clock, max_datagram, f"{dest[0]}:{dest[1]}")
        return self

    def _start(self, sock: socket.socket, dest: tuple[str, int], on_datagram: Callable[[bytes, float], None],
               clock: Callable[[], float], max_datagram: int, label: str) -> None:
        self._sock, self._dest, self._on_datagram, self._clock = sock, dest, on_datagram, clock
        self._max = max_datagram
        self.label = label
        self._lock = threading.Lock()  # send() may be called from several threads
        self._sent = self._sent_bytes = self._oversize = 0
        self._send_errors: dict[str, int] = {}
        self._next_log_s: dict[str, float] = {}
        self._received = self._received_bytes = self._callback_errors = 0
        self._recv_errors: dict[str, int] = {}
        self._callback_error_types: set[str] = set()
        self._closed = False
        self._interface: str | None = None
        self._next_rejoin_s = -float("inf")
        self._rejoins = 0
        #: How the receiver thread is scheduled (agent.threads.run_background_thread), once started.
        self.receiver_priority = ""
        #: The source IP of the datagram on_datagram is handling (read it only from there).
        self.last_source = ""
        self._budget: SourceBudget | None = None
        #: Source IP -> until when the kernel drops it (receiver thread only).
        self._banned: dict[str, float] = {}
        self._bans = 0
        self._thread = threading.Thread(target=self._receive_loop, name=f"mcast-rx {label}", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ send

    @property
    def max_datagram(self) -> int:
        """The largest payload `send` puts on the air (bytes)."""
        return self._max

    def send(self, payload: bytes) -> bool:
        """Put one datagram on the air. True if the kernel took it; never raises.

        A failure (the link down, an nft drop, a full qdisc) is counted by errno and logged
        (rate-limited); the socket stays as it was, so the next send works as soon as the cause
        is gone. This is where zenoh 1.10.2's multicast transport closed for good.
        """
        try:
            size = len(payload)
            if size > self._max:
                with self._lock:
                    self._oversize += 1
                self._log_failure("oversize", f"{size} B > max_datagram {self._max} B")
                return False
            self._sock.sendto(payload, self._dest)
        except OSError as exc:
            name = errno.errorcode.get(exc.errno or 0, str(exc.errno))
            self._count_failure(name, exc.strerror or "")
            self._drain_error_queue()
            if exc.errno in (errno.ENODEV, errno.ENXIO):
                self._rejoin()
            return False
        except Exception as exc:  # noqa: BLE001 - a closed socket, a payload that is not bytes: never raise
            self._count_failure(type(exc).__name__, str(exc))
            return False
        with self._lock:
            self._sent += 1
            self._sent_bytes += size
        return True

    def _count_failure(self, kind: str, detail: str) -> None:
        with self._lock:
            self._send_errors[kind] = self._send_errors.get(kind, 0) + 1
        self._log_failure(kind, detail)

    def _rejoin(self) -> None:
        """The interface was deleted, maybe re-created (a USB radio re-plugged, a driver reset): its
        index changed and the membership went with it. Join again on the new index (at most once
        per REJOIN_PERIOD_S; a receive-only channel never gets here, as only send() notices)."""
        now = self._clock()
        if self._interface is None or now < self._next_rejoin_s:
            return
        self._next_rejoin_s = now + REJOIN_PERIOD_S
        try:
            mreqn = _mreqn(self._dest[0], socket.if_nametoindex(self._interface))
            self._sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, mreqn)
            self._sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreqn)
        except OSError:
            return  # not back yet
        with self._lock:
            self._rejoins += 1
        log.warning("multicast %s: the interface came back with a new index; joined the group again", self.label)

    def _drain_error_queue(self) -> None:
        """Drop what IP_RECVERR queued: left there, it is charged to the receive buffer and would
        crowd out the datagrams we want (the queue is only ever read here)."""
        for _ in range(64):
            try:
                self._sock.recvmsg(1, 512, _MSG_ERRQUEUE | socket.MSG_DONTWAIT)
            except OSError:  # BlockingIOError: empty (or not a socket with an error queue)
                return

    def _log_failure(self, kind: str, detail: str) -> None:
        now = self._clock()
        with self._lock:
            if now < self._next_log_s.get(kind, -float("inf")):
                return
            self._next_log_s[kind] = now + SEND_ERROR_LOG_PERIOD_S
            count = self._oversize if kind == "oversize" else self._send_errors.get(kind, 0)
        log.warning("multicast %s: send failed (%s%s), %d so far; the channel keeps sending",
                    self.label, kind, f": {detail}" if detail else "", count)

    # ------------------------------------------------------------------ receive

    def limit_sources(self, rate_hz: float, burst: float) -> None:
        """Budget every source address (agent.flood.SourceBudget): a datagram over its source's
        budget is dropped before on_datagram sees it, counted (`flood`) and logged once per
        episode with its rate. Call before traffic arrives (the receiver thread reads it)."""
        self._budget = SourceBudget(rate_hz, burst, report_after_s=0.2, end_after_s=BAN_S + 1.0)

    @property
    def flood_dropped(self) -> int:
        """Datagrams dropped over their source's budget so far (as `counters().flood`, cheaper)."""
        return 0 if self._budget is None else self._budget.dropped

    def _ban(self, source: str, now: float) -> None:
        """Have the kernel drop a flooding source for BAN_S (a socket filter: no system call, no
        Python per datagram); best effort, the budget still holds if it cannot."""
        if len(self._banned) >= MAX_BANNED:
            return
        banned = {**self._banned, source: now + BAN_S}
        try:
            _attach_filter(self._sock, source_filter(sorted(banned)))
        except (OSError, ValueError) as exc:
            log.warning("multicast %s: cannot filter %s in the kernel (%s); budgeted in user space", self.label,
                        source, exc)
            self._banned[source] = now + BAN_S  # do not try again per datagram
            return
        self._banned = banned
        self._bans += 1

    def _unban(self, now: float) -> None:
        self._banned = {k: t for k, t in self._banned.items() if t > now}
        try:
            if self._banned:
                _attach_filter(self._sock, source_filter(sorted(self._banned)))
            else:
                self._sock.setsockopt(socket.SOL_SOCKET, _SO_DETACH_FILTER, 0)
        except OSError:
            pass

    def _log_floods(self, budget: SourceBudget) -> None:
        events, budget.events = budget.events, []
        for e in events:
            if e.ended:
                log.warning("FLOOD over: %s on multicast %s, %d dropped in %.1f s", e.source, self.label, e.dropped,
                            e.duration_s)
            else:
                log.warning("FLOOD: %.0f msg/s on multicast %s from %s (budget %.0f/s per source): the excess is "
                            "dropped before decoding (%d so far), then by the kernel for %.0f s at a time",
                            e.rate_hz, self.label, e.source, budget.rate_hz, e.dropped, BAN_S)

    def _receive_loop(self) -> None:
        name_os_thread("mcast-rx")
        self.receiver_priority = run_background_thread()
        sock, on_datagram, clock = self._sock, self._on_datagram, self._clock
        while True:
            try:
                payload, addr = sock.recvfrom(_RECV_BUFFER_BYTES)
            except OSError as exc:
                if self._closed:
                    return
                name = errno.errorcode.get(exc.errno or 0, str(exc.errno))
                self._recv_errors[name] = self._recv_errors.get(name, 0) + 1
                if exc.errno == errno.EBADF:
                    return
                time.sleep(0.01)  # never spin on an error that repeats
                continue
            receipt_s = clock()
            if self._closed:  # close() shut the socket down: recv returned at once with b""
                return
            self._received += 1
            self._received_bytes += len(payload)
            source = addr[0] if addr else ""
            budget = self._budget
            if budget is not None:
                now = time.monotonic()  # real rates, whatever the channel's clock
                if self._banned and now >= min(self._banned.values()):
                    self._unban(now)
                if not budget.admit(source, now):
                    if budget.events:
                        self._log_floods(budget)
                    if budget.reported(source) and source not in self._banned:
                        self._ban(source, now)
                    continue
                if budget.events:
                    self._log_floods(budget)
            self.last_source = source
            try:
                on_datagram(payload, receipt_s)
            except Exception as exc:  # noqa: BLE001 - nothing a callback raises may stop the receiver
                self._callback_errors += 1
                kind = type(exc).__name__
                if kind not in self._callback_error_types:
                    self._callback_error_types.add(kind)
                    log.error("multicast %s: on_datagram raised %s: %s (counted; logged once per type)",
                              self.label, kind, exc)

    # ------------------------------------------------------------------ state

    def counters(self) -> ChannelCounters:
        with self._lock:
            send_errors = dict(self._send_errors)
            sent, sent_bytes, oversize, rejoins = self._sent, self._sent_bytes, self._oversize, self._rejoins
        return ChannelCounters(sent, sent_bytes, self._received, self._received_bytes, send_errors, oversize,
                               self._callback_errors, dict(self._recv_errors), rejoins,
                               0 if self._budget is None else self._budget.dropped, self._bans)

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop the receiver (joined) and close the socket. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:  # wakes the blocked recv() (it returns b""), even on an unconnected UDP socket
            self._sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass  # ENOTCONN: expected for UDP, the wake-up happens anyway
        if self._thread is not threading.current_thread():
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.warning("multicast %s: receiver thread did not stop within %.1f s", self.label, timeout_s)
        self._sock.close()
