"""Safety filter: exact solver vs OSQP / scipy, barrier conditions from first principles, certificate."""

from __future__ import annotations

import math

import numpy as np
import osqp
import pytest
import scipy.sparse as sp
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog

from agent.control._active_set import lp3, minimax
from agent.control.safety import SafetyConfig, SafetyFilter, make_safety_filter

KINDS = ("cbf", "orca")


# ----------------------------------------------------------------------------- references
def osqp_project(target: np.ndarray, normals: np.ndarray, lower: np.ndarray) -> tuple[np.ndarray, str]:
    """min |u - target|^2  s.t.  normals @ u >= lower, solved by OSQP to high accuracy."""
    prob = osqp.OSQP()
    prob.setup(sp.eye(3, format="csc"), -np.asarray(target, float), sp.csc_matrix(normals),
               np.asarray(lower, float), np.full(len(lower), np.inf), eps_abs=1e-8, eps_rel=1e-8,
               eps_prim_inf=1e-7, polishing=True, polish_refine_iter=10, max_iter=50000, verbose=False)
    res = prob.solve(raise_error=False)
    if res.info.status == "solved" and res.info.status_polish == 1:
        return res.x, "solved"
    if "infeasible" in res.info.status:
        return res.x, res.info.status
    # polish failed (e.g. two parallel rows with almost equal offsets): iterate further, and as a
    # last resort use an interior-point reference (Clarabel via cvxpy) rather than pass silently
    prob.update_settings(eps_abs=1e-10, eps_rel=1e-10, max_iter=400000)
    res = prob.solve(raise_error=False)
    if res.info.status == "solved":
        return res.x, "solved"
    import cvxpy as cp

    u = cp.Variable(3)
    pr = cp.Problem(cp.Minimize(cp.sum_squares(u - target)), [normals @ u >= lower])
    pr.solve(solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    return np.asarray(u.value), "solved" if pr.status == "optimal" else pr.status


def lp_minimax(normals: np.ndarray, lower: np.ndarray, n_hard: int) -> float:
    """min_u max_k>=n_hard (lower_k - n_k.u)  s.t. hard rows exact (scipy HiGHS)."""
    m = len(lower)
    c = np.array([0.0, 0.0, 0.0, 1.0])
    a_ub = np.zeros((m, 4))
    b_ub = np.zeros(m)
    a_ub[:, :3] = -normals
    b_ub[:] = -lower
    a_ub[n_hard:, 3] = -1.0                       # lower - n.u <= t
    res = linprog(c, A_ub=a_ub, b_ub=b_ub, bounds=[(None, None)] * 4, method="highs")
    assert res.status == 0, res.message
    return float(res.x[3])


def random_unit(rng: np.random.Generator, m: int) -> np.ndarray:
    x = rng.standard_normal((m, 3))
    return x / np.linalg.norm(x, axis=1, keepdims=True)


BOX_ROWS = np.vstack([np.eye(3), -np.eye(3)])  # |u_i| <= 5 as n.u >= -5


# ----------------------------------------------------------------------------- raw solver
def test_solver_matches_osqp_on_random_feasible_instances() -> None:
    rng = np.random.default_rng(11)
    worst = 0.0
    for _ in range(300):
        m = int(rng.integers(1, 25))
        nrm = random_unit(rng, m)
        x0 = rng.uniform(-3, 3, 3)
        low = nrm @ x0 - rng.uniform(0.0, 2.0, m)           # x0 feasible: instance feasible
        normals = np.vstack([BOX_ROWS, nrm])
        lower = np.concatenate([np.full(6, -5.0), low])
        target = rng.uniform(-8, 8, 3)
        rows = [tuple(r) + (b,) for r, b in zip(normals.tolist(), lower.tolist())]
        mine, fail = lp3(rows, 10.0, tuple(target))
        assert fail == len(lower)
        ref, status = osqp_project(target, normals, lower)
        assert status == "solved"
        worst = max(worst, float(np.abs(np.array(mine) - ref).max()))
        assert (normals @ np.array(mine) - lower).min() >= -1e-9
    assert worst <= 1e-6, worst


def test_solver_reports_infeasible_and_minimax_is_optimal() -> None:
    rng = np.random.default_rng(5)
    for _ in range(200):
        m = int(rng.integers(2, 12))
        nrm = random_unit(rng, m)
        low = rng.uniform(0.5, 4.0, m)                       # n.u >= b > 0 for spread normals
        nrm[1] = -nrm[0]                                     # opposite pair with a gap: infeasible
        low[1] = -low[0] + rng.uniform(0.1, 2.0)
        normals = np.vstack([BOX_ROWS, nrm])
        lower = np.concatenate([np.full(6, -5.0), low])
        rows = [tuple(r) + (b,) for r, b in zip(normals.tolist(), lower)]
        res, fail = lp3(rows, 10.0, tuple(rng.uniform(-3, 3, 3)))
        assert fail < len(rows)
        _, status = osqp_project(np.zeros(3), normals, lower)
        assert "infeasible" in status
        brake = np.array(minimax(rows, 6, max(fail, 6), 10.0, res))
        assert (BOX_ROWS @ brake).min() >= -5.0 - 1e-9        # hard rows kept exactly
        worst = float((low - nrm @ brake).max())
        assert worst <= lp_minimax(normals, lower, 6) + 1e-6


# ----------------------------------------------------------------------------- filter strategies
def _finite(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


vec = lambda lo, hi: st.tuples(_finite(lo, hi), _finite(lo, hi), _finite(lo, hi)).map(np.array)


@st.composite
def scene(draw: st.DrawFn, max_k: int = 12) -> dict:
    k = draw(st.integers(0, max_k))
    own_p = draw(vec(-6, 6)) + np.array([0.0, 0.0, -8.0])
    nb_p = np.array([draw(vec(-9, 9)) for _ in range(k)]).reshape(k, 3) + np.array([0.0, 0.0, -8.0])
    return dict(
        pos=own_p, vel=draw(vec(-4, 4)) * np.array([1, 1, 0.4]), des=draw(vec(-7, 7)),
        ids=list(range(10, 10 + k)), nb_pos=nb_p,
        nb_vel=np.array([draw(vec(-4, 4)) for _ in range(k)]).reshape(k, 3),
        nb_age=np.array([draw(_finite(0.0, 0.3)) for _ in range(k)]),
    )


def _call(f: SafetyFilter, s: dict):
    return f.filter(s["pos"], s["vel"], s["des"], s["ids"], s["nb_pos"], s["nb_vel"], s["nb_age"])


def _independent_barriers(cfg: SafetyConfig, s: dict) -> tuple[np.ndarray, np.ndarray]:
    """h_ij and clearance from the documented formulas, written independently of the filter."""
    tau = np.array([cfg.fc_tau_s, cfg.fc_tau_s, cfg.fc_tau_s if cfg.fc_tau_z_s is None else cfg.fc_tau_z_s])
    h, clear = [], []
    qi = s["pos"] + tau * s["vel"]
    for pj, vj, age in zip(s["nb_pos"], s["nb_vel"], s["nb_age"]):
        qj = pj + tau * vj
        lag = math.sqrt(float(np.sum((tau * (s["vel"] - vj)) ** 2)) + cfg.lag_margin_floor_m ** 2)
        d = cfg.safety_distance_m + lag + age * cfg.neighbour_max_speed_m_s
        dist = float(np.linalg.norm(qi - qj))
        h.append(dist * dist - d * d)
        clear.append(dist - d)
    return np.array(h), np.array(clear)


# ----------------------------------------------------------------------------- properties
@pytest.mark.parametrize("kind,accel", [("cbf", None), ("orca", None), ("cbf", 5.0)])
@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(s=scene())
def test_output_satisfies_every_row_and_bound_and_certificate_is_consistent(kind: str, accel: float | None,
                                                                           s: dict) -> None:
    cfg = SafetyConfig(kind=kind, fc_tau_z_s=0.25, geofence_ned_m=((-20, 20), (-20, 20), (-30, 0)),
                       fc_max_accel_xy_m_s2=accel, fc_max_accel_z_m_s2=accel)
    f = make_safety_filter(cfg)
    res = _call(f, s)
    u = res.vel_ned_m_s
    c = res.certificate
    assert u.shape == (3,) and np.isfinite(u).all()
    # hard limits hold always, feasible or braking
    assert abs(u[2]) <= cfg.max_speed_z_m_s + 1e-9
    assert math.hypot(u[0], u[1]) <= cfg.max_speed_xy_m_s + 1e-9
    cons = f.constraints(s["pos"], s["vel"], s["des"], s["ids"], s["nb_pos"], s["nb_vel"], s["nb_age"])
    if accel is not None:
        # the accel box is dropped for the tick iff it cannot meet the speed polytope (|v| too big)
        hard_ok = linprog(np.zeros(3), A_ub=-cons.normals[:cons.n_hard], b_ub=-cons.lower[:cons.n_hard],
                          bounds=[(None, None)] * 3, method="highs").status == 0
        if not hard_ok:
            keep = [i for i, nm in enumerate(cons.names) if nm != "accel"]
            cons = type(cons)(cons.normals[keep], cons.lower[keep], tuple(cons.names[i] for i in keep),
                              10, cons.target_ned_m_s, cons.degenerate)
    slack = cons.normals @ u - cons.lower
    if c.feasible:
        assert slack.min() >= -1e-9
        ref, status = osqp_project(cons.target_ned_m_s, cons.normals, cons.lower)
        assert status == "solved"
        assert np.abs(ref - u).max() <= 1e-6
    else:
        assert c.braking
    assert c.braking == (not c.feasible)
    # certificate fields against independent computations
    assert c.correction_m_s == pytest.approx(float(np.linalg.norm(u - s["des"])), abs=1e-12)
    h, clear = _independent_barriers(cfg, s)
    assert [i for i, _ in c.clearances_m] == s["ids"]
    np.testing.assert_allclose([x for _, x in c.clearances_m], clear, atol=1e-9)
    qd = s["pos"][2] + 0.25 * s["vel"][2]
    box_h = [-qd - 1.0] + [x for ax in range(3) for x in
                           ((s["pos"][ax] + (0.5 if ax < 2 else 0.25) * s["vel"][ax]) - (-20, -20, -30)[ax],
                            (20, 20, 0)[ax] - (s["pos"][ax] + (0.5 if ax < 2 else 0.25) * s["vel"][ax]))]
    assert c.min_barrier == pytest.approx(min(list(h) + box_h), abs=1e-9)
    # each reported active constraint has (near) zero slack, and each tight row is reported
    tight = {cons.names[i] for i in np.flatnonzero(slack <= 1e-7)}
    assert set(c.active) == tight


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n=st.integers(2, 5), data=st.data())
def test_reciprocal_cbf_keeps_true_barrier_rate_for_the_lagging_vehicle(n: int, data: st.DataObject) -> None:
    """Every drone filters with the same (fresh) data; then along the *true* lag dynamics
    p' = v, v' = (u - v)/tau, each pair's barrier H = |q_ij|^2 - D(v_ij)^2 obeys H' >= -gamma H."""
    cfg = SafetyConfig(fc_tau_z_s=0.25, min_altitude_m=None, neighbour_max_speed_m_s=0.0)
    tau = np.array([0.5, 0.5, 0.25])
    f = make_safety_filter(cfg)
    p = np.array([data.draw(vec(-6, 6)) for _ in range(n)])
    v = np.array([data.draw(vec(-4, 4)) for _ in range(n)])
    ud = np.array([data.draw(vec(-6, 6)) for _ in range(n)])
    u = np.zeros((n, 3))
    for i in range(n):
        nb = [j for j in range(n) if j != i]
        r = f.filter(p[i], v[i], ud[i], nb, p[nb], v[nb], np.zeros(n - 1))
        if not r.certificate.feasible:
            return                                   # the guarantee is stated for feasible ticks
        u[i] = r.vel_ned_m_s

    def barrier(pp: np.ndarray, vv: np.ndarray, i: int, j: int) -> float:
        q = (pp[i] + tau * vv[i]) - (pp[j] + tau * vv[j])
        d = cfg.safety_distance_m + math.sqrt(float(np.sum((tau * (vv[i] - vv[j])) ** 2)) + 0.25)
        return float(q @ q) - d * d

    dt = 1e-6
    pdot, vdot = v, (u - v) / tau
    for i in range(n):
        for j in range(i + 1, n):
            hp = barrier(p + dt * pdot, v + dt * vdot, i, j)
            hm = barrier(p - dt * pdot, v - dt * vdot, i, j)
            rate = (hp - hm) / (2 * dt)
            h0 = barrier(p, v, i, j)
            assert rate >= -cfg.cbf_rate_1_s * h0 - 1e-4 * (1 + abs(h0)), (i, j, rate, h0)


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(pi=vec(-5, 5), pj=vec(-5, 5), vi=vec(-4, 4), vj=vec(-4, 4), di=vec(-5, 5), dj=vec(-5, 5))
def test_orca_pair_is_collision_free_over_the_horizon(pi, pj, vi, vj, di, dj) -> None:
    """ORCA's theorem: if both pick velocities in their half-spaces, the lead points stay at least
    the combined radius apart for the whole time horizon."""
    cfg = SafetyConfig(kind="orca", fc_tau_s=0.0, min_altitude_m=None, lag_margin_floor_m=1e-6,
                       neighbour_max_speed_m_s=0.0)
    f = make_safety_filter(cfg)
    if np.linalg.norm(pi - pj) <= cfg.safety_distance_m + 1e-3:
        return
    ri = f.filter(pi, vi, di, [1], pj[None], vj[None], [0.0])
    rj = f.filter(pj, vj, dj, [0], pi[None], vi[None], [0.0])
    if not (ri.certificate.feasible and rj.certificate.feasible):
        return
    r0 = pi - pj
    w = ri.vel_ned_m_s - rj.vel_ned_m_s
    t = np.clip(-(r0 @ w) / max(float(w @ w), 1e-12), 0.0, cfg.orca_time_horizon_s)
    assert np.linalg.norm(r0 + t * w) >= cfg.safety_distance_m - 1e-6


# ----------------------------------------------------------------------------- specific cases
@pytest.mark.parametrize("kind", KINDS)
def test_infeasible_squeeze_brakes_with_the_best_minimax_command(kind: str) -> None:
    cfg = SafetyConfig(kind=kind, min_altitude_m=None)
    f = make_safety_filter(cfg)
    # already overlapping neighbours on both sides (and above/below): no velocity can satisfy all
    nb = np.array([[1.0, 0, -10], [-1.0, 0, -10], [0, 1.0, -10], [0, -1.0, -10], [0, 0, -11], [0, 0, -9]])
    r = f.filter([0, 0, -10.0], [0, 0, 0], [3, 0, 0], list(range(6)), nb, np.zeros((6, 3)), np.zeros(6))
    c = r.certificate
    assert not c.feasible and c.braking
    assert np.isfinite(r.vel_ned_m_s).all()
    assert c.min_barrier < 0
    cons = f.constraints([0, 0, -10.0], [0, 0, 0], [3, 0, 0], list(range(6)), nb, np.zeros((6, 3)), np.zeros(6))
    soft = slice(cons.n_hard, None)
    worst = float((cons.lower[soft] - cons.normals[soft] @ r.vel_ned_m_s).max())
    assert worst <= lp_minimax(cons.normals, cons.lower, cons.n_hard) + 1e-6


@pytest.mark.parametrize("kind", KINDS)
def test_degenerate_inputs_give_finite_commands(kind: str) -> None:
    f = make_safety_filter(SafetyConfig(kind=kind))
    z = np.zeros((0, 3))
    r = f.filter([0, 0, -5], [0, 0, 0], [0, 0, 0], [], z, z, np.zeros(0))        # k = 0, zero request
    assert np.array_equal(r.vel_ned_m_s, np.zeros(3)) and r.certificate.feasible
    assert r.certificate.min_barrier == pytest.approx(4.0)                         # floor only
    r = f.filter([0, 0, -5], [1, 0, 0], [2, 0, 0], [7], [[0, 0, -5]], [[1, 0, 0]], [0.0])  # coincident
    assert np.isfinite(r.vel_ned_m_s).all() and r.certificate.braking
    r = f.filter([0, 0, -5], [0, 0, 0], [0, 0, 0], [7], [[0, 0, -5]], [[0, 0, 0]], [0.0])
    assert np.isfinite(r.vel_ned_m_s).all() and r.certificate.braking
    r = f.filter([0, 0, -5], [0, 0, 0], [np.nan, 1, 0], [], z, z, np.zeros(0))     # NaN request: hold
    assert np.array_equal(r.vel_ned_m_s, np.zeros(3))
    no_floor = make_safety_filter(SafetyConfig(kind=kind, min_altitude_m=None))
    assert no_floor.filter([0, 0, 0], [0, 0, 0], [0, 0, 0], [], z, z, []).certificate.min_barrier == math.inf


def test_bad_inputs_raise_clear_errors() -> None:
    f = make_safety_filter(SafetyConfig())
    with pytest.raises(ValueError, match="pos_ned_m"):
        f.filter([0, 0], [0, 0, 0], [0, 0, 0], [], np.zeros((0, 3)), np.zeros((0, 3)), [])
    with pytest.raises(ValueError, match="finite"):
        f.filter([0, np.nan, 0], [0, 0, 0], [0, 0, 0], [], np.zeros((0, 3)), np.zeros((0, 3)), [])
    with pytest.raises(ValueError, match="neighbour arrays"):
        f.filter([0, 0, 0], [0, 0, 0], [0, 0, 0], [1, 2], np.zeros((1, 3)), np.zeros((2, 3)), [0, 0])
    with pytest.raises(ValueError, match="finite"):
        f.filter([0, 0, 0], [0, 0, 0], [0, 0, 0], [1], [[np.inf, 0, 0]], [[0, 0, 0]], [0])


@pytest.mark.parametrize("kw", [dict(safety_distance_m=0.0), dict(kind="rvo"), dict(reciprocal_share=0.0),
                                dict(fc_tau_s=-1.0), dict(speed_polygon_sides=3),
                                dict(min_altitude_m=5.0, max_altitude_m=4.0),
                                dict(geofence_ned_m=((0, -1), (0, 1), (0, 1))),
                                dict(fc_max_accel_xy_m_s2=0.0), dict(cbf_rate_1_s=math.nan)])
def test_config_rejects_bad_values(kw: dict) -> None:
    with pytest.raises(ValueError):
        SafetyConfig(**kw)


def test_radius_grows_with_data_age_and_lag() -> None:
    cfg = SafetyConfig(fc_tau_s=0.5, lag_margin_floor_m=0.5, neighbour_max_speed_m_s=5.0)
    f = make_safety_filter(cfg)
    args = ([0, 0, -5], [0, 0, 0], [0, 0, 0], [3])
    fresh = f.filter(*args, [[10, 0, -5]], [[0, 0, 0]], [0.0]).certificate.clearances_m[0][1]
    stale = f.filter(*args, [[10, 0, -5]], [[0, 0, 0]], [0.4]).certificate.clearances_m[0][1]
    assert fresh - stale == pytest.approx(0.4 * 5.0)
    assert fresh == pytest.approx(10 - 2.0 - 0.5)
    # neighbour closing at 4 m/s: lead point 2 m closer and lag margin sqrt(2^2 + 0.5^2)
    moving = f.filter(*args, [[10, 0, -5]], [[-4, 0, 0]], [0.0]).certificate.clearances_m[0][1]
    assert moving == pytest.approx(8 - 2.0 - math.sqrt(4.0 + 0.25))


@pytest.mark.parametrize("kind", KINDS)
def test_symmetric_head_on_pair_turns_consistently_right(kind: str) -> None:
    f = make_safety_filter(SafetyConfig(kind=kind))
    a = f.filter([0, 0, -5], [2, 0, 0], [4, 0, 0], [1], [[6, 0, -5]], [[-2, 0, 0]], [0.0])
    b = f.filter([6, 0, -5], [-2, 0, 0], [-4, 0, 0], [0], [[0, 0, -5]], [[2, 0, 0]], [0.0])
    ua, ub = a.vel_ned_m_s, b.vel_ned_m_s
    np.testing.assert_allclose(ua, -ub, atol=1e-9)           # point symmetry is preserved
    assert ua[1] > 0.05                                        # heading north, veers east (right)
    assert ub[1] < -0.05
    # vertically stacked swap: sideways escape, opposite for the two drones
    a = f.filter([0, 0, -8], [0, 0, 0], [0, 0, -2], [1], [[0, 0, -11]], [[0, 0, 0]], [0.0])
    b = f.filter([0, 0, -11], [0, 0, 0], [0, 0, 2], [0], [[0, 0, -8]], [[0, 0, 0]], [0.0])
    np.testing.assert_allclose(a.vel_ned_m_s, -b.vel_ned_m_s * np.array([1, 1, 1]), atol=1e-9)
    assert abs(a.vel_ned_m_s[1]) > 0.05


@pytest.mark.parametrize("kind", KINDS)
def test_floor_ceiling_geofence_limit_the_command(kind: str) -> None:
    cfg = SafetyConfig(kind=kind, min_altitude_m=1.0, max_altitude_m=20.0, fc_tau_z_s=0.25,
                       geofence_ned_m=((-10, 10), (-10, 10), (-25, 0)))
    f = make_safety_filter(cfg)
    z = np.zeros((0, 3))
    r = f.filter([0, 0, -1.5], [0, 0, 0], [0, 0, 2.0], [], z, z, [])  # descending towards the floor
    assert r.vel_ned_m_s[2] == pytest.approx(cfg.cbf_rate_1_s * 0.5)
    assert r.certificate.active == ("floor",)
    r = f.filter([9.5, 0, -5], [0, 0, 0], [5.0, 0, 0], [], z, z, [])
    assert r.vel_ned_m_s[0] == pytest.approx(cfg.cbf_rate_1_s * 0.5)
    assert "geofence:n_max" in r.certificate.active
    r = f.filter([0, 0, -19.5], [0, 0, 0], [0, 0, -2.0], [], z, z, [])
    assert r.vel_ned_m_s[2] == pytest.approx(-cfg.cbf_rate_1_s * 0.5)
    assert r.certificate.active == ("ceiling",)


def test_free_flight_passes_the_request_and_clips_speed() -> None:
    f = make_safety_filter(SafetyConfig())
    z = np.zeros((0, 3))
    r = f.filter([0, 0, -5], [0, 0, 0], [1.0, -2.0, 0.5], [], z, z, [])
    np.testing.assert_array_equal(r.vel_ned_m_s, [1.0, -2.0, 0.5])
    assert r.certificate.active == () and r.certificate.correction_m_s == 0.0
    r = f.filter([0, 0, -5], [0, 0, 0], [9.0, 0.0, 3.0], [], z, z, [])
    np.testing.assert_allclose(r.vel_ned_m_s, [5.0, 0.0, 2.0], atol=1e-12)   # polygon vertex on north
    assert r.certificate.active == ("speed",)


def test_acceleration_box_keeps_the_fc_linear_and_is_dropped_when_it_conflicts() -> None:
    cfg = SafetyConfig(fc_max_accel_xy_m_s2=4.0, fc_max_accel_z_m_s2=4.0, fc_tau_z_s=0.25)
    f = make_safety_filter(cfg)
    z = np.zeros((0, 3))
    r = f.filter([0, 0, -5], [0, 0, 0], [5.0, 0, 0], [], z, z, [])
    assert r.vel_ned_m_s[0] == pytest.approx(0.5 * 4.0 / math.sqrt(2))         # tau * a / sqrt(2)
    assert r.certificate.active == ("accel",)
    r = f.filter([0, 0, -5], [9.0, 0, 0], [0.0, 0, 0], [], z, z, [])          # |v| way above the limit
    assert r.certificate.feasible and "accel" not in r.certificate.active
    np.testing.assert_allclose(r.vel_ned_m_s, np.zeros(3), atol=1e-12)


# ----------------------------------------------------------------------------- vs the numpy formulation
# The filter builds its rows and its tie-break on Python floats (a numpy call per 3-vector costs
# more than the arithmetic).  These references are the vectorised numpy formulation it replaced,
# kept here so the two can be checked against each other on random scenes.
def _reference_rows(cfg: SafetyConfig, s: dict) -> tuple[np.ndarray, list[str], int, bool, np.ndarray]:
    """(rows (m, 4): n . u >= b, names, n_hard, degenerate, q_i - q_j of each neighbour row)."""
    from agent.control.orca import orca_halfspaces

    tz = cfg.fc_tau_s if cfg.fc_tau_z_s is None else cfg.fc_tau_z_s
    tau = np.array([cfg.fc_tau_s, cfg.fc_tau_s, tz])
    m = cfg.speed_polygon_sides
    th = np.pi / m + 2.0 * np.pi * np.arange(m) / m
    r_in = cfg.max_speed_xy_m_s * np.cos(np.pi / m)
    blocks = [np.column_stack([-np.cos(th), -np.sin(th), np.zeros(m), np.full(m, -r_in)]),
              np.array([[0.0, 0.0, -1.0, -cfg.max_speed_z_m_s], [0.0, 0.0, 1.0, -cfg.max_speed_z_m_s]])]
    names = ["speed"] * (m + 2)
    p, v = np.asarray(s["pos"], float), np.asarray(s["vel"], float)
    if cfg.fc_max_accel_xy_m_s2 is not None or cfg.fc_max_accel_z_m_s2 is not None:
        axy, az = cfg.fc_max_accel_xy_m_s2, cfg.fc_max_accel_z_m_s2
        dxy = 1e6 if axy is None else cfg.fc_tau_s * axy / math.sqrt(2.0)
        dl = np.maximum([dxy, dxy, 1e6 if az is None else tz * az], 1e-3)
        eye = np.eye(3)
        blocks.append(np.column_stack([np.vstack([eye, -eye]), np.concatenate([v - dl, -v - dl])])
                      [[0, 3, 1, 4, 2, 5]])
        names += ["accel"] * 6
    n_hard = len(names)
    qi = p + tau * v
    degenerate = False
    rel = np.zeros((0, 3))
    k = len(s["ids"])
    if k:
        nbp, nbv = np.asarray(s["nb_pos"], float), np.asarray(s["nb_vel"], float)
        age = np.maximum(np.asarray(s["nb_age"], float), 0.0)
        r = qi - (nbp + tau * nbv)
        vr = v - nbv
        tv = tau * vr
        lag = np.sqrt((tv * tv).sum(1) + cfg.lag_margin_floor_m ** 2)
        d_eff = cfg.safety_distance_m + lag + age * cfg.neighbour_max_speed_m_s
        dist2 = (r * r).sum(1)
        h = dist2 - d_eff * d_eff
        if cfg.kind == "cbf":
            w = tv / lag[:, None]
            a = 2.0 * (r - d_eff[:, None] * w)
            rhs = -cfg.reciprocal_share * (cfg.cbf_rate_1_s * h + 2.0 * d_eff * (w * vr).sum(1))
            na = np.sqrt((a * a).sum(1))
            ok = na > 1e-9
            degenerate = bool((~ok & (rhs > 0.0)).any())
            safe = np.where(ok, na, 1.0)
            nb = np.column_stack([a / safe[:, None], rhs / safe])
        else:
            nrm, point, ok = orca_halfspaces(
                rel_pos=-r, rel_vel=vr, own_vel=v, radius=d_eff, dist2=dist2,
                time_horizon_s=cfg.orca_time_horizon_s, recovery_time_s=cfg.orca_recovery_time_s,
                share=cfg.reciprocal_share)
            degenerate = bool((~ok).any())
            nb = np.column_stack([nrm, (nrm * point).sum(1)])
        blocks.append(nb[ok])
        names += [f"neighbour:{s['ids'][j]}" for j in np.flatnonzero(ok)]
        rel = r[ok]
    box = []
    if cfg.min_altitude_m is not None:
        box.append((2, -1.0, -cfg.min_altitude_m, "floor"))
    if cfg.max_altitude_m is not None:
        box.append((2, 1.0, -cfg.max_altitude_m, "ceiling"))
    if cfg.geofence_ned_m is not None:
        for ax, (lo, hi) in enumerate(cfg.geofence_ned_m):
            box += [(ax, 1.0, lo, ("geofence:n_min", "geofence:e_min", "geofence:d_min")[ax]),
                    (ax, -1.0, hi, ("geofence:n_max", "geofence:e_max", "geofence:d_max")[ax])]
    for ax, sign, lim, name in box:
        row = np.zeros(4)
        row[ax] = sign
        row[3] = -cfg.cbf_rate_1_s * sign * (qi[ax] - lim)
        blocks.append(row[None])
        names.append(name)
    return np.vstack(blocks), names, n_hard, degenerate, rel


def _reference_turn(cfg: SafetyConfig, ud: np.ndarray, u1: np.ndarray, nb_rows: np.ndarray,
                    rel: np.ndarray) -> tuple[np.ndarray, bool]:
    """The tie-break (docs/control.md) in numpy; also says whether u1 sits near one of its thresholds."""
    sp2 = float(ud @ ud)
    if sp2 < 1e-12 or not len(nb_rows) or cfg.tie_break_bias <= 0.0:
        return ud, False
    b = 1.0 - float(np.linalg.norm(u1)) / math.sqrt(sp2)
    slack = nb_rows[:, :3] @ u1 - nb_rows[:, 3]
    near = abs(b - 0.02) < 1e-5 or bool((np.abs(slack - 1e-6) < 5e-7).any())
    if b < 0.02:
        return ud, near
    b = min(b, 1.0)
    act = slack <= 1e-6
    if not act.any():
        return ud, near
    n = -rel[act] / np.maximum(np.linalg.norm(rel[act], axis=1), 1e-12)[:, None]
    vert = n[:, 0] ** 2 + n[:, 1] ** 2 < 0.09
    near = near or bool((np.abs(n[:, 0] ** 2 + n[:, 1] ** 2 - 0.09) < 1e-9).any())
    if vert.any():
        event("vertical neighbour active")
    out = ud.copy()
    if not vert.all():
        t = cfg.tie_break_bias * 0.5 * np.pi * b
        out[:2] = [math.cos(t) * ud[0] - math.sin(t) * ud[1], math.sin(t) * ud[0] + math.cos(t) * ud[1]]
    for nv in n[vert]:
        side = np.array([0.0, -nv[2], nv[1]])                 # north x n
        out += cfg.tie_break_bias * b * math.sqrt(sp2) * side / max(float(np.linalg.norm(side)), 1e-12)
    return out, near


def _margin(normals: np.ndarray, lower: np.ndarray) -> float:
    """max t  s.t.  normals @ u >= lower + t  (t <= 1): > 0 feasible with room, < 0 infeasible."""
    m = len(lower)
    res = linprog(np.array([0.0, 0.0, 0.0, -1.0]), A_ub=np.column_stack([-normals, np.ones(m)]),
                  b_ub=-lower, bounds=[(None, None)] * 3 + [(None, 1.0)], method="highs")
    assert res.status == 0, res.message
    return float(res.x[3])


@st.composite
def close_scene(draw: st.DrawFn) -> dict:
    """A scene() whose neighbours are often in the way of the request, close, coincident or moving
    with us (degenerate rows)."""
    s = draw(scene(max_k=6))
    k = len(s["ids"])
    kinds = ["far"] * 3 + ["ahead"] * 5 + ["above", "close", "same_pos", "same_state"]
    ahead = s["des"] / max(float(np.linalg.norm(s["des"])), 1e-9)
    for j, kind in enumerate(draw(st.lists(st.sampled_from(kinds), min_size=k, max_size=k))):
        if kind == "ahead":
            s["nb_pos"][j] = s["pos"] + draw(_finite(2.5, 6.0)) * ahead + 0.3 * draw(vec(-1, 1))
        elif kind == "above":                                # straight above/below, where we go
            s["nb_pos"][j] = s["pos"] + 0.2 * draw(vec(-1, 1)) + [0.0, 0.0, math.copysign(
                draw(_finite(2.5, 5.0)), s["des"][2])]
        elif kind == "close":
            s["nb_pos"][j] = s["pos"] + draw(vec(-2.5, 2.5))
        elif kind in ("same_pos", "same_state"):
            s["nb_pos"][j] = s["pos"]
            if kind == "same_state":
                s["nb_vel"][j] = s["vel"]
    s["nb_age"] = s["nb_age"] - 0.05                        # some negative ages (clamped to 0)
    return s


@pytest.mark.parametrize("kind,accel,bias", [("cbf", None, 1.0), ("orca", None, 1.0), ("cbf", 3.0, 1.0),
                                             ("cbf", None, 0.0)])
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(s=close_scene())
def test_float_rows_and_tie_break_match_the_numpy_formulation_and_osqp(kind: str, accel: float | None,
                                                                       bias: float, s: dict) -> None:
    cfg = SafetyConfig(kind=kind, fc_tau_z_s=0.25, max_altitude_m=30.0, tie_break_bias=bias,
                       geofence_ned_m=((-20, 20), (-20, 20), (-30, 0)),
                       fc_max_accel_xy_m_s2=accel, fc_max_accel_z_m_s2=accel)
    f = make_safety_filter(cfg)
    args = (s["pos"], s["vel"], s["des"], s["ids"], s["nb_pos"], s["nb_vel"], s["nb_age"])
    rows, names, n_hard, degenerate, rel = _reference_rows(cfg, s)
    cons = f.constraints(*args)
    assert cons.names == tuple(names) and cons.n_hard == n_hard and cons.degenerate == degenerate
    np.testing.assert_allclose(cons.normals, rows[:, :3], rtol=0, atol=1e-12)
    np.testing.assert_allclose(cons.lower, rows[:, 3], rtol=1e-12, atol=1e-12)
    # the QP the filter solves: without the accel box if that conflicts with the speed limits
    if n_hard > 10:
        hard = _margin(rows[:n_hard, :3], rows[:n_hard, 3])
        assume(abs(hard) > 1e-7)
        if hard < 0.0:
            rows = np.vstack([rows[:10], rows[n_hard:]])
            n_hard = 10
    margin = _margin(rows[:, :3], rows[:, 3])
    assume(abs(margin) > 1e-7)                              # clear-cut feasible or infeasible
    if degenerate:
        event("degenerate")
    res = f.filter(*args)
    u = res.vel_ned_m_s
    feasible = margin > 0.0 and not degenerate
    assert res.certificate.feasible == feasible
    if margin < 0.0:                                         # braking: the best minimax command
        assert (rows[:n_hard, :3] @ u - rows[:n_hard, 3]).min() >= -1e-9
        worst = float((rows[n_hard:, 3] - rows[n_hard:, :3] @ u).max())
        # 1e-5 m/s: HiGHS holds the hard rows to its 1e-7 feasibility tolerance, where the filter
        # holds them exactly (above), so with nearly parallel rows (a neighbour 6e-8 m from
        # another, a fresh-clone run found) the LP's optimum can read 1.6e-6 better than exact
        assert worst <= lp_minimax(rows[:, :3], rows[:, 3], n_hard) + 1e-5
        event("braking")
        return
    ud = np.asarray(s["des"], float)
    u1, status = osqp_project(ud, rows[:, :3], rows[:, 3])
    assert status == "solved"
    n_nb = sum(nm.startswith("neighbour:") for nm in names)
    if degenerate:                                            # reported infeasible: no tie-break
        target, near = ud, False
    else:
        target, near = _reference_turn(cfg, ud, u1, rows[n_hard:n_hard + n_nb], rel)
    assume(not near)                                          # OSQP's u1 is exact to ~1e-8 only
    event("turned" if not np.array_equal(target, ud) else "not turned")
    np.testing.assert_allclose(cons.target_ned_m_s, target, rtol=0, atol=1e-6)
    ref_u, status = osqp_project(target, rows[:, :3], rows[:, 3])
    assert status == "solved"
    np.testing.assert_allclose(u, ref_u, rtol=0, atol=1e-6)
