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

Dead time (agent.control.response): a setpoint sent now acts only `dead_time` later, so
the step plans from where the vehicle will be then. The last telemetry sample and the
setpoints already sent give that state (`predict_path`); the reference, the neighbours'
plans and the safety filter's picture of the neighbours are all taken at ``now + dead_time``
too. The plan it publishes starts at now again (the already-committed path, then the MPC's),
so neighbours read it on the usual time base. The vehicle model (time constants, dead time)
comes in with each input; a changed one rebuilds the MPC and filters in the worker.

Multi-rate (`solve_every_ticks` k > 1): the MPC solves on one tick in k (`run`); the ticks
between (`between`, on the event-loop thread, only while the worker is idle) send the latest
plan's command for now (the MPC holds each command for one of its steps), slew-limited per tick,
through the same safety filter on that tick's own and neighbours' states, and publish that plan
shifted to now. The MPC's first command may then move by one solve period's worth of command
acceleration; every tick, the solving one included, moves the sent command by at most one
tick's worth towards it, so the vehicle sees the same command rate as with a solve every tick.
In traffic (agent.control.traffic_rate: a neighbour closing to within its avoidance radius +
1 m in the next 3 s, or whose plan passes that near ours, or avoidance rows in the last solve)
the MPC solves every tick again, with a one-tick command period, exactly as with k = 1: in the
dense traffic battery a plan five ticks old tripled the jams, and a test that waited for the
avoidance rows switched too late (docs/experiments.md "Multi-rate control"). The ticks between
compute only what the filter needs; the plan they publish is made when it is read
(StepOutput.plan_pos_ned_m), on the ticks that publish.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

from agent.control.formation import consensus_velocity
from agent.control.mpc import DistributedMpc, MpcResult
from agent.control.overload import cap_speed
from agent.control.response import VelocityResponse, predict_path
from agent.control.safety import SafetyCertificate, SafetyFilter
from agent.control.traffic_rate import in_traffic
from agent.runtime.clock import Clock

#: Builds the MPC and a safety filter for a vehicle model (called again when the model changes).
ModelFactory = Callable[[VelocityResponse], tuple[DistributedMpc, SafetyFilter]]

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
    #: (H, 3) own slot trajectory at now + lead + (k+1) dt, lead = the model's dead time.
    reference_ned_m: np.ndarray
    #: Formation offsets delta_ij for each neighbour with formation_neighbour=True, in order.
    offsets_ned_m: np.ndarray  # (k, 3)
    neighbours: tuple[NeighbourInput, ...]
    #: When own_pos/own_vel were measured (the telemetry sample's receipt); None: at now_s.
    own_stamp_s: float | None = None
    #: Setpoints already sent since before that sample (send times (n,), NED m/s (n, 3)), oldest first.
    command_times_s: np.ndarray | None = None
    commands_ned_m_s: np.ndarray | None = None
    #: The vehicle model for this tick; None: the step's current one.
    response: VelocityResponse | None = None
    #: A velocity to request instead of the MPC's (the identification probe, or moving off another
    #: drone's landing spot); still filtered. `override_source` names it in the output.
    request_override_ned_m_s: np.ndarray | None = None
    override_source: str = "probe"
    #: Overload caution (agent.control.overload): the requested speed is capped here before the
    #: filter (which may still exceed it to keep separation), and `extra_age_s` (the own state's
    #: age) is added to every neighbour's age in the filter.
    speed_cap_m_s: float = math.inf
    extra_age_s: float = 0.0


@dataclass(frozen=True, slots=True)
class StepOutput:
    command_vel_ned_m_s: np.ndarray
    requested_vel_ned_m_s: np.ndarray
    #: The plan to publish, (H, 3) on the wire's time base, empty when holding; or the function
    #: that makes it: most ticks do not publish (`control.publish_divisor`), so the step leaves
    #: the resampling to whoever reads `plan_pos_ned_m` (its inputs are immutable: any thread).
    plan: np.ndarray | Callable[[], np.ndarray]
    source: str  # "mpc" | "shifted" | "consensus" | "hold"
    mpc_status: str
    mpc_iterations: int
    mpc_over_budget: bool
    certificate: SafetyCertificate | None
    mpc_s: float
    filter_s: float
    #: Own state predicted to now (what is published), None when holding.
    state_now: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def plan_pos_ned_m(self) -> np.ndarray:
        """The published plan (H, 3), made on first read and kept."""
        plan = self.plan
        if callable(plan):
            plan = plan()
            object.__setattr__(self, "plan", plan)
        return plan


def hold_output() -> StepOutput:
    """Zero velocity: what is sent whenever no fresh, filtered command exists."""
    return StepOutput(ZERO3.copy(), ZERO3.copy(), np.empty((0, 3)), "hold", "none", 0, False, None, 0.0, 0.0)


_FD_S = 0.02  # finite-difference step for a neighbour's planned velocity


@dataclass(frozen=True, slots=True)
class NeighbourPicture:
    """What a tick takes from its neighbours' messages, row j for neighbour j.

    ``aligned_ned_m``: (k, steps, 3) each one's positions at my horizon times now + lead +
    (m+1) dt, from its (aged) plan. ``pos_ned_m``/``vel_ned_m_s``: (k, 3) its position and
    velocity at now + lead from its plan (velocity by finite difference), what the safety filter
    compares with our own state at now + lead; with lead 0, as reported.
    """

    aligned_ned_m: np.ndarray
    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    age_s: np.ndarray  # (k,)


@functools.lru_cache(maxsize=16)
def _query_offsets(dt_s: float, steps: int) -> np.ndarray:
    """Times after now + lead that a picture reads: my horizon steps, then the filter's two."""
    out = np.concatenate((dt_s * np.arange(1, steps + 1), (0.0, _FD_S)))
    out.flags.writeable = False
    return out


def neighbour_picture(nbs: Sequence[NeighbourInput], dt_s: float, steps: int,
                      lead_s: float = 0.0) -> NeighbourPicture:
    """Every neighbour's plan read at my horizon times and at now + lead, in one batch.

    A plan point m is at t_sent + (m+1)*plan_dt (the age says how long ago t_sent was),
    interpolated linearly; before the first point the segment starts at the reported position,
    and past the plan's end (or without a plan) the neighbour moves at its last known velocity.
    One numpy expression over all neighbours and times: a Python loop per neighbour cost more
    than the arithmetic. Ages are >= 0 (the bus clamps them), so every time read is >= 0.
    """
    k = len(nbs)
    if k == 0:
        return NeighbourPicture(np.empty((0, steps, 3)), np.empty((0, 3)), np.empty((0, 3)), np.empty(0))
    lengths = [0 if nb.plan_pos_ned_m.size == 0 or nb.plan_dt_s <= 0 else nb.plan_pos_ned_m.shape[0] for nb in nbs]
    pos = np.array([nb.pos_ned_m for nb in nbs], dtype=float)
    vel = np.array([nb.vel_ned_m_s for nb in nbs], dtype=float)
    age = np.array([nb.age_s for nb in nbs], dtype=float)
    times = (age + lead_s)[:, None] + _query_offsets(dt_s, steps)  # (k, steps + 2)
    every = all(lengths)
    if every:
        out = _interpolate(nbs, lengths, pos, vel, times, steps)
    else:  # rows without a plan drift at their velocity
        planned = np.array(lengths, dtype=bool)[:, None]
        out = pos[:, None, :] + times[:, :, None] * vel[:, None, :]
        if any(lengths):
            out = np.where(planned[:, :, None], _interpolate(nbs, lengths, pos, vel, times, steps), out)
    if lead_s > 0.0:
        at = out[:, steps]
        vel_at = (out[:, steps + 1] - at) / _FD_S
        if not every:
            vel_at = np.where(planned, vel_at, vel)
    else:
        at, vel_at = pos, vel
    return NeighbourPicture(out[:, :steps], at, vel_at, age)


#: Up to this many neighbours `filter_picture` reads them one by one in Python floats (cheaper
#: than the batch's two dozen array operations); more, the batch.
_SCALAR_PICTURE_MAX = 8


def filter_picture(nbs: Sequence[NeighbourInput], lead_s: float = 0.0) -> NeighbourPicture:
    """`neighbour_picture(nbs, dt, 0, lead_s)`, bit for bit: only what the safety filter reads
    (each neighbour at now + lead), for the ticks between solves. Its arithmetic, per neighbour
    in Python floats (the same IEEE operations in the same order), for a few neighbours."""
    k = len(nbs)
    if k == 0 or k > _SCALAR_PICTURE_MAX:
        return neighbour_picture(nbs, 1.0, 0, lead_s)
    ages = [float(nb.age_s) for nb in nbs]
    if not all(math.isfinite(a) for a in ages):
        return neighbour_picture(nbs, 1.0, 0, lead_s)
    pos = [nb.pos_ned_m.tolist() for nb in nbs]
    vel = [nb.vel_ned_m_s.tolist() for nb in nbs]
    if lead_s <= 0.0:  # as reported: no plan is read
        return NeighbourPicture(np.empty((k, 0, 3)), np.array(pos, dtype=float), np.array(vel, dtype=float),
                                np.array(ages, dtype=float))
    at_rows, vel_rows = [], []
    for nb, p, v, age in zip(nbs, pos, vel, ages):
        t0 = age + lead_s
        times = (t0 + 0.0, t0 + _FD_S)
        plan = nb.plan_pos_ned_m
        n = 0 if plan.size == 0 or nb.plan_dt_s <= 0 else plan.shape[0]
        if n == 0:  # drifts at its velocity; the filter takes the velocity as reported
            t = times[0]
            at_rows.append([p[0] + t * v[0], p[1] + t * v[1], p[2] + t * v[2]])
            vel_rows.append(v)
            continue
        plan_dt = float(nb.plan_dt_s)
        two = []
        for t in times:
            x = t / plan_dt
            if x >= n:  # on or past the last knot: from it at the last known velocity
                e = plan[n - 1].tolist()
                dt_end = t - n * plan_dt
                two.append([e[0] + dt_end * v[0], e[1] + dt_end * v[1], e[2] + dt_end * v[2]])
                continue
            i0 = int(x)
            a = p if i0 == 0 else plan[i0 - 1].tolist()
            b = plan[i0].tolist()  # i0 + 1 <= n
            f = x - i0
            two.append([a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), a[2] + f * (b[2] - a[2])])
        at, fd = two
        at_rows.append(at)
        vel_rows.append([(fd[0] - at[0]) / _FD_S, (fd[1] - at[1]) / _FD_S, (fd[2] - at[2]) / _FD_S])
    return NeighbourPicture(np.empty((k, 0, 3)), np.array(at_rows, dtype=float), np.array(vel_rows, dtype=float),
                            np.array(ages, dtype=float))


