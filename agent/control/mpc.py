"""One drone's local distributed MPC in 3D NED, on OSQP: built once, then only vectors change.

Model (what a velocity-controlled multirotor does): the flight controller tracks the velocity
setpoint ``u`` with a first-order lag per axis, ``dv/dt = (u - v) / tau`` (tau_xy, tau_z), and
``dp/dt = v``. Discretised exactly (zero-order hold) at ``dt``: with ``a = exp(-dt / tau)``::

    v[t+1] = a v[t] + (1 - a) u[t]
    p[t+1] = p[t] + tau (1 - a) v[t] + (dt - tau (1 - a)) u[t]

Problem solved each tick, over u[0..H-1] and the predicted states x[1..H] = (p, v)::

    min  sum_{t=1..H} [ q_w |p_t - r_t|^2 + rho sum_j w_j |(p_t - pj_t) - delta_ij|^2 ]
       + sum_{t=0..H-1} [ R |u_t - u_{t-1}|^2 + e |u_t|^2 ]                (u_{-1} = last command)
    s.t. dynamics above from the measured x[0];
         |u_t,x|, |u_t,y| <= max_speed_xy,  |u_t,z| <= max_speed_z          (per axis, hard)
         |v_t+1,k - v_t,k| <= max_accel * dt                                 (per axis)
         min_altitude <= -p_t,z <= max_altitude

``pj_t`` is neighbour j's broadcast plan at the same instant as our ``p_t`` (the runtime aligns
plans in time). Because ``sum_j w_j |p - pj - delta_j|^2 = W |p|^2 - 2 p . sum_j w_j (pj + delta_j)
+ const`` with ``W = sum_j w_j``, the neighbours enter *only* through the linear cost term and
the scalar W on the position diagonal of P. So the QP has no per-neighbour variables at all:
a changing number of neighbours only changes ``q`` (every tick) and, when W changes, the H*3
position-diagonal entries of P through ``update(Px=, Px_idx=)``, which keeps the sparsity
pattern (OSQP refactors numerically; no new ``setup``). ``max_neighbours`` bounds the input.

State constraints can be unsatisfiable from the measured state (a gust pushed the drone
faster than the box allows, or it is below the altitude floor / descending into it too fast).
Rather than fail every tick, the bounds are *repaired* for that tick only, deterministically:
the acceleration bound on an axis is widened to what braking at the box limit needs, and an
altitude bound is moved out to the fastest achievable climb (descent) trajectory. The result
reports ``bounds_relaxed``.

Fallback ladder: if OSQP does not return "solved" (iteration cap, time limit, inaccurate,
infeasible), the previous accepted plan's inputs shifted by one step are used (``shifted``,
for up to H-1 consecutive ticks), else the saturated consensus/tracking law
``u = -g [q_w (p - r_0) + rho sum_j w_j ((p - pj_0) - delta_ij)]`` (``consensus``). The command
is always within the speed box; the predicted plan is always re-propagated from the measured
state with the model, so what is broadcast is what this drone expects to do.

Pure: numpy, scipy.sparse and OSQP only; timing figures are OSQP's own.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import osqp
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

__all__ = ["DistributedMpc", "MpcConfig", "MpcResult", "discretise_lag"]

_STATUS_SOLVED = int(osqp.SolverStatus.OSQP_SOLVED)
_STATUS_BAD = {
    int(osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE),
    int(osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE),
    int(osqp.SolverStatus.OSQP_DUAL_INFEASIBLE),
    int(osqp.SolverStatus.OSQP_DUAL_INFEASIBLE_INACCURATE),
    int(osqp.SolverStatus.OSQP_NON_CVX),
    int(osqp.SolverStatus.OSQP_UNSOLVED),
}


@dataclass(frozen=True, slots=True)
class MpcConfig:
    """MPC tuning and limits. Speeds per axis (box), altitude = -z (NED), times in seconds."""

    horizon_steps: int = 20
    dt_s: float = 0.05
    max_neighbours: int = 12
    tracking_weight: float = 1.0
    formation_weight_rho: float = 1.0
    smoothness_weight: float = 0.1
    effort_weight: float = 0.01
    max_speed_xy_m_s: float = 5.0
    max_speed_z_m_s: float = 2.0
    max_accel_m_s2: float = 3.0
    min_altitude_m: float = 1.0
    max_altitude_m: float = 100.0
    fc_tau_xy_s: float = 0.5
    fc_tau_z_s: float = 0.25
    max_iter: int = 200
    time_limit_s: float = 0.002
    eps_abs: float = 1e-4
    eps_rel: float = 1e-4
    fallback_gain_1_s: float = 1.0
    # OSQP internals, fixed so the iteration count does not depend on machine load
    # (OSQP's default adaptive-rho interval is derived from the measured setup time).
    check_termination: int = 5
    adaptive_rho_interval: int = 25

    def __post_init__(self) -> None:
        ints = ("horizon_steps", "max_neighbours", "max_iter", "check_termination", "adaptive_rho_interval")
        for name in ints:
            val = getattr(self, name)
            if not isinstance(val, (int, np.integer)) or isinstance(val, bool):
                raise ValueError(f"MpcConfig.{name} must be an integer, got {val!r}")
        if self.horizon_steps < 1:
            raise ValueError("MpcConfig.horizon_steps must be >= 1")
        if self.max_neighbours < 0 or self.max_iter < 1 or self.check_termination < 1:
            raise ValueError("MpcConfig: max_neighbours >= 0, max_iter >= 1, check_termination >= 1")
        if self.adaptive_rho_interval < 1:
            raise ValueError("MpcConfig.adaptive_rho_interval must be >= 1")
        positive = ("dt_s", "max_speed_xy_m_s", "max_speed_z_m_s", "max_accel_m_s2", "fc_tau_xy_s",
                    "fc_tau_z_s", "time_limit_s", "eps_abs", "eps_rel")
        for name in positive:
            val = float(getattr(self, name))
            if not (math.isfinite(val) and val > 0.0):
                raise ValueError(f"MpcConfig.{name} must be finite and > 0, got {val!r}")
        for name in ("tracking_weight", "formation_weight_rho", "smoothness_weight", "effort_weight",
                     "fallback_gain_1_s"):
            val = float(getattr(self, name))
            if not (math.isfinite(val) and val >= 0.0):
                raise ValueError(f"MpcConfig.{name} must be finite and >= 0, got {val!r}")
        if self.tracking_weight + self.effort_weight <= 0.0:
            raise ValueError("MpcConfig: tracking_weight + effort_weight must be > 0 (else the QP is unbounded)")
        if not (math.isfinite(self.min_altitude_m) and math.isfinite(self.max_altitude_m)
                and self.min_altitude_m < self.max_altitude_m):
            raise ValueError("MpcConfig: need finite min_altitude_m < max_altitude_m")


@dataclass(frozen=True, slots=True)
class MpcResult:
    """One tick's answer. Arrays are NED. ``plan_*`` has H rows: t+1 .. t+H steps ahead.

    ``source``: "mpc" (OSQP solved), "shifted" (previous plan, one step on) or "consensus".
    ``cost`` is the full objective (constants included) of the OSQP solution; NaN for fallbacks.
    ``solve_time_s`` is OSQP's own reported solve time (0 when no solve ran).
    """

    command_vel_ned_m_s: NDArray[np.float64]
    plan_pos_ned_m: NDArray[np.float64]
    plan_vel_ned_m_s: NDArray[np.float64]
    converged: bool
    status: str
    source: str
    iterations: int
    solve_time_s: float
    cost: float
    bounds_relaxed: bool = False
    plan_cmd_ned_m_s: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)))


def discretise_lag(tau_s: float, dt_s: float) -> tuple[float, float, float, float]:
    """Exact ZOH of ``dv = (u - v)/tau, dp = v`` for one axis: (a, bv, ap_v, bp).

    v+ = a v + bv u;  p+ = p + ap_v v + bp u.
    """
    a = math.exp(-dt_s / tau_s)
    bv = 1.0 - a
    ap_v = tau_s * (1.0 - a)
    bp = dt_s - ap_v
    return a, bv, ap_v, bp


class DistributedMpc:
    """A drone's local MPC. ``solve`` once per tick; the OSQP problem is set up once in __init__."""

    def __init__(self, config: MpcConfig) -> None:
        self.config = config
        c = config
        h = c.horizon_steps
        self._h = h
        self._nx = 6 * h
        self._nu = 3 * h
        self._n = self._nx + self._nu
        self._umax = np.array([c.max_speed_xy_m_s, c.max_speed_xy_m_s, c.max_speed_z_m_s])
        taus = (c.fc_tau_xy_s, c.fc_tau_xy_s, c.fc_tau_z_s)
        coef = np.array([discretise_lag(t, c.dt_s) for t in taus])  # (3, 4)
        self._a, self._bv, self._apv, self._bp = (coef[:, k].copy() for k in range(4))
        self._dv_max = c.max_accel_m_s2 * c.dt_s
        self._dv_max3 = np.full(3, self._dv_max)
        self._build_prediction()
        self._build_qp()
        self.setup_count = 0
        self.matrix_update_count = 0
        self._solver = osqp.OSQP()
        self._solver.setup(
            self._P, np.zeros(self._n), self._A, self._l0.copy(), self._u0.copy(),
            verbose=False, warm_starting=True, polishing=False,
            eps_abs=c.eps_abs, eps_rel=c.eps_rel, max_iter=c.max_iter, time_limit=c.time_limit_s,
            check_termination=c.check_termination, adaptive_rho=True,
            adaptive_rho_interval=c.adaptive_rho_interval,
        )
        self.setup_count += 1
        self._raw = _RawSolver(self._solver)
        self._q = np.zeros(self._n)
        self._weight_sum = 0.0
        self.reset()

    # ------------------------------------------------------------------ construction
    def _build_prediction(self) -> None:
        """Condensed prediction X = Phi x0 + Gamma U (used for fallbacks' plans only)."""
        h = self._h
        ad = np.zeros((6, 6))
        bd = np.zeros((6, 3))
        for k in range(3):
            ad[k, k] = 1.0
            ad[k, 3 + k] = self._apv[k]
            ad[3 + k, 3 + k] = self._a[k]
            bd[k, k] = self._bp[k]
            bd[3 + k, k] = self._bv[k]
        self._ad, self._bd = ad, bd
        phi = np.zeros((6 * h, 6))
        gam = np.zeros((6 * h, 3 * h))
        powers = [np.eye(6)]
        for _ in range(h):
            powers.append(ad @ powers[-1])
        for t in range(h):
            phi[6 * t: 6 * t + 6] = powers[t + 1]
            for s in range(t + 1):
                gam[6 * t: 6 * t + 6, 3 * s: 3 * s + 3] = powers[t - s] @ bd
        self._phi, self._gam = phi, gam

    def _build_qp(self) -> None:
        c = self.config
        h, nx = self._h, self._nx
        r_w, e_w = c.smoothness_weight, c.effort_weight
        # --- P (upper triangle, CSC). Position diagonals always stored (their value moves with W).
        rows: list[int] = []
        cols: list[int] = []
        vals: list[float] = []
        self._p_diag_pos = np.array([6 * t + k for t in range(h) for k in range(3)], dtype=np.intp)
        for idx in self._p_diag_pos:
            rows.append(int(idx)); cols.append(int(idx)); vals.append(2.0 * c.tracking_weight)
        for t in range(h):
            diag = (2.0 * r_w if t < h - 1 else r_w) + e_w
            for k in range(3):
                iu = nx + 3 * t + k
                rows.append(iu); cols.append(iu); vals.append(2.0 * diag)
                if t < h - 1:
                    rows.append(iu); cols.append(iu + 3); vals.append(-2.0 * r_w)
        p = sp.csc_matrix((vals, (rows, cols)), shape=(self._n, self._n))
        p.sort_indices()
        self._P = p
        # Indices of the position diagonals inside P.data (for update(Px=, Px_idx=)).
        pos = []
        for idx in self._p_diag_pos:
            start, end = p.indptr[idx], p.indptr[idx + 1]
            hit = np.flatnonzero(p.indices[start:end] == idx)
            pos.append(start + int(hit[0]))
        self._px_idx = np.array(pos, dtype=np.intp)

        # --- A: dynamics (6H) | input box (3H) | accel (3H) | altitude (H)
        ar: list[int] = []
        ac: list[int] = []
        av: list[float] = []

        def put(r: int, col: int, v: float) -> None:
            ar.append(r); ac.append(col); av.append(v)

        for t in range(h):  # rows for x_{t+1}
            for k in range(3):
                rp, rv = 6 * t + k, 6 * t + 3 + k
                put(rp, 6 * t + k, 1.0)
                put(rv, 6 * t + 3 + k, 1.0)
                if t > 0:
                    put(rp, 6 * (t - 1) + k, -1.0)
                    put(rp, 6 * (t - 1) + 3 + k, -self._apv[k])
                    put(rv, 6 * (t - 1) + 3 + k, -self._a[k])
                put(rp, nx + 3 * t + k, -self._bp[k])
                put(rv, nx + 3 * t + k, -self._bv[k])
        self._row_box = 6 * h
        for t in range(h):
            for k in range(3):
                put(self._row_box + 3 * t + k, nx + 3 * t + k, 1.0)
        self._row_acc = self._row_box + 3 * h
        for t in range(h):
            for k in range(3):
                r = self._row_acc + 3 * t + k
                put(r, 6 * t + 3 + k, 1.0)
                if t > 0:
                    put(r, 6 * (t - 1) + 3 + k, -1.0)
        self._row_alt = self._row_acc + 3 * h
        for t in range(h):
            put(self._row_alt + t, 6 * t + 2, 1.0)
        m = self._row_alt + h
        self._m = m
        self._A = sp.csc_matrix((av, (ar, ac)), shape=(m, self._n))
        self._A.sort_indices()
        l0 = np.zeros(m)
        u0 = np.zeros(m)
        box = np.tile(self._umax, h)
        l0[self._row_box: self._row_acc] = -box
        u0[self._row_box: self._row_acc] = box
        l0[self._row_acc: self._row_alt] = -self._dv_max
        u0[self._row_acc: self._row_alt] = self._dv_max
        self._alt_lo = -c.max_altitude_m  # p_z >= -ceiling
        self._alt_hi = -c.min_altitude_m  # p_z <= -floor
        l0[self._row_alt:] = self._alt_lo
        u0[self._row_alt:] = self._alt_hi
        self._l0, self._u0 = l0, u0

    # ------------------------------------------------------------------ public
    def reset(self) -> None:
        """Forget the previous plan and the warm start (e.g. after a mode change or a long gap)."""
        self._prev_u: NDArray[np.float64] | None = None  # (H, 3) inputs of the last accepted plan
        self._shifts = 0
        self._ws_x: NDArray[np.float64] | None = None
        self._ws_y: NDArray[np.float64] | None = None
        self._ws_p0 = np.zeros(3)
        self._solver.warm_start(x=np.zeros(self._n), y=np.zeros(self._m))

    def solve(
        self,
        pos_ned_m: ArrayLike,
        vel_ned_m_s: ArrayLike,
        reference_ned_m: ArrayLike,
        neighbour_plans_ned_m: ArrayLike | None = None,
        neighbour_offsets_ned_m: ArrayLike | None = None,
        neighbour_weights: ArrayLike | None = None,
        last_command_ned_m_s: ArrayLike | None = None,
    ) -> MpcResult:
        """One tick. Raises ValueError on malformed/non-finite input (the runtime validates upstream).

        ``reference_ned_m``: (H, 3) for p_1..p_H or (3,) held over the horizon.
        ``neighbour_plans_ned_m``: (k, H, 3), row t at the same instant as our p_{t+1}.
        ``neighbour_offsets_ned_m``: (k, 3), delta_ij = slot_i - slot_j.
        ``last_command_ned_m_s``: u_{-1} for the smoothness term; defaults to the measured velocity.
        """
        c = self.config
        h = self._h
        p0 = _vec3(pos_ned_m, "pos_ned_m")
        v0 = _vec3(vel_ned_m_s, "vel_ned_m_s")
        ref = np.asarray(reference_ned_m, dtype=np.float64)
        if ref.shape == (3,):
            ref = np.repeat(ref[None, :], h, axis=0)
        elif ref.shape != (h, 3):
            raise ValueError(f"reference must be (3,) or ({h}, 3), got {ref.shape}")
        if not math.isfinite(float(ref.sum())):
            raise ValueError("reference contains non-finite values")
        plans, offs, w = self._neighbours(neighbour_plans_ned_m, neighbour_offsets_ned_m, neighbour_weights)
        u_last = v0 if last_command_ned_m_s is None else _vec3(last_command_ned_m_s, "last_command_ned_m_s")

        # The QP is posed in positions relative to p0 (translation invariance): its data stay
        # O(1) wherever the swarm is, which keeps OSQP's tolerances and scaling meaningful.
        rho = c.formation_weight_rho
        wq = c.tracking_weight
        wsum = float(w.sum())
        ref_rel = ref - p0
        lin = wq * ref_rel
        const = wq * float(np.vdot(ref_rel, ref_rel)) + c.smoothness_weight * float(u_last @ u_last)
        k = w.shape[0]
        if k:
            targets = plans + (offs - p0)[:, None, :]  # (k, H, 3): where each neighbour wants us
            flat = targets.reshape(k, 3 * h)
            lin = lin + rho * (w @ flat).reshape(h, 3)
            const += rho * float(w @ np.einsum("ij,ij->i", flat, flat))
        q = self._q
        q[: self._nx].reshape(h, 6)[:, :3] = -2.0 * lin
        q[self._nx: self._nx + 3] = -2.0 * c.smoothness_weight * u_last

        if abs(wsum - self._weight_sum) > 1e-12:
            self._solver.update(Px=np.full(3 * h, 2.0 * (wq + rho * wsum)), Px_idx=self._px_idx)
            self._weight_sum = wsum
            self.matrix_update_count += 1

        lo = self._l0.copy()
        up = self._u0.copy()
        first = np.concatenate([self._apv * v0, self._a * v0])
        lo[:6] = first
        up[:6] = first
        relaxed = self._repair_bounds(p0, v0, lo, up)
        if self._ws_x is not None:
            xs = self._ws_x
            xs[: self._nx].reshape(h, 6)[:, :3] += self._ws_p0 - p0
            self._raw.warm_start(xs, self._ws_y)
            self._ws_x = None
        self._raw.update_data_vec(q, lo, up)
        self._raw.solve()
        info = self._raw.info
        status_val = int(info.status_val)
        iters = int(info.iter)
        solve_time = float(info.solve_time)
        x = np.array(self._raw.solution.x, dtype=np.float64)
        finite = math.isfinite(float(x.sum()))
        if status_val == _STATUS_SOLVED and finite:
            u_plan = np.clip(x[self._nx:].reshape(h, 3), -self._umax, self._umax)
            states = x[: self._nx].reshape(h, 6)
            self._prev_u = u_plan
            self._shifts = 0
            self._prepare_warm_start(x, np.array(self._raw.solution.y, dtype=np.float64), p0)
            return MpcResult(
                command_vel_ned_m_s=u_plan[0].copy(),
                plan_pos_ned_m=states[:, :3] + p0,
                plan_vel_ned_m_s=states[:, 3:].copy(),
                converged=True,
                status=str(info.status),
                source="mpc",
                iterations=iters,
                solve_time_s=solve_time,
                cost=float(info.obj_val) + const,
                bounds_relaxed=relaxed,
                plan_cmd_ned_m_s=u_plan,
            )
        if status_val in _STATUS_BAD or not finite:
            # Do not warm-start the next tick from a diverged or infeasible iterate.
            self._raw.warm_start(np.zeros(self._n), np.zeros(self._m))
        return self._fallback(p0, v0, ref, plans, offs, w, str(info.status), iters, solve_time, relaxed)

    # ------------------------------------------------------------------ internals
    def _neighbours(
        self, plans: ArrayLike | None, offs: ArrayLike | None, weights: ArrayLike | None
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        h = self._h
        if plans is None or offs is None:
            if plans is not None or offs is not None:
                raise ValueError("neighbour plans and offsets must be given together")
            return np.zeros((0, h, 3)), np.zeros((0, 3)), np.zeros(0)
        pl = np.asarray(plans, dtype=np.float64)
        of = np.asarray(offs, dtype=np.float64)
        if pl.ndim != 3 or pl.shape[1:] != (h, 3):
            raise ValueError(f"neighbour plans must be (k, {h}, 3), got {pl.shape}")
        k = pl.shape[0]
        if of.shape != (k, 3):
            raise ValueError(f"neighbour offsets must be ({k}, 3), got {of.shape}")
        if k > self.config.max_neighbours:
            raise ValueError(f"{k} neighbours exceed max_neighbours={self.config.max_neighbours}")
        if weights is None:
            w = np.ones(k)
        else:
            w = np.asarray(weights, dtype=np.float64).reshape(-1)
            if w.shape != (k,):
                raise ValueError(f"neighbour weights must be ({k},), got {w.shape}")
            if not math.isfinite(float(w.sum())) or (k and float(w.min()) < 0.0):
                raise ValueError("neighbour weights must be finite and >= 0")
        if not (math.isfinite(float(pl.sum())) and math.isfinite(float(of.sum()))):
            raise ValueError("neighbour plans/offsets contain non-finite values")
        return pl, of, w

    def _repair_bounds(self, p0: NDArray, v0: NDArray, lo: NDArray, up: NDArray) -> bool:
        """Fill the per-tick state-constraint bounds, repaired so they are satisfiable from (p0, v0).

        Returns True when a bound had to be moved. Altitude rows are relative to p0 (like the QP).
        """
        relaxed = False
        dv = self._dv_max3
        # Box + accel are jointly feasible iff |v0_k| <= umax_k + dv/(1-a_k) (braking at the box).
        need = (np.abs(v0) - self._umax) * self._bv
        if need[0] > dv[0] or need[1] > dv[1] or need[2] > dv[2]:
            dv = np.where(need > dv, need * (1.0 + 1e-9) + 1e-9, dv)
            lo[self._row_acc: self._row_alt].reshape(self._h, 3)[:] = -dv
            up[self._row_acc: self._row_alt].reshape(self._h, 3)[:] = dv
            relaxed = True
        lo[self._row_acc: self._row_acc + 3] = v0 - dv
        up[self._row_acc: self._row_acc + 3] = v0 + dv
        pz0, vz0 = float(p0[2]), float(v0[2])
        lo_alt = lo[self._row_alt:]
        up_alt = up[self._row_alt:]
        lo_alt[:] = self._alt_lo - pz0
        up_alt[:] = self._alt_hi - pz0
        # Altitude: move a bound out to the fastest climb (descent) only where it is unreachable.
        a, bv, apv, bp = float(self._a[2]), float(self._bv[2]), float(self._apv[2]), float(self._bp[2])
        umax, dvz = float(self._umax[2]), float(dv[2])
        decel = max(min(dvz, bv * umax), 1e-12)
        cprime = dvz / bv
        for sign, alt, bound in ((1.0, up_alt, self._alt_hi), (-1.0, lo_alt, self._alt_lo)):
            # sign=+1: floor (p_z <= alt_hi) threatened by v_z > 0 (down); sign=-1: the ceiling.
            pz, vz = sign * pz0, sign * vz0
            vpos = max(vz, 0.0)
            # Upper bound on how far the fastest reversal still travels toward the bound.
            if pz + self.config.dt_s * vpos * (vpos / decel + 1.0) < sign * bound - 1e-9:
                continue
            # Greedy reversal (as hard as box and accel allow) minimises every sign*p_z,t at once.
            for t in range(self._h):
                u = max(-umax, vz - cprime)
                pz = pz + apv * vz + bp * u
                vz = a * vz + bv * u
                reach = sign * (pz + 1e-7) - pz0
                if (sign > 0 and reach > alt[t]) or (sign < 0 and reach < alt[t]):
                    alt[t] = reach
                    relaxed = True
        return relaxed

    def _prepare_warm_start(self, x: NDArray, y: NDArray, p0: NDArray) -> None:
        """Keep this solution advanced by one step (receding horizon) to warm-start the next tick.

        Applied at the next solve, once the new p0 is known (positions are relative to p0).
        """
        h = self._h
        xs = np.empty_like(x)
        st = x[: self._nx].reshape(h, 6)
        xst = xs[: self._nx].reshape(h, 6)
        xst[:-1] = st[1:]
        xst[-1] = st[-1]
        uu = x[self._nx:].reshape(h, 3)
        xsu = xs[self._nx:].reshape(h, 3)
        xsu[:-1] = uu[1:]
        xsu[-1] = uu[-1]
        ys = y.copy()
        for start, width in ((0, 6), (self._row_box, 3), (self._row_acc, 3), (self._row_alt, 1)):
            blk = ys[start: start + width * h].reshape(h, width)
            blk[:-1] = y[start + width: start + width * h].reshape(h - 1, width)
        self._ws_x, self._ws_y, self._ws_p0 = xs, ys, p0

    def _fallback(
        self, p0: NDArray, v0: NDArray, ref: NDArray, plans: NDArray, offs: NDArray, w: NDArray,
        status: str, iters: int, solve_time: float, relaxed: bool,
    ) -> MpcResult:
        c = self.config
        h = self._h
        if self._prev_u is not None and self._shifts < h - 1:
            self._shifts += 1
            s = self._shifts
            u_seq = np.concatenate([self._prev_u[s:], np.repeat(self._prev_u[-1:], s, axis=0)])
            source = "shifted"
        else:
            err = c.tracking_weight * (p0 - ref[0])
            if w.size:
                err = err + c.formation_weight_rho * (w @ ((p0[None, :] - plans[:, 0, :]) - offs))
            u = -c.fallback_gain_1_s * err
            over = np.max(np.abs(u) / self._umax)
            if over > 1.0:
                u = u / over  # direction-preserving saturation to the per-axis box
            u_seq = np.repeat(u[None, :], h, axis=0)
            self._prev_u = None
            source = "consensus"
        u_seq = np.clip(u_seq, -self._umax, self._umax)
        states = (self._phi @ np.concatenate([p0, v0]) + self._gam @ u_seq.reshape(-1)).reshape(h, 6)
        return MpcResult(
            command_vel_ned_m_s=u_seq[0].copy(),
            plan_pos_ned_m=states[:, :3].copy(),
            plan_vel_ned_m_s=states[:, 3:].copy(),
            converged=False,
            status=status,
            source=source,
            iterations=iters,
            solve_time_s=solve_time,
            cost=float("nan"),
            bounds_relaxed=relaxed,
            plan_cmd_ned_m_s=u_seq,
        )


class _RawSolver:
    """The OSQP calls of the hot path, without the Python wrapper's per-call bookkeeping.

    osqp-python's ``OSQP.update``/``solve`` add tens of microseconds per tick (a derivative
    cache and a namespace copy of ``info``); the underlying pybind11 solver exposes the same
    operations. Falls back to the public API if a future osqp release hides it.
    """

    def __init__(self, solver: osqp.OSQP) -> None:
        self._pub = solver
        ext = getattr(solver, "_solver", None)
        needed = ("update_data_vec", "solve", "warm_start", "info", "solution")
        self._ext = ext if ext is not None and all(hasattr(ext, n) for n in needed) else None
        self._res = None

    def update_data_vec(self, q: NDArray, l: NDArray, u: NDArray) -> None:
        if self._ext is not None:
            self._ext.update_data_vec(q, l, u)
        else:
            self._pub.update(q=q, l=l, u=u)

    def warm_start(self, x: NDArray, y: NDArray | None) -> None:
        if self._ext is not None:
            self._ext.warm_start(x, y)
        else:
            self._pub.warm_start(x=x, y=y)

    def solve(self) -> None:
        if self._ext is not None:
            self._ext.solve()
        else:
            self._res = self._pub.solve(raise_error=False)

    @property
    def info(self):  # noqa: ANN201 - osqp's info object (status, status_val, iter, solve_time, obj_val)
        return self._ext.info if self._ext is not None else self._res.info

    @property
    def solution(self):  # noqa: ANN201 - osqp's solution object (x, y)
        return self._ext.solution if self._ext is not None else self._res


def _vec3(x: ArrayLike, name: str) -> NDArray[np.float64]:
    a = np.asarray(x, dtype=np.float64)
    if a.shape != (3,):
        raise ValueError(f"{name} must be a (3,) NED vector, got shape {a.shape}")
    if not math.isfinite(float(a.sum())):  # any NaN/inf makes the sum non-finite
        raise ValueError(f"{name} contains non-finite values")
    return a
