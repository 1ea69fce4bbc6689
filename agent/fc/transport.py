"""Byte transports for the flight-controller link, chosen by a URL string.

Why its own module: pymavlink's `mavutil` mixes sockets, blocking reads and global state.
Here a transport only moves bytes, never blocks the event loop, and reports every chunk it
receives to one callback; the MAVLink codec sits on top (`agent.fc.link`). The URL forms are
the ones pymavlink, MAVSDK and QGroundControl users already write:

- ``udpin:HOST:PORT``   bind HOST:PORT, answer whoever last sent to us (PX4 SITL, sitl-mock)
- ``udpout:HOST:PORT``  send to HOST:PORT from an ephemeral port (telemetry radios, routers)
- ``tcp:HOST:PORT``     connect; reconnect with back-off when the peer goes away (ArduPilot SITL)
- ``serial:DEVICE:BAUD`` a UART (hardware); needs pyserial, otherwise a clear error

Sends are fire-and-forget: if there is no peer yet, or the kernel/peer is not keeping up,
the datagram is dropped and counted rather than queued, because a stale setpoint delivered
late is worse than one not delivered.
"""

from __future__ import annotations

import asyncio
import logging
import os
import socket
import struct
import sys
import threading
import time
from dataclasses import dataclass
from typing import Callable

log = logging.getLogger(__name__)

#: Called with each received chunk (a whole datagram for UDP, any slice of the stream otherwise).
#: `boundary` is True when the chunk is a self-contained datagram (the parser may discard a
#: partial frame left over from the previous chunk), False for byte streams.
DataCallback = Callable[[bytes, bool], None]
#: Called with datagrams read in one go, oldest first: (data, age in seconds since the kernel
#: received it (0 where the kernel does not stamp arrivals), sender address).
Datagram = tuple[bytes, float, tuple]
BatchCallback = Callable[[list[Datagram]], None]

_SCHEMES = ("udpin", "udpout", "tcp", "serial")
_MAX_TCP_WRITE_BUFFER_BYTES = 64 * 1024
_MAX_DATAGRAM = 65535
#: Datagrams read per readiness at most, so one flood cannot starve the loop; the rest next time.
_MAX_DRAIN = 256
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35 if sys.platform == "linux" else None)  # not exported by Python
_MAX_ARRIVAL_AGE_S = 10.0


class TransportUrlError(ValueError):
    """The flight-controller URL cannot be understood (message says what was expected)."""


@dataclass(frozen=True, slots=True)
class Endpoint:
    """A parsed flight-controller URL."""

    scheme: str  # one of _SCHEMES
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    def __str__(self) -> str:
        if self.scheme == "serial":
            return f"serial:{self.device}:{self.baud}"
        return f"{self.scheme}:{self.host}:{self.port}"


def parse_url(url: str) -> Endpoint:
    """Parse `udpin:H:P`, `udpout:H:P`, `tcp:H:P` or `serial:/dev/X:BAUD` (clear error otherwise)."""
    expected = "expected udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT or serial:DEVICE:BAUD"
    if not isinstance(url, str) or not url.strip():
        raise TransportUrlError(f"empty flight-controller URL; {expected}")
    text = url.strip()
    scheme, sep, rest = text.partition(":")
    scheme = scheme.lower()
    if not sep or scheme not in _SCHEMES:
        raise TransportUrlError(f"flight-controller URL {url!r}: unknown scheme {scheme!r}; {expected}")
    rest = rest.removeprefix("//")  # tolerate udpin://0.0.0.0:14540 as MAVSDK writes it
    head, sep, tail = rest.rpartition(":")
    if not sep or not head or not tail:
        what = "DEVICE:BAUD" if scheme == "serial" else "HOST:PORT"
        raise TransportUrlError(f"flight-controller URL {url!r}: expected {scheme}:{what}")
    try:
        number = int(tail)
    except ValueError:
        raise TransportUrlError(f"flight-controller URL {url!r}: {tail!r} is not a number") from None
    if scheme == "serial":
        if number <= 0:
            raise TransportUrlError(f"flight-controller URL {url!r}: baud rate must be positive")
        return Endpoint(scheme, device=head, baud=number)
    # udpin port 0 binds an ephemeral port (tests read it back); elsewhere 0 is meaningless.
    if not (0 if scheme == "udpin" else 1) <= number < 65536:
        raise TransportUrlError(f"flight-controller URL {url!r}: port {number} outside 1..65535")
    host = head.strip("[]")
    return Endpoint(scheme, host=host, port=number)


