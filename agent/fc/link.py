"""MAVLink 2 link to one autopilot: pymavlink's codec over an `agent.fc.transport`.

Why this layer exists: link-keeping must never depend on anything else in the agent. It owns
three things and nothing more:

* reception, in the transport callback: frames are found by their headers (`agent.fc.frames`);
  those the agent does not read (`decode_ids`) are counted and skipped, and of a batch of
  datagrams read together only the newest sample of each state message is decoded
  (`latest_only_ids`), so a backlog is never worked through in order. The rest, whole frames
  already, go straight to pymavlink's frame decoder (`MAVLink.decode`: CRC, signature,
  unpack; its byte-by-byte parser only for bytes that are not whole frames); malformed, corrupt
  or wrongly signed frames are dropped, counted and logged (rate-limited), never raised;
* our own 1 Hz HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, component 191)
  from its own task, so a slow planner or a command waiting for its ACK cannot stop it;
* link health: the autopilot's system id is latched from its first HEARTBEAT (component 1);
  no autopilot HEARTBEAT for ``heartbeat_timeout_s`` marks the link down (logged, counted),
  and the next HEARTBEAT brings it back.

Higher layers (`agent.fc.client`) subscribe to decoded messages from the latched autopilot.
Time for link-loss decisions comes from the injected `clock`, so the 3 s rule is tested
exactly; the periodic tasks only decide *when to look*, with asyncio sleeps.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from typing import Callable

from pymavlink.dialects.v20 import ardupilotmega as mavlink  # the v2 codec directly, no mavutil

from agent.fc.frames import MAGIC_V1, MAGIC_V2, FrameHeader, next_magic, scan
from agent.fc.transport import Transport, make_transport

log = logging.getLogger(__name__)

OWN_COMPONENT_ID = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
AUTOPILOT_COMPONENT_ID = mavlink.MAV_COMP_ID_AUTOPILOT1  # 1

#: Polls closer together than this read the socket once (one tick asks for the state twice).
_POLL_DEDUP_S = 0.001

MessageCallback = Callable[[object, float], None]
#: A frame found in received bytes: its header, the buffer it is in, arrival stamp, sender.
_Item = tuple[FrameHeader, bytes, float, "tuple | None"]


class _RateLimitedLog:
    """At most one log line per `period_s` per key, with the number suppressed in between."""

    def __init__(self, period_s: float, clock: Callable[[], float]) -> None:
        self._period_s = period_s
        self._clock = clock
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def __call__(self, key: str, level: int, msg: str, *args: object) -> None:
        now = self._clock()
        last = self._last.get(key)
        if last is not None and now - last < self._period_s:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return
        self._last[key] = now
        n = self._suppressed.pop(key, 0)
        if n:
            log.log(level, msg + " (%d more since last report)", *args, n)
        else:
            log.log(level, msg, *args)


class _TransportWriter:
    """The `file` pymavlink's MAVLink.send writes packed frames to."""

    def __init__(self, link: "MavlinkLink") -> None:
        self._link = link

    def write(self, buf: bytes) -> None:
        self._link._write(buf)


