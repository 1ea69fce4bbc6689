"""The mock's I/O shell: one UDP endpoint per vehicle, the physics clock, link faults.

Everything that touches sockets, the event loop or the wall clock is here; the behaviour is
in `sitl_mock.autopilot` (pure-ish) and `sitl_mock.vehicle`/`world` (pure). One asyncio loop
serves all K vehicles of a process:

* the physics loop steps the World at `physics_dt_s` of simulation time, paced against the
  wall clock times `speedup` (absolute schedule: no drift; when behind, it catches up at most
  `max_catchup_steps` per wakeup and counts the lateness), then ticks every autopilot and
  sends what is due;
* each vehicle has its own UDP socket bound to `local_host:(local_port_base + id)` (a host may
  name the vehicle, `10.201.{id}.1`: one link per vehicle, as in the network lab) (or an
  ephemeral port). It answers every address that sends to it, as PX4 SITL does, and streams
  to the default remote `remote_host:(remote_port_base + id)` plus every client heard within
  `client_timeout_s`;
* link faults act here, between the codec and the socket: a dropped link for a period,
  added latency, random loss per direction (up = client -> vehicle).

Each frame is packed once per message and the same bytes go to every destination.
"""

from __future__ import annotations

import asyncio
import collections
import json
import logging
import math
import os
import random
import signal
import struct
import threading
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Iterable, Mapping

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from sitl_mock.autopilot import Autopilot

log = logging.getLogger("sitl_mock.server")

Address = tuple[str, int]


@dataclass(frozen=True, slots=True)
class LinkFaults:
    """Faults on every vehicle's link. Times are simulation seconds (speedup-invariant)."""

    #: (start_s, duration_s): the link is down (nothing in, nothing out) in [start, start+duration).
    drops: tuple[tuple[float, float], ...] = ()
    latency_s: float = 0.0
    #: Fraction of datagrams lost client -> vehicle ("up") and vehicle -> client ("down").
    loss_up: float = 0.0
    loss_down: float = 0.0

    def __post_init__(self) -> None:
        for name in ("loss_up", "loss_down"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"LinkFaults.{name} must be in [0, 1], got {value}")
        if not math.isfinite(self.latency_s) or self.latency_s < 0:
            raise ValueError(f"LinkFaults.latency_s must be >= 0, got {self.latency_s}")
        for start_s, duration_s in self.drops:
            if not (math.isfinite(start_s) and math.isfinite(duration_s)) or duration_s <= 0:
                raise ValueError(f"bad link drop {start_s}:{duration_s}")

    def link_down(self, sim_s: float) -> bool:
        return any(start <= sim_s < start + dur for start, dur in self.drops)


@dataclass(frozen=True, slots=True)
class ServerConfig:
    remote_host: str = "127.0.0.1"
    remote_port_base: int = 14540
    local_host: str = "127.0.0.1"
    #: Vehicle N binds local_port_base + N; 0 = an ephemeral port per vehicle.
    local_port_base: int = 14580
    speedup: float = 1.0
    #: A client address is streamed to while it has sent something within this many wall seconds.
    client_timeout_s: float = 5.0
    faults: LinkFaults = field(default_factory=LinkFaults)
    seed: int = 0
    #: Steps run per wakeup at most when behind; the rest is counted as real-time overrun.
    max_catchup_steps: int = 50
    #: MAVLink 2 signing key (32 bytes) or None; with a key, unsigned input is refused.
    signing_key: bytes | None = None
    #: Frames due at once share a datagram up to this size (1 = one frame per datagram).
    max_datagram_bytes: int = 1200
    #: Keep this many physics-step lateness samples (for the bench and the summary).
    lateness_samples: int = 100_000

    def __post_init__(self) -> None:
        if not math.isfinite(self.speedup) or self.speedup <= 0:
            raise ValueError(f"speedup must be > 0, got {self.speedup}")


@dataclass(slots=True)
class LinkCounters:
    datagrams_in: int = 0
    datagrams_out: int = 0
    bytes_in: int = 0
    messages_in: int = 0
    bad_frames: int = 0
    truncated_frames: int = 0
    dropped_up_loss: int = 0
    dropped_down_loss: int = 0
    dropped_link_down: int = 0
    send_errors: int = 0
    encode_errors: int = 0


@dataclass(frozen=True, slots=True)
class DecodedDatagram:
    messages: tuple[Any, ...]
    bad_frames: int  # bad prefix, bad CRC, bad signature, undecodable
    truncated_frames: int  # a fragment left at the end of the datagram