class Transport:
    """Base: open once, deliver chunks to `on_data`, send without blocking, close."""

    def __init__(self, endpoint: Endpoint) -> None:
        self.endpoint = endpoint
        self.on_data: DataCallback | None = None
        #: Optional: datagram transports hand a drained batch here instead of to `on_data`.
        self.on_batch: BatchCallback | None = None
        self.tx_bytes = 0
        self.tx_dropped = 0
        self.rx_bytes = 0

    @property
    def connected(self) -> bool:
        """True when `send` has somewhere to go."""
        raise NotImplementedError

    async def open(self, on_data: DataCallback) -> None:
        raise NotImplementedError

    def send(self, data: bytes) -> bool:
        """Queue `data` for sending; False (and counted) if it had to be dropped."""
        raise NotImplementedError

    async def close(self) -> None:
        raise NotImplementedError

    def poll(self, now_s: float) -> None:
        """Read what has arrived, now (a caller about to read the state). Byte streams: nothing
        to do, their reader delivers as data comes."""

    def check_polling(self, now_s: float) -> None:
        """Called periodically (the link's watch): give reading back to the event loop if the
        polls stopped. Byte streams: nothing to do."""

    def _deliver(self, data: bytes, boundary: bool) -> None:
        self.rx_bytes += len(data)
        if self.on_data is not None:
            self.on_data(data, boundary)

    def _deliver_batch(self, datagrams: list[Datagram]) -> None:
        """Datagrams read together: to `on_batch` when set (the link keeps the newest of each
        message), else one by one to `on_data`."""
        self.rx_bytes += sum(len(d[0]) for d in datagrams)
        if self.on_batch is not None:
            self.on_batch(datagrams)
        elif self.on_data is not None:
            for data, _age, _addr in datagrams:
                self.on_data(data, True)


def _kernel_stamping(sock: socket.socket) -> bool:
    """Ask the kernel to stamp each datagram on arrival (SO_TIMESTAMPNS); False where it cannot."""
    if _SO_TIMESTAMPNS is None:
        return False
    try:
        sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
    except OSError:
        return False
    return True


def _arrival_age_s(ancdata: list, now_ns: int) -> float:
    """Seconds between the kernel's arrival stamp and `now_ns` (both CLOCK_REALTIME); 0 without one."""
    for level, kind, data in ancdata:
        if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS:
            sec, nsec = struct.unpack("qq" if len(data) >= 16 else "ii", data[:16] if len(data) >= 16 else data[:8])
            age_s = (now_ns - (sec * 1_000_000_000 + nsec)) * 1e-9
            # a wall-clock step between arrival and now must not make a sample look ancient or new
            return min(max(age_s, 0.0), _MAX_ARRIVAL_AGE_S)
    return 0.0


