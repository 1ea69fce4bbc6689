"""Benchmark of one control tick (distributed MPC on OSQP + safety filter), printing ONE JSON object.

A small closed-loop swarm simulation keeps warm starts realistic: k+1 drones on a complete
graph (so every drone has exactly k neighbours) fly a polygon formation whose centre follows
a slow circle in NE at 10 m altitude; each drone plans with its neighbours' last broadcast plans
(advanced by one step), its command goes through the safety filter, and the flight controller
is the same first-order velocity lag the MPC assumes (plus small velocity noise). Every drone's
tick is timed (time.perf_counter around MPC solve + filter), for H in {10, 20, 40} and
k in {2, 6, 12}.

The baseline is the chapter's Code 39.6.1 way: a cvxpy problem built from scratch every tick
for the same instances (recorded from the H=20, k=6 run), the same model, cost and
constraints, solved by cvxpy's default QP solver, followed by the same filter.
``speedup_vs_cvxpy`` is the ratio of the medians of the two full ticks.

Usage: ``python bench/control.py [--quick] [--rt] [--ticks N] [--cvxpy-ticks N] [--seed S]``.

Per case: ``p50_us``/``p99_us`` the whole tick; ``solve_only_*`` OSQP's own solve time;
``mpc_*`` the wall time of ``DistributedMpc.solve`` (OSQP plus building q and the bounds, warm
start, result); ``mpc_overhead_*`` = mpc - solve_only per tick, the Python/numpy part around
OSQP; ``filter_*`` the safety filter (``SafetyFilter.filter``).

Timings on a shared, loaded machine are pessimistic: a tick that the scheduler preempts takes
a whole time slice (~4 ms) longer. ``cpu_*`` (the thread's CPU time for the same ticks) and
``preempted_ticks`` (wall - CPU > 200 us) show how much of a wall-clock tail is the machine's.
``control_step_cases``: the agent's whole control step, ``ControlStep.run`` (neighbour picture,
dead-time prediction, obstacle choice, MPC, filter, published plan), built as the agent builds it
from the shipped config, at H = 20 with 6 formation neighbours, with 0 and 10 avoidance-only ones
(``simulate_control_step``); ``glue_*`` is run minus its MPC and filter stages.
``--rt`` runs the process as a deployed control loop would be (SCHED_FIFO priority 10, if
permitted; single-threaded; the kernel's RT throttling leaves the core 5 % to others) and says so
in ``scheduling``. BLAS is single-threaded either way (the matrices are tiny).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from dataclasses import dataclass, field

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy: tiny matrices, threads only add jitter

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from agent.control.formation import formation_slots  # noqa: E402
from agent.control.mpc import DistributedMpc, MpcConfig, discretise_lag  # noqa: E402

HORIZONS = (10, 20, 40)
NEIGHBOURS = (2, 6, 12)
ALTITUDE_M = 10.0


def _load_filter(mpc_cfg: MpcConfig):  # noqa: ANN202 - SafetyFilter or None
    """The safety filter, imported lazily (it is written by another engineer)."""
    try:
        from agent.control.safety import SafetyConfig, make_safety_filter
    except ImportError:
        return None
    cfg = SafetyConfig(
        safety_distance_m=2.0,
        max_speed_xy_m_s=mpc_cfg.max_speed_xy_m_s,
        max_speed_z_m_s=mpc_cfg.max_speed_z_m_s,
        min_altitude_m=mpc_cfg.min_altitude_m,
        fc_tau_s=mpc_cfg.fc_tau_xy_s,
        kind="cbf",
    )
    return make_safety_filter(cfg)


@dataclass
class Instance:
    """One recorded MPC problem (for the cvxpy replay)."""

    pos: np.ndarray
    vel: np.ndarray
    ref: np.ndarray
    plans: np.ndarray
    offs: np.ndarray
    last_cmd: np.ndarray
    nb_pos: np.ndarray
    nb_vel: np.ndarray
    mpc_cost: float


WARMUP_TICKS = 10  # per drone: cold starts (no warm start yet) are reported apart


@dataclass
class CaseResult:
    tick_us: list[float] = field(default_factory=list)
    tick_cpu_us: list[float] = field(default_factory=list)
    warmup_us: list[float] = field(default_factory=list)
    solve_us: list[float] = field(default_factory=list)
    mpc_us: list[float] = field(default_factory=list)
    filter_us: list[float] = field(default_factory=list)
    iterations: list[int] = field(default_factory=list)
    avoid_rows: list[int] = field(default_factory=list)
    sources: dict[str, int] = field(default_factory=dict)
    min_sep_m: float = math.inf
    #: to the avoidance-only drones, which fly their ring regardless (they neither avoid nor give
    #: way: the filter's reciprocal share assumes they would, so this can dip below its distance)
    min_sep_to_ring_m: float = math.inf
    instances: list[Instance] = field(default_factory=list)


STEP_HORIZON = 20  # the shipped control.horizon_steps: the ControlStep cases run the shipped config
AVOID_RADIUS_M = 2.3  # the shipped config's avoidance radius (safety 1.5 + filter margin 0.5 + 0.3)
AVOID_RING_M = 9.5    # the avoidance-only drones fly a ring round the formation centre, 3.7 m outside its drones


def _centre(t_s: np.ndarray) -> np.ndarray:
    """The formation centre at times t_s (...,): a 40 m radius circle in NE at 2 m/s, 10 m up."""
    w = 0.05  # rad/s
    return np.stack([40.0 * np.sin(w * t_s), 40.0 * (1.0 - np.cos(w * t_s)),
                     np.full_like(t_s, -ALTITUDE_M)], axis=-1)


def _ring(extra: int) -> np.ndarray:
    """(extra, 3) the avoidance-only drones' offsets from the centre: a ring AVOID_RING_M round it."""
    if not extra:
        return np.zeros((0, 3))
    return formation_slots("polygon", extra, 2 * AVOID_RING_M * math.sin(math.pi / extra),
                           altitude_m=ALTITUDE_M) - np.array([0.0, 0.0, -ALTITUDE_M])


