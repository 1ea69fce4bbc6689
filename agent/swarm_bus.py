"""The swarm bus: one Zenoh peer session per drone, latest-value neighbour slots, liveliness.

Key expressions (all under `swarm/<swarm>/`):

    agent/<id>/state    StateMsg (state + predicted plan), at the tick rate / publish_divisor
    agent/<id>/alive    liveliness token, held for the life of the process
    agent/<id>/health   HealthMsg at 1 Hz
    agent/<id>/seen/<j> queryable: drone <id>'s last StateMsg from drone j, its age in the attachment
    cmd/reference       ReferenceMsg from the coordinator (swarmctl)
    cmd/mission         MissionCmdMsg from the coordinator

Why it is built like this:
- A neighbour's states arrive into a small ring that Zenoh keeps (`RingChannel`): no Python
  runs per message. `snapshot(now_s)`, once per tick, takes each ring's samples and decodes only
  the newest that fully validates; the guard against replays advances only on that one, and a
  garbage sample never hides the last good one (the older samples still in the ring, then the
  last accepted state). Older samples of that tick are only checked cheaply (so garbage is still
  counted). The loop never waits on the network.
- A drone subscribes per neighbour id (`subscribe_neighbours`), so its message load grows
  with its neighbours, not with the swarm. Health (1 Hz, with a coarse position) can be
  watched swarm-wide to find drones that come near.
- A state's age is `now - (stamp + offset)`, the sender's stamp on our clock (agent.clock_offset
  estimates each sender's offset as the lower envelope of receipt - stamp), never less than its
  receipt age: it includes transit and queueing, and a skewed clock cannot make it look fresh.
- Liveliness: a neighbour whose token goes is stale at once and lost `LIVELINESS_GRACE_S` later
  (clean exit, crash: the link drops; hung: the 1 s link lease expires), unless a state it sent
  after the token went arrives meanwhile: then its token flapped, and its data decides.
- Every refused payload is dropped, counted per reason and logged (rate-limited); nothing
  raised in a callback can reach Zenoh. Payload bytes and messages are counted per kind and
  direction (`traffic()`).
- On a shared radio (`zenoh.state_multicast`), states and health go on a UDP multicast group of
  our own instead (agent.mcast_channel: one copy on the air, whatever the number of receivers);
  its receiver thread only reads a datagram's type and sender and puts a subscribed sender's
  state in the same kind of ring, with its receipt time; everything else is unchanged. Zenoh
  keeps liveliness, the `seen` queryable and the coordinator's commands.
- A drone whose agent died stops publishing, but its autopilot holds it in the air: a drone
  that subscribes to it later would never hear of it. So every drone answers queries for the
  last state it holds of others (`agent/<id>/seen/<j>`, the message as received and its age),
  and asks the swarm whenever it subscribes to a drone. The answer enters the slot with its
  true age, so the drone is lost (a still obstacle) or stale as it really is.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import struct
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass
from enum import Enum
from types import MappingProxyType
from typing import Any, Callable, Collection, Iterable, Mapping

import numpy as np
import zenoh

from agent import wire
from agent.clock_offset import ClockOffsets
from agent.config import DroneConfig, NeighboursSection, StateMulticastSection, ZenohSection
from agent.msg_auth import TRAILER_BYTES, sign_command, sign_state, verify_command
from agent.fc.signing import SigningError, load_signing_key
from agent.flood import FloodEpisode, SourceBudget
from agent.mcast_channel import MulticastChannel
from agent.state_intake import StateIntake
from agent.wire import (
    COORDINATOR_ID, HealthMsg, MissionCmdMsg, MsgType, ReferenceMsg, StateMsg, WireError,
)
from agent.zenoh_config import build_zenoh_config

__all__ = [
    "BusError",
    "NeighbourStatus",
    "NeighbourView",
    "NeighbourSnapshot",
    "Received",
    "SwarmBus",
    "Coordinator",
    "state_key",
    "alive_key",
    "health_key",
    "seen_key",
    "reference_key",
    "mission_key",
]

log = logging.getLogger("agent.swarm_bus")

#: How often one drop reason is logged at most (s, wall clock).
DROP_LOG_PERIOD_S = 5.0


def state_key(swarm: str, drone_id: int | str) -> str:
    return f"swarm/{swarm}/agent/{drone_id}/state"


def alive_key(swarm: str, drone_id: int | str) -> str:
    return f"swarm/{swarm}/agent/{drone_id}/alive"


def health_key(swarm: str, drone_id: int | str) -> str:
    return f"swarm/{swarm}/agent/{drone_id}/health"


def seen_key(swarm: str, holder_id: int | str, drone_id: int | str) -> str:
    """Where `holder_id` answers with the last state it holds of `drone_id`."""
    return f"swarm/{swarm}/agent/{holder_id}/seen/{drone_id}"


#: The age (s) that comes with a state answered from another drone's memory: little-endian float64.
_SEEN_AGE = struct.Struct("<d")
#: An answered state older than this is refused (nobody avoids a drone on hour-old news).
SEEN_MAX_AGE_S = 3600.0


def reference_key(swarm: str) -> str:
    return f"swarm/{swarm}/cmd/reference"


def mission_key(swarm: str) -> str:
    return f"swarm/{swarm}/cmd/mission"


#: How long a neighbour whose liveliness token went stays stale before it is lost, unless a
#: state it sent after the token went arrives: long enough for a few of its states to come
#: through (5 at 50 Hz), short against the lease (1 s) that tells a hung peer.
LIVELINESS_GRACE_S = 0.1
#: How many of a neighbour's newest states Zenoh holds between two ticks (a tick decodes the
#: newest that validates): a garbage sample cannot hide a good one unless this many arrive
#: between two ticks (a flood; Zenoh access control keeps unknown publishers off the keys).
STATE_RING = 8
#: The coordinator's messages: on the state group too where there is one (`Coordinator`).
_COMMAND_TYPES = frozenset((int(MsgType.REFERENCE), int(MsgType.MISSION_CMD)))
#: Payload kinds counted by `traffic()`; "other": datagrams on the state group that are none of ours.
KINDS = ("state", "health", "seen", "cmd", "other")
#: Opens the state channel for a bus: (on_datagram, clock) -> a MulticastChannel (tests give one
#: over a loopback socket, `MulticastChannel.over_socket`).
ChannelFactory = Callable[[Callable[[bytes, float], None], Callable[[], float]], MulticastChannel]


def load_command_key(path: str) -> bytes:
    """swarm.command_key_file's 32-byte key (the format and checks of fc.signing_key_file);
    ValueError naming the field for a key that cannot be used."""
    try:
        return bytes(load_signing_key(path))
    except SigningError as exc:
        raise ValueError(f"swarm.command_key_file: {exc}") from None


def load_state_keys(keys_dir: str, ids: Iterable[int]) -> dict[int, bytes]:
    """swarm.state_keys_dir's keys, one per drone id (`drone-<id>.key`, the format and checks of
    fc.signing_key_file); ValueError naming the field and the drone for one that cannot be used."""
    import os

    if not os.path.isdir(keys_dir):
        raise ValueError(f"swarm.state_keys_dir: {keys_dir!r} is not a directory")
    keys = {}
    for drone_id in sorted(ids):
        path = os.path.join(keys_dir, f"drone-{drone_id}.key")
        try:
            keys[drone_id] = bytes(load_signing_key(path))
        except SigningError as exc:
            raise ValueError(f"swarm.state_keys_dir: drone {drone_id}: {exc}") from None
    return keys


def command_payload(message: bytes, command_key: bytes | None, swarm: str, wall_ms: int) -> bytes:
    """What a coordinator publishes: the encoded command, with its tag where the swarm has a key."""
    return message if command_key is None else sign_command(message, command_key, swarm, wall_ms)


def send_command_on_group(channel: MulticastChannel | None, payload: bytes, command_key: bytes | None) -> bool:
    """Put an authenticated command on the state group (the drones take it from there only
    then); False where it must go on Zenoh: no group or no key, one datagram too small, or the
    interface refused it."""
    if channel is None or command_key is None or len(payload) > channel.max_datagram:
        return False
    return channel.send(payload)


def multicast_channel_factory(section: StateMulticastSection) -> ChannelFactory:
    """The channel a `zenoh.state_multicast` section asks for (loop off: an agent never hears itself)."""
    def open_channel(on_datagram: Callable[[bytes, float], None], clock: Callable[[], float]) -> MulticastChannel:
        return MulticastChannel(section.group, section.port, section.interface, ttl=section.ttl, loop=False,
                                on_datagram=on_datagram, clock=clock)
    return open_channel
#: Arrival ages kept for `traffic()` (the newest, per kind of age).
_AGE_RING = 4096
#: Knots a datagram may carry (a Zenoh sample: the receiver's max_plan_len). With state keys a
#: datagram also carries the trailer (agent.msg_auth): 59 + 6 x 200 + 24 = 1283 B, within 1400.
MAX_DATAGRAM_KNOTS = 200
#: Per-source budget on the state group, as a multiple of the configured publish rate (plus room
#: for health and commands): a drone sends one state per publish, so 4x is never its own traffic.
GROUP_BUDGET_FACTOR = 4.0
GROUP_BUDGET_EXTRA_HZ = 20.0
#: Per-key budgets on Zenoh for the messages a Python callback takes one by one (rate/s, burst):
#: health is 1 Hz per drone; the coordinator sends a command or two a second.
HEALTH_BUDGET = (20.0, 20.0)
CMD_BUDGET = (20.0, 40.0)
#: The coordinator watches every drone's states through a callback: per key, above any publish rate.
STATE_WATCH_BUDGET = (4.0 * 200.0 + 20.0, 4.0 * 200.0 + 20.0)
#: A drone id stays bound to the group source address its datagrams came from until that
#: address has been silent this long (s); another address meanwhile is a second source.
SOURCE_REBIND_S = 1.0
#: How often a second source for one drone is logged at most, with state keys (s).
SPOOF_LOG_PERIOD_S = 5.0


def _log_flood(e: FloodEpisode, where: str, budget_hz: float, source: str) -> None:
    if e.ended:
        log.warning("FLOOD over: %s on %s from %s: %d dropped in %.1f s", e.source, where, source, e.dropped,
                    e.duration_s)
    else:
        log.warning("FLOOD: %.0f msg/s on %s from %s (budget %.0f/s): the excess is dropped before decoding, "
                    "%d so far", e.rate_hz, e.source, source, budget_hz, e.dropped)


def neighbour_status(age_s: float, sent_s: float, live: tuple[bool, float] | None,
                     stale_after_s: float, lost_after_s: float, now_s: float) -> NeighbourStatus:
    """Fresh, stale or lost from the judged age, and the liveliness token.

    ``sent_s``: when the state was sent, on our clock (stamp + offset, at most its receipt);
    ``live``: (token present, when that last changed), None when never seen. A token that went
    after the state was sent makes the neighbour stale at once and lost LIVELINESS_GRACE_S
    later: it exited, crashed or hung (the lease), or its token flapped. A state sent after the
    token went proves it alive: its age alone decides, so a flapping token costs nothing while
    data flows.
    """
    if age_s > lost_after_s:
        return NeighbourStatus.LOST
    if live is not None and not live[0] and live[1] >= sent_s:
        return NeighbourStatus.LOST if now_s - live[1] >= LIVELINESS_GRACE_S else NeighbourStatus.STALE
    return NeighbourStatus.FRESH if age_s <= stale_after_s else NeighbourStatus.STALE


class BusError(RuntimeError):
    """The Zenoh session could not be opened (bad endpoint, port in use, bad json5 file)."""


class NeighbourStatus(str, Enum):
    FRESH = "fresh"
    STALE = "stale"
    LOST = "lost"


@dataclass(frozen=True, slots=True)
class Received:
    """A message and when it arrived on the receiver's clock."""

    msg: Any
    received_s: float
    #: The payload as it arrived (states only): what this drone answers when asked what it saw.
    payload: bytes | None = None