class _UdpTransport(Transport):
    """A non-blocking UDP socket read by the event loop's reader, or polled by the control tick.

    On every readiness it drains the socket (up to `_MAX_DRAIN` datagrams) and hands the whole
    batch over at once, each datagram with its age since the kernel received it. asyncio's own
    datagram transport reads one datagram per loop iteration, so a busy loop falls behind and
    works through old telemetry in order; here the link sees the backlog as one batch and keeps
    only the newest sample of each message.

    Polling: every datagram that wakes the event loop costs an epoll return, a loop iteration and
    a callback of its own (the autopilot streams ~80 a second, the tick runs at 50-200 Hz, and the
    tick reads the state anyway). So while `poll()` is called at least every `poll_fallback_s`
    (a control tick reading the state), the socket leaves the event loop's reader and is drained
    only by the polls; when the polls stop (no tick, a stalled or slow tick), `check_polling`
    (the link's 10 Hz watch) gives it back to the reader. The kernel's arrival stamps keep every
    sample's age honest either way; events (ACKs, heartbeats) wait at most one tick.
    """

    #: Polls at least this often keep the socket off the event loop's reader (s).
    poll_fallback_s = 0.05

    def __init__(self, endpoint: Endpoint) -> None:
        super().__init__(endpoint)
        self._sock: socket.socket | None = None
        self._peer: tuple | None = None
        self._stamped = False
        self.drains = 0
        self.max_batch = 0
        #: Drains by a poll (the rest: the event loop's reader), and times the reader came back.
        self.polled_drains = 0
        self.reader_restores = 0
        self._reading = False
        self._last_poll_s: float | None = None
        self._loop_thread: int | None = None

    @property
    def polling(self) -> bool:
        """True while the socket is read by polls only (off the event loop's reader)."""
        return self._sock is not None and not self._reading

    @property
    def connected(self) -> bool:
        return self._sock is not None and self._peer is not None

    @property
    def local_address(self) -> tuple | None:
        return None if self._sock is None else self._sock.getsockname()

    @property
    def peer(self) -> tuple | None:
        return self._peer

    def _accept(self, addr: tuple) -> bool:
        """Whether a datagram from `addr` is ours (and note its sender)."""
        return True

    def _open_socket(self, family: int, local: tuple) -> None:
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.setblocking(False)
            sock.bind(local)
        except OSError:
            sock.close()
            raise
        self._stamped = _kernel_stamping(sock)
        self._sock = sock
        asyncio.get_running_loop().add_reader(sock.fileno(), self._readable)
        self._reading = True
        self._loop_thread = threading.get_ident()

    def poll(self, now_s: float) -> None:
        sock = self._sock
        if sock is None or threading.get_ident() != self._loop_thread:
            return  # a read from another thread (a worker) must not touch the loop's socket
        last, self._last_poll_s = self._last_poll_s, now_s
        if self._reading and last is not None and now_s - last <= self.poll_fallback_s:
            asyncio.get_running_loop().remove_reader(sock.fileno())
            self._reading = False
        if self._drain() and not self._reading:
            self.polled_drains += 1

    def check_polling(self, now_s: float) -> None:
        sock = self._sock
        if sock is None or self._reading:
            return
        if self._last_poll_s is None or now_s - self._last_poll_s > self.poll_fallback_s:
            asyncio.get_running_loop().add_reader(sock.fileno(), self._readable)
            self._reading = True
            self.reader_restores += 1
            self._drain()  # what arrived since the last poll

    def _readable(self) -> None:
        self._drain()

    def _drain(self) -> bool:
        """Read every datagram waiting (at most `_MAX_DRAIN`) and deliver them as one batch;
        False if there was none."""
        sock = self._sock
        if sock is None:
            return False
        batch: list[tuple[bytes, list, tuple]] = []
        anc_size = socket.CMSG_SPACE(16) if self._stamped else 0
        for _ in range(_MAX_DRAIN):
            try:
                data, ancdata, _flags, addr = sock.recvmsg(_MAX_DATAGRAM, anc_size)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:  # ICMP port unreachable and the like: not fatal
                log.debug("udp receive error on %s: %s", self.endpoint, exc)
                break
            if not self._accept(addr):
                continue
            batch.append((data, ancdata, addr))
        if not batch:
            return False
        now_ns = time.time_ns()
        self.drains += 1
        self.max_batch = max(self.max_batch, len(batch))
        self._deliver_batch([(data, _arrival_age_s(anc, now_ns), addr) for data, anc, addr in batch])
        return True

    def send(self, data: bytes) -> bool:
        if self._sock is None or self._peer is None:
            self.tx_dropped += 1
            return False
        try:
            self._sock.sendto(data, self._peer)
        except OSError as exc:  # full send buffer (a stale setpoint is better dropped) or ICMP error
            log.debug("udp send failed on %s: %s", self.endpoint, exc)
            self.tx_dropped += 1
            return False
        self.tx_bytes += len(data)
        return True

    async def close(self) -> None:
        if self._sock is not None:
            if self._reading:
                try:
                    asyncio.get_running_loop().remove_reader(self._sock.fileno())
                except RuntimeError:  # pragma: no cover - no running loop at interpreter exit
                    pass
            self._reading = False
            self._sock.close()
            self._sock = None