def simulate(horizon: int, k: int, ticks: int, seed: int, record_every: int = 0,
             use_filter: bool = True, record_all: bool = False, avoid: int | None = None) -> CaseResult:
    """Run the closed loop for ``ticks`` ticks of every drone and time each drone's tick.

    ``avoid``: None, the MPC without avoidance rows (the cases kept from before issue 10); an
    integer, the MPC as shipped (avoidance rows on) planning round every other drone: its k
    formation neighbours and ``avoid`` more drones that fly a ring round the formation (their
    slots on the same moving centre), in the plans and the filter as avoidance-only neighbours.
    """
    extra = avoid or 0
    cfg = MpcConfig(horizon_steps=horizon, max_neighbours=max(12, k),
                    max_obstacles=0 if avoid is None else k + extra)
    n = k + 1
    rng = np.random.default_rng(seed)
    dt = cfg.dt_s
    slots = formation_slots("polygon", n, 5.0, altitude_m=ALTITUDE_M)
    rel_slots = slots - np.array([0.0, 0.0, -ALTITUDE_M])
    mpcs = [DistributedMpc(cfg) for _ in range(n)]
    filt = _load_filter(cfg) if use_filter else None
    coef = np.array([discretise_lag(t, dt) for t in (cfg.fc_tau_xy_s, cfg.fc_tau_xy_s, cfg.fc_tau_z_s)])
    a, bv, apv, bp = (coef[:, i] for i in range(4))
    pos = slots + rng.normal(scale=0.5, size=(n, 3)) * np.array([1.0, 1.0, 0.3])
    vel = np.zeros((n, 3))
    last = np.zeros((n, 3))
    steps_ahead = np.arange(1, horizon + 1)

    centre = _centre
    ring = _ring(extra)
    plans = pos[:, None, :] + np.zeros((n, horizon, 3))
    out = CaseResult()
    for tick in range(ticks):
        t_s = tick * dt
        ref_c = centre(t_s + dt * steps_ahead)
        new_plans = np.empty_like(plans)
        cmds = np.empty((n, 3))
        # Neighbours' plans were made one tick ago: advance them one step to align in time.
        shifted = np.concatenate([plans[:, 1:], plans[:, -1:]], axis=1)
        ring_pos = centre(np.array([t_s]))[0] + ring
        ring_plans = ref_c[None, :, :] + ring[:, None, :]
        ring_vel = (centre(np.array([t_s + dt]))[0] - centre(np.array([t_s]))[0]) / dt + 0.0 * ring
        for i in range(n):
            nb = [j for j in range(n) if j != i]
            ref = ref_c + rel_slots[i]
            offs = slots[i] - slots[nb]
            obstacles = radii = None
            if avoid is not None:
                obstacles = np.concatenate([shifted[nb], ring_plans])
                radii = np.full(obstacles.shape[0], AVOID_RADIUS_M)
            c0 = time.thread_time()
            t0 = time.perf_counter()
            res = mpcs[i].solve(pos[i], vel[i], ref, shifted[nb], offs, None, last[i],
                                obstacle_plans_ned_m=obstacles, obstacle_radii_m=radii)
            t1 = time.perf_counter()
            cmd = res.command_vel_ned_m_s
            if filt is not None:
                ids = nb + list(range(n, n + extra))
                fr = filt.filter(pos[i], vel[i], cmd, ids, np.concatenate([pos[nb], ring_pos]),
                                 np.concatenate([vel[nb], ring_vel]), np.full(k + extra, dt))
                cmd = fr.vel_ned_m_s
            t2 = time.perf_counter()
            c2 = time.thread_time()
            if tick < WARMUP_TICKS:
                out.warmup_us.append((t2 - t0) * 1e6)
                cmds[i] = cmd
                new_plans[i] = res.plan_pos_ned_m
                continue
            out.tick_us.append((t2 - t0) * 1e6)
            out.tick_cpu_us.append((c2 - c0) * 1e6)
            out.filter_us.append((t2 - t1) * 1e6)
            out.mpc_us.append((t1 - t0) * 1e6)
            out.solve_us.append(res.solve_time_s * 1e6)
            out.iterations.append(res.iterations)
            out.avoid_rows.append(res.avoid_rows)
            out.sources[res.source] = out.sources.get(res.source, 0) + 1
            if record_every and (record_all or i == 0) and tick % record_every == 0 and tick > 20:
                out.instances.append(Instance(pos[i].copy(), vel[i].copy(), ref.copy(), shifted[nb].copy(),
                                              offs.copy(), last[i].copy(), pos[nb].copy(), vel[nb].copy(),
                                              res.cost if res.source == "mpc" else math.nan))
            cmds[i] = cmd
            new_plans[i] = res.plan_pos_ned_m
        plans = new_plans
        last = cmds
        pos = pos + apv * vel + bp * cmds
        vel = a * vel + bv * cmds + rng.normal(scale=0.02, size=(n, 3))
        d = np.sqrt(np.sum((pos[:, None] - pos[None]) ** 2, axis=2)) + np.eye(n) * 1e9
        out.min_sep_m = min(out.min_sep_m, float(d.min()))
        if extra:
            ring_next = centre(np.array([t_s + dt]))[0] + ring
            d_ring = np.sqrt(np.sum((pos[:, None] - ring_next[None]) ** 2, axis=2))
            out.min_sep_to_ring_m = min(out.min_sep_to_ring_m, float(d_ring.min()))
    return out