def decode_datagram(codec: Any, data: bytes) -> DecodedDatagram:
    """All whole MAVLink frames in one UDP datagram. Never raises.

    A datagram carries whole frames, so whatever is left over is a fragment: it is counted and
    dropped with its datagram (the codec's buffer is reset), and can never corrupt the next one.
    """
    try:
        msgs = codec.parse_buffer(data) or []
        failed = 0
    except Exception:  # robust_parsing should make this unreachable; a hostile datagram must not escape
        msgs, failed = [], 1
    truncated = 1 if codec.buf_len() > 0 else 0
    codec.buf = bytearray()
    codec.buf_index = 0
    codec.expected_length = mavlink2.HEADER_LEN_V1 + 2
    codec.have_prefix_error = False
    good = tuple(m for m in msgs if m.get_type() != "BAD_DATA")
    return DecodedDatagram(good, failed + len(msgs) - len(good), truncated)


class VehicleLink(asyncio.DatagramProtocol):
    """One vehicle's UDP endpoint: decode, hand to the autopilot, encode and send replies."""

    def __init__(self, server: "SimServer", autopilot: Autopilot, vehicle_id: int, remote: Address | None) -> None:
        self.server = server
        self.ap = autopilot
        self.vehicle_id = vehicle_id
        self.remote = remote
        self.counters = LinkCounters()
        self.clients: dict[Address, float] = {}  # address -> wall time last heard
        self.transport: asyncio.DatagramTransport | None = None
        self._codec = mavlink2.MAVLink(None, srcSystem=autopilot.system_id, srcComponent=1)
        self._codec.robust_parsing = True
        self.signing_guard = None
        if server.config.signing_key is not None:
            self._set_signing_key(server.config.signing_key)
        self._rng = random.Random(server.config.seed * 1009 + vehicle_id)
        self._dest_cache: list[Address] = []
        self._dest_cache_wall = -math.inf

    # -------------------------------------------------------------- signing
    def _set_signing_key(self, key: bytes, initial_timestamp: int | None = None) -> None:
        """Sign and check with `key`, accepting unsigned only what the profile's autopilot does.

        ArduPilot (seen on ArduCopter 4.7 SITL) signs its output on a port only once a correctly
        signed frame has arrived there; until then its frames go out unsigned. The mock does the
        same for that profile (one port per vehicle), PX4's signs at once.
        """
        from agent.fc.signing import UNSIGNED_ACCEPTED_BY_AUTOPILOT, enable_signing  # the shared implementation

        accepted = UNSIGNED_ACCEPTED_BY_AUTOPILOT.get(self.ap.profile.name, ())
        self.signing_guard = enable_signing(self._codec, key, link_id=self.vehicle_id & 0xFF,
                                            allowed_unsigned_ids=accepted, initial_timestamp=initial_timestamp)
        if self.ap.profile.name == "ardupilot":
            self._codec.signing.sign_outgoing = self._codec.signing.goodsig_count > 0

    def _setup_signing(self, msg: Any) -> None:
        """SETUP_SIGNING as ArduPilot handles it (GCS_Signing.cpp): refused while armed; an
        all-zero key and timestamp turns signing off; otherwise the key is stored and used at
        once, our timestamp 60 s past the one given (ArduPilot's guard against a replay window
        after a reboot). No reply. Only reaches here if it passed the signing check itself: once
        keyed, an unsigned or wrongly signed SETUP_SIGNING is refused like any other message."""
        from agent.fc.signing import disable_signing

        if self.ap.armed:
            self.ap._say(3, "ERROR: Won't setup signing when armed")
            return
        key = bytes(msg.secret_key)
        if not any(key) and msg.initial_timestamp == 0:
            disable_signing(self._codec)
            self.signing_guard = None
            log.warning("vehicle %d: signing turned off by SETUP_SIGNING", self.vehicle_id)
            return
        self._set_signing_key(key, initial_timestamp=int(msg.initial_timestamp) + 60 * 100_000)
        log.info("vehicle %d: signing key set by SETUP_SIGNING", self.vehicle_id)

    # -------------------------------------------------------------- asyncio callbacks
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable from a client that went away: harmless, counted.
        self.counters.send_errors += 1

    def datagram_received(self, data: bytes, addr: Address) -> None:
        c = self.counters
        c.datagrams_in += 1
        c.bytes_in += len(data)
        faults = self.server.config.faults
        if faults.link_down(self.server.sim_time_s):
            c.dropped_link_down += 1
            return
        if faults.loss_up > 0 and self._rng.random() < faults.loss_up:
            c.dropped_up_loss += 1
            return
        if faults.latency_s > 0:
            self.server.loop.call_later(self.server.wall_delay(faults.latency_s), self._receive, data, addr)
        else:
            self._receive(data, addr)

    # -------------------------------------------------------------- receive / send
    def _receive(self, data: bytes, addr: Address) -> None:
        decoded = decode_datagram(self._codec, data)
        self.counters.bad_frames += decoded.bad_frames
        self.counters.truncated_frames += decoded.truncated_frames
        if not decoded.messages:
            return  # garbage does not make its sender a client
        if addr not in self.clients:
            log.info("vehicle %d: new client %s:%d", self.vehicle_id, *addr)
            self._dest_cache_wall = -math.inf
        self.clients[addr] = self.server.loop.time()
        now_s = self.server.sim_time_s
        out: list[Any] = []
        for msg in decoded.messages:
            self.counters.messages_in += 1
            if msg.get_type() == "SETUP_SIGNING":
                self._setup_signing(msg)
                continue
            try:
                out.extend(self.ap.handle(msg, now_s))
            except Exception:  # a bug in a handler must not kill the vehicle; it is logged loudly
                log.exception("vehicle %d: handler failed on %s", self.vehicle_id, msg.get_type())
                self.counters.bad_frames += 1
        if out:
            self.send(out)

    def destinations(self) -> list[Address]:
        now = self.server.loop.time()
        if now - self._dest_cache_wall < 0.5:
            return self._dest_cache
        timeout = self.server.config.client_timeout_s
        for addr, heard in list(self.clients.items()):
            if now - heard > timeout:
                del self.clients[addr]
                log.info("vehicle %d: client %s:%d timed out", self.vehicle_id, *addr)
        dests = list(self.clients)
        if self.remote is not None and self.remote not in self.clients:
            dests.append(self.remote)
        self._dest_cache = dests
        self._dest_cache_wall = now
        return dests

    def send(self, msgs: Iterable[Any]) -> None:
        """Pack each message once and send the frames, several per datagram (as PX4 does: one
        UDP packet carries what is due at once, up to `max_datagram_bytes`), to every destination."""
        transport = self.transport
        if transport is None:
            return
        codec = self._codec
        if self.signing_guard is not None and not codec.signing.sign_outgoing and codec.signing.goodsig_count:
            codec.signing.sign_outgoing = True  # the first signed frame has arrived (ArduPilot)
        if codec.srcSystem != self.ap.system_id:  # MAV_SYS_ID changed and the autopilot rebooted
            codec.srcSystem = self.ap.system_id
        limit = self.server.config.max_datagram_bytes
        datagrams: list[bytes] = []
        chunk = b""
        for msg in msgs:
            try:
                frame = msg.pack(codec)
            except (struct.error, TypeError, ValueError, OverflowError):  # a field out of its wire range
                log.exception("vehicle %d: cannot encode %s; not sent", self.vehicle_id, msg.get_type())
                self.counters.encode_errors += 1
                continue
            codec.seq = (codec.seq + 1) & 0xFF
            if chunk and len(chunk) + len(frame) > limit:
                datagrams.append(chunk)
                chunk = b""
            chunk += frame
        if chunk:
            datagrams.append(chunk)
        faults = self.server.config.faults
        if faults.link_down(self.server.sim_time_s):
            self.counters.dropped_link_down += len(datagrams)
            return
        dests = self.destinations()
        lossy = faults.loss_down > 0
        for datagram in datagrams:
            for addr in dests:
                if lossy and self._rng.random() < faults.loss_down:
                    self.counters.dropped_down_loss += 1
                    continue
                if faults.latency_s > 0:
                    self.server.loop.call_later(self.server.wall_delay(faults.latency_s), self._sendto, datagram, addr)
                else:
                    self._sendto(datagram, addr)

    def _sendto(self, frame: bytes, addr: Address) -> None:
        if self.transport is None or self.transport.is_closing():
            return
        try:
            self.transport.sendto(frame, addr)
            self.counters.datagrams_out += 1
        except OSError:
            self.counters.send_errors += 1

    @property
    def local_address(self) -> Address:
        assert self.transport is not None
        return self.transport.get_extra_info("sockname")[:2]


