"""The neighbours as a tick sees them, and which drones' states this drone subscribes to.

`neighbour_inputs` turns one bus snapshot into the control step's `NeighbourInput`s: the one
place where a neighbour's status (fresh, stale, lost) and age decide how it is planned and
filtered against; a silent (lost) one goes through agent.control.silence. `Neighbourhood` keeps the subscriptions: graph neighbours, slots near ours,
drones near us now.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Collection, Iterable, Mapping

import numpy as np

from agent.control.silence import Heard, SilenceConfig, SilenceVerdict, judge
from agent.runtime.control_step import NeighbourInput
from agent.wire import StateFlag
from agent.runtime.reference import FormationGeometry, FormationReference

#: How long a neighbour that fell silent alone is still avoided at its last position (it has
#: stopped there, agent.control.silence; a longer memory would only block airspace a landed
#: drone has left). A silence shared with others (a partition) is avoided as long as it lasts.
LOST_OBSTACLE_MEMORY_S = 60.0
#: A lone silent drone's disc is never grown by less than this age (s).
LOST_OBSTACLE_AGE_S = 0.3


def silence_config(cfg: Any) -> SilenceConfig:
    """The silence rules' parameters from a drone's config."""
    return SilenceConfig(
        top_speed_m_s=cfg.safety.neighbour_max_speed_m_s,
        group_window_s=cfg.neighbours.silence_group_window_s,
        run_on_s=cfg.neighbours.silent_run_on_s,
        brake_accel_m_s2=cfg.control.max_accel_m_s2,
        lost_floor_age_s=LOST_OBSTACLE_AGE_S,
    )


@dataclass(frozen=True, slots=True)
class NeighbourInputs:
    """One tick's neighbours: formation neighbours first, in the order of `coupled_ids` (the
    order the formation offsets are built in), then the avoidance-only ones."""

    neighbours: tuple[NeighbourInput, ...]
    coupled_ids: list[int]
    #: The ages (s) of the neighbours that are not lost, for the loop's figures.
    ages_s: list[float]
    #: What the silence rules made of the silent ones (and whether this drone is alone).
    silence: SilenceVerdict


def _heard(nb: Any, lost: bool) -> Heard:
    """The silence rules' view of one neighbour. Its speed and landed flag matter only when it is
    silent (agent.control.silence.judge reads them for silent ones alone), so a heard one has
    none: the rules' verdict is the same, without a norm a neighbour a tick."""
    if not lost:
        return Heard(nb.drone_id, float(nb.age_s), False)
    st = nb.state
    vx, vy, vz = (float(v) for v in st.vel_ned_m_s)
    # the same float as np.linalg.norm of the 3-vector (its sum runs in this order)
    return Heard(nb.drone_id, float(nb.age_s), True, math.sqrt(vx * vx + vy * vy + vz * vz),
                 bool(st.flags & StateFlag.LANDED))


def neighbour_inputs(views: Iterable[Any], graph_neighbours: Collection[int],
                     silence_cfg: SilenceConfig) -> NeighbourInputs:
    """The control step's neighbours from a bus snapshot's views (agent.swarm_bus.NeighbourView).

    A live neighbour (fresh or stale) is planned against with its plan and its age; a graph
    neighbour is also coupled in the formation. A silent (lost) one is a still obstacle at its
    last position, never coupled, its disc grown by the age the silence rules give it
    (agent.control.silence): until it must have stopped when it fell silent alone (kept for
    LOST_OBSTACLE_MEMORY_S), without bound while the silence is shared (a partition).
    """
    views = [(nb, nb.status == "lost") for nb in views if nb.state is not None]
    silence = judge([_heard(nb, lost) for nb, lost in views], silence_cfg)
    neighbours: list[NeighbourInput] = []
    coupled_ids: list[int] = []
    ages: list[float] = []
    for nb, lost in views:
        st = nb.state
        if lost:
            age = silence.obstacle_age_s.get(nb.drone_id)
            shared = nb.drone_id in silence.shared
            if age is not None and (shared or nb.age_s <= LOST_OBSTACLE_MEMORY_S):
                neighbours.append(
                    NeighbourInput(nb.drone_id, np.asarray(st.pos_ned_m, dtype=float), np.zeros(3),
                                   np.empty((0, 3)), 0.0, age, False)
                )
            continue
        is_formation = nb.drone_id in graph_neighbours
        neighbours.append(
            NeighbourInput(
                drone_id=nb.drone_id,
                pos_ned_m=np.asarray(st.pos_ned_m, dtype=float),
                vel_ned_m_s=np.asarray(st.vel_ned_m_s, dtype=float),
                plan_pos_ned_m=np.asarray(st.plan_pos_ned_m, dtype=float).reshape(-1, 3),
                plan_dt_s=float(st.plan_dt_s),
                age_s=float(nb.age_s),
                formation_neighbour=is_formation,
            )
        )
        if math.isfinite(nb.age_s):
            ages.append(nb.age_s)
        if is_formation:
            coupled_ids.append(nb.drone_id)
    neighbours.sort(key=lambda n: (not n.formation_neighbour,
                                   coupled_ids.index(n.drone_id) if n.formation_neighbour else 0))
    return NeighbourInputs(tuple(neighbours), coupled_ids, ages, silence)


