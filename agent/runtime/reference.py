"""The slow reference from the coordination layer, turned into this drone's fast one. Pure.

A `FormationReference` says where the formation is (centre, heading, shape, spacing,
altitude) and how its centre moves. Every drone derives the same slot geometry from it,
so drone i's tracking reference over the horizon is its own slot moving with the centre,
and its formation offsets to neighbours are differences of slots (delta_ij = s_i - s_j).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from agent.control.formation import formation_slots


@dataclass(frozen=True, slots=True)
class _CentreMotion:
    """A reference's centre motion as arrays, worked out once per reference: `centres_at` runs in
    every tick's plan, and the norms and conversions here would otherwise run there each time."""

    centre_ne_m: np.ndarray
    vel_ne_m_s: np.ndarray
    #: How long the centre moves before it reaches its goal (s); None: no goal, it moves on.
    travel_s: float | None
    #: A goal but no speed: the centre stays where it is.
    still: bool


def _centre_motion(ref: "FormationReference") -> _CentreMotion:
    centre = np.array(ref.centre_ne_m, dtype=float)
    vel = np.array(ref.centre_vel_ne_m_s, dtype=float)
    centre.setflags(write=False)
    vel.setflags(write=False)
    if ref.centre_goal_ne_m is None:
        return _CentreMotion(centre, vel, None, False)
    speed = float(np.linalg.norm(vel))
    if speed <= 0.0:
        return _CentreMotion(centre, vel, None, True)
    remaining = float(np.linalg.norm(np.array(ref.centre_goal_ne_m) - centre))
    return _CentreMotion(centre, vel, remaining / speed, False)


@dataclass(frozen=True, slots=True)
class FormationReference:
    shape: str
    spacing_m: float
    heading_rad: float
    altitude_m: float
    centre_ne_m: tuple[float, float]
    #: Centre velocity (north, east) in m/s, already limited to the mission's speed.
    centre_vel_ne_m_s: tuple[float, float] = (0.0, 0.0)
    #: Where the moving centre stops (None: it does not stop).
    centre_goal_ne_m: tuple[float, float] | None = None
    #: Local monotonic time at which centre_ne_m was valid.
    stamp_s: float = 0.0
    points_ned_m: tuple[tuple[float, float, float], ...] = ()
    #: slot_of[k] = slot index of the k-th drone id (sorted ids); empty = identity.
    slot_of: tuple[int, ...] = field(default=())
    version: int = 0
    _motion: _CentreMotion = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_motion", _centre_motion(self))

    def centre_at(self, t_s: float) -> np.ndarray:
        """Centre (north, east) at local time t_s, moving toward the goal and stopping there."""
        centre = np.array(self.centre_ne_m, dtype=float)
        vel = np.array(self.centre_vel_ne_m_s, dtype=float)
        dt = max(0.0, t_s - self.stamp_s)
        moved = centre + vel * dt
        if self.centre_goal_ne_m is None:
            return moved
        goal = np.array(self.centre_goal_ne_m, dtype=float)
        speed = float(np.linalg.norm(vel))
        if speed <= 0.0:
            return centre
        remaining = float(np.linalg.norm(goal - centre))
        return goal if speed * dt >= remaining else moved

    def centres_at(self, times_s: np.ndarray) -> np.ndarray:
        """centre_at for many times at once: (len(times), 2)."""
        motion = self._motion
        dt = np.maximum(0.0, np.asarray(times_s, dtype=float) - self.stamp_s)
        if motion.still:
            return np.tile(motion.centre_ne_m, (dt.size, 1))
        travelled = dt if motion.travel_s is None else np.minimum(dt, motion.travel_s)
        return motion.centre_ne_m + travelled[:, None] * motion.vel_ne_m_s

    def rebased(self, t_s: float) -> FormationReference:
        """Same motion, with the centre expressed at time t_s (stamps stay local)."""
        centre = self.centre_at(t_s)
        vel = self.centre_vel_ne_m_s
        if self.centre_goal_ne_m is not None and np.allclose(centre, self.centre_goal_ne_m):
            vel = (0.0, 0.0)
        return replace(self, centre_ne_m=(float(centre[0]), float(centre[1])), centre_vel_ne_m_s=vel, stamp_s=t_s)