class _Slot:
    """A subscribed neighbour's newest state (`Received`'s fields) and when it was sent on our
    clock (`_sent_s`), kept by the take that observes the sender's clock offset (the offset
    changes there only), so a snapshot reads it instead of looking the offset up each tick."""

    __slots__ = ("msg", "received_s", "payload", "sent_s")

    def __init__(self, msg: StateMsg, received_s: float, payload: bytes | None, sent_s: float) -> None:
        self.msg, self.received_s, self.payload, self.sent_s = msg, received_s, payload, sent_s


def _sent_s(msg: StateMsg, received_s: float, offset_s: float | None) -> float:
    """When a state was sent, on our clock: stamp + the sender's offset, never after its receipt
    (an answer from another drone's memory, of a boot we never heard, has only its receipt)."""
    if offset_s is None:
        return received_s
    sent = msg.stamp_s + offset_s
    return sent if sent < received_s else received_s


@dataclass(frozen=True, slots=True)
class NeighbourView:
    drone_id: int
    status: NeighbourStatus
    #: Latest accepted state (None: never heard). Still given when stale or lost, for logging.
    state: StateMsg | None
    #: When a tick took it from the bus (receiver's clock; at most one tick after its arrival).
    received_s: float | None
    #: The judged age, what control uses: now - (stamp + the sender's clock offset), never less
    #: than receipt_age_s; it includes transit and queueing (inf if never heard, >= 0).
    age_s: float
    #: Liveliness: True (token present), False (token gone), None (never seen).
    alive: bool | None
    #: now - received_s (inf if never heard, >= 0).
    receipt_age_s: float = math.inf
    #: now - stamp: the true age only where sender and receiver share a clock (one host, or the
    #: network lab's namespaces, which share CLOCK_MONOTONIC); meaningless across computers.
    raw_age_s: float = math.inf


_NEW_VIEW = NeighbourView.__new__
_VIEW_SLOTS = tuple(getattr(NeighbourView, f).__set__ for f in NeighbourView.__slots__)  # type: ignore[attr-defined]


def _view(drone_id: int, status: NeighbourStatus, state: StateMsg | None, received_s: float | None, age_s: float,
          alive: bool | None, receipt_age_s: float, raw_age_s: float) -> NeighbourView:
    """NeighbourView(...) for every neighbour of every tick: the slots' own setters, a frozen
    dataclass's __init__ costs twice as much (object.__setattr__ per field)."""
    v = _NEW_VIEW(NeighbourView)
    s = _VIEW_SLOTS
    s[0](v, drone_id); s[1](v, status); s[2](v, state); s[3](v, received_s)  # noqa: E702
    s[4](v, age_s); s[5](v, alive); s[6](v, receipt_age_s); s[7](v, raw_age_s)  # noqa: E702
    return v


@dataclass(frozen=True, slots=True)
class NeighbourSnapshot:
    """What the control loop sees in one tick: per subscribed neighbour, plus counters."""

    now_s: float
    neighbours: Mapping[int, NeighbourView]
    #: Drops since the bus started, per reason (wire.REASONS plus bad_key / internal).
    dropped: Mapping[str, int]
    received: int
    #: Ids whose liveliness token is present (whole swarm, not only subscribed ones).
    alive_ids: frozenset[int]

    def ids_with(self, *statuses: NeighbourStatus) -> tuple[int, ...]:
        return tuple(i for i, v in self.neighbours.items() if v.status in statuses)

    @property
    def fresh_ids(self) -> tuple[int, ...]:
        return self.ids_with(NeighbourStatus.FRESH)

    @property
    def usable_ids(self) -> tuple[int, ...]:
        """Fresh or stale: usable with a safety radius grown by age x max speed.

        Compare with the previous tick's to know when the set changed (recompute lambda_2)."""
        return self.ids_with(NeighbourStatus.FRESH, NeighbourStatus.STALE)

    @property
    def lost_ids(self) -> tuple[int, ...]:
        return self.ids_with(NeighbourStatus.LOST)


