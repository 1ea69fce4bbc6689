"""Where the formation should be: the coordinator's reference and commands, else the mission run locally."""

from __future__ import annotations

import logging
import math
from dataclasses import replace
from typing import Any

import numpy as np

from agent.coordinator import DroneView, MissionCoordinator
from agent.runtime.mission import Phase, mission_steps
from agent.runtime.neighbours import Neighbourhood
from agent.runtime.reference import FormationReference
from agent.runtime.view import EventSink, SharedView
from agent.wire import MissionCmdMsg, ReferenceMsg, StateFlag, WirePhase

log = logging.getLogger(__name__)


def _phase_of(code: int) -> Phase:
    try:
        return Phase[WirePhase(code).name]
    except (ValueError, KeyError):
        return Phase.CONNECT


def reference_from_msg(
    msg: ReferenceMsg, current: FormationReference | None, now_s: float, default_speed_m_s: float,
    drone_count: int,
) -> FormationReference:
    """A coordinator reference: the new shape at once; the centre moves to the new one at its speed.

    The coordinator's slot assignment is taken only if it covers exactly this swarm's drones; a
    coordinator configured for another swarm size gets identity slots (and a warning), the same on
    every drone, so the drones still agree.
    """
    slot_of = msg.slot_of
    if slot_of and len(slot_of) != drone_count:
        log.warning("reference %d assigns %d slots for %d drones: ignoring the assignment",
                    msg.ref_version, len(slot_of), drone_count)
        slot_of = ()
    start = current.centre_at(now_s) if current is not None else np.array(msg.centre_ned_m, dtype=float)
    goal = np.array(msg.centre_ned_m, dtype=float)
    speed = msg.speed_m_s or default_speed_m_s
    delta = goal - start
    dist = float(np.linalg.norm(delta))
    vel = (0.0, 0.0) if dist < 1e-9 else (float(delta[0] / dist * speed), float(delta[1] / dist * speed))
    return FormationReference(
        shape=msg.shape,
        spacing_m=msg.spacing_m,
        heading_rad=math.radians(msg.heading_deg),
        altitude_m=msg.altitude_m,
        centre_ne_m=(float(start[0]), float(start[1])),
        centre_vel_ne_m_s=vel,
        centre_goal_ne_m=(float(goal[0]), float(goal[1])),
        stamp_s=now_s,
        points_ned_m=tuple(msg.points),
        slot_of=tuple(slot_of),
        version=msg.ref_version,
    )