def _agent_control_step(cfg, k: int):  # noqa: ANN001, ANN202 - SwarmConfig -> (ControlStep, VelocityResponse)
    """A drone's ControlStep as the agent builds it (agent.runtime.models.build_control_step: the
    PX4 prior, the shipped config: avoidance of the nearest traffic.avoid_max_drones, keep right,
    slew limit), coupled to `k` formation neighbours, solving every tick (`mpc_every_ticks` 1:
    the case times a solving tick, as it did before the agent solved one tick in k)."""
    from dataclasses import replace

    from agent.runtime.clock import MonotonicClock
    from agent.runtime.models import build_control_step, response_prior

    cfg = replace(cfg, control=replace(cfg.control, mpc_every_ticks=1))
    prior, _ = response_prior(cfg, "px4")
    return build_control_step(cfg, k, MonotonicClock(), prior), prior


@dataclass
class StepCaseResult:
    """Per drone-tick timings of ``ControlStep.run`` (us) and what the ticks did."""

    tick_us: list[float] = field(default_factory=list)
    tick_cpu_us: list[float] = field(default_factory=list)
    mpc_us: list[float] = field(default_factory=list)
    filter_us: list[float] = field(default_factory=list)
    sources: dict[str, int] = field(default_factory=dict)
    over_budget: int = 0
    min_sep_m: float = math.inf
    min_sep_to_ring_m: float = math.inf


