"""Mission progression for the coordination layer. Pure: no I/O, no clock.

A mission is a list of steps (take off, form a shape, move the formation centre, hold,
land). `MissionCoordinator` turns it into the slow reference the swarm tracks and says
when each step is done, judging from the drone states it is given. It runs in `swarmctl`
and the `swarm-sim` launcher (with every drone's state from Zenoh) and inside each agent
when no coordinator is present (with only the agent's own and its neighbours' states):
the same code, different views.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Mapping, Sequence

import numpy as np

from agent.control.formation import assign_slots
from agent.runtime.reference import FormationGeometry, FormationReference

STEP_KINDS = ("takeoff", "form", "move", "hold", "land")


@dataclass(frozen=True, slots=True)
class MissionStep:
    kind: str
    shape: str | None = None
    spacing_m: float | None = None
    heading_deg: float | None = None
    altitude_m: float | None = None
    north_m: float = 0.0
    east_m: float = 0.0
    speed_m_s: float | None = None
    duration_s: float | None = None
    points: tuple[tuple[float, float, float], ...] = ()

    def __post_init__(self) -> None:
        if self.kind not in STEP_KINDS:
            raise ValueError(f"unknown mission step {self.kind!r}; expected one of {STEP_KINDS}")


@dataclass(frozen=True, slots=True)
class DroneView:
    """What the coordinator knows of one drone."""

    pos_ned_m: np.ndarray
    airborne: bool
    landed: bool


@dataclass(frozen=True, slots=True)
class MissionStatus:
    step_index: int
    step: MissionStep
    #: What every drone should be doing: "takeoff", "fly" (track the reference) or "land".
    command: str
    reference: FormationReference
    formation_error_m: float
    finished: bool  # the last step (land) is done: every drone landed


class MissionCoordinator:
    def __init__(
        self,
        steps: Sequence[MissionStep],
        ids: Sequence[int],
        initial: FormationReference,
        *,
        settle_error_m: float = 0.3,
        settle_time_s: float = 1.0,
        step_timeout_s: float = 60.0,
        default_speed_m_s: float = 2.0,
        reassign_slots: bool = True,
    ) -> None:
        if not steps:
            raise ValueError("a mission needs at least one step")
        self.steps = tuple(steps)
        self.geometry = FormationGeometry(tuple(ids))
        self._reference = initial
        self._settle_error_m = settle_error_m
        self._settle_time_s = settle_time_s
        self._step_timeout_s = step_timeout_s
        self._default_speed_m_s = default_speed_m_s
        self._reassign = reassign_slots
        self._index = -1
        self._step_started_s = 0.0
        self._settled_since_s: float | None = None
        self._version = initial.version

    @property
    def step_index(self) -> int:
        return self._index

    @property
    def reference(self) -> FormationReference:
        return self._reference

    def update(self, now_s: float, drones: Mapping[int, DroneView]) -> MissionStatus:
        if self._index < 0:
            self._enter(0, now_s, drones)
        error = self.geometry.formation_error_m(
            self._reference, {i: d.pos_ned_m for i, d in drones.items() if d.airborne}, now_s
        )
        while self._index < len(self.steps) - 1 and self._step_done(now_s, drones, error):
            self._enter(self._index + 1, now_s, drones)
            error = self.geometry.formation_error_m(
                self._reference, {i: d.pos_ned_m for i, d in drones.items() if d.airborne}, now_s
            )
        step = self.steps[self._index]
        finished = (
            self._index == len(self.steps) - 1
            and step.kind == "land"
            and bool(drones)
            and all(d.landed for d in drones.values())
        )
        return MissionStatus(self._index, step, _command_for(step), self._reference, error, finished)

    # --- internals -------------------------------------------------------------------------
    def _step_done(self, now_s: float, drones: Mapping[int, DroneView], error_m: float) -> bool:
        step = self.steps[self._index]
        elapsed = now_s - self._step_started_s
        if step.kind == "land":
            return False
        if elapsed >= self._step_timeout_s:
            return True
        if step.kind == "hold":
            return elapsed >= (step.duration_s or 0.0)
        if step.kind == "takeoff":
            return bool(drones) and all(d.airborne for d in drones.values())
        if step.kind == "move":
            goal = self._reference.centre_goal_ne_m
            if goal is not None and not np.allclose(self._reference.centre_at(now_s), goal, atol=1e-6):
                self._settled_since_s = None
                return False
        # form / move: settled in formation for settle_time_s
        if not math.isfinite(error_m) or error_m > self._settle_error_m:
            self._settled_since_s = None
            return False
        if self._settled_since_s is None:
            self._settled_since_s = now_s
        return now_s - self._settled_since_s >= self._settle_time_s

    def _enter(self, index: int, now_s: float, drones: Mapping[int, DroneView]) -> None:
        self._index = index
        self._step_started_s = now_s
        self._settled_since_s = None
        step = self.steps[index]
        ref = self._reference.rebased(now_s)
        if step.kind in ("takeoff", "form"):
            ref = replace(
                ref,
                shape=step.shape or ref.shape,
                spacing_m=step.spacing_m if step.spacing_m is not None else ref.spacing_m,
                heading_rad=math.radians(step.heading_deg) if step.heading_deg is not None else ref.heading_rad,
                altitude_m=step.altitude_m if step.altitude_m is not None else ref.altitude_m,
                points_ned_m=step.points if step.shape == "points" else ref.points_ned_m,
                slot_of=(),
                centre_vel_ne_m_s=(0.0, 0.0),
                centre_goal_ne_m=None,
            )
            if step.kind == "form" and self._reassign:
                ref = self._assign(ref, drones)
        elif step.kind == "move":
            speed = step.speed_m_s or self._default_speed_m_s
            goal = (ref.centre_ne_m[0] + step.north_m, ref.centre_ne_m[1] + step.east_m)
            delta = np.array(goal) - np.array(ref.centre_ne_m)
            dist = float(np.linalg.norm(delta))
            vel = (0.0, 0.0) if dist == 0 else tuple(float(v) for v in delta / dist * speed)
            ref = replace(ref, centre_vel_ne_m_s=vel, centre_goal_ne_m=goal)
        elif step.kind in ("hold", "land"):
            ref = replace(ref, centre_vel_ne_m_s=(0.0, 0.0), centre_goal_ne_m=None)
        self._version += 1
        self._reference = replace(ref, version=self._version)

    def _assign(self, ref: FormationReference, drones: Mapping[int, DroneView]) -> FormationReference:
        """Hungarian assignment of drones to the new shape's slots, when every position is known."""
        ids = self.geometry.ids
        if any(i not in drones for i in ids):
            return ref
        base = replace(ref, slot_of=())
        slots = self.geometry.slots_ned_m(base) + np.array([ref.centre_ne_m[0], ref.centre_ne_m[1], 0.0])
        positions = np.stack([np.asarray(drones[i].pos_ned_m, dtype=float) for i in ids])
        perm = assign_slots(positions, slots)
        return replace(ref, slot_of=tuple(int(p) for p in perm))


def _command_for(step: MissionStep) -> str:
    if step.kind == "takeoff":
        return "takeoff"
    if step.kind == "land":
        return "land"
    return "fly"