@dataclass(frozen=True, slots=True)
class ClockStats:
    """How well the physics loop kept to its schedule."""

    steps: int
    sim_time_s: float
    wall_time_s: float
    realtime_factor: float  # sim seconds per wall second / speedup (1.0 = on schedule)
    lateness_median_ms: float
    lateness_p99_ms: float
    lateness_max_ms: float
    overrun_steps: int  # steps skipped from the schedule because the loop could not keep up


class SimServer:
    """K autopilots on one World, served over UDP on one asyncio loop."""

    def __init__(self, world: Any, autopilots: Mapping[int, Autopilot], config: ServerConfig = ServerConfig()) -> None:
        self.world = world
        self.autopilots = dict(autopilots)
        self.config = config
        self.links: dict[int, VehicleLink] = {}
        self.loop: asyncio.AbstractEventLoop = None  # type: ignore[assignment]
        self._wall0 = 0.0
        self._sim0 = 0.0
        self._lateness_s: collections.deque[float] = collections.deque(maxlen=config.lateness_samples)
        self._steps = 0
        self._overrun_steps = 0
        self._stop_requested = False
        self._started = False

    @property
    def sim_time_s(self) -> float:
        return float(self.world.time_s)

    def wall_delay(self, sim_delay_s: float) -> float:
        return sim_delay_s / self.config.speedup

    # -------------------------------------------------------------- lifecycle
    async def start(self) -> dict[int, Address]:
        """Bind every vehicle's endpoint. Returns id -> bound (host, port)."""
        self.loop = asyncio.get_running_loop()
        cfg = self.config
        try:
            for vid, ap in sorted(self.autopilots.items()):
                port = 0 if cfg.local_port_base == 0 else cfg.local_port_base + vid
                remote_host = host_for(cfg.remote_host, vid)
                remote = None if cfg.remote_port_base <= 0 else (remote_host, cfg.remote_port_base + vid)
                link = VehicleLink(self, ap, vid, remote)
                await self.loop.create_datagram_endpoint(lambda link=link: link,
                                                         local_addr=(host_for(cfg.local_host, vid), port))
                self.links[vid] = link
        except OSError:
            self.close()
            raise
        self._started = True
        return self.ports()

    def ports(self) -> dict[int, Address]:
        return {vid: link.local_address for vid, link in self.links.items()}

    def close(self) -> None:
        for link in self.links.values():
            if link.transport is not None:
                link.transport.close()

    def stop(self) -> None:
        self._stop_requested = True

    async def run(self, duration_s: float | None = None) -> ClockStats:
        """Run the physics clock until `stop()` (or for `duration_s` wall seconds)."""
        if not self._started:
            await self.start()
        loop = self.loop
        world = self.world
        dt = float(world.physics_dt_s)
        speedup = self.config.speedup
        self._wall0 = loop.time()
        self._sim0 = float(world.time_s)
        end_wall = math.inf if duration_s is None else self._wall0 + duration_s
        links = list(self.links.values())
        lateness = self._lateness_s
        max_steps = self.config.max_catchup_steps
        step_index = 0  # steps since run() began, so the schedule is absolute (no drift)
        while not self._stop_requested:
            now = loop.time()
            if now >= end_wall:
                break
            n = 0
            while n < max_steps:
                due = self._wall0 + (step_index + 1) * dt / speedup
                if due > now:
                    break
                lateness.append(now - due)
                world.step()
                step_index += 1
                self._steps += 1
                sim_now = float(world.time_s)
                for link in links:
                    out = link.ap.tick(sim_now)
                    if out:
                        link.send(out)
                n += 1
                now = loop.time()
            if n == max_steps:
                # Could not keep up: drop the backlog from the schedule instead of bursting later.
                behind = int((now - self._wall0) * speedup / dt) - step_index
                if behind > 0:
                    self._overrun_steps += behind
                    self._wall0 += behind * dt / speedup
            next_due = self._wall0 + (step_index + 1) * dt / speedup
            # A plain sleep to the next step (at most a physics step): stop() is seen within one
            # step, and no task or timer is created per wakeup (that was a measurable cost at K=50).
            delay = min(next_due, end_wall) - loop.time()
            await asyncio.sleep(delay if delay > 0 else 0)
        return self.clock_stats()

    def clock_stats(self) -> ClockStats:
        wall = max(1e-9, self.loop.time() - self._wall0) if self.loop else 1e-9
        sim = float(self.world.time_s) - self._sim0
        lat = sorted(self._lateness_s)

        def pct(q: float) -> float:
            if not lat:
                return 0.0
            return lat[min(len(lat) - 1, int(q * (len(lat) - 1) + 0.5))] * 1000.0

        return ClockStats(
            steps=self._steps,
            sim_time_s=sim,
            wall_time_s=wall,
            realtime_factor=sim / wall / self.config.speedup,
            lateness_median_ms=pct(0.5),
            lateness_p99_ms=pct(0.99),
            lateness_max_ms=(lat[-1] * 1000.0) if lat else 0.0,
            overrun_steps=self._overrun_steps,
        )

    def counters(self) -> dict[int, dict[str, int]]:
        out = {}
        for vid, link in self.links.items():
            merged = asdict(link.counters)
            merged.update(asdict(link.ap.counters))
            if link.signing_guard is not None:
                merged.update(asdict(link.signing_guard.counters(link._codec)))
            out[vid] = merged
        return out

    def signing_refusals(self) -> dict[int, dict[str, dict[str, int]]]:
        """Per vehicle, signing's refusals by kind (unsigned, bad_signature, replayed) and message
        name, and what was accepted unsigned (unsigned_accepted); empty without signing."""
        return {vid: {k: dict(v) for k, v in link.signing_guard.by_kind.items()}
                for vid, link in self.links.items() if link.signing_guard is not None}

    def ready_info(self) -> dict[str, Any]:
        """What launchers and tests need to find the vehicles: pid and ports, per vehicle."""
        cfg = self.config
        vehicles = []
        for vid, link in sorted(self.links.items()):
            host, port = link.local_address
            vehicles.append(
                {
                    "id": vid,
                    "system_id": link.ap.system_id,
                    "local_host": host,
                    "local_port": port,
                    "remote_host": None if link.remote is None else link.remote[0],
                    "remote_port": None if link.remote is None else link.remote[1],
                    "profile": link.ap.profile.name,
                }
            )
        return {"pid": os.getpid(), "speedup": cfg.speedup, "vehicles": vehicles}


