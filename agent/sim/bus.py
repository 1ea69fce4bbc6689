"""The launcher's own Zenoh peer session: watch every drone, publish the coordinator's messages.

A peer on loopback with multicast scouting off (never traffic off the machine), listening
on its own free port and connecting to every agent's endpoint. Zenoh callbacks only decode
and write into latest-value slots under a lock (they run on Zenoh's threads); the launcher
reads `snapshot()` at its own pace. Every payload goes through `agent.wire.decode`, so
garbage on the keys is dropped and counted, never trusted. With external autopilots the
decoded states are also the run's "ground truth" (see docs/sim.md for the caveat), so they
are recorded, decimated to `record_period_s` per drone.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from dataclasses import dataclass, replace
from typing import Any, Mapping, Sequence

import numpy as np

from agent import wire
from agent.sim import runreport as rr

log = logging.getLogger(__name__)

#: Collision radius applied to autopilot-reported positions (the mock's default radius).
REPORTS_COLLISION_RADIUS_M = 0.5
#: A state's own stamp is trusted as the time it describes when it is at most this old on arrival.
MAX_REPORT_DELAY_S = 2.0


def report_time(stamp_s: float, received_s: float) -> float:
    """The time a drone's state report describes: its own stamp (the same host's monotonic
    clock in SITL), not its arrival. Under load the bus delay made a true estimate look metres
    off. A stamp that is not on this clock (another host, or nonsense) falls back to arrival."""
    return stamp_s if received_s - MAX_REPORT_DELAY_S <= stamp_s <= received_s + 0.05 else received_s


def keys(swarm: str) -> dict[str, str]:
    """Key expressions; taken from agent.swarm_bus when it defines them, so both sides agree."""
    out = {
        "state": f"swarm/{swarm}/agent/*/state",
        "health": f"swarm/{swarm}/agent/*/health",
        "alive": f"swarm/{swarm}/agent/*/alive",
        "reference": f"swarm/{swarm}/cmd/reference",
        "mission": f"swarm/{swarm}/cmd/mission",
    }
    try:
        from agent import swarm_bus as sb  # type: ignore[attr-defined]
    except ImportError:
        return out
    for name, attr in (("reference", "reference_key"), ("mission", "mission_key")):
        fn = getattr(sb, attr, None)
        if callable(fn):
            try:
                out[name] = str(fn(swarm))
            except TypeError:
                pass
    return out


def _id_from_key(key: str) -> int | None:
    parts = key.split("/")
    try:
        return int(parts[3])
    except (IndexError, ValueError):
        return None


@dataclass(frozen=True, slots=True)
class DroneObs:
    """The launcher's latest view of one drone (shared NED frame)."""

    drone_id: int
    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray | None
    phase: str
    airborne: bool
    landed: bool
    armed: bool
    rx_mono_s: float
    alive: bool
    miss_ratio: float | None = None
    tick_p99_ms: float | None = None
    lambda_2: float | None = None
    mode: str = ""

    @property
    def state(self) -> str:
        return self.phase


def zenoh_config(listen: Sequence[str], connect: Sequence[str], lease_s: float = 1.0) -> Any:
    """Loopback peer config (agent.zenoh_config, the same builder the agents use): explicit
    endpoints, multicast scouting off, gossip on, short lease, fast reconnect."""
    from agent.config import ZenohSection
    from agent.zenoh_config import build_zenoh_config

    section = ZenohSection(mode="peer", listen=tuple(listen), connect=tuple(connect), multicast_scouting=False,
                           gossip_scouting=True, lease_s=lease_s)
    return build_zenoh_config(section)