def alive_graph_neighbours(views: Iterable[Any], graph_neighbours: Collection[int]) -> frozenset[int]:
    """The graph neighbours a snapshot shows alive (not lost, with a state): the certificate's input."""
    return frozenset(nb.drone_id for nb in views if nb.status != "lost" and nb.state is not None
                     and nb.drone_id in graph_neighbours)


def neighbour_log_rows(views: Iterable[Any]) -> list[dict[str, Any]]:
    """The flight log's row per neighbour view of a bus snapshot. Built only for the ticks the log
    takes (one in `logging.mcap_every_ticks`), not in every plan."""
    return [
        {"id": nb.drone_id, "age_s": nb.age_s if math.isfinite(nb.age_s) else None, "state": str(nb.status.value)
         if hasattr(nb.status, "value") else str(nb.status), "used": nb.status != "lost" and nb.state is not None}
        for nb in views
    ]


class Neighbourhood:
    """Full-rate state of the drones that matter: formation neighbours, drones whose slots are
    near ours, and drones actually near us now (from everyone's 1 Hz health position). So a
    drone's message load grows with its neighbourhood, not with the swarm, and a drone that
    left its slot (failsafe, dead agent) is still seen by those it drifts toward."""

    def __init__(self, cfg: Any, geometry: FormationGeometry, graph: Any, bus: Any) -> None:
        self._own_id = cfg.drone_id
        self._ids = tuple(sorted(cfg.swarm.ids))
        self._radius_m = cfg.neighbours.proximity_radius_m
        self._drift_m = 2.0 * cfg.safety.neighbour_max_speed_m_s
        self._geometry = geometry
        self._graph = graph  # SwarmGraph: its `neighbours` may change (decoupled in the virtual swarm)
        self._bus = bus
        self.subscribed: frozenset[int] = frozenset()

    def update(self, ref: FormationReference | None, own: Any = None) -> None:
        """Subscribe to the drones that matter for this reference and own state (None: slots only)."""
        wanted = set(self._graph.neighbours)
        radius = self._radius_m
        if ref is not None:
            slots = self._geometry.slots_ned_m(ref)
            mine = slots[self._geometry.index_of(self._own_id)]
            for drone_id in self._ids:
                if np.linalg.norm(slots[self._geometry.index_of(drone_id)] - mine) <= radius:
                    wanted.add(drone_id)
        if own is not None:
            here = np.asarray(own.pos_ned_m, dtype=float)
            health: Mapping[int, Any] = self._bus.latest_health()
            for drone_id, received in health.items():
                if np.linalg.norm(np.asarray(received.msg.pos_ned_m) - here) <= radius + self._drift_m:
                    wanted.add(drone_id)
        wanted.discard(self._own_id)
        if frozenset(wanted) != self.subscribed:
            self.subscribed = frozenset(wanted)
            self._bus.subscribe_neighbours(sorted(wanted))
