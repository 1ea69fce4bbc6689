"""One control tick's computation: MPC -> fallback ladder -> safety filter. No I/O.

The runtime hands this a snapshot (own state, neighbours, reference) and gets back the
command to send. It reads time only through the injected clock, to time its stages and
to enforce the MPC's budget: an MPC answer that arrives after its budget is discarded in
favour of the next rung of the ladder *in the same tick* (shifted previous plan, then the
consensus law), and every path ends in the safety filter. `run` is the full step (worker
thread); `fallback` is the ladder without the MPC, for the event-loop thread when the
worker is late or busy, with its own filter instance so the two never share solver state.
Without a fresh own state there is nothing to filter, so the answer is hold (zero
velocity), never a repeat.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.control.formation import consensus_velocity
from agent.control.mpc import DistributedMpc, MpcResult
from agent.control.safety import SafetyCertificate, SafetyFilter
from agent.runtime.clock import Clock

ZERO3 = np.zeros(3)


@dataclass(frozen=True, slots=True)
class NeighbourInput:
    drone_id: int
    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    #: The neighbour's broadcast plan: positions at t_sent + (m+1) * plan_dt_s.
    plan_pos_ned_m: np.ndarray
    plan_dt_s: float
    #: Receipt age of the data (local clock), used to align the plan and grow the safety radius.
    age_s: float
    #: True: coupled in the formation (graph neighbour). False: only avoided.
    formation_neighbour: bool


@dataclass(frozen=True, slots=True)
class StepInput:
    now_s: float
    own_pos_ned_m: np.ndarray | None  # None: no fresh own state
    own_vel_ned_m_s: np.ndarray | None
    reference_ned_m: np.ndarray  # (H, 3) own slot trajectory
    #: Formation offsets delta_ij for each neighbour with formation_neighbour=True, in order.
    offsets_ned_m: np.ndarray  # (k, 3)
    neighbours: tuple[NeighbourInput, ...]


@dataclass(frozen=True, slots=True)
class StepOutput:
    command_vel_ned_m_s: np.ndarray
    requested_vel_ned_m_s: np.ndarray
    plan_pos_ned_m: np.ndarray  # (H, 3), empty when holding
    source: str  # "mpc" | "shifted" | "consensus" | "hold"
    mpc_status: str
    mpc_iterations: int
    mpc_over_budget: bool
    certificate: SafetyCertificate | None
    mpc_s: float
    filter_s: float


def hold_output() -> StepOutput:
    """Zero velocity: what is sent whenever no fresh, filtered command exists."""
    return StepOutput(ZERO3.copy(), ZERO3.copy(), np.empty((0, 3)), "hold", "none", 0, False, None, 0.0, 0.0)


def align_plan(nb: NeighbourInput, dt_s: float, steps: int) -> np.ndarray:
    """The neighbour's positions at my horizon times now + (k+1)*dt, from its (aged) plan.

    Its plan point m is at t_sent + (m+1)*plan_dt and t_sent = now - age, so my step k sits
    at fractional plan index (age + (k+1)dt)/plan_dt - 1, interpolated linearly; before its
    first point the segment starts at its reported position, and past the plan's end (or
    without a plan) the neighbour is extrapolated at its last known velocity.
    """
    times = nb.age_s + dt_s * np.arange(1, steps + 1)
    plan = nb.plan_pos_ned_m
    if plan.size == 0 or nb.plan_dt_s <= 0:
        return nb.pos_ned_m + times[:, None] * nb.vel_ned_m_s
    # knots: the reported position at t = 0, then plan point m at (m+1)*plan_dt
    knots = np.vstack([nb.pos_ned_m, plan])
    last = knots.shape[0] - 1
    x = times / nb.plan_dt_s
    i0 = np.minimum(np.floor(x).astype(int), last)
    i1 = np.minimum(i0 + 1, last)
    frac = np.clip(x - i0, 0.0, 1.0)[:, None]
    out = knots[i0] + frac * (knots[i1] - knots[i0])
    beyond = x > last
    if beyond.any():
        out[beyond] = knots[last] + (times[beyond] - last * nb.plan_dt_s)[:, None] * nb.vel_ned_m_s
    return out


class ControlStep:
    def __init__(
        self,
        mpc: DistributedMpc,
        safety: SafetyFilter,
        clock: Clock,
        *,
        horizon_steps: int,
        dt_s: float,
        max_neighbours: int,
        consensus_gain: float,
        max_speed_m_s: float,
        mpc_budget_s: float,
        fallback_safety: SafetyFilter | None = None,
    ) -> None:
        self._mpc = mpc
        self._safety = safety
        self._fallback_safety = fallback_safety if fallback_safety is not None else safety
        self._clock = clock
        self._steps = horizon_steps
        self._dt_s = dt_s
        self._max_neighbours = max_neighbours
        self._gain = consensus_gain
        self._max_speed = max_speed_m_s
        self._mpc_budget_s = mpc_budget_s
        #: The last good plan, replaced (never mutated) as one tuple so a reader on another
        #: thread sees a consistent (commands, positions, stamp).
        self._prev_plan: tuple[np.ndarray, np.ndarray, float] | None = None
        self._last_command = ZERO3.copy()

    def hold(self) -> StepOutput:
        """Hold, and forget the previous plan: after a gap it is no longer a valid fallback."""
        self._prev_plan = None
        self._last_command = ZERO3.copy()
        return hold_output()

    def _coupled(self, inp: StepInput, pos: np.ndarray) -> tuple[list[NeighbourInput], np.ndarray]:
        """Formation neighbours (the nearest max_neighbours) and their offsets, in order."""
        coupled = [nb for nb in inp.neighbours if nb.formation_neighbour]
        if len(coupled) > self._max_neighbours:
            order = np.argsort([np.linalg.norm(nb.pos_ned_m - pos) for nb in coupled])
            keep = order[: self._max_neighbours]
            return [coupled[i] for i in keep], inp.offsets_ned_m[keep]
        return coupled, inp.offsets_ned_m

    def _filter(self, safety: SafetyFilter, inp: StepInput, requested: np.ndarray):
        nbs = inp.neighbours
        if nbs:
            nb_pos = np.stack([nb.pos_ned_m for nb in nbs])
            nb_vel = np.stack([nb.vel_ned_m_s for nb in nbs])
            nb_age = np.array([nb.age_s for nb in nbs])
        else:
            nb_pos = nb_vel = np.empty((0, 3))
            nb_age = np.empty(0)
        return safety.filter(inp.own_pos_ned_m, inp.own_vel_ned_m_s, requested,
                             [nb.drone_id for nb in nbs], nb_pos, nb_vel, nb_age)

    def fallback(self, inp: StepInput) -> StepOutput:
        """The ladder below the MPC, filtered: for a tick whose worker is late or busy."""
        if inp.own_pos_ned_m is None or inp.own_vel_ned_m_s is None:
            return hold_output()
        t0 = self._clock.now()
        coupled, offsets = self._coupled(inp, inp.own_pos_ned_m)
        requested, plan, source = self._fallback(inp, inp.own_pos_ned_m, coupled, offsets)
        filtered = self._filter(self._fallback_safety, inp, requested)
        t1 = self._clock.now()
        return StepOutput(
            command_vel_ned_m_s=np.asarray(filtered.vel_ned_m_s, dtype=float),
            requested_vel_ned_m_s=np.asarray(requested, dtype=float),
            plan_pos_ned_m=np.asarray(plan, dtype=float),
            source=source,
            mpc_status="late",
            mpc_iterations=0,
            mpc_over_budget=True,
            certificate=filtered.certificate,
            mpc_s=0.0,
            filter_s=t1 - t0,
        )

    def run(self, inp: StepInput) -> StepOutput:
        if inp.own_pos_ned_m is None or inp.own_vel_ned_m_s is None:
            return self.hold()
        pos, vel = inp.own_pos_ned_m, inp.own_vel_ned_m_s
        coupled, offsets = self._coupled(inp, pos)
        plans = (
            np.stack([align_plan(nb, self._dt_s, self._steps) for nb in coupled])
            if coupled
            else np.empty((0, self._steps, 3))
        )

        t0 = self._clock.now()
        result: MpcResult = self._mpc.solve(
            pos, vel, inp.reference_ned_m, plans, offsets, None, last_command_ned_m_s=self._last_command
        )
        t1 = self._clock.now()
        mpc_s = t1 - t0
        over_budget = mpc_s > self._mpc_budget_s
        if over_budget:
            requested, plan, source = self._fallback(inp, pos, coupled, offsets)
        else:
            requested, plan, source = result.command_vel_ned_m_s, result.plan_pos_ned_m, result.source
            if result.source == "mpc":
                self._prev_plan = (result.plan_cmd_ned_m_s, result.plan_pos_ned_m, inp.now_s)

        filtered = self._filter(self._safety, inp, requested)
        t2 = self._clock.now()
        command = np.asarray(filtered.vel_ned_m_s, dtype=float)
        self._last_command = command
        return StepOutput(
            command_vel_ned_m_s=command,
            requested_vel_ned_m_s=np.asarray(requested, dtype=float),
            plan_pos_ned_m=np.asarray(plan, dtype=float),
            source=source,
            mpc_status=result.status,
            mpc_iterations=result.iterations,
            mpc_over_budget=over_budget,
            certificate=filtered.certificate,
            mpc_s=mpc_s,
            filter_s=t2 - t1,
        )

    def _fallback(
        self, inp: StepInput, pos: np.ndarray, coupled: list[NeighbourInput], offsets: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, str]:
        """Next rung after a late MPC: the previous plan's setpoints shifted to now, else consensus."""
        prev = self._prev_plan
        if prev is not None:
            commands, positions, stamp_s = prev
            shift = int(round((inp.now_s - stamp_s) / self._dt_s))
            if 0 <= shift < len(commands):
                plan = np.concatenate([positions[shift:], np.repeat(positions[-1:], shift, axis=0)])
                return np.asarray(commands[shift], dtype=float), plan, "shifted"
        # Consensus toward the reference's first point plus the neighbour offsets.
        if coupled:
            x_nb = np.stack([nb.pos_ned_m for nb in coupled])
            u = consensus_velocity(pos, x_nb, offsets, self._gain, self._max_speed)
        else:
            u = np.zeros(3)
        u = u + self._gain * (inp.reference_ned_m[0] - pos)
        speed = float(np.linalg.norm(u))
        if speed > self._max_speed:
            u = u * (self._max_speed / speed)
        plan = pos + np.outer(self._dt_s * np.arange(1, self._steps + 1), u)
        return u, plan, "consensus"
