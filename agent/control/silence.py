"""What a neighbour that went silent may be doing, and what this drone does about it. Pure.

A neighbour whose messages stopped may be anywhere its top speed could have taken it since
its last state, and this drone cannot tell why it went quiet: its agent died (its autopilot's
offboard-loss failsafe then stops it), its radio went dark (its agent is alive and still
flying), or the network split. The rules, the same on every drone, so each side of a split
applies them to the other (docs/control.md "Silent neighbours"):

* **Alone** (every neighbour this drone has heard from is silent: its own radio is the likely
  cause): hold where it is until it hears one again. So a drone that went dark stops, as a
  dead agent's autopilot does.
* **A silence shared by several** (two or more neighbours fell silent within
  `group_window_s` of each other: a partition): each of them occupies a disc that grows at the
  top speed with its silence, without bound. The drones on the other side may still be
  flying their mission; a disc that reaches this drone makes its safety filter infeasible,
  so it brakes and holds. They apply the same rule to this drone, so both sides stop short of
  each other, and both resume once they hear each other again.
* **A lone silence** (one neighbour fell silent while the others are heard): by the first rule
  that drone stops itself, or its autopilot's failsafe stops it. Until then it may run on at
  its last speed for `run_on_s` and brake: its disc grows at top speed until it covers that
  run-on and the braking distance, and stays that size. Never smaller than
  `lost_floor_age_s` of growth (a hovering drone that died is a still obstacle).

A silent drone's disc is centred on its last reported position; its radius grows in the
safety filter and the MPC by `age x neighbour_max_speed_m_s`. This module turns each silent
neighbour into the age that radius is grown with.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum
from typing import Iterable, Mapping

__all__ = ["SilenceConfig", "Heard", "Silence", "SilenceVerdict", "judge"]


@dataclass(frozen=True, slots=True)
class SilenceConfig:
    #: The speed a silent neighbour's disc grows at (safety.neighbour_max_speed_m_s).
    top_speed_m_s: float = 5.0
    #: Silences that began this close together are one event: a partition, not a death.
    group_window_s: float = 1.0
    #: A lone silent drone stops within this of its last message: its own agent, alone, holds
    #: after `neighbours.lost_after_s` (1 s); a dead agent's autopilot after its setpoint-loss
    #: timeout (PX4 COM_OF_LOSS_T, ArduPilot GUID_TIMEOUT), which every agent sets to at most
    #: this before it flies (FlightController.limit_setpoint_loss_timeout).
    run_on_s: float = 1.0
    #: The braking it does then (m/s^2).
    brake_accel_m_s2: float = 3.0
    #: A lone silent drone's disc is never grown by less than this age.
    lost_floor_age_s: float = 0.3

    def __post_init__(self) -> None:
        for name in ("top_speed_m_s", "brake_accel_m_s2"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0")
        for name in ("group_window_s", "run_on_s", "lost_floor_age_s"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"{name} must be >= 0")


@dataclass(frozen=True, slots=True)
class Heard:
    """One neighbour as the tick sees it."""

    drone_id: int
    #: Age of its last state (s), judged on its sender stamp (transit and queueing included).
    age_s: float
    #: Silent: lost by the bus (nothing for `lost_after_s`, or its liveliness token went).
    silent: bool
    #: Its last speed (m/s).
    speed_m_s: float = 0.0
    #: Its last state said it was on the ground.
    landed: bool = False


class Silence(str, Enum):
    HEARD = "heard"
    LONE = "lone"
    SHARED = "shared"


@dataclass(frozen=True, slots=True)
class SilenceVerdict:
    #: Per silent neighbour: the age its disc is grown with.
    obstacle_age_s: Mapping[int, float]
    #: Per neighbour: heard, or which kind of silence.
    kind: Mapping[int, Silence]
    #: Every neighbour this drone has heard from is silent: hold.
    alone: bool

    @property
    def shared(self) -> tuple[int, ...]:
        return tuple(sorted(i for i, k in self.kind.items() if k is Silence.SHARED))


def lone_reach_m(speed_m_s: float, cfg: SilenceConfig) -> float:
    """How far a lone silent drone can get before it has stopped: run-on plus braking."""
    v = max(0.0, speed_m_s)
    return v * cfg.run_on_s + v * v / (2.0 * cfg.brake_accel_m_s2)


def judge(neighbours: Iterable[Heard], cfg: SilenceConfig) -> SilenceVerdict:
    """Classify every silent neighbour and give the age its disc is grown with."""
    nbs = [n for n in neighbours if math.isfinite(n.age_s)]
    silent = [n for n in nbs if n.silent]
    onsets = sorted(-n.age_s for n in silent)  # when each silence began, relative to now
    kind: dict[int, Silence] = {n.drone_id: Silence.HEARD for n in nbs if not n.silent}
    ages: dict[int, float] = {}
    for n in silent:
        began = -n.age_s
        together = sum(1 for t in onsets if abs(t - began) <= cfg.group_window_s) - 1
        if together > 0 and not n.landed:
            kind[n.drone_id] = Silence.SHARED
            ages[n.drone_id] = n.age_s
            continue
        kind[n.drone_id] = Silence.LONE
        reach_age_s = 0.0 if n.landed else lone_reach_m(n.speed_m_s, cfg) / cfg.top_speed_m_s
        ages[n.drone_id] = min(n.age_s, max(cfg.lost_floor_age_s, reach_age_s))
    alone = bool(silent) and len(silent) == len(nbs) and any(not n.landed for n in silent)
    return SilenceVerdict(ages, kind, alone)
