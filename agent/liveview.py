"""`swarmctl view`: the swarm's Zenoh traffic, live in Foxglove (foxglove-sdk WebSocket server).

Why Foxglove: it already has the 3D scene, map, plots and tables an operator needs; this
module only translates. It listens like any other participant (read-only: it declares no
publisher, so a router's access control may give it the `viewer` role), validates every
message with `agent.wire` (bad or spoofed messages are dropped and counted, never shown),
and publishes at a fixed rate:

  /droneN/state       JSON   position/velocity (NED, m, m/s), phase, mode, armed, age_s, seq
  /droneN/health      JSON   loop figures at 1 Hz: tick rate, deadline-miss ratio, tick p99, neighbours, lambda_2
  /droneN/location    foxglove.LocationFix   (only with swarm.origin set: NED -> WGS84)
  /swarm/scene        foxglove.SceneUpdate   a sphere and a label per drone, frame "swarm_enu"
                                             (Foxglove's 3D panel is z-up: x = east, y = north, z = up)
  /swarm/separation   JSON   every pair's distance and the minimum, m
  /swarm/formation    JSON   shape error (RMS, translation removed, best slot assignment), m

Open Foxglove -> "Open connection" -> ws://HOST:PORT (default ws://127.0.0.1:8765).
"""

from __future__ import annotations

import argparse
import itertools
import logging
import math
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from agent import wire

log = logging.getLogger("agent.liveview")

__all__ = ["DroneView", "SwarmPicture", "FoxgloveBridge", "ZenohSource", "LiveView", "main"]

_PHASES = {int(p): p.name.lower() for p in wire.WirePhase}
_MODES = {int(m): m.name.lower() for m in wire.ControlMode}
_COLOURS = [(0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16), (0.58, 0.4, 0.74),
            (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5), (0.74, 0.74, 0.13), (0.09, 0.75, 0.81)]


@dataclass(frozen=True, slots=True)
class DroneView:
    drone_id: int
    pos_ned_m: tuple[float, float, float]
    vel_ned_m_s: tuple[float, float, float]
    phase: str
    mode: str
    armed: bool
    seq: int
    age_s: float
    alive: bool


class SwarmPicture:
    """Latest validated state of every drone and the swarm figures derived from it. No I/O.

    Written from Zenoh callback threads, read by the publishing loop: all access is locked.
    """

    def __init__(self, ids: Sequence[int], *, lost_after_s: float = 1.0,
                 formation: Mapping[str, Any] | None = None) -> None:
        self.ids = tuple(sorted(ids))
        self.lost_after_s = lost_after_s
        self._lock = threading.Lock()
        self._state: dict[int, tuple[wire.StateMsg, float]] = {}
        self._health: dict[int, wire.HealthMsg] = {}
        self._alive: dict[int, bool] = {}
        f = dict(formation or {})
        self._formation = {"shape": f.get("shape", "polygon"), "spacing_m": float(f.get("spacing_m", 4.0)),
                           "heading_deg": float(f.get("heading_deg", 0.0)), "altitude_m": float(f.get("altitude_m", 5.0)),
                           "points": f.get("points") or None}

    def on_state(self, msg: wire.StateMsg, rx_s: float) -> None:
        with self._lock:
            self._state[msg.sender_id] = (msg, rx_s)

    def on_health(self, msg: wire.HealthMsg) -> None:
        with self._lock:
            self._health[msg.sender_id] = msg

    def on_alive(self, drone_id: int, alive: bool) -> None:
        with self._lock:
            self._alive[drone_id] = alive

    def on_reference(self, msg: wire.ReferenceMsg) -> None:
        with self._lock:
            self._formation.update(shape=msg.shape, spacing_m=msg.spacing_m, heading_deg=msg.heading_deg,
                                   altitude_m=msg.altitude_m, points=[list(p) for p in msg.points] or None)

    def drones(self, now_s: float) -> dict[int, DroneView]:
        with self._lock:
            items = list(self._state.items())
            alive = dict(self._alive)
        out = {}
        for i, (m, rx) in sorted(items):
            age = now_s - rx
            out[i] = DroneView(i, tuple(m.pos_ned_m), tuple(m.vel_ned_m_s), _PHASES.get(m.phase, str(m.phase)),
                               _MODES.get(m.mode, str(m.mode)), m.has_flag(wire.StateFlag.ARMED), m.seq, age,
                               alive.get(i, True) and age <= self.lost_after_s)
        return out

    def health(self) -> dict[int, wire.HealthMsg]:
        with self._lock:
            return dict(self._health)

    def separations(self, now_s: float) -> dict[tuple[int, int], float]:
        live = {i: np.asarray(d.pos_ned_m) for i, d in self.drones(now_s).items() if d.alive}
        return {(i, j): float(np.linalg.norm(live[i] - live[j])) for i, j in itertools.combinations(sorted(live), 2)}

    def formation_error_m(self, now_s: float) -> float | None:
        """Shape error of the live drones against the current formation (translation removed,
        each drone matched to its nearest-cost slot), RMS in metres; None with fewer than 2."""
        from agent.control.formation import assign_slots, formation_error_rms, formation_slots

        live = [d for d in self.drones(now_s).values() if d.alive]
        if len(live) < 2:
            return None
        with self._lock:
            f = dict(self._formation)
        p = np.array([d.pos_ned_m for d in live])
        try:
            slots = formation_slots(f["shape"], len(live), f["spacing_m"], math.radians(f["heading_deg"]),
                                    f["altitude_m"], f["points"])
        except ValueError:
            return None
        slots = slots - slots.mean(axis=0) + p.mean(axis=0)
        perm = assign_slots(p, slots)
        return formation_error_rms(p, slots[perm], aligned=True)