class FormationGeometry:
    """Slot positions of a reference for a fixed, ordered set of drone ids, cached per shape."""

    def __init__(self, ids: tuple[int, ...]) -> None:
        self.ids = tuple(sorted(ids))
        self._index = {drone_id: k for k, drone_id in enumerate(self.ids)}
        self._cache_key: tuple | None = None
        self._slots: np.ndarray | None = None
        #: The reference the cached slots were last asked for: the same object (a frozen
        #: dataclass, every tick until the mission changes it) skips building the key.
        self._cache_ref: FormationReference | None = None
        #: (dt_s, steps) -> dt_s * [1..steps]: the horizon's time offsets, the same every tick.
        self._horizon_offsets: dict[tuple[float, int], np.ndarray] = {}

    def index_of(self, drone_id: int) -> int:
        return self._index[drone_id]

    def slots_ned_m(self, ref: FormationReference) -> np.ndarray:
        """(n, 3) slot offsets from the centre (altitude included in z), in id order."""
        if ref is self._cache_ref and self._slots is not None:
            return self._slots
        key = (ref.shape, ref.spacing_m, ref.heading_rad, ref.altitude_m, ref.points_ned_m, ref.slot_of)
        if key != self._cache_key:
            slots = formation_slots(
                ref.shape,
                len(self.ids),
                spacing_m=ref.spacing_m,
                heading_rad=ref.heading_rad,
                altitude_m=ref.altitude_m,
                points=np.array(ref.points_ned_m, dtype=float) if ref.points_ned_m else None,
            )
            if ref.slot_of:
                slots = slots[np.array(ref.slot_of, dtype=int)]
            self._slots = np.asarray(slots, dtype=float)
            self._cache_key = key
        assert self._slots is not None
        self._cache_ref = ref
        return self._slots

    def slot_trajectory(
        self, ref: FormationReference, drone_id: int, t0_s: float, dt_s: float, steps: int
    ) -> np.ndarray:
        """(steps, 3) reference positions for one drone at t0 + (k+1)*dt, k = 0..steps-1."""
        slot = self.slots_ned_m(ref)[self._index[drone_id]]
        offsets = self._horizon_offsets.get((dt_s, steps))
        if offsets is None:
            offsets = self._horizon_offsets[(dt_s, steps)] = dt_s * np.arange(1, steps + 1)
        times = t0_s + offsets
        out = np.empty((steps, 3))
        out[:, :2] = ref.centres_at(times) + slot[:2]
        out[:, 2] = slot[2]
        return out

    def offsets_ned_m(self, ref: FormationReference, drone_id: int, neighbour_ids: list[int]) -> np.ndarray:
        """(k, 3) desired offsets delta_ij = s_i - s_j to each neighbour."""
        slots = self.slots_ned_m(ref)
        own = slots[self._index[drone_id]]
        return np.array([own - slots[self._index[j]] for j in neighbour_ids]).reshape(-1, 3)

    def formation_error_m(self, ref: FormationReference, positions_ned_m: dict[int, np.ndarray], t_s: float) -> float:
        """RMS distance of the given drones from their absolute slots at time t_s."""
        if not positions_ned_m:
            return math.nan
        slots = self.slots_ned_m(ref)
        centre = ref.centre_at(t_s)
        errs = []
        for drone_id, pos in positions_ned_m.items():
            target = slots[self._index[drone_id]] + np.array([centre[0], centre[1], 0.0])
            errs.append(float(np.sum((np.asarray(pos) - target) ** 2)))
        return math.sqrt(sum(errs) / len(errs))
