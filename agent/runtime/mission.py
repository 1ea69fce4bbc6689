"""Config mission steps -> coordinator steps, and the per-drone flight phases. Pure."""

from __future__ import annotations

import math
from enum import Enum
from typing import Iterable

from agent.coordinator import MissionStep
from agent.runtime.reference import FormationReference


class Phase(str, Enum):
    """Where one drone is in its flight; published (as wire.WirePhase of the same name)."""

    CONNECT = "connect"
    WAIT_READY = "wait_ready"
    WAIT_START = "wait_start"
    TAKEOFF = "takeoff"
    FLY = "fly"
    HOLD = "hold"  # the autopilot holds by itself (signal with on_signal=hold, or failsafe)
    LANDING = "landing"
    LANDED = "landed"

    @property
    def airborne(self) -> bool:
        return self in (Phase.FLY, Phase.HOLD)


def mission_steps(config_steps: Iterable[object], default_altitude_m: float) -> list[MissionStep]:
    """Turn the config's typed steps (TakeoffStep, FormStep, MoveStep, HoldStep, LandStep) into one kind."""
    out: list[MissionStep] = []
    for step in config_steps:
        kind = getattr(step, "kind")
        if kind == "takeoff":
            out.append(MissionStep("takeoff", altitude_m=getattr(step, "altitude_m", None) or default_altitude_m))
        elif kind == "form":
            out.append(
                MissionStep(
                    "form",
                    shape=getattr(step, "shape", None),
                    spacing_m=getattr(step, "spacing_m", None),
                    heading_deg=getattr(step, "heading_deg", None),
                    points=tuple(getattr(step, "points", ()) or ()),
                )
            )
        elif kind == "move":
            out.append(MissionStep("move", north_m=step.north_m, east_m=step.east_m, speed_m_s=step.speed_m_s))
        elif kind == "hold":
            out.append(MissionStep("hold", duration_s=step.duration_s))
        elif kind == "land":
            out.append(MissionStep("land"))
        else:  # config validation makes this unreachable; keep the error honest anyway
            raise ValueError(f"unknown mission step kind {kind!r}")
    return out


def initial_reference(formation: object) -> FormationReference:
    """The formation section of the config as the reference before any coordinator speaks."""
    centre = getattr(formation, "centre_ned_m", (0.0, 0.0))
    return FormationReference(
        shape=formation.shape,
        spacing_m=formation.spacing_m,
        heading_rad=math.radians(formation.heading_deg),
        altitude_m=formation.altitude_m,
        centre_ne_m=(float(centre[0]), float(centre[1])),
        points_ned_m=tuple(tuple(map(float, p)) for p in getattr(formation, "points", ()) or ()),
    )