_NEW_SNAPSHOT = NeighbourSnapshot.__new__
_SNAPSHOT_SLOTS = tuple(getattr(NeighbourSnapshot, f.name).__set__ for f in dataclasses.fields(NeighbourSnapshot))


def _id_from_key(key: str) -> int | None:
    """`swarm/<s>/agent/<id>/<leaf>` -> id, or None."""
    parts = key.split("/")
    if len(parts) != 5 or parts[2] != "agent" or not parts[3].isdigit() or len(parts[3]) > 5:
        return None
    return int(parts[3])


class _BusBase:
    """Session, lock, drop counters and the liveliness subscriber shared by SwarmBus and Coordinator."""

    def __init__(self, config: ZenohSection, swarm_name: str, allowed_ids: Collection[int],
                 clock: Callable[[], float], own_id: int | None,
                 session: zenoh.Session | None = None, *, state_keys: Mapping[int, bytes] | None = None,
                 wall_clock_ms: Callable[[], int] = lambda: time.time_ns() // 1_000_000,
                 group_budget_hz: float = 4.0 * 100.0 + 20.0) -> None:
        self.swarm = swarm_name
        self._wall_ms = wall_clock_ms
        #: States and health of drones: tag (swarm.state_keys_dir), decode, guard (agent.state_intake).
        self._intake = StateIntake(swarm_name, state_keys, wall_clock_ms)
        #: Per-key budgets for Zenoh callbacks, before any decoding (agent.flood).
        self._key_budgets = {"health": SourceBudget(*HEALTH_BUDGET), "cmd": SourceBudget(*CMD_BUDGET),
                             "state": SourceBudget(*STATE_WATCH_BUDGET)}
        self._budget_list = (self._key_budgets["health"], self._key_budgets["cmd"], self._key_budgets["state"])
        self._group_budget_hz = group_budget_hz
        #: Drone id -> (group source address, last datagram from it) and when a second one was logged.
        self._sources: dict[int, tuple[str, float]] = {}
        self._spoof_logged: dict[int, float] = {}
        self._floods_folded = 0
        self.allowed_ids = frozenset(allowed_ids)
        self.own_id = own_id
        self.boot_id = wire.new_boot_id()
        self._clock = clock
        self._lock = threading.Lock()
        self._receiver = wire.Receiver()
        self._dropped: dict[str, int] = {}
        self._drop_log: dict[str, tuple[float, int]] = {}
        self._received = 0
        self._received_bytes = 0
        #: [messages, payload bytes] per kind: what this process puts on the bus (each put once,
        #: however many subscribers Zenoh copies it to) and what reaches it (dropped ones too).
        self._tx = {k: [0, 0] for k in KINDS}
        self._rx = {k: [0, 0] for k in KINDS}
        self._started_s = clock()
        #: The state channel (zenoh.state_multicast), opened by the subclass once it can take datagrams.
        self._channel: MulticastChannel | None = None
        self._alive: dict[int, tuple[bool, float]] = {}
        #: What a snapshot hands out of _dropped and _alive, made anew only after they change.
        self._dropped_view: Mapping[str, int] | None = None
        self._alive_view: tuple[dict[int, tuple[bool, float]], frozenset[int]] | None = None
        self._closed = False
        self._declared: list[Any] = []
        if session is None:
            try:
                session = zenoh.open(build_zenoh_config(config))
            except ValueError as exc:
                raise BusError(str(exc)) from None
            except Exception as exc:  # zenoh.ZError: port in use, bad endpoint, ...
                raise BusError(f"cannot open the Zenoh session (listen {list(config.listen)}, "
                               f"connect {list(config.connect)}): {exc}") from None
        self.session = session
        self._declared.append(self.session.liveliness().declare_subscriber(
            f"swarm/{swarm_name}/agent/*/alive", self._guarded(self._on_alive), history=True))

    # -- callbacks (Zenoh threads) ---------------------------------------------------------

    def _guarded(self, fn: Callable[[zenoh.Sample], None]) -> Callable[[zenoh.Sample], None]:
        def callback(sample: zenoh.Sample) -> None:
            try:
                fn(sample)
            except Exception as exc:  # noqa: BLE001 - nothing may escape into Zenoh's thread
                self._drop("internal", str(getattr(sample, "key_expr", "?")), repr(exc))
        return callback

    def _drop(self, reason: str, key: str, detail: str = "") -> None:
        with self._lock:
            self._dropped[reason] = self._dropped.get(reason, 0) + 1
            self._dropped_view = None
            now = time.monotonic()
            last, suppressed = self._drop_log.get(reason, (-1e18, 0))
            if now - last < DROP_LOG_PERIOD_S:
                self._drop_log[reason] = (last, suppressed + 1)
                return
            self._drop_log[reason] = (now, 0)
        more = f" (+{suppressed} more since last report)" if suppressed else ""
        log.warning("dropped message on %s: %s %s%s", key, reason, detail, more)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        drone_id = _id_from_key(key)
        if drone_id is None or drone_id not in self.allowed_ids:
            self._drop("bad_key", key, "liveliness token outside the swarm")
            return
        if drone_id == self.own_id:
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        now = self._clock()
        with self._lock:
            was = self._alive.get(drone_id)
            self._alive[drone_id] = (alive, now)
            self._alive_view = None
        if not alive:
            log.warning("drone %d liveliness token gone: marked lost", drone_id)
        elif was is not None and not was[0]:
            log.info("drone %d is back (liveliness token present)", drone_id)

    def _admit(self, key: str, key_id: int | None, payload: bytes, allowed: Collection[int], expect: MsgType,
               max_plan_len: int = 200, replay_check: bool = True, kind: str = "",
               verified: bool = False) -> tuple[Any, float] | None:
        """Decode + validate + replay check (off for a message retold from memory, which may be
        one this bus took before); None if dropped (counted). `kind`: count it as received.
        A drone's state or health goes through the intake (its tag first, with state keys);
        `verified`: its tag was checked on arrival (a datagram)."""
        now = self._clock()
        if kind:
            with self._lock:
                rx = self._rx[kind]
                rx[0] += 1
                rx[1] += len(payload)
        try:
            if expect in (MsgType.STATE, MsgType.HEALTH):
                if replay_check:
                    msg = self._intake.accept(key_id, payload, allowed, expect=expect, now_s=now,
                                              max_plan_len=max_plan_len, verified=verified)
                else:
                    msg = self._intake.decode(key_id, payload, allowed, expect=expect, max_plan_len=max_plan_len)
            elif replay_check:
                msg = self._receiver.accept(key_id, payload, allowed, expect=expect, max_plan_len=max_plan_len)
            else:
                msg = wire.decode(key_id, payload, allowed, max_plan_len=max_plan_len, expect=expect)
        except WireError as exc:
            self._drop(exc.reason, key, exc.detail)
            return None
        with self._lock:
            self._received += 1
            self._received_bytes += len(payload)
        return msg, now

    def _within_budget(self, kind: str, key: str) -> bool:
        """The Zenoh callbacks' flood defence: False for a sample over its key's budget (counted as
        `flood` at the next snapshot, logged once per episode with its rate), before decoding."""
        budget = self._key_budgets[kind]
        ok = budget.admit(key, time.monotonic())
        if budget.events:
            events, budget.events = budget.events, []
            for e in events:
                _log_flood(e, "Zenoh", budget.rate_hz, "an unknown Zenoh peer")
        return ok

    def _fold_floods(self) -> None:
        """Bring the budgets' drop counts into the drop counters as `flood` (they are counted
        where the drop costs least: a plain int in the budget)."""
        health, cmd, state = self._budget_list
        total = health.dropped + cmd.dropped + state.dropped
        if self._channel is not None:
            total += self._channel.flood_dropped
        if total != self._floods_folded:
            with self._lock:
                self._floods_folded = total
                self._dropped["flood"] = total
                self._dropped_view = None

    def _bind_source(self, sender: int, kind: str, size: int, receipt_s: float) -> bool:
        """A state group datagram of `sender` from the channel's current source address: each
        drone id is bound to the address its datagrams come from (its first, with state keys only
        authentic ones get here) until that one is silent SOURCE_REBIND_S. Another address for a
        live id is a second source: without keys the id is contested (agent.stream_guard: all its
        data untrusted meanwhile) and the datagram dropped; with keys it is logged (authentic bytes
        from elsewhere are a replay, which the sequence guard refuses) and let through."""
        source = self._channel.last_source if self._channel is not None else ""
        bound = self._sources.get(sender)
        if bound is None or bound[0] == source or receipt_s - bound[1] >= SOURCE_REBIND_S:
            self._sources[sender] = (source, receipt_s)
            return True
        detail = f"from {source} while it sends from {bound[0]}"
        if self._intake.authenticated:
            if receipt_s - self._spoof_logged.get(sender, -math.inf) >= SPOOF_LOG_PERIOD_S:
                self._spoof_logged[sender] = receipt_s
                log.warning("SPOOFING: drone %d: authentic %s %s (a replay of its own bytes?); the sequence "
                            "guard refuses repeats", sender, kind, detail)
            return True
        self._intake.contest(sender, receipt_s, detail)
        self._count_rx(kind, size)
        self._drop("contested", "multicast", f"drone {sender} {kind} {detail}")
        return False

    # -- queries ---------------------------------------------------------------------------

    def received(self) -> tuple[int, int]:
        """Messages and payload bytes accepted so far (states: taken by a tick, or superseded in
        its ring by a newer one that was)."""
        with self._lock:
            return self._received, self._received_bytes

    def traffic(self) -> dict[str, Any]:
        """Payload messages and bytes per kind, sent (`tx`: once per put, before Zenoh copies it
        to each subscriber and adds its framing) and received (`rx`: dropped ones included),
        over `window_s` since the bus started. For loop_stats.json and the lab's summary."""
        with self._lock:
            tx = {k: {"messages": v[0], "bytes": v[1]} for k, v in self._tx.items()}
            rx = {k: {"messages": v[0], "bytes": v[1]} for k, v in self._rx.items()}
        out: dict[str, Any] = {"window_s": self._clock() - self._started_s, "tx": tx, "rx": rx}
        if self._channel is not None:  # the channel's own view: datagrams, send errors by errno
            out["multicast"] = dataclasses.asdict(self._channel.counters())
        return out

    def dropped(self) -> dict[str, int]:
        self._fold_floods()
        with self._lock:
            return dict(self._dropped)

    def alive_ids(self) -> frozenset[int]:
        with self._lock:
            return frozenset(i for i, (a, _) in self._alive.items() if a)

    # -- lifetime --------------------------------------------------------------------------

    def close(self) -> None:
        """Undeclare everything and close the session (idempotent). Neighbours see our token go."""
        if self._closed:
            return
        self._closed = True
        for obj in reversed(self._declared):
            try:
                obj.undeclare()
            except Exception:  # noqa: BLE001 - best effort on shutdown
                pass
        self._declared.clear()
        if self._channel is not None:
            self._channel.close()
        try:
            self.session.close()
        except Exception:  # noqa: BLE001
            pass

    def _open_channel(self, config: ZenohSection, factory: ChannelFactory | None) -> None:
        """Open the state channel if the config (or a test's factory) asks for one; BusError if it cannot."""
        if factory is None and config.state_multicast is None:
            return
        try:
            self._channel = (factory or multicast_channel_factory(config.state_multicast))(  # type: ignore[arg-type]
                self._guarded_datagram, self._clock)
        except (OSError, ValueError) as exc:
            self.close()
            raise BusError(f"cannot open the state multicast channel: {exc}") from None
        self._channel.limit_sources(self._group_budget_hz, self._group_budget_hz)

    def _guarded_datagram(self, payload: bytes, receipt_s: float) -> None:
        try:
            self._on_datagram(payload, receipt_s)
        except Exception as exc:  # noqa: BLE001 - counted here, never up into the channel's thread
            self._drop("internal", "multicast", repr(exc))

    def _on_datagram(self, payload: bytes, receipt_s: float) -> None:
        raise NotImplementedError

    def _datagram_frame(self, payload: bytes, expect: MsgType | None = None) -> tuple[MsgType, int] | None:
        """(type, sender) of a datagram that passes `wire.check_frame` with its own sender id as the
        key id (there is no key expression); None if dropped (counted). States and health: a
        command here is refused as `wrong_type` (an agent's bus takes the coordinator's before)."""
        sender = payload[4] | payload[5] << 8 if len(payload) >= 6 else None
        try:
            mtype = wire.check_frame(sender, self._intake.message(payload) if len(payload) > TRAILER_BYTES
                                     else payload, self.allowed_ids, expect, MAX_DATAGRAM_KNOTS)
            if mtype not in (MsgType.STATE, MsgType.HEALTH):
                raise WireError("wrong_type", f"{mtype.name} on the state multicast group")
        except WireError as exc:
            self._count_rx("other", len(payload))
            self._drop(exc.reason, "multicast", exc.detail)
            return None
        return mtype, sender  # type: ignore[return-value]

    def _count_rx(self, kind: str, size: int) -> None:
        with self._lock:
            rx = self._rx[kind]
            rx[0] += 1
            rx[1] += size

    def __enter__(self) -> "_BusBase":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