def _interpolate(nbs: Sequence[NeighbourInput], lengths: list[int], pos: np.ndarray, vel: np.ndarray,
                 times: np.ndarray, steps: int) -> np.ndarray:
    """`neighbour_picture`'s reading of the rows with a plan (the caller replaces the others).

    Knot 0 of a row is the reported position, knot i its plan point i-1. At a time exactly on
    the last knot, the horizon columns take the knot and the filter's two the extrapolation:
    the two formulations before the batch differed there, and both are kept bit for bit.
    """
    k = len(nbs)
    width = max(lengths) + 1
    # Plans of one length and one step (the usual swarm) take the fast path: no padding, and
    # Python scalars for the length and the step, which broadcast to the same arithmetic.
    last: int | np.ndarray = width - 1
    if min(lengths) == last:
        plans = np.array([nb.plan_pos_ned_m for nb in nbs], dtype=float)
        knots = np.concatenate((pos[:, None, :], plans), axis=1)
        end_pos = plans[:, -1]  # each row's last knot
    else:
        knots = np.zeros((k, width, 3))
        knots[:, 0] = pos
        end_pos = pos.copy()
        for j, (nb, n) in enumerate(zip(nbs, lengths)):
            if n:
                knots[j, 1:n + 1] = nb.plan_pos_ned_m
                end_pos[j] = knots[j, n]
        last = np.array(lengths)[:, None]
    flat = knots.reshape(-1, 3)
    steps_s = [nb.plan_dt_s if n else 1.0 for nb, n in zip(nbs, lengths)]
    plan_dt = steps_s[0] if steps_s.count(steps_s[0]) == k else np.array(steps_s)[:, None]
    x = times / plan_dt
    i0 = np.minimum(x.astype(int), last)  # x >= 0: truncation is the floor
    i1 = np.minimum(i0 + 1, last)
    base = np.arange(0, k * width, width)[:, None]
    k0 = flat.take(i0 + base, axis=0)
    # x - i0 is in [0, 1) wherever the interpolation is kept, so it needs no clipping
    out = k0 + (x - i0)[:, :, None] * (flat.take(i1 + base, axis=0) - k0)
    beyond = x > last
    beyond[:, steps:] |= x[:, steps:] == last
    if beyond.any():
        end = end_pos[:, None, :] + (times - last * plan_dt)[:, :, None] * vel[:, None, :]
        out = np.where(beyond[:, :, None], end, out)
    return out


