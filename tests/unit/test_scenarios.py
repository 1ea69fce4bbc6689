"""Closed-loop scenarios: N drones, each running the safety filter on delayed neighbour data, flown
by a lagging, acceleration-limited velocity loop (pure numpy).  Asserts that the *true* separation
(closest approach on every physics sub-step, not just at samples) never drops below the safety
distance and that every drone reaches its goal within a time bound, for kind="cbf" and "orca".

Each drone sees the others within sense_m as they were delay_ticks ticks ago, with that age.
sense_m must exceed the largest barrier radius plus both lead-point offsets (2 + 5.1 + 2*2.5 m at
full closing speed), or a neighbour could appear already inside the barrier.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
import pytest

from agent.control.safety import SafetyConfig, make_safety_filter

TAU = np.array([0.5, 0.5, 0.25])        # FC velocity-loop lag, horizontal / vertical (s)
ACC_XY_M_S2 = 5.0                        # FC horizontal acceleration limit (norm), as sitl_mock (PX4 MPC_ACC_HOR_MAX)
ACC_Z_M_S2 = 3.0
D0_M = 2.0
KP_1_S = 1.0                             # go-to-goal gain
GOAL_TOL_M = 0.3


@dataclass
class Outcome:
    min_sep_m: float
    reached_s: float | None
    brake_ticks: int
    ticks: int


def _fc_step(v: np.ndarray, u: np.ndarray, h: float) -> np.ndarray:
    """First-order velocity loop v' = (u - v)/tau, accel-limited (horizontal norm, vertical abs)."""
    a = (u - v) / TAU
    axy = np.sqrt(a[:, 0] ** 2 + a[:, 1] ** 2)
    a[:, :2] *= np.minimum(1.0, ACC_XY_M_S2 / np.maximum(axy, 1e-12))[:, None]
    a[:, 2] = np.clip(a[:, 2], -ACC_Z_M_S2, ACC_Z_M_S2)
    return v + h * a


def _min_sep_on_segment(p: np.ndarray, v: np.ndarray, h: float, iu: tuple) -> float:
    """Exact minimum pairwise distance while every drone moves with constant v for time h."""
    r0 = p[iu[0]] - p[iu[1]]
    w = v[iu[0]] - v[iu[1]]
    ww = (w * w).sum(1)
    s = np.clip(-(r0 * w).sum(1) / np.maximum(ww, 1e-12), 0.0, h)
    r = r0 + s[:, None] * w
    return float(np.sqrt((r * r).sum(1)).min())


def simulate(starts: np.ndarray, goals: np.ndarray, kind: str, t_max_s: float, dt_s: float = 0.01,
             substeps: int = 2, delay_ticks: int = 1, sense_m: float = 13.0,
             **cfg_kw: object) -> Outcome:
    kw: dict = dict(kind=kind, safety_distance_m=D0_M, fc_tau_s=float(TAU[0]),
                    fc_tau_z_s=float(TAU[2]), min_altitude_m=1.0)
    kw.update(cfg_kw)
    cfg = SafetyConfig(**kw)
    filt = make_safety_filter(cfg)
    n = len(starts)
    p = np.array(starts, dtype=float)
    v = np.zeros_like(p)
    iu = np.triu_indices(n, 1)
    hist = deque([(p.copy(), v.copy())] * (delay_ticks + 1), maxlen=delay_ticks + 1)
    age = delay_ticks * dt_s
    idx = np.arange(n)
    min_sep = np.inf
    brakes = 0
    vmax_xy = cfg.max_speed_xy_m_s
    for tick in range(int(round(t_max_s / dt_s))):
        p_seen, v_seen = hist[0]                       # what the radio delivered, delay_ticks old
        e = goals - p
        ud = KP_1_S * e
        sxy = np.sqrt(ud[:, 0] ** 2 + ud[:, 1] ** 2)
        ud[:, :2] *= np.minimum(1.0, vmax_xy / np.maximum(sxy, 1e-12))[:, None]
        ud[:, 2] = np.clip(ud[:, 2], -cfg.max_speed_z_m_s, cfg.max_speed_z_m_s)
        d = p_seen[:, None, :] - p_seen[None, :, :]
        near = ((d * d).sum(2) < sense_m ** 2) & (idx[:, None] != idx[None, :])
        u = np.empty_like(p)
        for i in range(n):
            nb = np.flatnonzero(near[i])
            res = filt.filter(p[i], v[i], ud[i], nb.tolist(), p_seen[nb], v_seen[nb],
                              np.full(nb.shape[0], age))
            u[i] = res.vel_ned_m_s
            brakes += res.certificate.braking
        h = dt_s / substeps
        for _ in range(substeps):
            if n > 1:
                min_sep = min(min_sep, _min_sep_on_segment(p, v, h, iu))
            p = p + h * v
            v = _fc_step(v, u, h)
        hist.append((p.copy(), v.copy()))
        if np.sqrt(((goals - p) ** 2).sum(1)).max() < GOAL_TOL_M:
            return Outcome(min_sep, (tick + 1) * dt_s, brakes, tick + 1)
    return Outcome(min_sep, None, brakes, int(round(t_max_s / dt_s)))