#: How long a query for others' memory of a drone waits for answers (s).
SEEN_QUERY_TIMEOUT_S = 2.0


def _parse_ids(parameters: str) -> list[int]:
    """`ids=3,7` -> [3, 7]; anything else in the parameters is ignored, bad ids are skipped."""
    for item in parameters.split(";"):
        name, _, value = item.partition("=")
        if name == "ids":
            return [int(v) for v in value.split(",") if v.isdigit() and len(v) <= 5]
    return []


class _DatagramRing:
    """A subscribed neighbour's newest states from the multicast group, (payload, receipt_s), the
    way Zenoh's RingChannel holds a subscription's samples: the oldest go when it is full."""

    __slots__ = ("_items", "_appended", "_counted")

    def __init__(self) -> None:
        self._items: deque[tuple[bytes, float]] = deque(maxlen=STATE_RING)
        #: Datagrams put in (the receiver thread's count) and those a take has counted (the
        #: taker's): arrivals are counted when they arrive, so the ones the ring let go while no
        #: tick took (on the ground, the drone not flying) still count as heard.
        self._appended = 0
        self._counted = 0

    def append(self, item: tuple[bytes, float]) -> None:
        self._items.append(item)
        self._appended += 1

    def take_arrived(self) -> int:
        """Datagrams that arrived since the last call (the ring may have dropped some unread)."""
        appended = self._appended
        n, self._counted = appended - self._counted, appended
        return n

    def try_recv(self) -> tuple[bytes, float] | None:
        try:
            return self._items.popleft()
        except IndexError:
            return None

    def undeclare(self) -> None:
        self._items.clear()


