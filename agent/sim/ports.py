"""Free loopback port allocation that never assumes a port is free.

Every port is proven free by binding it, and the binding is held (`PortReservation`) until
just before the child process that needs it starts, so two allocations in one launcher can
never collide and the window in which another process can grab a port is as short as
possible. Blocks (MAVLink needs base+1 .. base+K, one UDP port per drone id) are searched
outside the kernel's ephemeral range, where port-0 binds of other programs land.
No fixed port is ever hard-coded.
"""

from __future__ import annotations

import random
import socket
from dataclasses import dataclass, field

LOOPBACK = "127.0.0.1"
_DEFAULT_EPHEMERAL = (32768, 60999)
_BLOCK_SEARCH_LOW = 10000


class PortAllocationError(RuntimeError):
    """No free port (or block of ports) could be found."""


def ephemeral_range() -> tuple[int, int]:
    """The kernel's ephemeral port range (Linux), where port-0 binds land."""
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range", encoding="ascii") as f:
            low, high = (int(x) for x in f.read().split())
            return low, high
    except (OSError, ValueError):
        return _DEFAULT_EPHEMERAL


def _bind(kind: int, port: int, host: str = LOOPBACK) -> socket.socket:
    """Bind one socket; raises OSError if the port is taken. No SO_REUSEADDR: we want the truth."""
    sock = socket.socket(socket.AF_INET, kind)
    try:
        sock.bind((host, port))
    except OSError:
        sock.close()
        raise
    return sock


@dataclass
class PortReservation:
    """Ports held bound by this process until `release()`; a context manager."""

    tcp: list[int] = field(default_factory=list)
    udp: list[int] = field(default_factory=list)
    _socks: list[socket.socket] = field(default_factory=list, repr=False)

    def release(self) -> None:
        """Close every held socket so the children can bind the ports."""
        for s in self._socks:
            s.close()
        self._socks.clear()

    @property
    def held(self) -> bool:
        return bool(self._socks)

    def __enter__(self) -> "PortReservation":
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def reserve_tcp_ports(count: int, host: str = LOOPBACK) -> PortReservation:
    """`count` distinct free TCP ports (kernel-chosen), held bound until released."""
    res = PortReservation()
    try:
        for _ in range(count):
            s = _bind(socket.SOCK_STREAM, 0, host)
            res._socks.append(s)
            res.tcp.append(s.getsockname()[1])
    except OSError as e:
        res.release()
        raise PortAllocationError(f"cannot bind a free TCP port on {host}: {e}") from e
    return res


def free_tcp_port(host: str = LOOPBACK) -> int:
    """One free TCP port (released at once: prefer `reserve_tcp_ports` when you can hold it)."""
    with reserve_tcp_ports(1, host) as r:
        return r.tcp[0]


def free_udp_port(host: str = LOOPBACK) -> int:
    """One free UDP port (released at once)."""
    s = _bind(socket.SOCK_DGRAM, 0, host)
    port = int(s.getsockname()[1])
    s.close()
    return port


def reserve_udp_block(
    count: int,
    *,
    host: str = LOOPBACK,
    offset: int = 1,
    attempts: int = 200,
    rng: random.Random | None = None,
    also_tcp: bool = False,
) -> tuple[int, PortReservation]:
    """Find `base` such that UDP ports base+offset .. base+offset+count-1 are all free; hold them.

    The SITL port convention is per drone id (vehicle N streams to base+N), so the launcher
    needs a contiguous block rather than K arbitrary ports. Candidate bases are drawn below
    the ephemeral range (so other programs' port-0 binds do not race us) and each port is
    proven free by binding it. `also_tcp` additionally requires the same numbers free on TCP.
    Returns (base, reservation).
    """
    if count < 1:
        raise ValueError("count must be >= 1")
    rng = rng or random.Random()
    eph_low, eph_high = ephemeral_range()
    ranges = []
    if eph_low - _BLOCK_SEARCH_LOW > count + offset + 1:
        ranges.append((_BLOCK_SEARCH_LOW, eph_low - count - offset - 1))
    if 65535 - eph_high > count + offset + 1:
        ranges.append((eph_high + 1, 65535 - count - offset))
    if not ranges:  # unusual kernel config: search anywhere above the privileged ports
        ranges.append((1024, 65535 - count - offset))
    last_error: OSError | None = None
    for _ in range(attempts):
        low, high = rng.choice(ranges)
        base = rng.randint(low, high)
        res = PortReservation()
        try:
            for port in range(base + offset, base + offset + count):
                res._socks.append(_bind(socket.SOCK_DGRAM, port, host))
                res.udp.append(port)
                if also_tcp:
                    res._socks.append(_bind(socket.SOCK_STREAM, port, host))
                    res.tcp.append(port)
        except OSError as e:
            last_error = e
            res.release()
            continue
        return base, res
    raise PortAllocationError(
        f"no block of {count} free UDP ports on {host} after {attempts} attempts (last: {last_error})"
    )


def is_udp_port_free(port: int, host: str = LOOPBACK) -> bool:
    try:
        _bind(socket.SOCK_DGRAM, port, host).close()
        return True
    except OSError:
        return False


def is_tcp_port_free(port: int, host: str = LOOPBACK) -> bool:
    try:
        _bind(socket.SOCK_STREAM, port, host).close()
        return True
    except OSError:
        return False