class SwarmObserver:
    def __init__(
        self,
        swarm: str,
        ids: Sequence[int],
        *,
        listen: str,
        connect: Sequence[str],
        lease_s: float = 1.0,
        record_period_s: float = 0.05,
        clock: Any = time.monotonic,
        zenoh_section: Any = None,
        command_key: bytes | None = None,
        state_keys: Mapping[int, bytes] | None = None,
    ) -> None:
        """zenoh_section: an agent.config.ZenohSection to open instead of the loopback peer
        (the network lab's ground station: multicast on the air, or a router's client).
        state_keys (swarm.state_keys_dir): states and health count only with their drone's tag;
        they are verified, decoded and guarded as a drone's bus does (agent.state_intake)."""
        from agent.state_intake import StateIntake

        import zenoh

        self.ids = tuple(ids)
        self._swarm = swarm
        #: The swarm's command key (swarm.command_key_file): commands carry its tag.
        self._command_key = command_key
        self._clock = clock
        self._lock = threading.Lock()
        self._state: dict[int, tuple[wire.StateMsg, float]] = {}
        self._health: dict[int, wire.HealthMsg] = {}
        self._alive: dict[int, bool] = {}
        self._intake = StateIntake(swarm, state_keys, lambda: time.time_ns() // 1_000_000)
        self.drops: Counter[str] = Counter()
        self._record_period_s = record_period_s
        self._last_rec: dict[int, float] = {}
        self._newest: dict[int, tuple[tuple[float, int, float, float, float], tuple[float, int, bool]]] = {}
        self.samples: list[tuple[float, int, float, float, float]] = []
        self.armed_samples: list[tuple[float, int, bool]] = []
        #: (t, id, deadline_miss_ratio, tick_p99_ms, neighbours_fresh, lambda_2) from 1 Hz health.
        self.health_samples: list[tuple[float, int, float, float, float, float]] = []
        self._keys = keys(swarm)
        self._boot = wire.new_boot_id()
        self._seq: Counter[str] = Counter()
        if zenoh_section is not None:
            from agent.zenoh_config import build_zenoh_config

            self.session = zenoh.open(build_zenoh_config(zenoh_section))
        else:
            self.session = zenoh.open(zenoh_config([listen], connect, lease_s))
        self._subs = [self.session.liveliness().declare_subscriber(self._keys["alive"], self._on_alive, history=True)]
        #: The state group (zenoh.state_multicast): states and health arrive there, not on Zenoh;
        #: listening costs the drones nothing (one copy on the air whoever hears it).
        self._channel: Any = None
        state_multicast = getattr(zenoh_section, "state_multicast", None)
        if state_multicast is None:
            self._subs += [self.session.declare_subscriber(self._keys["state"], self._on_state),
                           self.session.declare_subscriber(self._keys["health"], self._on_health)]
        else:
            from agent.swarm_bus import multicast_channel_factory

            self._channel = multicast_channel_factory(state_multicast)(self._on_datagram, self._clock)
        self._pubs = {
            name: self.session.declare_publisher(self._keys[name]) for name in ("reference", "mission")
        }
        self._closed = False

    # --- callbacks (Zenoh threads): decode, store, nothing else --------------------------
    def _decode(self, sample: Any, expect: wire.MsgType) -> tuple[int, Any] | None:
        key = str(sample.key_expr)
        key_id = _id_from_key(key)
        try:
            msg = self._intake.accept(key_id, sample.payload.to_bytes(), self.ids, expect=expect,
                                      now_s=self._clock())
        except wire.WireError as e:
            with self._lock:
                self.drops[e.reason] += 1
            return None
        assert key_id is not None
        return key_id, msg

    def _on_datagram(self, payload: bytes, receipt_s: float) -> None:
        """A datagram on the state group: a state or health of the drone its header names."""
        sender = payload[4] | payload[5] << 8 if len(payload) >= 6 else None
        mtype = payload[3] if len(payload) >= 4 else None
        try:
            if mtype not in (wire.MsgType.STATE, wire.MsgType.HEALTH):  # a command has no business here
                wire.check_frame(sender, payload, self.ids)  # the reason of what is not even that
                raise wire.WireError("wrong_type", "not a state or health on the state group")
            msg = self._intake.accept(sender, payload, self.ids, expect=wire.MsgType(mtype), now_s=receipt_s)
        except wire.WireError as e:
            with self._lock:
                self.drops[e.reason] += 1
            return
        if isinstance(msg, wire.StateMsg):
            self._take_state(msg.sender_id, msg, receipt_s)
        else:
            self._take_health(msg.sender_id, msg, receipt_s)

    def _on_state(self, sample: Any) -> None:
        got = self._decode(sample, wire.MsgType.STATE)
        if got is not None:
            self._take_state(got[0], got[1], self._clock())

    def _take_state(self, drone_id: int, msg: wire.StateMsg, now: float) -> None:
        t = report_time(msg.stamp_s, now)
        with self._lock:
            self._state[drone_id] = (msg, now)
            self._alive.setdefault(drone_id, True)
            # Decimated record, but never lose the newest state (e.g. the final "landed, disarmed").
            self._newest[drone_id] = ((t, drone_id, *map(float, msg.pos_ned_m)),
                                      (t, drone_id, msg.has_flag(wire.StateFlag.ARMED)))
            if t - self._last_rec.get(drone_id, -1e9) >= self._record_period_s:
                self._last_rec[drone_id] = t
                self.samples.append((t, drone_id, *map(float, msg.pos_ned_m)))
                self.armed_samples.append((t, drone_id, msg.has_flag(wire.StateFlag.ARMED)))

    def _on_health(self, sample: Any) -> None:
        got = self._decode(sample, wire.MsgType.HEALTH)
        if got is not None:
            self._take_health(got[0], got[1], self._clock())

    def _take_health(self, drone_id: int, h: wire.HealthMsg, now: float) -> None:
        with self._lock:
            self._health[drone_id] = h
            self.health_samples.append((now, drone_id, float(h.deadline_miss_ratio), float(h.tick_p99_ms),
                                        float(h.neighbours_fresh), float(h.lambda_2)))

    def _on_alive(self, sample: Any) -> None:
        drone_id = _id_from_key(str(sample.key_expr))
        if drone_id is None or drone_id not in self.ids:
            with self._lock:
                self.drops["unknown_id"] += 1
            return
        import zenoh

        with self._lock:
            self._alive[drone_id] = sample.kind == zenoh.SampleKind.PUT

    # --- reading --------------------------------------------------------------------------
    def snapshot(self, now: float, lost_after_s: float = 1.0) -> dict[int, DroneObs]:
        """Latest view of every drone heard from; `alive` is false once its liveliness token
        is gone or nothing arrived for `lost_after_s`."""
        with self._lock:
            states = dict(self._state)
            health = dict(self._health)
            alive = dict(self._alive)
        out = {}
        for i, (msg, rx) in states.items():
            try:
                phase = wire.WirePhase(int(msg.phase))
            except ValueError:
                phase = wire.WirePhase.UNKNOWN
            h = health.get(i)
            armed = msg.has_flag(wire.StateFlag.ARMED)
            # Landed means on the ground AND disarmed: an agent may call its landing done while
            # the autopilot is still descending (e.g. a land command that timed out).
            landed = not armed and (
                phase == wire.WirePhase.LANDED
                or (msg.has_flag(wire.StateFlag.LANDED) and phase not in (wire.WirePhase.TAKEOFF, wire.WirePhase.FLY))
            )
            try:
                mode = wire.ControlMode(int(msg.mode)).name.lower()
            except ValueError:
                mode = ""
            out[i] = DroneObs(
                drone_id=i,
                pos_ned_m=np.asarray(msg.pos_ned_m, dtype=float),
                vel_ned_m_s=np.asarray(msg.vel_ned_m_s, dtype=float),
                phase=phase.name.lower(),
                airborne=phase in (wire.WirePhase.FLY, wire.WirePhase.HOLD),
                landed=landed,
                armed=armed,
                rx_mono_s=rx,
                alive=alive.get(i, True) and now - rx <= lost_after_s,
                miss_ratio=None if h is None else h.deadline_miss_ratio,
                tick_p99_ms=None if h is None else h.tick_p99_ms,
                lambda_2=None if h is None else h.lambda_2,
                mode=mode,
            )
        return out

    def report_samples(self) -> list[tuple[float, int, float, float, float]]:
        """The recorded reports (t, id, n, e, d), each at the time it describes, oldest first."""
        with self._lock:
            return sorted(self.samples + [row for i, (row, _) in self._newest.items()
                                          if row[0] > self._last_rec.get(i, -1e9)])

    def truth_from_reports(self) -> rr.Truth:
        with self._lock:
            samples = list(self.samples)
            armed = list(self.armed_samples)
            for drone_id, (pos_row, armed_row) in self._newest.items():
                if pos_row[0] > self._last_rec.get(drone_id, -1e9):
                    samples.append(pos_row)
                    armed.append(armed_row)
        truth = rr.truth_from_samples(samples, self.ids, source="autopilot-reports",
                                      period_s=self._record_period_s, armed_samples=armed)
        return replace(truth, collision_radius_m=REPORTS_COLLISION_RADIUS_M)

    # --- publishing (the coordinator) -----------------------------------------------------
    def publish(self, msg: wire.ReferenceMsg | wire.MissionCmdMsg) -> None:
        name = "reference" if isinstance(msg, wire.ReferenceMsg) else "mission"
        self._seq[name] += 1
        from agent.swarm_bus import command_payload, send_command_on_group

        payload = command_payload(wire.encode(msg, sender_id=wire.COORDINATOR_ID, boot_id=self._boot,
                                              seq=self._seq[name]), self._command_key, self._swarm,
                                  time.time_ns() // 1_000_000)
        if not send_command_on_group(self._channel, payload, self._command_key):  # as swarm_bus.Coordinator
            self._pubs[name].put(payload)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._channel is not None:
            self._channel.close()
        try:
            for s in self._subs:
                s.undeclare()
            for p in self._pubs.values():
                p.undeclare()
            self.session.close()
        except Exception as e:  # closing must never hide the run's result
            log.warning("closing the Zenoh session: %s", e)

    def health_series(self, t0: float = 0.0) -> dict[int, np.ndarray]:
        """Per drone: rows (t - t0, miss ratio, tick p99 ms, fresh neighbours, lambda_2)."""
        with self._lock:
            rows = list(self.health_samples)
        out: dict[int, np.ndarray] = {}
        for i in self.ids:
            r = [(t - t0, *vals) for t, j, *vals in rows if j == i]
            if r:
                out[i] = np.array(r, dtype=float)
        return out

    def counters(self) -> Mapping[str, int]:
        with self._lock:
            return dict(self.drops)
