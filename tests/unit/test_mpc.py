"""Distributed MPC: model, bounds (hypothesis), bound repair, fallback ladder, no rebuild on a
changing neighbour set. The cvxpy cross-check lives in test_mpc_cvxpy.py."""

from __future__ import annotations

import functools
import math

import numpy as np
import osqp
import pytest
import scipy.linalg
from hypothesis import event, given, settings, strategies as st

from agent.control.mpc import DistributedMpc, MpcConfig, MpcResult, discretise_lag

ALT = -10.0  # z of 10 m altitude (NED)
EXACT = dict(time_limit_s=5.0, max_iter=20000)  # deterministic: no machine-dependent time limit


@functools.lru_cache(maxsize=None)
def _zoh(tau: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Independent exact discretisation of dp = v, dv = (u - v)/tau via the matrix exponential."""
    m = np.zeros((3, 3))
    m[0, 1] = 1.0
    m[1, 1] = -1.0 / tau
    m[1, 2] = 1.0 / tau
    e = scipy.linalg.expm(m * dt)
    return e[:2, :2], e[:2, 2]


def _simulate(cfg: MpcConfig, p0: np.ndarray, v0: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    taus = (cfg.fc_tau_xy_s, cfg.fc_tau_xy_s, cfg.fc_tau_z_s)
    pos, vel = np.zeros((len(u), 3)), np.zeros((len(u), 3))
    for k, tau in enumerate(taus):
        a, b = _zoh(tau, cfg.dt_s)
        x = np.array([p0[k], v0[k]])
        for t in range(len(u)):
            x = a @ x + b * u[t, k]
            pos[t, k], vel[t, k] = x
    return pos, vel


def _umax(cfg: MpcConfig) -> np.ndarray:
    return np.array([cfg.max_speed_xy_m_s, cfg.max_speed_xy_m_s, cfg.max_speed_z_m_s])


def test_discretisation_is_the_exact_zoh() -> None:
    for tau, dt in ((0.5, 0.05), (0.25, 0.05), (0.3, 0.1)):
        a, bv, apv, bp = discretise_lag(tau, dt)
        ad, bd = _zoh(tau, dt)
        assert np.allclose(ad, [[1.0, apv], [0.0, a]], atol=1e-12)
        assert np.allclose(bd, [bp, bv], atol=1e-12)


def test_plan_is_the_model_response_to_the_planned_commands() -> None:
    cfg = MpcConfig(**EXACT)
    mpc = DistributedMpc(cfg)
    p0, v0 = np.array([1.0, -2.0, ALT]), np.array([0.5, 1.0, -0.3])
    res = mpc.solve(p0, v0, np.array([10.0, 5.0, -14.0]))
    assert res.source == "mpc" and res.converged
    pos, vel = _simulate(cfg, p0, v0, res.plan_cmd_ned_m_s)
    assert np.allclose(res.plan_pos_ned_m, pos, atol=1e-9)
    assert np.allclose(res.plan_vel_ned_m_s, vel, atol=1e-9)
    assert np.array_equal(res.command_vel_ned_m_s, res.plan_cmd_ned_m_s[0])
    assert res.plan_pos_ned_m.shape == (cfg.horizon_steps, 3)


def test_hover_at_the_reference_commands_zero() -> None:
    mpc = DistributedMpc(MpcConfig(**EXACT))
    p0 = np.array([3.0, 4.0, ALT])
    res = mpc.solve(p0, np.zeros(3), p0, last_command_ned_m_s=np.zeros(3))
    assert np.allclose(res.command_vel_ned_m_s, 0.0, atol=1e-3)
    assert res.cost == pytest.approx(0.0, abs=1e-4)


def test_closed_loop_settles_on_the_weighted_formation_target() -> None:
    cfg = MpcConfig(**EXACT)
    mpc = DistributedMpc(cfg)
    h = cfg.horizon_steps
    ref = np.array([0.0, 0.0, ALT])
    nb = np.array([[4.0, 0.0, ALT], [0.0, 6.0, ALT]])
    offs = np.array([[-2.0, 0.0, 0.0], [0.0, -2.0, 0.0]])
    plans = np.repeat(nb[:, None, :], h, axis=1)
    target = (cfg.tracking_weight * ref + cfg.formation_weight_rho * (nb + offs).sum(0)) / (
        cfg.tracking_weight + 2 * cfg.formation_weight_rho)
    p, v, last = np.array([-3.0, 2.0, -8.0]), np.zeros(3), np.zeros(3)
    for _ in range(400):
        res = mpc.solve(p, v, ref, plans, offs, None, last)
        assert res.source == "mpc"
        pos, vel = _simulate(cfg, p, v, res.command_vel_ned_m_s[None, :])
        p, v, last = pos[0], vel[0], res.command_vel_ned_m_s
    assert np.allclose(p, target, atol=1e-3)


_f = st.floats(-1.0, 1.0)


@settings(max_examples=40, deadline=None)
@given(
    pos=st.tuples(st.floats(-50, 50), st.floats(-50, 50), st.floats(-120.0, 5.0)),
    vel=st.tuples(st.floats(-9, 9), st.floats(-9, 9), st.floats(-4, 4)),
    ref=st.tuples(st.floats(-100, 100), st.floats(-100, 100), st.floats(-150.0, 10.0)),
    k=st.integers(0, 12),
    seed=st.integers(0, 2**31 - 1),
)
def test_commands_always_respect_the_speed_box(pos, vel, ref, k, seed) -> None:  # noqa: ANN001
    cfg = MpcConfig()
    mpc = DistributedMpc(cfg)
    rng = np.random.default_rng(seed)
    h = cfg.horizon_steps
    plans = np.asarray(pos) + rng.normal(scale=10.0, size=(k, h, 3))
    offs = rng.normal(scale=5.0, size=(k, 3))
    umax = _umax(cfg)
    for _ in range(3):
        res = mpc.solve(np.asarray(pos), np.asarray(vel), np.asarray(ref), plans, offs)
        assert res.source in ("mpc", "shifted", "consensus")
        assert np.all(np.isfinite(res.command_vel_ned_m_s))
        assert np.all(np.abs(res.command_vel_ned_m_s) <= umax + 1e-12)
        assert np.all(np.abs(res.plan_cmd_ned_m_s) <= umax + 1e-12)
        assert res.plan_pos_ned_m.shape == (h, 3) and np.all(np.isfinite(res.plan_pos_ned_m))


def test_overspeed_and_below_floor_are_repaired_not_failed() -> None:
    cfg = MpcConfig(**EXACT)
    mpc = DistributedMpc(cfg)
    # A gust left us at 8 m/s north (box 5): the accel bound is widened to braking at the box.
    res = mpc.solve(np.array([0.0, 0.0, ALT]), np.array([8.0, 0.0, 0.0]), np.array([0.0, 0.0, ALT]))
    assert res.source == "mpc" and res.bounds_relaxed
    assert abs(res.command_vel_ned_m_s[0]) <= cfg.max_speed_xy_m_s + 1e-12
    # On the ground (altitude 0.2 m, floor 1 m), descending: climb as hard as allowed.
    mpc.reset()
    res = mpc.solve(np.array([0.0, 0.0, -0.2]), np.array([0.0, 0.0, 0.5]), np.array([0.0, 0.0, -5.0]))
    assert res.source == "mpc" and res.bounds_relaxed and res.command_vel_ned_m_s[2] < 0.0
    # ... and where the floor is reachable the plan respects it.
    reach = res.plan_pos_ned_m[:, 2] <= -cfg.min_altitude_m + 1e-4
    assert reach[-1]
    # Well inside every limit nothing is relaxed.
    res = mpc.solve(np.array([0.0, 0.0, ALT]), np.array([1.0, 0.0, 0.0]), np.array([5.0, 0.0, ALT]))
    assert res.source == "mpc" and not res.bounds_relaxed


def test_descending_fast_toward_the_floor_plans_a_stop_above_it() -> None:
    cfg = MpcConfig(**EXACT)
    mpc = DistributedMpc(cfg)
    p0, v0 = np.array([0.0, 0.0, -4.0]), np.array([0.0, 0.0, 2.0])  # 4 m up, 2 m/s down
    res = mpc.solve(p0, v0, np.array([0.0, 0.0, 0.0]))  # reference underground
    assert res.source == "mpc" and not res.bounds_relaxed
    assert np.all(-res.plan_pos_ned_m[:, 2] >= cfg.min_altitude_m - 1e-4)


def _counting_setup(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    calls = [0]
    real = osqp.OSQP.setup

    def setup(self, *a, **kw):  # noqa: ANN001, ANN002, ANN003, ANN202
        calls[0] += 1
        return real(self, *a, **kw)

    monkeypatch.setattr(osqp.OSQP, "setup", setup)
    return calls


def test_changing_neighbour_count_never_rebuilds_the_problem(monkeypatch: pytest.MonkeyPatch) -> None:
    calls = _counting_setup(monkeypatch)
    cfg = MpcConfig(**EXACT)
    mpc = DistributedMpc(cfg)
    assert calls[0] == 1 and mpc.setup_count == 1
    rng = np.random.default_rng(3)
    h = cfg.horizon_steps
    p, v = np.array([0.0, 0.0, ALT]), np.zeros(3)
    updates = []
    for k in (0, 3, 12, 12, 5, 0, 1, 7):
        plans = p + rng.normal(scale=3.0, size=(k, h, 3))
        offs = rng.normal(size=(k, 3))
        res = mpc.solve(p, v, p, plans, offs)
        assert res.source == "mpc"
        updates.append(mpc.matrix_update_count)
    assert calls[0] == 1 and mpc.setup_count == 1
    # P's values change (in place, same sparsity) only when the total coupling weight does.
    assert updates == [0, 1, 2, 2, 3, 4, 5, 6]


def test_zero_weight_neighbours_are_the_same_as_none() -> None:
    cfg = MpcConfig(**EXACT, eps_abs=1e-8, eps_rel=1e-8)
    h = cfg.horizon_steps
    rng = np.random.default_rng(5)
    p, v = np.array([1.0, 2.0, ALT]), np.array([0.3, 0.0, 0.0])
    plans = p + rng.normal(scale=3.0, size=(4, h, 3))
    offs = rng.normal(size=(4, 3))
    a = DistributedMpc(cfg).solve(p, v, p + 3.0, plans[:2], offs[:2])
    b = DistributedMpc(cfg).solve(p, v, p + 3.0, plans, offs, np.array([1.0, 1.0, 0.0, 0.0]))
    assert np.allclose(a.plan_cmd_ned_m_s, b.plan_cmd_ned_m_s, atol=1e-5)
    assert a.cost == pytest.approx(b.cost, rel=1e-6)


def test_fallback_ladder_shifted_then_consensus_always_bounded() -> None:
    cfg = MpcConfig(**EXACT)
    mpc = DistributedMpc(cfg)
    h = cfg.horizon_steps
    p, v = np.array([0.0, 0.0, ALT]), np.zeros(3)
    ref = np.array([30.0, -20.0, -12.0])
    ok = mpc.solve(p, v, ref)
    assert ok.source == "mpc"
    mpc.set_solver_limits(max_iter=1)  # OSQP can no longer finish (the problem keeps changing)
    for s in range(1, h):
        res = mpc.solve(p, v, ref + np.array([5.0 * s, 0.0, 0.0]))
        assert res.source == "shifted" and not res.converged
        assert res.status == "maximum iterations reached"
        assert np.allclose(res.command_vel_ned_m_s, ok.plan_cmd_ned_m_s[s])
        assert math.isnan(res.cost)
    res = mpc.solve(p, v, ref)  # previous plan used up: the saturated consensus/tracking law
    assert res.source == "consensus", res.status
    expected = -cfg.fallback_gain_1_s * cfg.tracking_weight * (p - ref)
    expected = expected / np.max(np.abs(expected) / _umax(cfg))
    assert np.allclose(res.command_vel_ned_m_s, expected)
    assert np.all(np.abs(res.command_vel_ned_m_s) <= _umax(cfg) + 1e-12)
    # A time limit that cannot be met also falls back; the answer is still usable.
    mpc.set_solver_limits(max_iter=20000, time_limit_s=1e-9)
    res = mpc.solve(p, v, ref)
    assert res.source == "consensus" and res.status == "run time limit reached"
    # With a sane budget it recovers; reset() forgets the plan.
    mpc.set_solver_limits(time_limit_s=5.0)
    assert mpc.solve(p, v, ref).source == "mpc"
    mpc.reset()
    mpc.set_solver_limits(max_iter=1)
    assert mpc.solve(p, v, ref).source == "consensus"


def test_consensus_fallback_uses_the_neighbours() -> None:
    cfg = MpcConfig(max_iter=1)
    mpc = DistributedMpc(cfg)
    h = cfg.horizon_steps
    p = np.array([0.0, 0.0, ALT])
    plans = np.repeat(np.array([[1.0, 0.0, ALT]])[:, None, :], h, axis=1)
    offs = np.array([[-0.5, 0.0, 0.0]])
    res = mpc.solve(p, np.zeros(3), p, plans, offs)
    assert res.source == "consensus"
    # u = -g [q_w (p - r) + rho ((p - p_j) - delta)] = -(0 + (-1 + 0.5)) = +0.5 north
    assert np.allclose(res.command_vel_ned_m_s, [0.5, 0.0, 0.0])


def test_bad_input_is_a_clear_error() -> None:
    cfg = MpcConfig(max_neighbours=2)
    mpc = DistributedMpc(cfg)
    h = cfg.horizon_steps
    p = np.array([0.0, 0.0, ALT])
    with pytest.raises(ValueError, match="max_neighbours"):
        mpc.solve(p, np.zeros(3), p, np.zeros((3, h, 3)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="non-finite"):
        mpc.solve(np.array([np.nan, 0.0, 0.0]), np.zeros(3), p)
    with pytest.raises(ValueError, match="plans"):
        mpc.solve(p, np.zeros(3), p, np.zeros((1, h + 1, 3)), np.zeros((1, 3)))
    with pytest.raises(ValueError, match="reference"):
        mpc.solve(p, np.zeros(3), np.zeros((h - 1, 3)))
    with pytest.raises(ValueError, match="weights"):
        mpc.solve(p, np.zeros(3), p, np.zeros((1, h, 3)), np.zeros((1, 3)), np.array([-1.0]))
    with pytest.raises(ValueError):
        MpcConfig(horizon_steps=0)
    with pytest.raises(ValueError):
        MpcConfig(min_altitude_m=10.0, max_altitude_m=5.0)
    with pytest.raises(ValueError):
        MpcConfig(dt_s=-0.1)
    # A good call after bad ones still works: nothing was left half-updated.
    assert isinstance(mpc.solve(p, np.zeros(3), p), MpcResult)


# ------------------------------------------------------------------ vs the straightforward formulation
# ``solve`` builds q and the bounds in preallocated buffers, the objective's constant on floats,
# checks finiteness through the built targets and skips the bound repair with a float test. The
# references below are the allocating numpy formulation it replaced (q = mq @ [lin; v0; u_-1],
# bounds = nominal - moff @ x0, then the repair loop): OSQP must get the same data, bit for bit.
def _reference_repair(mpc: DistributedMpc, p0: np.ndarray, v0: np.ndarray, lo: np.ndarray,
                      up: np.ndarray) -> bool:
    c = mpc.config
    h, n = c.horizon_steps, 3 * c.horizon_steps
    a_z, bv, apv, bp = discretise_lag(c.fc_tau_z_s, c.dt_s)
    bvs = [discretise_lag(t, c.dt_s)[1] for t in (c.fc_tau_xy_s, c.fc_tau_xy_s, c.fc_tau_z_s)]
    umax = _umax(c)
    dv = c.max_accel_m_s2 * c.dt_s
    dvs = [dv, dv, dv]
    relaxed = False
    for k in range(3):
        need = (abs(float(v0[k])) - umax[k]) * bvs[k]
        if need > dv:
            dvs[k] = need * (1.0 + 1e-9) + 1e-9
            lo[n + k * h: n + (k + 1) * h] -= dvs[k] - dv
            up[n + k * h: n + (k + 1) * h] += dvs[k] - dv
            relaxed = True
    decel = max(min(dvs[2], bv * umax[2]), 1e-12)
    shift = float(p0[2]) + mpc._fp[2] * float(v0[2])
    for sign, arr, bound in ((1.0, up, -c.min_altitude_m), (-1.0, lo, -c.max_altitude_m)):
        pz, vz = sign * float(p0[2]), sign * float(v0[2])
        vpos = max(vz, 0.0)
        if pz + c.dt_s * vpos * (vpos / decel + 1.0) < sign * bound - 1e-9:
            continue
        for t in range(h):
            u = max(-umax[2], vz - dvs[2] / bv)
            pz, vz = pz + apv * vz + bp * u, a_z * vz + bv * u
            reach = sign * (pz + 1e-7) - shift[t]
            if (sign > 0 and reach > arr[2 * n + t]) or (sign < 0 and reach < arr[2 * n + t]):
                arr[2 * n + t] = reach
                relaxed = True
    return relaxed


def _reference_data(mpc: DistributedMpc, p0, v0, ref, plans, offs, w, u_last):  # noqa: ANN001, ANN202
    """(q, lower, upper, relaxed, constant of the objective) of one tick."""
    c = mpc.config
    h = c.horizon_steps
    ref = np.repeat(ref[None], h, axis=0) if ref.shape == (3,) else ref
    ref_rel = ref - p0
    lin = c.tracking_weight * ref_rel
    c0 = c.tracking_weight * float(np.vdot(ref_rel, ref_rel))
    k = plans.shape[0]
    if k:
        d = (plans + (offs - p0)[:, None, :]).reshape(k, 3 * h)
        lin = lin + (c.formation_weight_rho * (w @ d)).reshape(h, 3)
        c0 += c.formation_weight_rho * float(w @ np.einsum("ij,ij->i", d, d))
    lin_tm = lin.reshape(-1)
    q = mpc._mq @ np.concatenate([lin_tm, v0, u_last])
    free = mpc._ftm @ v0
    const = c0 + c.smoothness_weight * float(u_last @ u_last) + mpc._alpha * float(free @ free) \
        - 2.0 * float(free @ lin_tm)
    off = mpc._moff @ np.concatenate([p0, v0])
    lo, up = mpc._l0 - off, mpc._u0 - off
    widened = False
    if c.max_command_accel_m_s2 is not None:
        first = 2 * 3 * h + h + h * np.arange(3)
        lo[first] = u_last - c.max_command_accel_m_s2 * c.command_period_s
        up[first] = u_last + c.max_command_accel_m_s2 * c.command_period_s
        # ... but reaching to the setpoints the first acceleration row allows from v0
        umax = np.array([c.max_speed_xy_m_s, c.max_speed_xy_m_s, c.max_speed_z_m_s])
        reach = c.max_accel_m_s2 * c.dt_s / mpc._bv
        acc_lo, acc_hi = np.maximum(v0 - reach, -umax), np.minimum(v0 + reach, umax)
        below, above = up[first] < acc_lo, lo[first] > acc_hi
        up[first] = np.where(below, acc_lo, up[first])
        lo[first] = np.where(above & ~below, acc_hi, lo[first])
        widened = bool(below.any() or above.any())
    relaxed = _reference_repair(mpc, p0, v0, lo, up) or widened
    return q, lo, up, relaxed, const


@settings(max_examples=150, deadline=None)
@given(
    h=st.sampled_from([3, 10, 20]),
    rho=st.sampled_from([1.0, 0.7]),
    slew=st.booleans(),
    weights=st.sampled_from(["default", "random", "zeros"]),
    ticks=st.lists(st.tuples(
        st.tuples(st.floats(-30, 30), st.floats(-30, 30),                           # pos: near floor/ceiling
                  st.one_of(st.floats(-101.0, 0.5), st.floats(-2.5, -0.5), st.floats(-100.5, -98.5))),
        st.tuples(st.floats(-9, 9), st.floats(-9, 9), st.floats(-5, 5)),            # vel: overspeed
        st.integers(0, 4), st.booleans(), st.booleans(), st.integers(0, 2**31 - 1)), min_size=1, max_size=4),
)
def test_osqp_gets_the_straightforward_formulation_bit_for_bit(h, rho, slew, weights, ticks) -> None:  # noqa: ANN001
    kw = dict(max_command_accel_m_s2=4.0, command_period_s=0.05) if slew else {}
    cfg = MpcConfig(horizon_steps=h, max_neighbours=4, tracking_weight=0.5 if weights == "zeros" else 1.0,
                    formation_weight_rho=rho, **EXACT, **kw)
    mpc = DistributedMpc(cfg)
    sent: list[tuple[np.ndarray, ...]] = []
    real = mpc._raw.update_data_vec
    mpc._raw.update_data_vec = lambda q, l, u: (sent.append((q.copy(), l.copy(), u.copy())), real(q, l, u))[1]
    for pos, vel, k, held_ref, with_last, seed in ticks:
        rng = np.random.default_rng(seed)
        p0, v0 = np.array(pos), np.array(vel)
        ref = p0 + rng.normal(scale=8.0, size=3 if held_ref else (h, 3))
        plans = p0 + rng.normal(scale=6.0, size=(k, h, 3))
        offs = rng.normal(scale=4.0, size=(k, 3))
        w = {"default": None, "random": rng.uniform(0.0, 2.0, k), "zeros": np.zeros(k)}[weights]
        last = rng.normal(scale=2.0, size=3) if with_last else None
        res = mpc.solve(p0, v0, ref, plans, offs, w, last)
        # the reference after the tick: it reads the (possibly just updated) q matrix
        q, lo, up, relaxed, const = _reference_data(mpc, p0, v0, ref, plans, offs,
                                                    np.ones(k) if w is None else w, v0 if last is None else last)
        got_q, got_lo, got_up = sent[-1]
        assert np.array_equal(got_q, q) and np.array_equal(got_lo, lo) and np.array_equal(got_up, up)
        assert res.bounds_relaxed == relaxed
        event(f"source {res.source}, bounds relaxed {relaxed}")
        if res.source == "mpc":
            obj = float(mpc._raw.info.obj_val)
            assert res.cost == pytest.approx(obj + const, rel=1e-12, abs=1e-9)