def simulate_control_step(k: int, ticks: int, seed: int, extra: int) -> StepCaseResult:
    """The closed loop of ``simulate``, each drone ticking the agent's whole ControlStep.run.

    At the shipped rate (100 Hz) and horizon, with the PX4 prior (dead time 0.08 s) as the
    vehicle: a first-order lag per axis acting on the setpoint sent a dead time ago (plus small
    velocity noise). A tick reads the other drones' state and plan as published one tick before
    (age: one period), and the ``extra`` avoidance-only drones flying their ring, fresh; its own
    state is measured at the tick, with the setpoints sent since a dead time before.
    """
    from agent.config import default_config
    from agent.runtime.control_step import NeighbourInput, StepInput

    cfg = default_config()
    period_s, dt, h = 1.0 / cfg.control.rate_hz, cfg.control.mpc_dt_s, cfg.control.horizon_steps
    assert h == STEP_HORIZON, f"the shipped horizon is {h}, the case is named for {STEP_HORIZON}"
    n = k + 1
    built = [_agent_control_step(cfg, k) for _ in range(n)]
    prior = built[0][1]
    lead_s, lag_ticks = prior.dead_time_s, round(prior.dead_time_s / period_s)
    coef = np.array([discretise_lag(t, period_s) for t in prior.tau_ned_s])
    a, bv, apv, bp = (coef[:, i] for i in range(4))
    rng = np.random.default_rng(seed)
    slots = formation_slots("polygon", n, 5.0, altitude_m=ALTITUDE_M)
    rel_slots = slots - np.array([0.0, 0.0, -ALTITUDE_M])
    pos = slots + rng.normal(scale=0.5, size=(n, 3)) * np.array([1.0, 1.0, 0.3])
    vel = np.zeros((n, 3))
    published = [(pos[i].copy(), vel[i].copy(), np.empty((0, 3))) for i in range(n)]
    sent: list[list[np.ndarray]] = [[] for _ in range(n)]  # setpoints by tick
    ring = _ring(extra)
    ahead_s = dt * np.arange(1, h + 1)
    out = StepCaseResult()
    for tick in range(ticks):
        now_s = tick * period_s
        ring_pos = _centre(np.array([now_s]))[0] + ring
        ring_vel = (_centre(np.array([now_s + period_s]))[0] - _centre(np.array([now_s]))[0]) / period_s
        ring_plans = _centre(now_s + ahead_s)[None, :, :] + ring[:, None, :]
        ref_c = _centre(now_s + lead_s + ahead_s)
        others = [NeighbourInput(n + r, ring_pos[r], ring_vel, ring_plans[r], dt, 0.0, False) for r in range(extra)]
        new_published = []
        for i, (step, _) in enumerate(built):
            nb = [j for j in range(n) if j != i]
            mates = [NeighbourInput(j, *published[j], dt, period_s, True) for j in nb]
            first = max(0, tick - lag_ticks - 1)
            inp = StepInput(now_s, pos[i], vel[i], ref_c + rel_slots[i], slots[i] - slots[nb], tuple(mates + others),
                            own_stamp_s=now_s, command_times_s=period_s * np.arange(first, tick),
                            commands_ned_m_s=np.array(sent[i][first:tick]).reshape(-1, 3))
            c0 = time.thread_time()
            t0 = time.perf_counter()
            res = step.run(inp)
            t1 = time.perf_counter()
            c1 = time.thread_time()
            sent[i].append(res.command_vel_ned_m_s)
            new_published.append((*res.state_now, res.plan_pos_ned_m))
            if tick < WARMUP_TICKS:
                continue
            out.tick_us.append((t1 - t0) * 1e6)
            out.tick_cpu_us.append((c1 - c0) * 1e6)
            out.mpc_us.append(res.mpc_s * 1e6)
            out.filter_us.append(res.filter_s * 1e6)
            out.sources[res.source] = out.sources.get(res.source, 0) + 1
            out.over_budget += bool(res.mpc_over_budget)
        published = new_published
        acting = np.array([sent[i][tick - lag_ticks] if tick >= lag_ticks else np.zeros(3) for i in range(n)])
        pos = pos + apv * vel + bp * acting
        vel = a * vel + bv * acting + rng.normal(scale=0.01, size=(n, 3))
        d = np.sqrt(np.sum((pos[:, None] - pos[None]) ** 2, axis=2)) + np.eye(n) * 1e9
        out.min_sep_m = min(out.min_sep_m, float(d.min()))
        if extra:
            ring_next = _centre(np.array([now_s + period_s]))[0] + ring
            out.min_sep_to_ring_m = min(out.min_sep_to_ring_m,
                                        float(np.sqrt(np.sum((pos[:, None] - ring_next[None]) ** 2, axis=2)).min()))
    return out