class Coordination:
    """Follows the coordinator once one speaks; until then runs the mission locally, with its own
    and its neighbours' states. Writes the reference and the command into the shared view."""

    def __init__(self, cfg: Any, fc: Any, bus: Any, view: SharedView, neighbourhood: Neighbourhood,
                 events: EventSink) -> None:
        self.id = cfg.drone_id
        self.fc = fc
        self.bus = bus
        self.view = view
        self.neighbourhood = neighbourhood
        self._events = events
        self._drone_count = len(cfg.swarm.ids)
        self.default_speed_m_s = min(2.0, cfg.control.max_speed_xy_m_s)
        steps = mission_steps(cfg.mission.steps, cfg.formation.altitude_m)
        self.takeoff_altitude_m = next(
            (s.altitude_m for s in steps if s.kind == "takeoff" and s.altitude_m), cfg.formation.altitude_m
        )
        self.local_mission = MissionCoordinator(
            steps,
            tuple(sorted(cfg.swarm.ids)),
            view.reference,
            settle_error_m=cfg.mission.step_settle_error_m,
            step_timeout_s=cfg.mission.step_timeout_s,
            # Slot re-assignment needs every drone to agree on one assignment, which views that
            # differ from drone to drone cannot give: without a coordinator, slots stay in id order.
            reassign_slots=False,
        )
        self._ref_version_seen = -1
        self._last_command_key: tuple | None = None

    def update(self, now_s: float, run_local: bool = True) -> None:
        """Follow the coordinator if one speaks; otherwise run the mission locally (when
        run_local: on the ground a drone first listens for a coordinator for a while)."""
        view = self.view
        ref_msg = self.bus.latest_reference()
        cmds = self.bus.pop_mission_cmds()
        if (ref_msg is not None or cmds) and not view.coordinator_seen:
            log.info("coordinator present: following its reference and commands")
            view.coordinator_seen = True
        if view.coordinator_seen:
            if ref_msg is not None and ref_msg.ref_version != self._ref_version_seen:
                self._ref_version_seen = ref_msg.ref_version
                self.set_reference(reference_from_msg(ref_msg, view.reference, now_s, self.default_speed_m_s,
                                                      self._drone_count))
            for cmd in cmds:
                self._apply_command(cmd, now_s)
            return
        if not run_local:
            return
        status = self.local_mission.update(now_s, self._drone_views(now_s))
        if status.step_index != view.mission_step:
            log.info("mission step %d: %s", status.step_index, status.step.kind)
            self._events("mission", f"step {status.step_index}: {status.step.kind}")
        view.mission_step = status.step_index
        self.set_reference(status.reference)
        view.command = status.command

    def set_reference(self, ref: FormationReference) -> None:
        """The reference to fly; a new shape (or assignment) re-subscribes by slot proximity."""
        old = self.view.reference
        self.view.reference = ref
        if old is None or (old.shape, old.spacing_m, old.heading_rad, old.slot_of) != (
            ref.shape, ref.spacing_m, ref.heading_rad, ref.slot_of
        ):
            self.neighbourhood.update(ref)

    def _drone_views(self, now_s: float) -> dict[int, DroneView]:
        views: dict[int, DroneView] = {}
        own = self.fc.predicted_state(now_s)
        if own is not None:
            views[self.id] = DroneView(np.asarray(own.pos_ned_m), self.view.phase.airborne, own.landed)
        for nb in self.bus.snapshot(now_s).neighbours.values():
            if nb.status == "lost" or nb.state is None:
                continue
            phase = _phase_of(nb.state.phase)
            views[nb.drone_id] = DroneView(
                np.asarray(nb.state.pos_ned_m), phase.airborne, bool(nb.state.flags & StateFlag.LANDED)
            )
        return views

    def _apply_command(self, cmd: MissionCmdMsg, now_s: float) -> None:
        if not cmd.applies_to(self.id):
            return
        key = (cmd.cmd, cmd.shape, cmd.spacing_m, cmd.heading_deg, cmd.centre_ned_m, cmd.altitude_m, cmd.speed_m_s)
        if key == self._last_command_key:
            return  # coordinators repeat commands (lossy transport); apply each once
        self._last_command_key = key
        log.info("coordinator command: %s", cmd.cmd)
        self._events("mission", f"coordinator command {cmd.cmd}")
        view = self.view
        ref = view.reference
        assert ref is not None
        if cmd.cmd == "takeoff":
            view.command = "takeoff"
            if cmd.altitude_m is not None:
                self.takeoff_altitude_m = cmd.altitude_m
        elif cmd.cmd == "land":
            view.command = "land"
        elif cmd.cmd == "hold":  # the formation stops where it is
            self.set_reference(replace(ref.rebased(now_s), centre_vel_ne_m_s=(0.0, 0.0), centre_goal_ne_m=None))
            if view.command != "land":
                view.command = "fly" if view.phase.airborne else view.command
        elif cmd.cmd == "resume":
            if view.phase.airborne:
                view.command = "fly"
        elif cmd.cmd in ("form", "move"):
            msg = ReferenceMsg(
                sender_id=cmd.sender_id, seq=cmd.seq, stamp_s=cmd.stamp_s, ref_version=ref.version + 1,
                centre_ned_m=cmd.centre_ned_m if cmd.centre_ned_m is not None else
                tuple(float(x) for x in ref.centre_at(now_s)),
                altitude_m=cmd.altitude_m if cmd.altitude_m is not None else ref.altitude_m,
                heading_deg=cmd.heading_deg if cmd.heading_deg is not None else math.degrees(ref.heading_rad),
                shape=cmd.shape or ref.shape, spacing_m=cmd.spacing_m or ref.spacing_m,
                speed_m_s=cmd.speed_m_s or 0.0,
                slot_of=ref.slot_of,  # every drone applies the same command to the same assignment
            )
            self.set_reference(reference_from_msg(msg, ref, now_s, self.default_speed_m_s, self._drone_count))
            if view.phase.airborne:
                view.command = "fly"