def host_for(template: str, vehicle_id: int) -> str:
    """A host option for one vehicle: `{id}` becomes its id, so each vehicle can have its own
    address (e.g. one link per vehicle, as a serial cable per flight controller)."""
    return template.replace("{id}", str(vehicle_id))


def write_json_atomic(path: str, data: Any) -> None:
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(data, fh, indent=1)
        fh.write("\n")
    os.replace(tmp, path)


class BackgroundServer:
    """Run a SimServer on its own event loop in a daemon thread (tests, embedding).

    >>> with BackgroundServer(server) as bg: port = bg.ports[1][1]
    """

    def __init__(self, server: SimServer) -> None:
        self.server = server
        self.ports: dict[int, Address] = {}
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._main, name="sitl-mock", daemon=True)
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self.stats: ClockStats | None = None

    def _main(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self.ports = self._loop.run_until_complete(self.server.start())
        except BaseException as exc:  # reported to the starting thread
            self._error = exc
            self._ready.set()
            return
        self._ready.set()
        try:
            self.stats = self._loop.run_until_complete(self.server.run())
        finally:
            self.server.close()
            self._loop.run_until_complete(asyncio.sleep(0))
            self._loop.close()

    def call(self, fn: Callable[[], Any]) -> Any:
        """Run `fn` on the server's loop thread and return its result (thread-safe inspection)."""
        async def wrapper() -> Any:
            return fn()

        return asyncio.run_coroutine_threadsafe(wrapper(), self._loop).result(timeout=5.0)

    def __enter__(self) -> "BackgroundServer":
        self._thread.start()
        self._ready.wait(timeout=10.0)
        if self._error is not None:
            raise self._error
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._loop.is_running():
            self._loop.call_soon_threadsafe(self.server.stop)
        self._thread.join(timeout=10.0)


def install_signal_handlers(loop: asyncio.AbstractEventLoop, on_stop: Callable[[], None],
                            on_dump: Callable[[], None]) -> None:
    """SIGINT/SIGTERM -> clean stop; SIGUSR1 -> write the ground-truth records now."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, on_stop)
    if hasattr(signal, "SIGUSR1"):
        loop.add_signal_handler(signal.SIGUSR1, on_dump)


def wall_clock_s() -> float:
    return time.time()