def _step_case(horizon: int, k: int, extra: int, r: StepCaseResult) -> dict:
    """The JSON of one ControlStep case; ``glue`` = the whole run minus the MPC's and the filter's stages."""
    cfg_note = "shipped config (default_config), PX4 prior, ControlStep built as agent.runtime.models builds it"
    glue = [t - m - f for t, m, f in zip(r.tick_us, r.mpc_us, r.filter_us)]
    return {
        "horizon": horizon, "neighbours": k, "avoidance_only_neighbours": extra, "what": cfg_note,
        "samples": len(r.tick_us),
        "p50_us": _pct(r.tick_us, 50), "p99_us": _pct(r.tick_us, 99), "max_us": max(r.tick_us),
        "cpu_p50_us": _pct(r.tick_cpu_us, 50), "cpu_p99_us": _pct(r.tick_cpu_us, 99),
        "preempted_ticks": int(sum(w - c > 200.0 for w, c in zip(r.tick_us, r.tick_cpu_us))),
        "mpc_p50_us": _pct(r.mpc_us, 50), "mpc_p99_us": _pct(r.mpc_us, 99),
        "filter_p50_us": _pct(r.filter_us, 50), "filter_p99_us": _pct(r.filter_us, 99),
        "glue_p50_us": _pct(glue, 50), "glue_p99_us": _pct(glue, 99),
        "mpc_over_budget_ticks": r.over_budget, "sources": r.sources, "min_separation_m": r.min_sep_m,
        "min_separation_to_avoidance_only_m": r.min_sep_to_ring_m if extra else None,
    }