@dataclass(frozen=True, slots=True)
class _Resampling:
    """np.interp's arithmetic from knots at lead + i dt (i = 0..h) to samples at (j+1) dt
    (j = m..h-1), all but the knot values worked out once: a tick does the rest in a few array
    operations, with np.interp's cases and operations (so its bits)."""

    start: np.ndarray  # (n,) knot index where each sample's segment starts
    offset: np.ndarray  # (n, 1) sample time - that knot's time
    width: np.ndarray  # (n, 1) the segment's length
    exact: np.ndarray  # (n,) bool: the sample takes a knot's value as is (on a knot, or outside)
    knot: np.ndarray  # that knot, for each exact sample
    any_exact: bool


@functools.lru_cache(maxsize=16)
def _resampling(lead_s: float, dt_s: float, h: int, m: int) -> _Resampling:
    knots_t = lead_s + dt_s * np.arange(0, h + 1)
    t = dt_s * np.arange(m + 1, h + 1)
    j = np.searchsorted(knots_t, t, side="right") - 1  # knots_t[j] <= t < knots_t[j + 1]
    start = np.clip(j, 0, h - 1)
    # np.interp: below the first knot the first value, from the last knot on the last value,
    # exactly on a knot that knot's value; otherwise slope * (t - t_j) + y_j
    below, above = j < 0, j >= h
    exact = below | above | (knots_t[start] == t)
    knot = np.where(below, 0, np.where(above, h, start))[exact]
    arrays = (start, (t - knots_t[start])[:, None], (knots_t[start + 1] - knots_t[start])[:, None], exact, knot)
    for arr in arrays:  # shared by every tick (and both threads): read-only
        arr.flags.writeable = False
    return _Resampling(*arrays, bool(exact.any()))