class SwarmBus(_BusBase):
    """One drone's view of the swarm bus. Thread-safe; callbacks never block the loop.

    States are decoded by `snapshot()` (the loop's thread), newest first, once each."""

    def __init__(self, config: ZenohSection, swarm_name: str, own_id: int, allowed_ids: Collection[int],
                 clock: Callable[[], float], *, neighbours: NeighboursSection | None = None,
                 max_plan_len: int = 200, coordinator_ids: Collection[int] = (COORDINATOR_ID,),
                 watch_health: bool = False, session: zenoh.Session | None = None,
                 cmd_queue_len: int = 32, channel_factory: ChannelFactory | None = None,
                 command_key: bytes | None = None,
                 wall_clock_ms: Callable[[], int] = lambda: time.time_ns() // 1_000_000,
                 state_keys: Mapping[int, bytes] | None = None, state_rate_hz: float = 100.0) -> None:
        if own_id not in allowed_ids:
            raise ValueError(f"own id {own_id} is not in the swarm {sorted(allowed_ids)}")
        if state_keys is not None and own_id not in state_keys:
            raise ValueError(f"swarm.state_keys_dir: no key for this drone ({own_id})")
        super().__init__(config, swarm_name, allowed_ids, clock, own_id, session, state_keys=state_keys,
                         wall_clock_ms=wall_clock_ms,
                         group_budget_hz=GROUP_BUDGET_FACTOR * state_rate_hz + GROUP_BUDGET_EXTRA_HZ)
        #: swarm.state_keys_dir's key of this drone: its states and health carry a tag of it.
        self._own_key = None if state_keys is None else state_keys[own_id]
        nb = neighbours or NeighboursSection()
        self.stale_after_s = nb.stale_after_s
        self.lost_after_s = nb.lost_after_s
        self.plan_knot_spacing_s = nb.plan_knot_spacing_s
        self.max_plan_len = max_plan_len
        self._offsets = ClockOffsets()
        #: Serialises taking samples from the rings (the loop's snapshots, a seen query's answer).
        self._take_lock = threading.Lock()
        #: Arrival ages of the states taken (judged, and raw now - stamp), the newest _AGE_RING.
        self._arrived_from: Counter[int] = Counter()
        self._newest_seq: dict[int, tuple[int, int]] = {}
        self._judged_ages = [0.0] * _AGE_RING
        self._raw_ages = [0.0] * _AGE_RING
        self._arrivals = 0
        self._watch_health = watch_health
        #: States and health on the multicast group (zenoh.state_multicast) instead of Zenoh.
        self.multicast = channel_factory is not None or config.state_multicast is not None
        self.coordinator_ids = frozenset(coordinator_ids)
        #: swarm.command_key_file's key: commands count only with its tag (agent.msg_auth), and
        #: then also from the multicast group.
        self._command_key = command_key
        self._wall_ms = wall_clock_ms
        self._slots: dict[int, _Slot] = {}
        self._health: dict[int, Received] = {}
        self._reference: Received | None = None
        self._mission: Received | None = None
        self._mission_queue: deque[MissionCmdMsg] = deque(maxlen=cmd_queue_len)
        self._subs: dict[int, Any] = {}
        #: _subs as (id, subscriber) sorted by id: what every snapshot walks.
        self._sub_list: tuple[tuple[int, Any], ...] = ()
        self._subs_lock = threading.Lock()
        self._seq = {MsgType.STATE: 0, MsgType.HEALTH: 0}
        try:
            self._token = self.session.liveliness().declare_token(alive_key(swarm_name, own_id))
            self._declared.append(self._token)
            self._state_pub = self._health_pub = None
            if not self.multicast:
                self._state_pub = self.session.declare_publisher(
                    state_key(swarm_name, own_id), congestion_control=zenoh.CongestionControl.DROP,
                    priority=zenoh.Priority.INTERACTIVE_HIGH, express=True)
                self._declared.append(self._state_pub)
                self._health_pub = self.session.declare_publisher(
                    health_key(swarm_name, own_id), congestion_control=zenoh.CongestionControl.DROP)
                self._declared.append(self._health_pub)
            self._declared.append(self.session.declare_subscriber(
                f"swarm/{swarm_name}/cmd/**", self._guarded(self._on_cmd)))
            self._declared.append(self.session.declare_queryable(
                seen_key(swarm_name, own_id, "*"), self._guarded(self._on_seen_query)))
            if watch_health and not self.multicast:
                self._declared.append(self.session.declare_subscriber(
                    f"swarm/{swarm_name}/agent/*/health", self._guarded(self._on_health)))
        except Exception:
            self.close()
            raise
        self._open_channel(config, channel_factory)

    @classmethod
    def for_drone(cls, cfg: DroneConfig, clock: Callable[[], float], **kw: Any) -> "SwarmBus":
        """A bus configured from a drone's resolved config."""
        # max_plan_len stays at its default (200, the largest horizon_steps a config allows):
        # another drone may override control.horizon_steps and its plans must still pass.
        if "command_key" not in kw and cfg.swarm.command_key_file is not None:
            kw["command_key"] = load_command_key(cfg.swarm.command_key_file)
        if "state_keys" not in kw and cfg.swarm.state_keys_dir is not None:
            kw["state_keys"] = load_state_keys(cfg.swarm.state_keys_dir, cfg.swarm.ids)
        kw.setdefault("state_rate_hz", cfg.control.rate_hz / cfg.control.publish_divisor)
        return cls(cfg.zenoh, cfg.swarm.name, cfg.drone_id, cfg.swarm.ids, clock, neighbours=cfg.neighbours, **kw)

    # -- subscriptions ---------------------------------------------------------------------

    def subscribe_neighbours(self, ids: Iterable[int]) -> None:
        """Subscribe to exactly these drones' state (own id and unknown ids are ignored)."""
        wanted = {i for i in ids if i in self.allowed_ids and i != self.own_id}
        with self._subs_lock:
            if self._closed:
                return
            for drone_id in sorted(set(self._subs) - wanted):
                sub = self._subs.pop(drone_id)
                try:
                    sub.undeclare()
                except Exception:  # noqa: BLE001
                    pass
                with self._lock:
                    self._slots.pop(drone_id, None)
            added = sorted(wanted - set(self._subs))
            for drone_id in added:
                self._subs[drone_id] = _DatagramRing() if self.multicast else self.session.declare_subscriber(
                    state_key(self.swarm, drone_id), zenoh.handlers.RingChannel(STATE_RING))
            self._sub_list = tuple(sorted(self._subs.items()))
        if added:
            self._ask_seen(added)

    def arrivals_by_sender(self) -> dict[int, tuple[int, int, int]]:
        """Per subscribed sender heard from: (states arrived so far, garbage included; the
        newest accepted state's boot id and seq). Arrivals against the seq's advance is what
        the radio delivered of what the sender sent, whatever its publish rate or phase."""
        subscribed = self.subscribed_ids()
        with self._take_lock:
            return {i: (self._arrived_from[i], *self._newest_seq[i]) for i in subscribed if i in self._newest_seq}

    def subscribed_ids(self) -> frozenset[int]:
        with self._subs_lock:
            return frozenset(self._subs)

    def _take(self, subs: Iterable[tuple[int, Any]]) -> None:
        """Take every sample waiting in these rings; per drone, the newest that fully validates
        (and is newer than its replay guard) becomes its slot. Older samples of the same take
        only get `wire.check_frame`, so garbage is counted without decoding what is superseded."""
        with self._take_lock:
            waiting = []
            arrived_from = self._arrived_from
            for drone_id, sub in subs:
                try:
                    sample = sub.try_recv()
                    if sample is None:
                        continue
                    samples = [sample]
                    while (sample := sub.try_recv()) is not None:
                        samples.append(sample)
                except zenoh.ZError:  # undeclared meanwhile (unsubscribed): nothing to take
                    continue
                waiting.append((drone_id, samples))
                arrived_from[drone_id] += sub.take_arrived() if type(sub) is _DatagramRing else len(samples)
            if not waiting:
                return
            # Zenoh's samples arrived at most one tick ago: they are received now, after the rings
            # were emptied (so no sample taken arrived later); a datagram brings its receipt time.
            now = self._clock()
            allowed, max_len = self.allowed_ids, self.max_plan_len
            accept, check = self._intake.accept_state, self._intake.check
            arrived = nbytes = accepted = accepted_bytes = 0
            taken = []
            for drone_id, samples in waiting:
                guarded = False  # the guard saw one of this take (only the newest that validates)
                for sample in reversed(samples):
                    if type(sample) is tuple:  # a datagram: its tag was verified on arrival
                        payload, receipt = sample
                        verified = True
                    else:
                        payload, receipt = sample.payload.to_bytes(), now
                        verified = False
                    size = len(payload)
                    nbytes += size
                    try:
                        if not guarded:
                            msg = accept(drone_id, payload, allowed, receipt, max_len, verified)
                            guarded = True
                            taken.append((drone_id, msg, payload, receipt))
                        else:
                            check(drone_id, payload, allowed, MsgType.STATE, max_len, verified)
                    except WireError as exc:
                        # a contested id: nothing of it is trusted, and its older samples fed to the
                        # guard would look like replays (more contest); after a replay an older
                        # sample may still be the real one's next
                        guarded = guarded or exc.reason == "contested"
                        self._drop(exc.reason, state_key(self.swarm, drone_id), exc.detail)
                        continue
                    accepted += 1
                    accepted_bytes += size
                arrived += len(samples)
            observe, newest_seq = self._offsets.observe, self._newest_seq
            slots_new = []
            for drone_id, msg, payload, receipt in taken:
                stamp, boot = msg.stamp_s, msg.boot_id
                newest_seq[drone_id] = (boot, msg.seq)
                age = receipt - stamp
                offset = observe(drone_id, boot, stamp, receipt)
                k = self._arrivals % _AGE_RING
                self._judged_ages[k] = age - offset if age > offset else 0.0
                self._raw_ages[k] = age
                self._arrivals += 1
                # when it was sent, on our clock: never after its receipt
                sent = stamp + offset
                slots_new.append((drone_id, _Slot(msg, receipt, payload, sent if sent < receipt else receipt), offset))
            with self._lock:
                rx = self._rx["state"]
                rx[0] += arrived
                rx[1] += nbytes
                self._received += accepted
                self._received_bytes += accepted_bytes
                slots, subscribed = self._slots, self._subs
                for drone_id, slot, offset in slots_new:
                    mine = slots.get(drone_id)
                    # a late take after unsubscribe must not refill the slot; an answer from memory
                    # that is newer stays (judged with the offset estimate as it is now)
                    if drone_id in subscribed:
                        if mine is None or mine.received_s <= slot.received_s:
                            slots[drone_id] = slot
                        else:
                            mine.sent_s = _sent_s(mine.msg, mine.received_s,
                                                  offset if mine.msg.boot_id == slot.msg.boot_id else None)

    def traffic(self) -> dict[str, Any]:
        """`_BusBase.traffic()`, plus the ages of the states taken, on arrival (ms): judged
        (now - stamp - offset) and raw (now - stamp: the true age where sender and receiver share
        a clock, as in the network lab)."""
        out = super().traffic()
        with self._take_lock:
            n = min(self._arrivals, _AGE_RING)
            ages = np.array((self._judged_ages[:n], self._raw_ages[:n])) * 1e3
        out["arrival_age_ms"] = {
            name: ({"n": n, "p50": float(np.percentile(row, 50)), "p99": float(np.percentile(row, 99)),
                    "max": float(row.max())} if n else {"n": 0})
            for name, row in zip(("judged", "raw"), ages)
        }
        return out

    def _on_datagram(self, payload: bytes, receipt_s: float) -> None:
        """The multicast receiver thread: a subscribed sender's state goes into its ring as it
        is (a tick validates it); health is decoded (with watch_health); the coordinator's
        commands are taken as from their Zenoh keys; the rest is refused."""
        n = len(payload)
        if n >= wire.HEADER_SIZE and payload[3] == MsgType.STATE and payload[0] == 0x53 and payload[1] == 0x57:
            sender = payload[4] | payload[5] << 8
            ring = self._subs.get(sender)
            if ring is not None:
                if self._intake.authenticated and not self._authentic_datagram(sender, payload, MsgType.STATE):
                    return  # a forgery never takes a ring slot from a real state
                if self._bind_source(sender, "state", n, receipt_s):
                    ring.append((payload, receipt_s))  # counted when a tick takes it
                return
            self._count_rx("state", n)  # not subscribed to: on the air, not ours to decode
            if sender not in self.allowed_ids:
                self._drop("unknown_id", "multicast", f"sender {sender}")
            return
        if self._command_key is not None and n >= wire.HEADER_SIZE and payload[3] in _COMMAND_TYPES:
            self._take_cmd("multicast", payload, MsgType(payload[3]))  # authenticated: taken from the group too
            return
        got = self._datagram_frame(payload, None)
        if got is None or got[1] == self.own_id:
            return
        if not self._watch_health or got[0] != MsgType.HEALTH:
            self._count_rx("health" if got[0] == MsgType.HEALTH else "state", n)
            return
        if not self._bind_source(got[1], "health", n, receipt_s):
            return
        health = self._admit("multicast", got[1], payload, self.allowed_ids, MsgType.HEALTH, kind="health")
        if health is not None:
            with self._lock:
                self._health[got[1]] = Received(health[0], receipt_s)

    def _authentic_datagram(self, sender: int, payload: bytes, mtype: MsgType) -> bool:
        """With state keys: the tag and window of a datagram, then its frame, in the receiver
        thread (within its source's budget); False if dropped (counted)."""
        try:
            wire.check_frame(sender, self._intake.open(payload), self.allowed_ids, mtype, MAX_DATAGRAM_KNOTS)
        except WireError as exc:
            self._count_rx("state" if mtype == MsgType.STATE else "health", len(payload))
            self._drop(exc.reason, "multicast", exc.detail)
            return False
        return True

    def _ask_seen(self, ids: Iterable[int]) -> None:
        """Ask every drone for the last state it holds of these (answers: `_on_seen_reply`)."""
        try:
            self.session.get(f"{seen_key(self.swarm, '*', '*')}?ids={','.join(map(str, ids))}",
                             self._guarded(self._on_seen_reply), consolidation=zenoh.ConsolidationMode.NONE,
                             timeout=SEEN_QUERY_TIMEOUT_S)
        except Exception as exc:  # noqa: BLE001 - a closed session: nothing to ask
            self._drop("query_error", "seen", repr(exc))

    def _on_seen_query(self, query: zenoh.Query) -> None:
        """Answer with the last state held of each drone asked for (none of our own), taking
        what waits in their rings first: the answer is the newest this drone has."""
        wanted = _parse_ids(str(query.parameters))
        with self._subs_lock:
            subs = [(i, self._subs[i]) for i in wanted if i in self._subs]
        self._take(subs)
        now = self._clock()
        with self._lock:
            held = [(i, self._slots[i]) for i in wanted if i in self._slots and self._slots[i].payload is not None]
        for drone_id, rec in held:
            attachment = _SEEN_AGE.pack(max(0.0, now - rec.sent_s))  # its judged age, as the loop sees it
            query.reply(seen_key(self.swarm, self.own_id, drone_id), rec.payload, attachment=attachment)
            with self._lock:
                tx = self._tx["seen"]
                tx[0] += 1
                tx[1] += len(rec.payload) + len(attachment)

    def _on_seen_reply(self, reply: zenoh.Reply) -> None:
        """Take another drone's memory of a drone only where it is newer than ours."""
        sample = reply.ok
        if sample is None:
            return  # the query's own errors (a replier gone meanwhile): nothing to take
        key = str(sample.key_expr)
        parts = key.split("/")
        if len(parts) != 6 or parts[4] != "seen" or not parts[5].isdigit() or len(parts[5]) > 5:
            self._drop("bad_key", key, "not agent/<id>/seen/<id>")
            return
        drone_id = int(parts[5])
        att = sample.attachment
        raw_age = att.to_bytes() if att is not None else b""
        age = _SEEN_AGE.unpack(raw_age)[0] if len(raw_age) == _SEEN_AGE.size else math.nan
        payload = sample.payload.to_bytes()
        if self._intake.authenticated:  # the drone's own tag; its stamp bounds the age the holder tells
            try:
                self._intake.open(payload, window=False)
            except WireError as exc:
                self._count_rx("seen", len(payload))
                self._drop(exc.reason, key, exc.detail)
                return
            if not math.isnan(age):
                age = max(age, self._intake.signed_age_s(payload))
        if not 0.0 <= age <= SEEN_MAX_AGE_S:
            self._drop("bad_seen_age", key, f"age {age!r} s")
            return
        received = self._clock() - age
        with self._lock:
            mine = self._slots.get(drone_id)
            if drone_id not in self._subs or (mine is not None and mine.received_s >= received):
                return  # not wanted any more, or we know something as new
        got = self._admit(key, drone_id, payload, self.allowed_ids, MsgType.STATE, self.max_plan_len,
                          replay_check=False, kind="seen")
        if got is None:
            return
        with self._lock:
            mine = self._slots.get(drone_id)
            taken = drone_id in self._subs and (mine is None or mine.received_s < received)
            if taken:
                self._slots[drone_id] = _Slot(got[0], received, payload, _sent_s(
                    got[0], received, self._offsets.offset_s(drone_id, got[0].boot_id)))
        if taken and age > self.stale_after_s:  # a live drone's own messages follow at once: not news
            log.info("drone %d: its last state, %.1f s old, from drone %s's memory", drone_id, age, parts[3])

    def _on_health(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        drone_id = _id_from_key(key)
        if drone_id is None:
            self._drop("bad_key", key)
            return
        if not self._within_budget("health", key):
            return
        got = self._admit(key, drone_id, sample.payload.to_bytes(), self.allowed_ids, MsgType.HEALTH, kind="health")
        if got is not None:
            with self._lock:
                self._health[drone_id] = Received(*got)

    def _on_cmd(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if not self._within_budget("cmd", key):
            return
        leaf = key.rsplit("/", 1)[-1]
        expect = {"reference": MsgType.REFERENCE, "mission": MsgType.MISSION_CMD}.get(leaf)
        if expect is None or key.count("/") != 3:
            self._drop("bad_key", key, "not cmd/reference or cmd/mission")
            return
        self._take_cmd(key, sample.payload.to_bytes(), expect)

    def _take_cmd(self, key: str, payload: bytes, expect: MsgType) -> None:
        """A coordinator's reference or mission command, from its Zenoh key or the state group;
        with a command key, only one with a valid tag (agent.msg_auth)."""
        if self._command_key is not None:
            try:
                payload = verify_command(payload, self._command_key, self.swarm, self._wall_ms())
            except WireError as exc:
                self._count_rx("cmd", len(payload))
                self._drop(exc.reason, key, exc.detail)
                return
        got = self._admit(key, None, payload, self.coordinator_ids, expect, kind="cmd")
        if got is None:
            return
        msg, now = got
        with self._lock:
            if isinstance(msg, ReferenceMsg):
                if self._reference is not None and msg.ref_version < self._reference.msg.ref_version:
                    stale = True
                else:
                    stale = False
                    self._reference = Received(msg, now)
            else:
                stale = False
                if msg.applies_to(self.own_id):  # type: ignore[arg-type]
                    self._mission = Received(msg, now)
                    self._mission_queue.append(msg)
        if stale:
            self._drop("replayed", key, f"reference version {msg.ref_version} older than the current one")
        elif isinstance(msg, MissionCmdMsg) and msg.applies_to(self.own_id):  # type: ignore[arg-type]
            log.info("mission command from coordinator: %s", msg)

    # -- the loop's view -------------------------------------------------------------------

    def snapshot(self, now_s: float | None = None) -> NeighbourSnapshot:
        """Take what arrived, then classify every subscribed neighbour at now_s (default: the
        bus clock) on its judged age and liveliness (`neighbour_status`)."""
        subs = self._sub_list
        self._take(subs)
        self._fold_floods()
        now = self._clock() if now_s is None else now_s
        with self._lock:
            slots = [(i, self._slots.get(i)) for i, _ in subs]
            if self._alive_view is None:
                alive = dict(self._alive)
                self._alive_view = (alive, frozenset(i for i, (a, _) in alive.items() if a))
            alive, alive_ids = self._alive_view
            if self._dropped_view is None:
                self._dropped_view = MappingProxyType(dict(self._dropped))
            dropped = self._dropped_view
            received = self._received
        stale_after_s, lost_after_s = self.stale_after_s, self.lost_after_s
        fresh_within_s = min(stale_after_s, lost_after_s)
        views: dict[int, NeighbourView] = {}
        for i, slot in slots:
            live = alive.get(i)
            alive_flag = None if live is None else live[0]
            if slot is None:
                views[i] = _view(i, NeighbourStatus.LOST, None, None, math.inf, alive_flag, math.inf, math.inf)
                continue
            msg, received_s, sent = slot.msg, slot.received_s, slot.sent_s
            age = now - sent
            if age < 0.0:
                age = 0.0  # the clock went backwards (an injected one): never negative
            receipt_age = now - received_s
            if age <= fresh_within_s and (live is None or live[0]):
                status = NeighbourStatus.FRESH  # neighbour_status's answer, without the call
            else:
                status = neighbour_status(age, sent, live, stale_after_s, lost_after_s, now)
            views[i] = _view(i, status, msg, received_s, age, alive_flag,
                             receipt_age if receipt_age > 0.0 else 0.0, now - msg.stamp_s)
        snap = _NEW_SNAPSHOT(NeighbourSnapshot)
        s = _SNAPSHOT_SLOTS
        s[0](snap, now); s[1](snap, MappingProxyType(views)); s[2](snap, dropped)  # noqa: E702
        s[3](snap, received); s[4](snap, alive_ids)  # noqa: E702
        return snap

    def latest_reference(self) -> ReferenceMsg | None:
        with self._lock:
            return None if self._reference is None else self._reference.msg

    def latest_mission_cmd(self) -> MissionCmdMsg | None:
        with self._lock:
            return None if self._mission is None else self._mission.msg

    def pop_mission_cmds(self) -> list[MissionCmdMsg]:
        """Every mission command for this drone since the last call, oldest first (none lost between ticks)."""
        with self._lock:
            out = list(self._mission_queue)
            self._mission_queue.clear()
        return out

    def latest_health(self) -> Mapping[int, Received]:
        """Latest HealthMsg per drone (only with watch_health=True)."""
        with self._lock:
            return MappingProxyType(dict(self._health))

    # -- publishing (the loop's thread) ----------------------------------------------------

    def _publish(self, pub: Any, mtype: MsgType, msg: Any, kind: str) -> bool:
        if self._closed:
            return False
        self._seq[mtype] += 1
        try:
            payload = wire.encode(msg, sender_id=self.own_id, boot_id=self.boot_id, seq=self._seq[mtype],
                                  max_plan_len=self.max_plan_len, knot_spacing_s=self.plan_knot_spacing_s)
        except WireError as exc:
            self._drop(f"encode_{exc.reason}", f"own {mtype.name.lower()}", exc.detail)
            return False
        if self._own_key is not None:
            payload = sign_state(payload, self._own_key, self.swarm, self._wall_ms())
        if self._channel is not None:  # never raises; a failure is counted by errno in the channel
            if not self._channel.send(payload):
                self._drop("publish_error", f"own {mtype.name.lower()}", "multicast send failed")
                return False
        else:
            try:
                pub.put(payload)  # the encoder's one bytes object; Zenoh copies it once into its own buffer
            except Exception as exc:  # noqa: BLE001 - a closed session must not kill the loop
                self._drop("publish_error", f"own {mtype.name.lower()}", repr(exc))
                return False
        tx = self._tx[kind]  # the loop's thread only
        tx[0] += 1
        tx[1] += len(payload)
        return True

    def publish_state(self, msg: StateMsg) -> bool:
        """Publish own state+plan. sender_id, boot_id and seq are set by the bus. False if refused."""
        return self._publish(self._state_pub, MsgType.STATE, msg, "state")

    def publish_health(self, msg: HealthMsg) -> bool:
        return self._publish(self._health_pub, MsgType.HEALTH, msg, "health")


class Coordinator(_BusBase):
    """The coordinator's side (swarmctl): publishes the reference and mission commands, watches the swarm."""

    def __init__(self, config: ZenohSection, swarm_name: str, allowed_ids: Collection[int],
                 clock: Callable[[], float] = time.monotonic, *, sender_id: int = COORDINATOR_ID,
                 watch: bool = True, session: zenoh.Session | None = None,
                 wall_clock_ms: Callable[[], int] = lambda: time.time_ns() // 1_000_000,
                 channel_factory: ChannelFactory | None = None, command_key: bytes | None = None,
                 state_keys: Mapping[int, bytes] | None = None) -> None:
        """state_keys (swarm.state_keys_dir): states and health count only with their drone's tag."""
        super().__init__(config, swarm_name, allowed_ids, clock, None, session, state_keys=state_keys,
                         wall_clock_ms=wall_clock_ms, group_budget_hz=STATE_WATCH_BUDGET[0])
        self.sender_id = sender_id
        self._seq = {MsgType.REFERENCE: 0, MsgType.MISSION_CMD: 0}
        self._ref_version = 0
        self._wall_ms = wall_clock_ms
        self._command_key = command_key
        self._states: dict[int, Received] = {}
        self._health: dict[int, Received] = {}
        self._ref_pub = self.session.declare_publisher(reference_key(swarm_name))
        self._mission_pub = self.session.declare_publisher(mission_key(swarm_name))
        self._declared += [self._ref_pub, self._mission_pub]
        self._watch = watch
        multicast = channel_factory is not None or config.state_multicast is not None
        if watch and not multicast:
            self._declared.append(self.session.declare_subscriber(
                f"swarm/{swarm_name}/agent/*/state", self._guarded(self._on_agent(MsgType.STATE, self._states))))
            self._declared.append(self.session.declare_subscriber(
                f"swarm/{swarm_name}/agent/*/health", self._guarded(self._on_agent(MsgType.HEALTH, self._health))))
        # States and health on the multicast group, where the deployment puts them; authenticated
        # commands go there too: one datagram each, never queued behind a stalled TCP stream (at
        # 40 % loss each way Zenoh's TCP held them back for tens of seconds; docs/swarm_bus.md).
        self._open_channel(config, channel_factory)

    def _on_datagram(self, payload: bytes, receipt_s: float) -> None:
        if not self._watch:
            return
        got = self._datagram_frame(payload)
        if got is None:
            return
        mtype, sender = got
        msg = self._admit("multicast", sender, payload, self.allowed_ids, mtype, 1000,
                          kind="state" if mtype == MsgType.STATE else "health")
        if msg is not None:
            with self._lock:
                (self._states if mtype == MsgType.STATE else self._health)[sender] = Received(msg[0], receipt_s)

    def wait_for_agents(self, ids: Iterable[int] | None = None, timeout_s: float = 5.0,
                        poll_s: float = 0.01) -> frozenset[int]:
        """Block (CLI use only) until these drones' liveliness tokens are seen (default: any drone)
        AND the command publishers have matching subscribers, so a command sent next is not lost
        to a session that has not finished connecting. Returns the alive ids (maybe short of `ids`
        on timeout: the caller decides whether to send anyway)."""
        wanted = None if ids is None else frozenset(ids)
        deadline = time.monotonic() + timeout_s
        while True:
            alive = self.alive_ids()
            have = bool(alive) if wanted is None else wanted <= alive
            if have and self._mission_pub.matching_status.matching and self._ref_pub.matching_status.matching:
                return alive
            if time.monotonic() >= deadline:
                return alive
            time.sleep(poll_s)

    def _on_agent(self, mtype: MsgType, into: dict[int, Received]) -> Callable[[zenoh.Sample], None]:
        def callback(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            drone_id = _id_from_key(key)
            if drone_id is None:
                self._drop("bad_key", key)
                return
            if not self._within_budget("state" if mtype == MsgType.STATE else "health", key):
                return
            got = self._admit(key, drone_id, sample.payload.to_bytes(), self.allowed_ids, mtype, 1000,
                              kind="state" if mtype == MsgType.STATE else "health")
            if got is not None:
                with self._lock:
                    into[drone_id] = Received(*got)
        return callback

    def _put(self, pub: Any, mtype: MsgType, msg: Any) -> None:
        self._seq[mtype] += 1
        payload = command_payload(wire.encode(msg, sender_id=self.sender_id, boot_id=self.boot_id,
                                              seq=self._seq[mtype]), self._command_key, self.swarm, self._wall_ms())
        if not send_command_on_group(self._channel, payload, self._command_key):
            pub.put(payload)
        with self._lock:
            tx = self._tx["cmd"]
            tx[0] += 1
            tx[1] += len(payload)

    def publish_reference(self, centre_ned_m: tuple[float, float], altitude_m: float, heading_deg: float,
                          shape: str, spacing_m: float, speed_m_s: float = 0.0,
                          points: tuple[tuple[float, float, float], ...] = (),
                          slot_of: tuple[int, ...] = ()) -> ReferenceMsg:
        """Publish a new reference; its version exceeds every earlier one (seeded from wall-clock ms).

        Raises WireError if a value is invalid (nothing is sent then).
        """
        self._ref_version = max(self._ref_version + 1, self._wall_ms())
        msg = ReferenceMsg(self.sender_id, 0, self._clock(), self._ref_version,
                           (float(centre_ned_m[0]), float(centre_ned_m[1])), float(altitude_m), float(heading_deg),
                           shape, float(spacing_m), float(speed_m_s), tuple(tuple(map(float, p)) for p in points),
                           self.boot_id, tuple(int(k) for k in slot_of))
        self._put(self._ref_pub, MsgType.REFERENCE, msg)
        return msg

    def publish_mission_cmd(self, cmd: str, *, targets: Iterable[int] = (), **params: Any) -> MissionCmdMsg:
        """Publish takeoff|land|hold|resume|form{shape,spacing_m,heading_deg}|move{centre_ned_m,speed_m_s}|
        takeoff{altitude_m}. Raises WireError for an invalid command (nothing is sent then)."""
        if "centre_ned_m" in params and params["centre_ned_m"] is not None:
            c = params["centre_ned_m"]
            params["centre_ned_m"] = (float(c[0]), float(c[1]))
        msg = MissionCmdMsg(self.sender_id, 0, self._clock(), cmd, targets=tuple(targets), boot_id=self.boot_id,
                            **params)
        self._put(self._mission_pub, MsgType.MISSION_CMD, msg)
        return msg

    def states(self) -> Mapping[int, Received]:
        """Latest StateMsg per drone (watch=True)."""
        with self._lock:
            return MappingProxyType(dict(self._states))

    def health(self) -> Mapping[int, Received]:
        """Latest HealthMsg per drone (watch=True)."""
        with self._lock:
            return MappingProxyType(dict(self._health))