class UdpInTransport(_UdpTransport):
    """Bind HOST:PORT; replies go to the address the last datagram came from.

    Once the link above has identified the autopilot it calls `pin_peer()`: from then on only
    the autopilot's own heartbeats may move the reply address, so a stray or hostile sender
    on our port cannot divert our setpoints.
    """

    def __init__(self, endpoint: Endpoint) -> None:
        super().__init__(endpoint)
        self.last_sender: tuple | None = None
        self._pinned = False

    def _accept(self, addr: tuple) -> bool:
        self.last_sender = addr
        if not self._pinned and addr != self._peer:
            self._peer = addr
        return True

    def pin_peer(self, addr: tuple | None = None) -> None:
        """Reply only to `addr` (default: the sender of the newest datagram read)."""
        addr = self.last_sender if addr is None else addr
        if addr is None:
            return
        if addr != self._peer:
            if self._peer is not None:
                log.info("flight controller at %s now at %s", self.endpoint, addr)
            self._peer = addr
        self._pinned = True

    async def open(self, on_data: DataCallback) -> None:
        self.on_data = on_data
        host = self.endpoint.host or "0.0.0.0"
        try:
            self._open_socket(socket.AF_INET6 if ":" in host else socket.AF_INET, (host, self.endpoint.port))
        except OSError as exc:
            raise OSError(exc.errno, f"cannot bind {self.endpoint}: {exc.strerror}") from exc


class UdpOutTransport(_UdpTransport):
    """Send to HOST:PORT from an ephemeral local port; accept replies from that address only."""

    async def open(self, on_data: DataCallback) -> None:
        self.on_data = on_data
        loop = asyncio.get_running_loop()
        infos = await loop.getaddrinfo(self.endpoint.host, self.endpoint.port, type=socket.SOCK_DGRAM)
        if not infos:  # pragma: no cover - getaddrinfo raises instead
            raise OSError(f"cannot resolve {self.endpoint}")
        family, _, _, _, addr = infos[0]
        self._open_socket(family, ("::" if family == socket.AF_INET6 else "0.0.0.0", 0))
        self._peer = addr

    def _accept(self, addr: tuple) -> bool:
        return self._peer is None or addr[:2] == self._peer[:2]  # only the autopilot we talk to


class _StreamProtocol(asyncio.Protocol):
    def __init__(self, owner: "TcpTransport") -> None:
        self._owner = owner
        self.lost = asyncio.get_running_loop().create_future()

    def data_received(self, data: bytes) -> None:
        self._owner._deliver(data, False)

    def connection_lost(self, exc: Exception | None) -> None:
        if not self.lost.done():
            self.lost.set_result(exc)