@functools.lru_cache(maxsize=16)
def _prediction_offsets(dt_s: float, n_committed: int, lead_s: float) -> np.ndarray:
    """Times after now a prediction reads: now, the committed steps (j+1) dt, now + lead
    (now + these is bit for bit the sums formed one by one)."""
    out = np.concatenate(([0.0], dt_s * np.arange(1, n_committed + 1), [lead_s]))
    out.flags.writeable = False
    return out


@dataclass(frozen=True, slots=True)
class _Predicted:
    """Own state at now (published), the committed path until now + lead, and the state at now + lead."""

    pos_now: np.ndarray
    vel_now: np.ndarray
    committed: np.ndarray  # (m, 3) positions at now + (j+1) dt for (j+1) dt <= lead
    pos_eff: np.ndarray
    vel_eff: np.ndarray
    lead_s: float


def _shifted_plan(plan_steps: np.ndarray, positions: np.ndarray, steps: float) -> np.ndarray:
    """A solved plan's positions (at plan steps 1..H) read `steps` MPC steps later (the end held)."""
    query = plan_steps + steps
    return np.stack([np.interp(query, plan_steps, positions[:, a]) for a in range(3)], axis=1)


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
        response: VelocityResponse | None = None,
        models: ModelFactory | None = None,
        command_period_s: float | None = None,
        max_obstacles: int = 0,
        avoid_radius_m: float = 0.0,
        avoid_age_speed_m_s: float = 0.0,
        drone_id: int = 0,
        solve_every_ticks: int = 1,
    ) -> None:
        self._mpc = mpc
        self._safety = safety
        self._fallback_safety = fallback_safety if fallback_safety is not None else safety
        #: The vehicle model the MPC and filters were built for, and how to build them anew.
        self.response = response
        self._fallback_response = response
        self._models = models
        #: The tick period: non-MPC commands (probe, consensus) are slew-limited per tick.
        self._command_period_s = command_period_s
        self.rebuilds = 0
        self._clock = clock
        self._steps = horizon_steps
        self._dt_s = dt_s
        self._max_neighbours = max_neighbours
        self._gain = consensus_gain
        self._max_speed = max_speed_m_s
        self._mpc_budget_s = mpc_budget_s
        #: Drones the MPC plans around (the nearest), and the centre distance it plans to keep.
        self._max_obstacles = max_obstacles
        self._avoid_radius_m = avoid_radius_m
        #: The safety filter grows a drone's radius by its data age times this (its
        #: neighbour_max_speed_m_s); the MPC plans to the same radius, or the filter would hold
        #: the drone short of a plan that passes a stale or lost drone at the radius at rest.
        self._avoid_age_speed_m_s = avoid_age_speed_m_s
        #: The MPC's plan climbs over the drones of higher id (MpcConfig.avoid_climb_rad): a
        #: strict order, so of any two drones exactly one passes over the other.
        self._drone_id = drone_id
        #: Farther than this now, a drone cannot come within the radius (+ the MPC's activation
        #: margin) inside the horizon, both flying flat out: not worth aligning its plan.
        self._avoid_reach_m = avoid_radius_m + 2.0 + 2.0 * max_speed_m_s * horizon_steps * dt_s
        #: The last good plan, replaced (never mutated) as one tuple so a reader on another
        #: thread sees a consistent (commands, positions, stamp).
        self._prev_plan: tuple[np.ndarray, np.ndarray, float] | None = None
        self._last_command = ZERO3.copy()
        #: Ticks one MPC solve serves (module docstring, "Multi-rate"); 1: a solve every tick.
        self.solve_every_ticks = solve_every_ticks
        self._plan_steps = np.arange(1, horizon_steps + 1, dtype=float)
        self._plan_steps.flags.writeable = False  # read by `_shifted_plan` on any thread
        #: The last solve planned round another drone: solve every tick until one does not.
        self._in_traffic = False
        #: The command period (in ticks) the MPC's first slew window is set for.
        self._mpc_period_ticks = solve_every_ticks

    @property
    def solve_interval_ticks(self) -> int:
        """Ticks until the next solve is due: 1 in traffic, else `solve_every_ticks`."""
        return 1 if self._in_traffic else self.solve_every_ticks

    @property
    def has_plan(self) -> bool:
        """A solved plan exists (the ticks between solves fly it; a rebuild or a hold drops it)."""
        return self._prev_plan is not None

    def hold(self) -> StepOutput:
        """Hold, and forget the previous plan: after a gap it is no longer a valid fallback."""
        self._prev_plan = None
        self._last_command = ZERO3.copy()
        return hold_output()

    def _coupled(self, inp: StepInput, pos: np.ndarray) -> tuple[list[int], np.ndarray]:
        """Formation neighbours (the nearest max_neighbours; their indices in inp.neighbours)
        and their offsets, in order."""
        nbs = inp.neighbours
        coupled = [j for j, nb in enumerate(nbs) if nb.formation_neighbour]
        if len(coupled) > self._max_neighbours:
            order = np.argsort([np.linalg.norm(nbs[j].pos_ned_m - pos) for j in coupled])
            keep = order[: self._max_neighbours]
            return [coupled[i] for i in keep], inp.offsets_ned_m[keep]
        return coupled, inp.offsets_ned_m

    # --- the vehicle model --------------------------------------------------------------------
    def _model_for(self, inp: StepInput) -> VelocityResponse | None:
        return inp.response if inp.response is not None else self.response

    def _use_model(self, response: VelocityResponse | None) -> None:
        """Worker side: rebuild the MPC and the filter when the tick brings another model."""
        if response is None or response == self.response or self._models is None:
            return
        self._mpc, self._safety = self._models(response)
        self._prev_plan = None  # planned for another model
        self.response = response
        self.rebuilds += 1
        self._mpc_period_ticks = self.solve_every_ticks  # as built

    def _use_fallback_model(self, response: VelocityResponse | None) -> None:
        """Event-loop side: the fallback's own filter, never shared with the worker."""
        if response is None or response == self._fallback_response or self._models is None:
            return
        _, self._fallback_safety = self._models(response)
        self._fallback_response = response

    def _predict(self, inp: StepInput, response: VelocityResponse | None) -> _Predicted:
        """Own state now, the committed path, and the state at now + dead time (module docstring)."""
        pos, vel = inp.own_pos_ned_m, inp.own_vel_ned_m_s
        assert pos is not None and vel is not None
        lead = response.dead_time_s if response is not None else 0.0
        sample = inp.now_s if inp.own_stamp_s is None else min(inp.own_stamp_s, inp.now_s)
        n_committed = math.floor(lead / self._dt_s + 1e-9)
        if response is None or (lead == 0.0 and sample == inp.now_s):
            return _Predicted(pos, vel, np.empty((0, 3)), pos, vel, 0.0)
        query = inp.now_s + _prediction_offsets(self._dt_s, n_committed, lead)
        times = inp.command_times_s if inp.command_times_s is not None else np.zeros(0)
        cmds = inp.commands_ned_m_s if inp.commands_ned_m_s is not None else np.zeros((0, 3))
        p, v = predict_path(pos, vel, sample, query, lead, response.tau_ned_s, times, cmds)
        return _Predicted(p[0], v[0], p[1:-1], p[-1], v[-1], lead)

    def _publishable_plan(self, pred: _Predicted, plan: Any) -> np.ndarray:
        """The plan on the wire's time base (points at now + (m+1) dt): the committed path up to
        now + lead, then the plan from now + lead on, interpolated. `plan`: on the MPC's time
        base (from now + lead), or a function that makes it (`_planned`). Called when the plan
        is read (StepOutput.plan_pos_ned_m), on ticks that publish."""
        plan = np.asarray(plan() if callable(plan) else plan, dtype=float)
        if pred.lead_s == 0.0 or plan.shape[0] == 0:
            return plan
        h, m = plan.shape[0], pred.committed.shape[0]
        knots = np.concatenate((pred.pos_eff[None, :], plan))
        at = _resampling(pred.lead_s, self._dt_s, h, m)
        y0 = knots[at.start]
        rest = (knots[at.start + 1] - y0) / at.width * at.offset + y0
        if at.any_exact:
            rest[at.exact] = knots[at.knot]
        if math.isnan(float(rest.sum())):  # np.interp's own NaN handling (non-finite plans only)
            t = self._dt_s * np.arange(m + 1, h + 1)
            knots_t = pred.lead_s + self._dt_s * np.arange(0, h + 1)
            rest = np.stack([np.interp(t, knots_t, knots[:, k]) for k in range(3)], axis=1)
        return np.concatenate((pred.committed, rest))

    def _filter(self, safety: SafetyFilter, inp: StepInput, pred: _Predicted, seen: NeighbourPicture,
                requested: np.ndarray):
        if inp.speed_cap_m_s < math.inf:
            requested = np.array(cap_speed(requested, inp.speed_cap_m_s))
        return safety.filter(pred.pos_eff, pred.vel_eff, requested, [nb.drone_id for nb in inp.neighbours],
                             seen.pos_ned_m, seen.vel_ned_m_s, seen.age_s + inp.extra_age_s)

    def fallback(self, inp: StepInput) -> StepOutput:
        """The ladder below the MPC, filtered: for a tick whose worker is late or busy."""
        if inp.own_pos_ned_m is None or inp.own_vel_ned_m_s is None:
            return hold_output()
        t0 = self._clock.now()
        response = self._model_for(inp)
        self._use_fallback_model(response)
        pred = self._predict(inp, response)
        seen = neighbour_picture(inp.neighbours, self._dt_s, self._steps, pred.lead_s)
        coupled, offsets = self._coupled(inp, pred.pos_eff)
        requested, plan, source = self._fallback(inp, pred, seen, coupled, offsets)
        filtered = self._filter(self._fallback_safety, inp, pred, seen, requested)
        t1 = self._clock.now()
        return self._output(pred, np.asarray(filtered.vel_ned_m_s, dtype=float), requested, plan, source, filtered,
                            "late", filter_s=t1 - t0, over_budget=True)

    def run(self, inp: StepInput) -> StepOutput:
        if inp.own_pos_ned_m is None or inp.own_vel_ned_m_s is None:
            return self.hold()
        self._use_model(self._model_for(inp))
        pred = self._predict(inp, self.response)
        pos, vel = pred.pos_eff, pred.vel_eff
        seen = neighbour_picture(inp.neighbours, self._dt_s, self._steps, pred.lead_s)
        if inp.request_override_ned_m_s is not None:
            return self._overridden(inp, pred, seen)
        coupled, offsets = self._coupled(inp, pos)
        near = self._obstacles(inp, pred)
        plans, obstacles, radii = self._aligned(seen, coupled, near, inp.extra_age_s)
        climb = [inp.neighbours[j].drone_id > self._drone_id for j in near] if near else None

        period_ticks = self.solve_interval_ticks
        if period_ticks != self._mpc_period_ticks and self._command_period_s is not None:
            self._mpc.set_command_period(period_ticks * self._command_period_s)
            self._mpc_period_ticks = period_ticks
        t0 = self._clock.now()
        result: MpcResult = self._mpc.solve(
            pos, vel, inp.reference_ned_m, plans, offsets, None, last_command_ned_m_s=self._last_command,
            obstacle_plans_ned_m=obstacles, obstacle_radii_m=radii, obstacle_climb=climb,
        )
        t1 = self._clock.now()
        mpc_s = t1 - t0
        over_budget = mpc_s > self._mpc_budget_s
        if over_budget:
            requested, plan, source = self._fallback(inp, pred, seen, coupled, offsets)
        else:
            requested, plan, source = result.command_vel_ned_m_s, result.plan_pos_ned_m, result.source
            if result.source == "mpc":
                self._prev_plan = (result.plan_cmd_ned_m_s, result.plan_pos_ned_m, inp.now_s)
                if period_ticks > 1:
                    requested = self._slew(np.asarray(requested, dtype=float))
        if self.solve_every_ticks > 1:
            self._in_traffic = result.avoid_rows > 0 or self._traffic_near(inp, pred, seen, plan)

        filtered = self._filter(self._safety, inp, pred, seen, requested)
        t2 = self._clock.now()
        command = np.asarray(filtered.vel_ned_m_s, dtype=float)
        self._last_command = command
        return self._output(pred, command, requested, plan, source, filtered, result.status, filter_s=t2 - t1,
                            iterations=result.iterations, over_budget=over_budget, mpc_s=mpc_s)

    def between(self, inp: StepInput) -> StepOutput:
        """A tick between MPC solves: the latest plan's command for now, slew-limited, through the
        safety filter on this tick's states; past the plan's end, the consensus rung. Event-loop
        thread, while the worker is idle (it uses the worker's filter and command memory)."""
        if inp.own_pos_ned_m is None or inp.own_vel_ned_m_s is None:
            return hold_output()
        pred = self._predict(inp, self.response)
        seen = filter_picture(inp.neighbours, pred.lead_s)  # the filter's states only
        requested, plan, source = self._planned(inp, pred, seen)
        t0 = self._clock.now()
        filtered = self._filter(self._safety, inp, pred, seen, requested)
        t1 = self._clock.now()
        command = np.asarray(filtered.vel_ned_m_s, dtype=float)
        self._last_command = command
        return self._output(pred, command, requested, plan, source, filtered, "between", filter_s=t1 - t0)

    def _traffic_near(self, inp: StepInput, pred: _Predicted, seen: NeighbourPicture, plan: Any) -> bool:
        """Some neighbour may come near soon (agent.control.traffic_rate): solve every tick."""
        if not inp.neighbours:
            return False
        radii = self._avoid_radius_m + self._avoid_age_speed_m_s * (seen.age_s + inp.extra_age_s)
        own_plan = np.asarray(plan, dtype=float)
        return in_traffic(pred.pos_eff, pred.vel_eff, seen.pos_ned_m, seen.vel_ned_m_s, radii,
                          own_plan_m=own_plan if own_plan.ndim == 2 and own_plan.shape[0] == self._steps else None,
                          nb_plans_m=seen.aligned_ned_m)

    def _planned(self, inp: StepInput, pred: _Predicted, seen: NeighbourPicture
                 ) -> tuple[np.ndarray, np.ndarray | Callable[[], np.ndarray], str]:
        """The latest plan at now: its command for the MPC step now falls in (each is held for one
        step), slewed, and its positions from now + lead on (interpolated, past the end the last
        one; made only if published: `_shifted_plan`). None left (the plan is older than its
        horizon): the consensus rung, as `_fallback`."""
        prev = self._prev_plan
        if prev is not None:
            commands, positions, stamp_s = prev
            steps = (inp.now_s - stamp_s) / self._dt_s
            k = math.floor(steps + 1e-9)
            if 0 <= k < len(commands):
                plan = functools.partial(_shifted_plan, self._plan_steps, positions, steps)
                return self._slew(np.asarray(commands[k], dtype=float)), plan, "mpc"
        coupled, offsets = self._coupled(inp, pred.pos_eff)
        self._prev_plan = None
        return self._fallback(inp, pred, seen, coupled, offsets)

    def _aligned(self, seen: NeighbourPicture, coupled: list[int], obstacles: list[int], extra_age_s: float
                 ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """The coupled neighbours' and the obstacles' aligned plans, and the obstacles' radii
        (None: no obstacle): the radius at rest, grown with the age the filter sees."""
        plans = seen.aligned_ned_m[coupled] if coupled else np.empty((0, self._steps, 3))
        if not obstacles:
            return plans, None, None
        ages = seen.age_s.take(obstacles) + extra_age_s
        return plans, seen.aligned_ned_m[obstacles], self._avoid_radius_m + self._avoid_age_speed_m_s * ages

    def _obstacles(self, inp: StepInput, pred: _Predicted) -> list[int]:
        """Every drone the MPC plans around (indices in inp.neighbours): the nearest max_obstacles
        within reach, formation neighbour or not, lost ones included (a still obstacle)."""
        if self._max_obstacles == 0 or not inp.neighbours:
            return []
        px, py, pz = pred.pos_eff.tolist()
        near = []
        for j, nb in enumerate(inp.neighbours):
            nx, ny, nz = nb.pos_ned_m.tolist()
            d = math.sqrt((nx - px) ** 2 + (ny - py) ** 2 + (nz - pz) ** 2)
            if d < self._avoid_reach_m:
                near.append((d, nb.drone_id, j))
        near.sort(key=lambda e: (e[0], e[1]))
        return [j for _, _, j in near[: self._max_obstacles]]

    def _slew(self, requested: np.ndarray) -> np.ndarray:
        """`requested`, changed from the last command no faster than the model's command_accel
        over one tick, as the MPC plans its own; for the commands that do not come from the MPC."""
        if self.response is None or self._command_period_s is None:
            return requested
        step = self.response.command_accel_m_s2 * self._command_period_s
        return self._last_command + np.clip(requested - self._last_command, -step, step)

    def _overridden(self, inp: StepInput, pred: _Predicted, seen: NeighbourPicture) -> StepOutput:
        """The requested override (the probe), slew-limited like the MPC's commands (so what it
        identifies is the response to the commands the MPC will send) and filtered; its plan is
        the model's answer to holding it."""
        requested = self._slew(np.asarray(inp.request_override_ned_m_s, dtype=float))
        plan, _ = self._mpc.predict(pred.pos_eff, pred.vel_eff, np.repeat(requested[None, :], self._steps, axis=0))
        self._prev_plan = None
        t1 = self._clock.now()
        filtered = self._filter(self._safety, inp, pred, seen, requested)
        t2 = self._clock.now()
        command = np.asarray(filtered.vel_ned_m_s, dtype=float)
        self._last_command = command
        return self._output(pred, command, requested, plan, inp.override_source, filtered, "none", filter_s=t2 - t1)

    def _output(self, pred: _Predicted, command: np.ndarray, requested: Any, plan: Any, source: str, filtered: Any,
                status: str, *, filter_s: float, iterations: int = 0, over_budget: bool = False,
                mpc_s: float = 0.0) -> StepOutput:
        """A filtered command as the step's output (every path but the hold builds it here)."""
        return StepOutput(
            command_vel_ned_m_s=command,
            requested_vel_ned_m_s=np.asarray(requested, dtype=float),
            plan=functools.partial(self._publishable_plan, pred, plan),
            source=source,
            mpc_status=status,
            mpc_iterations=iterations,
            mpc_over_budget=over_budget,
            certificate=filtered.certificate,
            mpc_s=mpc_s,
            filter_s=filter_s,
            state_now=(pred.pos_now, pred.vel_now),
        )

    def _fallback(
        self, inp: StepInput, pred: _Predicted, seen: NeighbourPicture, coupled: list[int], offsets: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, str]:
        """Next rung after a late MPC: the previous plan's setpoints shifted to now, else consensus.
        The plan returned is on the MPC's time base (from now + lead)."""
        pos = pred.pos_eff
        prev = self._prev_plan
        if prev is not None:
            commands, positions, stamp_s = prev
            shift = int(round((inp.now_s - stamp_s) / self._dt_s))
            if 0 <= shift < len(commands):
                plan = np.concatenate([positions[shift:], np.repeat(positions[-1:], shift, axis=0)])
                return np.asarray(commands[shift], dtype=float), plan, "shifted"
        # Consensus toward the reference's first point plus the neighbour offsets.
        if coupled:
            u = consensus_velocity(pos, seen.pos_ned_m[coupled], offsets, self._gain, self._max_speed)
        else:
            u = np.zeros(3)
        u = u + self._gain * (inp.reference_ned_m[0] - pos)
        speed = float(np.linalg.norm(u))
        if speed > self._max_speed:
            u = u * (self._max_speed / speed)
        u = self._slew(u)
        plan = pos + np.outer(self._dt_s * np.arange(1, self._steps + 1), u)
        return u, plan, "consensus"