class MavlinkLink:
    """One MAVLink 2 link to one autopilot (see module docstring)."""

    def __init__(
        self,
        transport: Transport | str,
        *,
        own_system_id: int | None = None,
        own_component_id: int = OWN_COMPONENT_ID,
        heartbeat_period_s: float = 1.0,
        heartbeat_timeout_s: float = 3.0,
        signing_key: bytes | None = None,
        signing_link_id: int = 0,
        clock: Callable[[], float] = time.monotonic,
        bad_frame_log_period_s: float = 5.0,
    ) -> None:
        if heartbeat_period_s <= 0 or heartbeat_timeout_s <= 0:
            raise ValueError("heartbeat_period_s and heartbeat_timeout_s must be positive")
        if own_system_id is not None and not 1 <= own_system_id <= 255:
            raise ValueError(f"own_system_id must be in 1..255, got {own_system_id}")
        self.transport = make_transport(transport) if isinstance(transport, str) else transport
        self.url = str(self.transport.endpoint)
        self._clock = clock
        self._own_system_id_fixed = own_system_id
        # Before the autopilot is known and without a configured id we speak as system 1.
        self.mav = mavlink.MAVLink(
            _TransportWriter(self), srcSystem=own_system_id or 1, srcComponent=own_component_id
        )
        self.mav.robust_parsing = True
        self.heartbeat_period_s = heartbeat_period_s
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.target_system: int | None = None
        self.target_component: int = AUTOPILOT_COMPONENT_ID
        self.last_autopilot_heartbeat = None
        self.last_heartbeat_s: float | None = None
        #: When the link was last declared lost (injected clock), None if never.
        self.last_loss_s: float | None = None
        self.link_up = False
        self._signing_guard = None
        self._counters: dict[str, int] = {
            "rx_frames": 0,
            "rx_bad": 0,
            "rx_foreign": 0,
            "tx": 0,
            "tx_dropped": 0,
            "heartbeats_sent": 0,
            "autopilot_heartbeats": 0,
            "link_losses": 0,
            "rx_lost": 0,
            "rx_skipped": 0,
            "rx_superseded": 0,
        }
        #: Message ids worth decoding (None: all). Other frames are counted and skipped by header.
        self.decode_ids: frozenset[int] | None = None
        #: State messages: of these only the newest sample in one batch of datagrams is decoded.
        self.latest_only_ids: frozenset[int] = frozenset()
        #: Called (msg_id, arrival stamp) for an autopilot frame skipped as superseded.
        self.on_superseded: Callable[[int, float], None] | None = None
        self._stream_buf = bytearray()
        self._last_poll_s = -math.inf
        #: Wall time spent in the reception callbacks (s): the agent's stage cost table reads it.
        self.rx_cost_s = 0.0
        #: The part of rx_cost_s spent inside `poll()`, i.e. inside the caller's own stage (a tick's
        #: plan reads the state): subtract it there to keep a stage table additive.
        self.rx_polled_cost_s = 0.0
        self._last_seq: int | None = None
        self._subscribers: list[MessageCallback] = []
        self._link_callbacks: list[Callable[[bool], None]] = []
        self._tasks: list[asyncio.Task] = []
        self._connected = asyncio.Event()
        self._bad_log = _RateLimitedLog(bad_frame_log_period_s, clock)
        if signing_key is not None:
            self.enable_signing(signing_key, link_id=signing_link_id)

    # --- signing (key loading lives in agent.fc.signing; this is the hook) ---------------
    def enable_signing(self, key: bytes, link_id: int = 0) -> None:
        """Sign every outgoing frame with `key` (32 bytes) and refuse unsigned or forged incoming ones.

        Refused frames come out of the parser as BAD_DATA and are counted in rx_bad as well as
        in rx_bad_signature / rx_unsigned_rejected.
        """
        from agent.fc.signing import enable_signing

        self._signing_guard = enable_signing(self.mav, key, link_id)

    @property
    def counters(self) -> dict[str, int]:
        merged = dict(self._counters)
        guard = self._signing_guard
        if guard is not None:
            merged["rx_bad_signature"] = guard.bad_signature_rejected
            merged["rx_unsigned_rejected"] = guard.unsigned_rejected
        return merged

    @property
    def signing(self) -> bool:
        return self.mav.signing.secret_key is not None

    # --- lifecycle --------------------------------------------------------------------------
    async def start(self) -> None:
        """Open the transport and start the heartbeat and link-watch tasks; returns at once."""
        self.transport.on_batch = self._on_batch
        await self.transport.open(self._on_data)
        loop = asyncio.get_running_loop()
        self._tasks = [
            loop.create_task(self._heartbeat_loop(), name=f"mavlink heartbeat {self.url}"),
            loop.create_task(self._watch_loop(), name=f"mavlink link watch {self.url}"),
        ]

    async def close(self) -> None:
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            try:
                await task
            except asyncio.CancelledError:
                pass
        self._tasks = []
        await self.transport.close()

    def subscribe(self, callback: MessageCallback) -> None:
        """`callback(msg, stamp_s)` for every valid message from the latched autopilot system."""
        self._subscribers.append(callback)

    async def wait_connected(self) -> None:
        await self._connected.wait()

    @property
    def connected(self) -> bool:
        """True once an autopilot HEARTBEAT has been seen (the target is latched)."""
        return self._connected.is_set()

    # --- transmit ---------------------------------------------------------------------------
    def send(self, msg: object) -> bool:
        """Pack and send one message without blocking; False if the transport dropped it."""
        before = self.transport.tx_dropped
        try:
            self.mav.send(msg)
        except Exception:  # a bad field value from a caller must not kill a task silently
            log.exception("cannot pack %s", getattr(msg, "get_type", lambda: msg)())
            self._counters["tx_dropped"] += 1
            return False
        ok = self.transport.tx_dropped == before
        if ok:
            self._counters["tx"] += 1
        else:
            self._counters["tx_dropped"] += 1
        return ok

    def send_frame(self, frame: bytes) -> bool:
        """Send one frame already packed against this codec (`agent.fc.setpoint`); False if the
        transport dropped it. Counted like `send`."""
        ok = self.transport.send(frame)
        self._counters["tx" if ok else "tx_dropped"] += 1
        return ok

    def _write(self, buf: bytes) -> None:
        self.transport.send(buf)

    def send_heartbeat(self) -> None:
        self.send(
            self.mav.heartbeat_encode(
                mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                mavlink.MAV_AUTOPILOT_INVALID,
                0,
                0,
                mavlink.MAV_STATE_ACTIVE,
            )
        )
        self._counters["heartbeats_sent"] += 1

    async def _heartbeat_loop(self) -> None:
        """Own heartbeat on an absolute schedule (no drift, no catch-up burst after a stall)."""
        loop = asyncio.get_running_loop()
        next_s = loop.time()
        while True:
            try:
                self.send_heartbeat()
            except Exception:  # never let the heartbeat die
                log.exception("heartbeat send failed")
            next_s += self.heartbeat_period_s
            now = loop.time()
            if next_s < now:  # we were stalled: skip the missed beats
                next_s = now + self.heartbeat_period_s
            await asyncio.sleep(next_s - now)

    async def _watch_loop(self) -> None:
        period_s = min(0.1, self.heartbeat_timeout_s / 10.0)
        transport = self.transport
        while True:
            transport.check_polling(time.monotonic())  # real time: when to look, not a link rule
            self.check_link(self._clock())
            await asyncio.sleep(period_s)

    def poll(self) -> None:
        """Take in what has arrived, now: a control tick about to read the state calls this
        (through `FlightController.state`), and while it does, reception rides on the tick's own
        wake-up instead of waking the event loop for every datagram (`agent.fc.transport`)."""
        now_s = time.monotonic()
        if now_s - self._last_poll_s < _POLL_DEDUP_S:
            return  # the same tick asking again (plan, prediction): the socket was just read
        self._last_poll_s = now_s
        before_s = self.rx_cost_s
        self.transport.poll(now_s)
        self.rx_polled_cost_s += self.rx_cost_s - before_s

    def check_link(self, now_s: float) -> bool:
        """Apply the heartbeat-timeout rule at `now_s`; returns link_up."""
        if self.link_up and self.last_heartbeat_s is not None:
            silence_s = now_s - self.last_heartbeat_s
            if silence_s > self.heartbeat_timeout_s:
                self.link_up = False
                self._counters["link_losses"] += 1
                self.last_loss_s = now_s
                log.warning(
                    "flight-controller link %s LOST: no autopilot heartbeat for %.1f s", self.url, silence_s
                )
                self._notify_link_change(False)
        return self.link_up

    # --- receive ----------------------------------------------------------------------------
    def _on_data(self, data: bytes, boundary: bool) -> None:
        """One chunk from the transport: a whole datagram (`boundary`) or a slice of a byte stream."""
        if boundary:
            self._on_batch([(data, 0.0, None)])
            return
        t0 = time.perf_counter_ns()
        try:
            self._on_stream_data(data)
        finally:
            self.rx_cost_s += (time.perf_counter_ns() - t0) * 1e-9

    def _on_stream_data(self, data: bytes) -> None:
        now_s = self._clock()
        buf = self._stream_buf
        buf += data
        frames: list[FrameHeader] = []
        i = 0
        while i < len(buf):
            found, i = scan(buf, i)
            frames.extend(found)
            if i >= len(buf) or buf[i] in (MAGIC_V2, MAGIC_V1):
                break  # all used, or a frame still arriving
            j = next_magic(buf, i + 1)
            self._bad("junk", "dropped %d bytes of non-MAVLink data", j - i)
            i = j
        view = bytes(buf[:i])
        del buf[:i]
        self._dispatch([(h, view, now_s, None) for h in frames])

    def _on_batch(self, datagrams: list[tuple[bytes, float, tuple | None]]) -> None:
        """Datagrams read together (each with its age since arrival): the frames in them are
        decoded in order, but of a state message only the newest sample (`latest_only_ids`)."""
        t0 = time.perf_counter_ns()
        try:
            self._batch(datagrams)
        finally:
            self.rx_cost_s += (time.perf_counter_ns() - t0) * 1e-9

    def _batch(self, datagrams: list[tuple[bytes, float, tuple | None]]) -> None:
        now_s = self._clock()
        items: list[_Item] = []
        for data, age_s, addr in datagrams:
            stamp_s = now_s - age_s
            frames, end = scan(data)
            items.extend((h, data, stamp_s, addr) for h in frames)
            if end < len(data):  # junk or a truncated frame: pymavlink's parser judges and counts it
                self._parse_raw(data[end:], stamp_s, addr)
        self._dispatch(items)

    def _dispatch(self, items: list[_Item]) -> None:
        """Decode and handle the frames in order; of a state message only the newest sample that
        decodes: when the newest fails its check (a bad CRC or signature: a forged frame that
        arrived last), the next older one is taken, so an injected frame cannot hide the real sample."""
        older: dict[tuple[int, int, int], list[int]] = {}
        if len(items) > 1 and self.latest_only_ids:
            for k, (h, _, _, _) in enumerate(items):
                if h.msg_id in self.latest_only_ids:
                    older.setdefault((h.msg_id, h.system_id, h.component_id), []).append(k)
        counters = self._counters
        decode = self.decode_ids
        for k, (h, buf, stamp_s, addr) in enumerate(items):
            counters["rx_frames"] += 1
            from_target = h.system_id == self.target_system and h.component_id == self.target_component
            if decode is not None and h.msg_id not in decode:
                counters["rx_skipped"] += 1
                if from_target:
                    self._count_sequence(h.seq)
                continue
            same = older.get((h.msg_id, h.system_id, h.component_id)) if older else None
            if same is not None and same[-1] != k:
                if from_target:
                    self._count_sequence(h.seq)  # judged with the newest, below
                continue
            msg = self._decode_frame(buf, h)
            if msg is not None:
                self._handle(msg, stamp_s, addr)
            if h.system_id == self.target_system and h.component_id == self.target_component:
                self._count_sequence(h.seq)  # after _handle: the first heartbeat latches the target
            if same is not None:
                self._fall_back(items, same[:-1], msg is None)

    def _fall_back(self, items: list[_Item], earlier: list[int], newest_failed: bool) -> None:
        """The older samples of a state message the newest superseded: counted as such, except
        that while the newest failed to decode they are tried, newest first, until one does."""
        for j in reversed(earlier):
            h, buf, stamp_s, addr = items[j]
            if newest_failed:
                msg = self._decode_frame(buf, h)
                if msg is not None:
                    self._handle(msg, stamp_s, addr)
                    newest_failed = False
                continue
            self._counters["rx_superseded"] += 1
            if self.on_superseded is not None and h.system_id == self.target_system \
                    and h.component_id == self.target_component:
                self.on_superseded(h.msg_id, stamp_s)

    def _decode_frame(self, buf: bytes, h: FrameHeader) -> object | None:
        """One whole frame through pymavlink's decoder (CRC, signature, unpack), without its
        byte-by-byte parser (which only finds the frame boundaries `scan` already found); a bad
        frame is dropped and counted as that parser would have reported it."""
        frame = bytearray(buf[h.start:h.start + h.size])
        try:
            if frame[0] == MAGIC_V2 and frame[2] & ~mavlink.MAVLINK_IFLAG_SIGNED:
                raise mavlink.MAVError(f"invalid incompat_flags 0x{frame[2]:x}")
            return self.mav.decode(frame)
        except mavlink.MAVError as exc:
            reason = str(exc.message)
            self._bad(reason.split(" ")[0] if reason else "bad", "dropped malformed MAVLink data: %s", reason)
        except Exception as exc:  # never let a codec failure escape the transport callback
            self._bad("parser", "MAVLink parser error: %s", exc)
        return None

    def _reset_parser(self) -> None:
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        self.mav.expected_length = mavlink.HEADER_LEN_V1 + 2

    def _parse_raw(self, data: bytes, now_s: float, addr: tuple | None) -> None:
        """The rest of a datagram that is not whole frames, through pymavlink's own parser."""
        try:
            msgs = self.mav.parse_buffer(data)
        except Exception as exc:  # robust_parsing should prevent this; never let it escape
            self._bad("parser", "MAVLink parser error: %s", exc)
            self._reset_parser()
            return
        if self.mav.buf_len() > 0:
            self._bad("truncated", "dropped a truncated MAVLink frame (%d bytes)", self.mav.buf_len())
            self._reset_parser()
        for msg in msgs or ():
            self._counters["rx_frames"] += 1
            if msg.get_srcSystem() == self.target_system and msg.get_srcComponent() == self.target_component:
                self._count_sequence(msg.get_seq())
            self._handle(msg, now_s, addr)

    def _bad(self, key: str, fmt: str, *args: object) -> None:
        self._counters["rx_bad"] += 1
        self._bad_log(key, logging.WARNING, "%s: " + fmt, self.url, *args)

    def _handle(self, msg: object, now_s: float, addr: tuple | None = None) -> None:
        """One decoded message, received at `now_s` from `addr` (None: the stream's one peer)."""
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            reason = getattr(msg, "reason", "")
            self._bad(reason.split(" ")[0] if reason else "bad", "dropped malformed MAVLink data: %s", reason)
            return
        if mtype.startswith("UNKNOWN_"):
            return
        src_system = msg.get_srcSystem()
        src_component = msg.get_srcComponent()
        if mtype == "HEARTBEAT":
            self._on_heartbeat(msg, src_system, src_component, now_s, addr)
        if self.target_system is None or src_system != self.target_system:
            self._counters["rx_foreign"] += 1
            return
        for callback in self._subscribers:
            try:
                callback(msg, now_s)
            except Exception:
                self._bad_log("subscriber", logging.ERROR, "subscriber failed on %s", mtype)
                log.debug("subscriber traceback", exc_info=True)

    def _count_sequence(self, seq: int) -> None:
        """Frames lost on the way from the autopilot, from gaps in its MAVLink sequence numbers."""
        last = self._last_seq
        self._last_seq = seq
        if last is None:
            return
        gap = (seq - last - 1) & 0xFF
        if 0 < gap < 128:  # larger: a reordered or duplicated frame, or the autopilot restarted
            self._counters["rx_lost"] += gap

    def _on_heartbeat(self, msg: object, src_system: int, src_component: int, now_s: float,
                      addr: tuple | None = None) -> None:
        if src_component != AUTOPILOT_COMPONENT_ID or msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
            return  # a GCS, a camera, another companion computer
        if self.target_system is None:
            self.target_system = src_system
            self.target_component = src_component
            if self._own_system_id_fixed is None:
                self.mav.srcSystem = src_system  # an onboard computer shares its vehicle's id
            log.info(
                "flight controller at %s: system %d, autopilot type %d, vehicle type %d",
                self.url,
                src_system,
                msg.autopilot,
                msg.type,
            )
        elif src_system != self.target_system:
            return
        self._counters["autopilot_heartbeats"] += 1
        self.last_autopilot_heartbeat = msg
        self.last_heartbeat_s = now_s
        pin = getattr(self.transport, "pin_peer", None)
        if pin is not None:
            pin(addr)  # replies go to where the autopilot's heartbeats come from, nobody else
        if not self.link_up:
            recovered = self._connected.is_set()
            if recovered:
                log.warning("flight-controller link %s RECOVERED", self.url)
            self.link_up = True
            self._notify_link_change(True)
        self._connected.set()

    def on_link_change(self, callback: Callable[[bool], None]) -> None:
        """`callback(link_up)` whenever the link goes down or comes back (not on first connect)."""
        self._link_callbacks.append(callback)

    def _notify_link_change(self, up: bool) -> None:
        if up and self._counters["link_losses"] == 0:
            return  # the first connection is not a change listeners care about
        for callback in self._link_callbacks:
            try:
                callback(up)
            except Exception:
                log.exception("link-change callback failed")