class TcpTransport(Transport):
    """Connect to HOST:PORT and keep reconnecting (with back-off) while open."""

    def __init__(self, endpoint: Endpoint, retry_min_s: float = 0.2, retry_max_s: float = 2.0) -> None:
        super().__init__(endpoint)
        self._retry_min_s = retry_min_s
        self._retry_max_s = retry_max_s
        self._transport: asyncio.Transport | None = None
        self._task: asyncio.Task | None = None
        self.connects = 0

    @property
    def connected(self) -> bool:
        return self._transport is not None and not self._transport.is_closing()

    async def open(self, on_data: DataCallback) -> None:
        self.on_data = on_data
        self._task = asyncio.get_running_loop().create_task(self._run(), name=f"tcp {self.endpoint}")

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        delay_s = self._retry_min_s
        while True:
            try:
                transport, protocol = await loop.create_connection(
                    lambda: _StreamProtocol(self), self.endpoint.host, self.endpoint.port
                )
            except OSError as exc:
                log.debug("tcp connect to %s failed: %s (retry in %.1f s)", self.endpoint, exc, delay_s)
                await asyncio.sleep(delay_s)
                delay_s = min(self._retry_max_s, delay_s * 2)
                continue
            sock = transport.get_extra_info("socket")
            if sock is not None:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._transport = transport
            self.connects += 1
            delay_s = self._retry_min_s
            log.info("tcp connected to %s", self.endpoint)
            exc = await protocol.lost
            self._transport = None
            log.warning("tcp connection to %s lost (%s); reconnecting", self.endpoint, exc or "closed by peer")

    def send(self, data: bytes) -> bool:
        t = self._transport
        if t is None or t.is_closing() or t.get_write_buffer_size() > _MAX_TCP_WRITE_BUFFER_BYTES:
            self.tx_dropped += 1
            return False
        t.write(data)
        self.tx_bytes += len(data)
        return True

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            self._task = None
        if self._transport is not None:
            self._transport.close()
            self._transport = None


class SerialTransport(Transport):
    """A UART via pyserial, read through the event loop's reader (no blocking reads)."""

    def __init__(self, endpoint: Endpoint) -> None:
        super().__init__(endpoint)
        self._serial = None

    @property
    def connected(self) -> bool:
        return self._serial is not None

    async def open(self, on_data: DataCallback) -> None:
        try:
            import serial  # type: ignore[import-not-found]
        except ImportError:
            raise TransportUrlError(
                f"{self.endpoint}: serial links need pyserial (pip install pyserial)"
            ) from None
        self.on_data = on_data
        self._serial = serial.Serial(self.endpoint.device, self.endpoint.baud, timeout=0, write_timeout=0)
        asyncio.get_running_loop().add_reader(self._serial.fileno(), self._readable)

    def _readable(self) -> None:
        try:
            data = os.read(self._serial.fileno(), 4096)
        except BlockingIOError:
            return
        except OSError as exc:
            log.error("serial read failed on %s: %s", self.endpoint, exc)
            return
        if data:
            self._deliver(data, False)

    def send(self, data: bytes) -> bool:
        if self._serial is None:
            self.tx_dropped += 1
            return False
        try:
            written = os.write(self._serial.fileno(), data)
        except (BlockingIOError, OSError):
            self.tx_dropped += 1
            return False
        if written < len(data):
            self.tx_dropped += 1
            return False
        self.tx_bytes += written
        return True

    async def close(self) -> None:
        if self._serial is not None:
            asyncio.get_running_loop().remove_reader(self._serial.fileno())
            self._serial.close()
            self._serial = None


def make_transport(url: str) -> Transport:
    """The transport for a flight-controller URL (not opened yet)."""
    endpoint = parse_url(url)
    if endpoint.scheme == "udpin":
        return UdpInTransport(endpoint)
    if endpoint.scheme == "udpout":
        return UdpOutTransport(endpoint)
    if endpoint.scheme == "tcp":
        return TcpTransport(endpoint)
    try:
        import serial  # type: ignore[import-not-found]  # noqa: F401
    except ImportError:
        raise TransportUrlError(f"{url!r}: serial links need pyserial (pip install pyserial)") from None
    return SerialTransport(endpoint)
