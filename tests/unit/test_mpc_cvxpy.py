"""The OSQP MPC against an independent cvxpy formulation of the same problem (the chapter's
Code 39.6.1 generalised to 3D, the flight controller's lag, acceleration and altitude limits).

The reference is written here from the equations in docs/control.md, not from the MPC's
matrices: states p, v as cvxpy variables, the model from scipy's matrix exponential, the cost
term by term. Tolerances: cost |J_mpc - J_ref| <= 1e-3 * max(1, |J_ref|) (relative, with an
absolute floor of 1e-3 for near-zero costs); constraints of the MPC's plan, re-simulated here,
satisfied to 1e-4.
"""

from __future__ import annotations

import functools

import cvxpy as cp
import numpy as np
import pytest
import scipy.linalg

from agent.control.mpc import DistributedMpc, MpcConfig

N_INSTANCES = 240
TOL_CONS = 1e-4


@functools.lru_cache(maxsize=None)
def _zoh(tau: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    m = np.zeros((3, 3))
    m[0, 1] = 1.0
    m[1, 1] = -1.0 / tau
    m[1, 2] = 1.0 / tau
    e = scipy.linalg.expm(m * dt)
    return e[:2, :2], e[:2, 2]


def _axes(cfg: MpcConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-axis (north, east, down) ZOH coefficients: p+ = p + c_pv v + c_pu u, v+ = c_vv v + c_vu u."""
    mats = [_zoh(t, cfg.dt_s) for t in (cfg.fc_tau_xy_s, cfg.fc_tau_xy_s, cfg.fc_tau_z_s)]
    return (np.array([a[0, 1] for a, _ in mats]), np.array([b[0] for _, b in mats]),
            np.array([a[1, 1] for a, _ in mats]), np.array([b[1] for _, b in mats]))


def _reference_solve(cfg: MpcConfig, inst: dict) -> tuple[float, np.ndarray] | None:
    """Optimal cost and inputs of the hard-constrained problem; None if it is infeasible."""
    h = cfg.horizon_steps
    c_pv, c_pu, c_vv, c_vu = _axes(cfg)
    umax = np.array([cfg.max_speed_xy_m_s, cfg.max_speed_xy_m_s, cfg.max_speed_z_m_s])
    p = cp.Variable((3, h + 1))
    v = cp.Variable((3, h + 1))
    u = cp.Variable((3, h))
    cons = [
        p[:, 0] == inst["pos"],
        v[:, 0] == inst["vel"],
        v[:, 1:] == cp.multiply(c_vv[:, None], v[:, :-1]) + cp.multiply(c_vu[:, None], u),
        p[:, 1:] == p[:, :-1] + cp.multiply(c_pv[:, None], v[:, :-1]) + cp.multiply(c_pu[:, None], u),
        cp.abs(u) <= np.repeat(umax[:, None], h, axis=1),
        cp.abs(v[:, 1:] - v[:, :-1]) <= cfg.max_accel_m_s2 * cfg.dt_s,
        -p[2, 1:] >= cfg.min_altitude_m,
        -p[2, 1:] <= cfg.max_altitude_m,
    ]
    cost = cfg.tracking_weight * cp.sum_squares(p[:, 1:] - inst["ref"].T)
    for xj, dij, wj in zip(inst["plans"], inst["offs"], inst["weights"]):
        cost += cfg.formation_weight_rho * wj * cp.sum_squares(p[:, 1:] - xj.T - dij[:, None])
    previous = cp.hstack([inst["last"][:, None], u[:, :-1]])
    cost += cfg.smoothness_weight * cp.sum_squares(u - previous)
    cost += cfg.effort_weight * cp.sum_squares(u)
    prob = cp.Problem(cp.Minimize(cost), cons)
    prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    if prob.status == cp.INFEASIBLE:
        return None
    assert prob.status == cp.OPTIMAL, prob.status
    return float(prob.value), np.asarray(u.value).T


def _cost(cfg: MpcConfig, inst: dict, u: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """The objective of an input sequence, by plain simulation (third, independent evaluation)."""
    c_pv, c_pu, c_vv, c_vu = _axes(cfg)
    p, v = inst["pos"].copy(), inst["vel"].copy()
    pos, vel = [], []
    j = 0.0
    prev = inst["last"]
    for t in range(cfg.horizon_steps):
        p, v = p + c_pv * v + c_pu * u[t], c_vv * v + c_vu * u[t]
        pos.append(p)
        vel.append(v)
        j += cfg.tracking_weight * np.sum((p - inst["ref"][t]) ** 2)
        for xj, dij, wj in zip(inst["plans"], inst["offs"], inst["weights"]):
            j += cfg.formation_weight_rho * wj * np.sum(((p - xj[t]) - dij) ** 2)
        j += cfg.smoothness_weight * np.sum((u[t] - prev) ** 2) + cfg.effort_weight * np.sum(u[t] ** 2)
        prev = u[t]
    return float(j), np.array(pos), np.array(vel)


def _instance(rng: np.random.Generator) -> tuple[MpcConfig, dict]:
    h = int(rng.choice([5, 10, 20]))
    cfg = MpcConfig(
        horizon_steps=h,
        dt_s=float(rng.choice([0.02, 0.05, 0.1])),
        tracking_weight=float(rng.uniform(0.1, 3.0)),
        formation_weight_rho=float(rng.uniform(0.0, 3.0)),
        smoothness_weight=float(rng.uniform(0.0, 1.0)),
        effort_weight=float(rng.uniform(0.001, 0.1)),
        max_speed_xy_m_s=float(rng.uniform(2.0, 8.0)),
        max_speed_z_m_s=float(rng.uniform(1.0, 3.0)),
        max_accel_m_s2=float(rng.uniform(1.0, 6.0)),
        min_altitude_m=float(rng.uniform(0.5, 3.0)),
        max_altitude_m=float(rng.uniform(20.0, 60.0)),
        fc_tau_xy_s=float(rng.uniform(0.2, 0.8)),
        fc_tau_z_s=float(rng.uniform(0.1, 0.5)),
        max_iter=200000, time_limit_s=30.0, eps_abs=1e-6, eps_rel=1e-6,
    )
    umax = np.array([cfg.max_speed_xy_m_s, cfg.max_speed_xy_m_s, cfg.max_speed_z_m_s])
    alt = rng.uniform(cfg.min_altitude_m + 6.0, cfg.max_altitude_m - 6.0)
    pos = np.array([rng.uniform(-50, 50), rng.uniform(-50, 50), -alt])
    vel = rng.uniform(-0.7, 0.7, 3) * umax
    vel[2] *= 0.5  # keeps every altitude bound reachable, so the hard problem is feasible
    kind = rng.integers(3)
    if kind == 0:  # near: mostly unconstrained
        ref = pos + rng.normal(scale=1.0, size=(h, 3))
    elif kind == 1:  # far: speed and acceleration limits active
        ref = np.repeat((pos + rng.normal(scale=30.0, size=3))[None], h, axis=0)
    else:  # just above the floor / below the ceiling, pulled through it: altitude limits active
        floor = bool(rng.integers(2))
        margin = rng.uniform(0.1, 1.0)
        pos[2] = -(cfg.min_altitude_m + margin) if floor else -(cfg.max_altitude_m - margin)
        vel[2] = rng.uniform(0.0, 0.6) * (1.0 if floor else -1.0)  # moving toward the limit
        target_alt = -5.0 if floor else cfg.max_altitude_m + 20.0
        ref = np.repeat(np.array([pos[0], pos[1], -target_alt])[None], h, axis=0)
    k = int(rng.integers(0, 8))
    inst = {
        "pos": pos, "vel": vel, "ref": ref,
        "plans": pos + rng.normal(scale=4.0, size=(k, h, 3)),
        "offs": rng.normal(scale=2.0, size=(k, 3)),
        "weights": rng.uniform(0.0, 2.0, k),
        "last": np.clip(vel + rng.normal(scale=0.5, size=3), -umax, umax),
    }
    return cfg, inst


@pytest.mark.timeout(900)
def test_osqp_mpc_matches_an_independent_cvxpy_formulation() -> None:
    rng = np.random.default_rng(20261213)
    worst_cost = 0.0
    worst_cons = 0.0
    active = {"speed": 0, "accel": 0, "altitude": 0}
    relaxed = 0
    for _ in range(N_INSTANCES):
        cfg, inst = _instance(rng)
        mpc = DistributedMpc(cfg)
        res = mpc.solve(inst["pos"], inst["vel"], inst["ref"], inst["plans"], inst["offs"],
                        inst["weights"], inst["last"])
        assert res.source == "mpc" and res.converged, res.status
        ref_sol = _reference_solve(cfg, inst)
        if res.bounds_relaxed:
            # The MPC moved an altitude/accel bound only because the limits were unreachable:
            # the independent formulation must agree that the hard problem is infeasible.
            assert ref_sol is None
            relaxed += 1
            continue
        assert ref_sol is not None, "hard problem infeasible but the MPC did not notice"
        j_ref, _ = ref_sol
        j_sim, pos, vel = _cost(cfg, inst, res.plan_cmd_ned_m_s)
        scale = max(1.0, abs(j_ref))
        assert abs(res.cost - j_ref) <= 1e-3 * scale
        assert abs(j_sim - j_ref) <= 1e-3 * scale  # the plan actually achieves that cost
        assert j_sim >= j_ref - 1e-6 * scale  # and the reference really is the optimum
        worst_cost = max(worst_cost, abs(res.cost - j_ref) / scale)
        # Constraints, on the plan re-simulated here from the commands.
        umax = np.array([cfg.max_speed_xy_m_s, cfg.max_speed_xy_m_s, cfg.max_speed_z_m_s])
        u = res.plan_cmd_ned_m_s
        dv = np.abs(np.diff(np.vstack([inst["vel"], vel]), axis=0)) - cfg.max_accel_m_s2 * cfg.dt_s
        viol = max(
            float(np.max(np.abs(u) - umax)),
            float(np.max(dv)),
            float(np.max(cfg.min_altitude_m + pos[:, 2])),   # altitude -z >= floor
            float(np.max(-pos[:, 2] - cfg.max_altitude_m)),  # altitude <= ceiling
        )
        assert viol <= TOL_CONS
        active["speed"] += bool(np.max(np.abs(u) - umax) > -1e-6)
        active["accel"] += bool(np.max(dv) > -1e-5)
        alt_slack = min(float(np.min(-pos[:, 2] - cfg.min_altitude_m)), float(np.min(cfg.max_altitude_m + pos[:, 2])))
        active["altitude"] += bool(alt_slack < 1e-5)
        worst_cons = max(worst_cons, viol)
        assert np.allclose(res.plan_pos_ned_m, pos, atol=1e-8)
    print(f"worst relative cost gap {worst_cost:.2e}, worst constraint violation {worst_cons:.2e}, "
          f"instances with active limits {active}, relaxed (infeasible) {relaxed}")
    assert relaxed < N_INSTANCES // 10
    # The instances must exercise every constraint family, or the comparison proves little.
    assert all(n >= N_INSTANCES // 10 for n in active.values()), active


def test_bounds_are_relaxed_exactly_when_the_hard_problem_is_infeasible() -> None:
    """Overspeed and altitude-limit approaches: the repair triggers iff cvxpy finds no solution."""
    rng = np.random.default_rng(77)
    seen = {True: 0, False: 0}
    for _ in range(40):
        cfg, inst = _instance(rng)
        floor = bool(rng.integers(2))
        umax_z = cfg.max_speed_z_m_s
        margin = rng.uniform(0.05, 1.5)
        inst["pos"][2] = -(cfg.min_altitude_m + margin) if floor else -(cfg.max_altitude_m - margin)
        inst["vel"][2] = rng.uniform(0.0, 1.5 * umax_z) * (1.0 if floor else -1.0)
        if rng.integers(3) == 0:  # sometimes also a horizontal overspeed (a gust)
            inst["vel"][0] = rng.uniform(1.0, 2.0) * cfg.max_speed_xy_m_s
        res = DistributedMpc(cfg).solve(inst["pos"], inst["vel"], inst["ref"], inst["plans"],
                                        inst["offs"], inst["weights"], inst["last"])
        assert res.source == "mpc"
        infeasible = _reference_solve(cfg, inst) is None
        assert res.bounds_relaxed == infeasible
        seen[infeasible] += 1
    assert seen[True] >= 5 and seen[False] >= 5, seen
