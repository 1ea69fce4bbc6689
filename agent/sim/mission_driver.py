"""The launcher as mission coordinator: `agent.coordinator.MissionCoordinator` ticked at ~5 Hz.

The coordinator is pure (the lead's `agent/coordinator.py`); this module is the thin shell
that feeds it every drone's latest state from the launcher's Zenoh session and publishes
what it decides as wire messages (`ReferenceMsg` for the formation, `MissionCmdMsg` for
takeoff/land). Commands are re-sent every `resend_s` so a drone that joins or reconnects
late still hears them. With `enabled=False` the same coordinator runs as a shadow (nothing
is published): the agents fly the config's mission on their own and the launcher only
follows along to know the phases for the report.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from agent import wire
from agent.coordinator import DroneView, MissionCoordinator, MissionStatus
from agent.runtime.mission import initial_reference, mission_steps
from agent.runtime.reference import FormationReference

#: Step kinds during which the swarm is supposed to hold a formation shape.
FORMATION_KINDS = ("form", "move", "hold")


@dataclass(frozen=True, slots=True)
class DriverStatus:
    phase: str  # "takeoff", "form polygon", "move", "hold", "land", "waiting", "landing (forced)"
    step_index: int
    step_count: int
    formation_error_m: float | None
    finished: bool
    #: (K, 3) slots in id order when the step holds a formation, else None.
    slots_ned_m: np.ndarray | None


def reference_msg(ref: FormationReference, step_kind: str, now_s: float, version_base: int,
                  speed_m_s: float | None) -> wire.ReferenceMsg:
    """FormationReference -> ReferenceMsg. A move is sent as its goal plus the centre's speed,
    so every agent moves the centre itself and a lost message costs nothing."""
    if ref.centre_goal_ne_m is not None:
        centre = ref.centre_goal_ne_m
        speed = float(np.hypot(*ref.centre_vel_ne_m_s)) if speed_m_s is None else speed_m_s
    else:
        c = ref.centre_at(now_s)
        centre = (float(c[0]), float(c[1]))
        speed = 0.0
    return wire.ReferenceMsg(
        sender_id=wire.COORDINATOR_ID,
        seq=1,
        stamp_s=time.time(),
        ref_version=version_base + int(ref.version),
        centre_ned_m=(float(centre[0]), float(centre[1])),
        altitude_m=float(ref.altitude_m),
        heading_deg=math.degrees(ref.heading_rad),
        shape=ref.shape,
        spacing_m=float(ref.spacing_m),
        speed_m_s=float(speed),
        points=tuple(tuple(float(x) for x in p) for p in ref.points_ned_m) if ref.shape == "points" else (),
        slot_of=tuple(ref.slot_of),
    )


class MissionDriver:
    def __init__(self, cfg: Any, ids: Sequence[int], *, enabled: bool = True, resend_s: float = 1.0) -> None:
        steps = mission_steps(cfg.mission.steps, cfg.formation.altitude_m)
        self.coordinator = MissionCoordinator(
            steps,
            tuple(ids),
            initial_reference(cfg.formation),
            settle_error_m=cfg.mission.step_settle_error_m,
            step_timeout_s=cfg.mission.step_timeout_s,
        )
        self.steps = steps
        self.ids = tuple(ids)
        self.enabled = enabled
        self.resend_s = resend_s
        self._version_base = int(time.time() * 1000)
        self._last_sent: dict[str, tuple[Any, float]] = {}
        self._forced_land = False
        self._status: MissionStatus | None = None
        self._step_timeout_s = float(cfg.mission.step_timeout_s)
        self._step_started: tuple[int, float] | None = None
        #: Steps that ended because step_timeout_s ran out, not because they were done.
        self.timed_out: list[str] = []

    def _send(self, bus: Any, kind: str, msg: Any, identity: Any, now: float, force: bool = False) -> None:
        if not (self.enabled or force):
            return
        last = self._last_sent.get(kind)
        if last is not None and last[0] == identity and now - last[1] < self.resend_s:
            return
        bus.publish(msg)
        self._last_sent[kind] = (identity, now)

    def _views(self, obs: Mapping[int, Any]) -> dict[int, DroneView]:
        return {
            i: DroneView(np.asarray(o.pos_ned_m, dtype=float), bool(o.airborne), bool(o.landed))
            for i, o in obs.items()
            if o.alive
        }

    def tick(self, now: float, obs: Mapping[int, Any], bus: Any) -> DriverStatus:
        views = self._views(obs)
        if self._forced_land:
            # Published even as a shadow coordinator: an abort must reach every drone.
            self._send(bus, "mission", wire.MissionCmdMsg(wire.COORDINATOR_ID, 1, time.time(), "land"), "land", now,
                       force=True)
            return DriverStatus("landing (forced)", len(self.steps) - 1, len(self.steps), None, False, None)
        if not views:
            return DriverStatus("waiting for drones", -1, len(self.steps), None, False, None)
        status = self.coordinator.update(now, views)
        self._status = status
        step = status.step
        self._track_step(now, status.step_index)
        if status.command in ("takeoff", "land"):
            cmd = wire.MissionCmdMsg(
                wire.COORDINATOR_ID, 1, time.time(), status.command,
                altitude_m=step.altitude_m if status.command == "takeoff" else None,
            )
            self._send(bus, "mission", cmd, status.command, now)
        ref = status.reference
        speed = step.speed_m_s if step.kind == "move" else None
        self._send(bus, "reference", reference_msg(ref, step.kind, now, self._version_base, speed), ref.version, now)
        slots = None
        if step.kind in FORMATION_KINDS:
            slots = np.array(self.coordinator.geometry.slots_ned_m(ref), dtype=float)
        phase = step.kind if step.kind != "form" else f"form {ref.shape}"
        if step.kind == "land":
            phase = "land"
        err = status.formation_error_m if math.isfinite(status.formation_error_m) else None
        return DriverStatus(phase, status.step_index, len(self.steps), err, status.finished, slots)

    def _track_step(self, now: float, index: int) -> None:
        """Note a step that ran into the coordinator's step timeout (it moves on regardless)."""
        if self._step_started is None:
            self._step_started = (index, now)
            return
        prev, since = self._step_started
        if index == prev:
            return
        kind = self.steps[prev].kind
        # hold ends by its duration; the others should end by being done (settled, airborne)
        if kind != "hold" and now - since >= self._step_timeout_s - 1.0 / 5.0:
            name = kind if kind != "form" else f"form {self.steps[prev].shape or ''}".strip()
            self.timed_out.append(f"step {prev + 1} ({name}) timed out after {now - since:.0f} s")
        self._step_started = (index, now)

    def announce(self, now: float, bus: Any) -> None:
        """Before the start: publish the initial reference, so the agents know a coordinator is
        present and wait for its takeoff command instead of starting their local missions."""
        ref = self.coordinator.reference
        self._send(bus, "reference", reference_msg(ref, "takeoff", now, self._version_base, None), ref.version, now)

    def command_land(self, now: float, bus: Any) -> None:
        """Abort the mission: land everybody (timeout or Ctrl-C)."""
        self._forced_land = True
        self._last_sent.pop("mission", None)
        self._send(bus, "mission", wire.MissionCmdMsg(wire.COORDINATOR_ID, 1, time.time(), "land"), "land", now,
                   force=True)


def make_driver(config_path: Path, ids: Sequence[int], *, enabled: bool = True) -> MissionDriver:
    from agent.config import load_config

    return MissionDriver(load_config(config_path), ids, enabled=enabled)