def chapter_cvxpy_tick(cfg: MpcConfig, inst: Instance):  # noqa: ANN201
    """The same MPC problem, built the chapter's way (Code 39.6.1) from scratch, and solved."""
    import cvxpy as cp

    h, dt = cfg.horizon_steps, cfg.dt_s
    taus = np.array([cfg.fc_tau_xy_s, cfg.fc_tau_xy_s, cfg.fc_tau_z_s])
    av = np.exp(-dt / taus)
    umax = np.array([cfg.max_speed_xy_m_s, cfg.max_speed_xy_m_s, cfg.max_speed_z_m_s])
    p = cp.Variable((3, h + 1))
    v = cp.Variable((3, h + 1))
    u = cp.Variable((3, h))
    cost = 0
    cons = [p[:, 0] == inst.pos, v[:, 0] == inst.vel]
    for t in range(h):
        cons += [v[:, t + 1] == cp.multiply(av, v[:, t]) + cp.multiply(1 - av, u[:, t])]
        cons += [p[:, t + 1] == p[:, t] + cp.multiply(taus * (1 - av), v[:, t])
                 + cp.multiply(dt - taus * (1 - av), u[:, t])]
        cons += [cp.abs(u[:, t]) <= umax]
        cons += [cp.abs(v[:, t + 1] - v[:, t]) <= cfg.max_accel_m_s2 * dt]
        cons += [-p[2, t + 1] >= cfg.min_altitude_m, -p[2, t + 1] <= cfg.max_altitude_m]
        cost += cfg.tracking_weight * cp.sum_squares(p[:, t + 1] - inst.ref[t])
        for xj, dij in zip(inst.plans, inst.offs):
            cost += cfg.formation_weight_rho * cp.sum_squares((p[:, t + 1] - xj[t]) - dij)
        prev = inst.last_cmd if t == 0 else u[:, t - 1]
        cost += cfg.smoothness_weight * cp.sum_squares(u[:, t] - prev)
        cost += cfg.effort_weight * cp.sum_squares(u[:, t])
    prob = cp.Problem(cp.Minimize(cost), cons)
    prob.solve()
    return u.value[:, 0], float(prob.value), prob.solver_stats.solver_name


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs), q)) if xs else math.nan


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="few ticks, for a smoke test")
    ap.add_argument("--ticks", type=int, default=None, help="closed-loop ticks per case")
    ap.add_argument("--cvxpy-ticks", type=int, default=None, help="cvxpy baseline ticks")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--rt", action="store_true", help="SCHED_FIFO priority 10 for this process, if permitted")
    args = ap.parse_args(argv)
    scheduling = "SCHED_OTHER"
    if args.rt:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
            scheduling = "SCHED_FIFO 10"
        except (OSError, AttributeError) as exc:
            scheduling = f"SCHED_OTHER (SCHED_FIFO refused: {exc})"
    ticks_target = args.ticks or (60 if args.quick else 3000)  # timed drone-ticks per case (approx.)
    cvx_ticks = args.cvxpy_ticks or (3 if args.quick else 40)

    cases = []
    ref_case: CaseResult | None = None
    grid = [(h, k, None) for h in HORIZONS for k in NEIGHBOURS] + [(20, 6, 0), (20, 6, 10)]
    for h, k, avoid in grid:
            ticks = WARMUP_TICKS + max(30, ticks_target // (k + 1))
            rec = max(1, (ticks - 25) // cvx_ticks) if (h == 20 and k == 6 and avoid is None) else 0
            r = simulate(h, k, ticks, args.seed, record_every=rec, avoid=avoid)
            if h == 20 and k == 6 and avoid is None:
                ref_case = r
            overhead = [m - s for m, s in zip(r.mpc_us, r.solve_us)]
            cases.append({
                "horizon": h, "neighbours": k, "samples": len(r.tick_us),
                # None: no avoidance rows; n: the MPC as shipped, round its k neighbours and n more drones
                "avoidance_only_neighbours": avoid,
                "avoid_rows_p50": _pct(r.avoid_rows, 50), "avoid_rows_max": max(r.avoid_rows),
                "p50_us": _pct(r.tick_us, 50), "p99_us": _pct(r.tick_us, 99), "max_us": max(r.tick_us),
                "cpu_p50_us": _pct(r.tick_cpu_us, 50), "cpu_p99_us": _pct(r.tick_cpu_us, 99),
                "warmup_max_us": max(r.warmup_us),
                "preempted_ticks": int(sum(w - c > 200.0 for w, c in zip(r.tick_us, r.tick_cpu_us))),
                "solve_only_p50_us": _pct(r.solve_us, 50), "solve_only_p99_us": _pct(r.solve_us, 99),
                "filter_p50_us": _pct(r.filter_us, 50), "filter_p99_us": _pct(r.filter_us, 99),
                "mpc_p50_us": _pct(r.mpc_us, 50), "mpc_p99_us": _pct(r.mpc_us, 99),
                "mpc_overhead_p50_us": _pct(overhead, 50), "mpc_overhead_p99_us": _pct(overhead, 99),
                "iterations_p50": _pct(r.iterations, 50), "iterations_p99": _pct(r.iterations, 99),
                "sources": r.sources, "min_separation_m": r.min_sep_m,
                "min_separation_to_avoidance_only_m": r.min_sep_to_ring_m if avoid else None,
            })
    assert ref_case is not None
    step_cases = []
    for extra in (0, 10):  # the agent's whole control step, H = 20, 6 formation neighbours
        r = simulate_control_step(6, WARMUP_TICKS + max(30, ticks_target // 7), args.seed, extra)
        step_cases.append(_step_case(STEP_HORIZON, 6, extra, r))
    cfg20 = MpcConfig(horizon_steps=20)
    filt = _load_filter(cfg20)
    cvx_us: list[float] = []
    cost_rel: list[float] = []
    solver_name = ""
    for inst in ref_case.instances[:cvx_ticks]:
        t0 = time.perf_counter()
        cmd, cost, solver_name = chapter_cvxpy_tick(cfg20, inst)
        if filt is not None:
            filt.filter(inst.pos, inst.vel, cmd, list(range(1, 7)), inst.nb_pos, inst.nb_vel, np.full(6, 0.05))
        cvx_us.append((time.perf_counter() - t0) * 1e6)
        if math.isfinite(inst.mpc_cost):
            cost_rel.append(abs(cost - inst.mpc_cost) / max(1.0, abs(cost)))
    mpc_p50 = next(c["p50_us"] for c in cases if c["horizon"] == 20 and c["neighbours"] == 6
                   and c["avoidance_only_neighbours"] is None)
    cvx_p50 = _pct(cvx_us, 50)
    result = {
        "cases": cases,
        "control_step_cases": step_cases,
        "speedup_vs_cvxpy": cvx_p50 / mpc_p50,
        "cvxpy_p50_us": cvx_p50,
        "cvxpy_p99_us": _pct(cvx_us, 99),
        "cvxpy_samples": len(cvx_us),
        "cvxpy_solver": solver_name,
        "cvxpy_vs_mpc_cost_rel_diff_max": max(cost_rel) if cost_rel else None,
        "filter": "cbf" if filt is not None else None,
        "quick": bool(args.quick),
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(),
                    "loadavg_1m": os.getloadavg()[0]},
        "warmup_ticks_excluded_per_drone": WARMUP_TICKS,
        "scheduling": scheduling,
        "note": ("wall-clock per tick (perf_counter) on a shared 2-core machine loaded by other builds: "
                 "pessimistic; cpu_* is the thread's CPU time for the same ticks (immune to preemption)"),
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