_STATE_SCHEMA = {"title": "swarm.LiveState", "type": "object", "properties": {
    "drone_id": {"type": "integer"}, "pos_ned_m": {"type": "array", "items": {"type": "number"}},
    "vel_ned_m_s": {"type": "array", "items": {"type": "number"}}, "phase": {"type": "string"},
    "mode": {"type": "string"}, "armed": {"type": "boolean"}, "age_s": {"type": "number"},
    "alive": {"type": "boolean"}, "seq": {"type": "integer"}}}
_HEALTH_SCHEMA = {"title": "swarm.LiveHealth", "type": "object"}
_SEPARATION_SCHEMA = {"title": "swarm.Separation", "type": "object", "properties": {
    "min_m": {"type": ["number", "null"]}, "pair": {"type": ["string", "null"]},
    "pairs_m": {"type": "object", "additionalProperties": {"type": "number"}}}}
_FORMATION_SCHEMA = {"title": "swarm.Formation", "type": "object", "properties": {
    "shape_error_m": {"type": ["number", "null"]}, "drones_live": {"type": "integer"}}}


class FoxgloveBridge:
    """The foxglove-sdk WebSocket server and its channels; `publish(picture)` sends one frame."""

    def __init__(self, ids: Sequence[int], *, host: str = "127.0.0.1", port: int = 8765,
                 origin: Any = None, name: str = "swarm-agent live view") -> None:
        try:
            import foxglove
            from foxglove.channels import LocationFixChannel, SceneUpdateChannel
        except ImportError:
            raise RuntimeError("the live view needs foxglove-sdk on this machine: pip install foxglove-sdk") from None

        self._fx = foxglove
        self.context = foxglove.Context()
        self.origin = origin
        self.server = foxglove.start_server(name=name, host=host, port=port, context=self.context)
        ctx = self.context
        self._state = {i: foxglove.Channel(f"/drone{i}/state", schema=_STATE_SCHEMA, context=ctx) for i in ids}
        self._health = {i: foxglove.Channel(f"/drone{i}/health", schema=_HEALTH_SCHEMA, context=ctx) for i in ids}
        self._location = ({i: LocationFixChannel(f"/drone{i}/location", context=ctx) for i in ids}
                          if origin is not None else {})
        self._scene = SceneUpdateChannel("/swarm/scene", context=ctx)
        self._separation = foxglove.Channel("/swarm/separation", schema=_SEPARATION_SCHEMA, context=ctx)
        self._formation = foxglove.Channel("/swarm/formation", schema=_FORMATION_SCHEMA, context=ctx)
        self._health_seq: dict[int, int] = {}

    @property
    def port(self) -> int:
        return int(self.server.port)

    def publish(self, picture: SwarmPicture, now_s: float, wall_ns: int) -> int:
        """Log one frame of every channel; returns the number of drones shown."""
        from foxglove.messages import (Color, LocationFix, Pose, Quaternion, SceneEntity, SceneUpdate,
                                       SpherePrimitive, TextPrimitive, Timestamp, Vector3)

        drones = picture.drones(now_s)
        stamp = Timestamp(wall_ns // 1_000_000_000, wall_ns % 1_000_000_000)
        entities = []
        for i, d in drones.items():
            if i in self._state:
                self._state[i].log({"drone_id": i, "pos_ned_m": list(d.pos_ned_m), "vel_ned_m_s": list(d.vel_ned_m_s),
                                    "phase": d.phase, "mode": d.mode, "armed": d.armed, "age_s": round(d.age_s, 4),
                                    "alive": d.alive, "seq": d.seq}, log_time=wall_ns)
            if i in self._location:
                from agent.geo import ned_to_geodetic

                g = ned_to_geodetic(self.origin, d.pos_ned_m)
                self._location[i].log(LocationFix(timestamp=stamp, frame_id=f"drone{i}", latitude=g.lat_deg,
                                                  longitude=g.lon_deg, altitude=g.alt_m), log_time=wall_ns)
            n, e, down = d.pos_ned_m
            r, gc, b = _COLOURS[(i - 1) % len(_COLOURS)]
            alpha = 1.0 if d.alive else 0.3
            pose = Pose(position=Vector3(x=e, y=n, z=-down), orientation=Quaternion(w=1.0))
            label = Pose(position=Vector3(x=e, y=n, z=-down + 0.8), orientation=Quaternion(w=1.0))
            entities.append(SceneEntity(
                timestamp=stamp, frame_id="swarm_enu", id=f"drone{i}",
                spheres=[SpherePrimitive(pose=pose, size=Vector3(x=0.6, y=0.6, z=0.3), color=Color(r=r, g=gc, b=b, a=alpha))],
                texts=[TextPrimitive(pose=label, billboard=True, font_size=14.0, scale_invariant=True,
                                     color=Color(r=1.0, g=1.0, b=1.0, a=1.0), text=f"{i} {d.phase}")]))
        self._scene.log(SceneUpdate(entities=entities), log_time=wall_ns)
        for i, h in picture.health().items():
            if i in self._health and self._health_seq.get(i) != h.seq:
                self._health_seq[i] = h.seq
                self._health[i].log({"drone_id": i, "tick_rate_hz": h.tick_rate_hz,
                                     "deadline_miss_ratio": h.deadline_miss_ratio, "tick_p99_ms": h.tick_p99_ms,
                                     "neighbours_fresh": h.neighbours_fresh, "neighbours_stale": h.neighbours_stale,
                                     "neighbours_lost": h.neighbours_lost, "lambda_2": h.lambda_2,
                                     "fc_link_up": h.fc_link_up, "skipped_ticks": h.skipped_ticks,
                                     "mpc_fallbacks": h.mpc_fallbacks, "uptime_s": h.uptime_s}, log_time=wall_ns)
        seps = picture.separations(now_s)
        best = min(seps.items(), key=lambda kv: kv[1]) if seps else None
        self._separation.log({"min_m": best[1] if best else None, "pair": f"{best[0][0]}-{best[0][1]}" if best else None,
                              "pairs_m": {f"{i}-{j}": round(v, 4) for (i, j), v in seps.items()}}, log_time=wall_ns)
        ferr = picture.formation_error_m(now_s)
        self._formation.log({"shape_error_m": ferr, "drones_live": sum(d.alive for d in drones.values())},
                            log_time=wall_ns)
        return len(drones)

    def close(self) -> None:
        self.server.stop()


class ZenohSource:
    """Read-only Zenoh participant feeding a SwarmPicture; bad messages are dropped and counted."""

    def __init__(self, zenoh_config: Any, swarm: str, picture: SwarmPicture,
                 clock: Any = time.monotonic, state_keys: Mapping[int, bytes] | None = None) -> None:
        """state_keys (swarm.state_keys_dir): drones' states and health are verified with them."""
        import zenoh

        from agent.state_intake import StateIntake

        self.picture = picture
        self._clock = clock
        self._receiver = wire.Receiver()
        self._intake = StateIntake(swarm, state_keys, lambda: time.time_ns() // 1_000_000)
        self._lock = threading.Lock()
        self.drops: Counter[str] = Counter()
        self.received = 0
        self._ids = set(picture.ids)
        base = f"swarm/{swarm}"
        self.session = zenoh.open(zenoh_config)
        self._subs = [
            self.session.declare_subscriber(f"{base}/agent/*/state", self._on_state),
            self.session.declare_subscriber(f"{base}/agent/*/health", self._on_health),
            self.session.declare_subscriber(f"{base}/cmd/reference", self._on_reference),
            self.session.liveliness().declare_subscriber(f"{base}/agent/*/alive", self._on_alive, history=True),
        ]

    @staticmethod
    def _key_id(key: str) -> int | None:
        parts = key.split("/")
        try:
            return int(parts[3]) if len(parts) >= 5 and parts[2] == "agent" else None
        except ValueError:
            return None

    def _decode(self, sample: Any, expect: wire.MsgType, allowed: Any, key_id: int | None) -> Any:
        try:
            if expect in (wire.MsgType.STATE, wire.MsgType.HEALTH):
                msg = self._intake.accept(key_id, sample.payload.to_bytes(), allowed, expect=expect,
                                          now_s=self._clock())
            else:
                msg = self._receiver.accept(key_id, sample.payload.to_bytes(), allowed, expect=expect)
        except wire.WireError as exc:
            with self._lock:
                self.drops[exc.reason] += 1
            return None
        with self._lock:
            self.received += 1
        return msg

    def _on_state(self, sample: Any) -> None:
        msg = self._decode(sample, wire.MsgType.STATE, self._ids, self._key_id(str(sample.key_expr)))
        if msg is not None:
            self.picture.on_state(msg, self._clock())

    def _on_health(self, sample: Any) -> None:
        msg = self._decode(sample, wire.MsgType.HEALTH, self._ids, self._key_id(str(sample.key_expr)))
        if msg is not None:
            self.picture.on_health(msg)

    def _on_reference(self, sample: Any) -> None:
        msg = self._decode(sample, wire.MsgType.REFERENCE, {wire.COORDINATOR_ID}, None)
        if msg is not None:
            self.picture.on_reference(msg)

    def _on_alive(self, sample: Any) -> None:
        import zenoh

        drone_id = self._key_id(str(sample.key_expr))
        if drone_id is None or drone_id not in self._ids:
            with self._lock:
                self.drops["unknown_id"] += 1
            return
        self.picture.on_alive(drone_id, sample.kind == zenoh.SampleKind.PUT)

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:  # noqa: BLE001 - closing anyway
                pass
        self.session.close()


class LiveView:
    """Source + picture + bridge, published at `rate_hz` from a background thread."""

    def __init__(self, swarm: str, ids: Sequence[int], zenoh_config: Any, *, host: str = "127.0.0.1",
                 port: int = 8765, origin: Any = None, formation: Mapping[str, Any] | None = None,
                 rate_hz: float = 20.0, lost_after_s: float = 1.0,
                 state_keys: Mapping[int, bytes] | None = None) -> None:
        self.picture = SwarmPicture(ids, lost_after_s=lost_after_s, formation=formation)
        self.bridge = FoxgloveBridge(ids, host=host, port=port, origin=origin)
        try:
            self.source = ZenohSource(zenoh_config, swarm, self.picture, state_keys=state_keys)
        except Exception:
            self.bridge.close()
            raise
        self.period_s = 1.0 / rate_hz
        self.frames = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="liveview", daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        return self.bridge.port

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                self.bridge.publish(self.picture, time.monotonic(), time.time_ns())
                self.frames += 1
            except Exception:  # noqa: BLE001 - a bad frame must not end the view
                log.exception("live view frame failed")
            next_t += self.period_s
            delay = next_t - time.monotonic()
            if delay < 0:
                next_t = time.monotonic()
                delay = 0.0
            self._stop.wait(delay)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.source.close()
        self.bridge.close()

    def __enter__(self) -> "LiveView":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def main(argv: Sequence[str] | None = None) -> int:
    """`swarmctl view` (or `python -m agent.liveview`): serve the swarm to Foxglove until Ctrl-C."""
    ap = argparse.ArgumentParser(prog="swarmctl view", description="Live view of the swarm in Foxglove (WebSocket).")
    ap.add_argument("--config", type=Path, default=None, help="swarm config (swarm name, ids, zenoh, origin)")
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="zenoh endpoint, e.g. tcp/127.0.0.1:7451 (repeatable; overrides the config)")
    ap.add_argument("--host", default="127.0.0.1", help="address of the Foxglove WebSocket server")
    ap.add_argument("--port", type=int, default=8765)
    ap.add_argument("--rate-hz", type=float, default=20.0)
    ap.add_argument("--duration-s", type=float, default=None, help="stop after this long (default: until Ctrl-C)")
    try:
        a = ap.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0) and 2
    logging.basicConfig(level=logging.INFO, format="%(asctime)s liveview %(levelname)s %(message)s")
    from dataclasses import replace

    from agent.cli import default_config_path
    from agent.config import ConfigError, coordinator_zenoh, load_config
    from agent.zenoh_config import build_zenoh_config

    path = a.config or default_config_path()
    try:
        cfg = load_config(path)
    except (ConfigError, FileNotFoundError) as exc:
        print(f"swarmctl view: config error: {exc}", file=sys.stderr)
        return 2
    section = coordinator_zenoh(cfg)
    if a.connect:
        section = replace(section, connect=tuple(a.connect), listen=("tcp/127.0.0.1:0",), config_file=None)
    origin = None
    if cfg.swarm.origin is not None:
        from agent.geo import GeoPoint

        o = cfg.swarm.origin
        origin = GeoPoint(o.lat_deg, o.lon_deg, o.alt_m)
    f = cfg.formation
    formation = {"shape": f.shape, "spacing_m": f.spacing_m, "heading_deg": f.heading_deg, "altitude_m": f.altitude_m,
                 "points": [list(p) for p in f.points] or None}
    try:
        from agent.swarm_bus import load_state_keys

        keys = None if cfg.swarm.state_keys_dir is None else load_state_keys(cfg.swarm.state_keys_dir, cfg.swarm.ids)
        view = LiveView(cfg.swarm.name, cfg.swarm.ids, build_zenoh_config(section), host=a.host, port=a.port,
                        origin=origin, formation=formation, rate_hz=a.rate_hz, lost_after_s=cfg.neighbours.lost_after_s,
                        state_keys=keys)
    except Exception as exc:  # noqa: BLE001 - port in use, bad zenoh config: say it plainly
        print(f"swarmctl view: cannot start: {exc}", file=sys.stderr)
        return 1
    print(f"Foxglove live view of swarm {cfg.swarm.name!r}: open ws://{a.host}:{view.port} in Foxglove", flush=True)
    try:
        end = None if a.duration_s is None else time.monotonic() + a.duration_s
        while end is None or time.monotonic() < end:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        drops = dict(view.source.drops)
        view.close()
        if drops:
            print(f"dropped messages: {drops}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