def circle(n: int, radius_m: float, alt_m: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    th = 2.0 * np.pi * np.arange(n) / n
    starts = np.stack([radius_m * np.cos(th), radius_m * np.sin(th), np.full(n, -alt_m)], axis=1)
    return starts, -starts * np.array([1.0, 1.0, -1.0])  # antipodes, same altitude


def _spread_points(rng: np.random.Generator, n: int, lo: np.ndarray, hi: np.ndarray,
                   min_gap_m: float) -> np.ndarray:
    pts: list[np.ndarray] = []
    while len(pts) < n:
        c = rng.uniform(lo, hi)
        if all(np.linalg.norm(c - q) >= min_gap_m for q in pts):
            pts.append(c)
    return np.array(pts)


def _check(out: Outcome, t_bound_s: float) -> None:
    assert out.min_sep_m >= D0_M, f"true separation {out.min_sep_m:.3f} m < {D0_M} m"
    assert out.reached_s is not None, f"goals not reached within {out.ticks} ticks"
    assert out.reached_s <= t_bound_s, f"reached at {out.reached_s:.1f} s > bound {t_bound_s} s"


KINDS = ("cbf", "orca")

# (n, circle radius, time bound): radius keeps the start spacing >= ~5 m; the bound is the
# straight-line time at full speed plus slack for the detour around the centre.
CIRCLES = [(2, 10.0, 16.0), (4, 10.0, 20.0), (8, 12.0, 30.0), (16, 14.0, 45.0), (20, 16.0, 50.0)]


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("n,radius,bound", CIRCLES)
def test_antipodal_circle_swap(kind: str, n: int, radius: float, bound: float) -> None:
    starts, goals = circle(n, radius)
    # control at 100 / 50 / 25 Hz for N <= 4 / 8 / 16+, physics always at 200 Hz (keeps the file fast)
    dt = 0.01 if n <= 4 else (0.02 if n <= 8 else 0.04)
    _check(simulate(starts, goals, kind, t_max_s=bound, dt_s=dt, substeps=round(dt / 0.005)), bound)


@pytest.mark.parametrize("kind", KINDS)
def test_head_on_pairs(kind: str) -> None:
    # three exactly head-on pairs at different altitudes plus one vertical swap (stacked drones)
    starts = np.array([[-10, 0, -5], [10, 0, -5], [0, -10, -10], [0, 10, -10],
                       [-10, -10, -15], [10, 10, -15], [20, 20, -4], [20, 20, -12]], dtype=float)
    goals = np.array([[10, 0, -5], [-10, 0, -5], [0, 10, -10], [0, -10, -10],
                      [10, 10, -15], [-10, -10, -15], [20, 20, -12], [20, 20, -4]], dtype=float)
    _check(simulate(starts, goals, kind, t_max_s=30.0, dt_s=0.02, substeps=4), 30.0)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("seed", [1, 2])
def test_random_goals_in_box(kind: str, seed: int) -> None:
    rng = np.random.default_rng(seed)
    lo, hi = np.array([-12.0, -12.0, -14.0]), np.array([12.0, 12.0, -3.0])
    starts = _spread_points(rng, 10, lo, hi, 4.0)
    goals = _spread_points(rng, 10, lo, hi, 4.0)
    _check(simulate(starts, goals, kind, t_max_s=40.0, dt_s=0.02, substeps=4, delay_ticks=2), 40.0)


# Negative controls: each mechanism is needed, and the assertions above can fail.
@pytest.mark.parametrize("kind,n,radius,dt", [("cbf", 8, 12.0, 0.02), ("orca", 2, 10.0, 0.01)])
def test_ignoring_the_fc_lag_lets_true_separation_drop_below_d0(kind: str, n: int, radius: float,
                                                                dt: float) -> None:
    starts, goals = circle(n, radius)
    out = simulate(starts, goals, kind, t_max_s=20.0, dt_s=dt, substeps=round(dt / 0.005),
                   fc_tau_s=0.0, fc_tau_z_s=0.0, lag_margin_floor_m=0.01)
    assert out.min_sep_m < D0_M


def test_without_tie_break_a_symmetric_cbf_pair_deadlocks() -> None:
    starts, goals = circle(2, 10.0)
    out = simulate(starts, goals, "cbf", t_max_s=16.0, tie_break_bias=0.0)
    assert out.min_sep_m >= D0_M and out.reached_s is None
