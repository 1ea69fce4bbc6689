"""One drone's local distributed MPC in 3D NED, on OSQP: built once, then only vectors change.

Model (what a velocity-controlled multirotor does): the flight controller tracks the velocity
setpoint ``u`` with a first-order lag per axis, ``dv/dt = (u - v) / tau`` (tau_xy, tau_z), and
``dp/dt = v``. Discretised exactly (zero-order hold) at ``dt``: with ``a = exp(-dt / tau)``::

    v[t+1] = a v[t] + (1 - a) u[t]
    p[t+1] = p[t] + tau (1 - a) v[t] + (dt - tau (1 - a)) u[t]

Problem solved each tick, over the setpoints u[0..H-1] (predicted x[1..H] = (p, v))::

    min  sum_{t=1..H} [ q_w |p_t - r_t|^2 + rho sum_j w_j |(p_t - pj_t) - delta_ij|^2 ]
       + sum_{t=0..H-1} [ R |u_t - u_{t-1}|^2 + e |u_t|^2 ]                (u_{-1} = last command)
    s.t. dynamics above from the measured x[0];
         |u_t,x|, |u_t,y| <= max_speed_xy,  |u_t,z| <= max_speed_z          (per axis, hard)
         |v_t+1,k - v_t,k| <= max_accel * dt                                 (per axis)
         min_altitude <= -p_t,z <= max_altitude

Condensed: the states are eliminated (they are affine in u and the measured state), positions
are taken relative to p0, and the three axes decouple, so the QP has 3H variables and 7H rows.
``pj_t`` is neighbour j's broadcast plan at the same instant as our ``p_t`` (the runtime aligns
plans in time). Because ``sum_j w_j |p - pj - delta_j|^2 = W |p|^2 - 2 p . sum_j w_j (pj + delta_j)
+ const`` with ``W = sum_j w_j``, the neighbours enter *only* through the linear cost term and
the scalar W in P. So the QP has no per-neighbour variables at all: a changing number of
neighbours only changes ``q`` (every tick) and, when W changes, the values of P through
``update(Px=)`` on the same sparsity pattern (OSQP refactors numerically; no new ``setup``).
``max_neighbours`` only bounds the input.

Avoidance (``max_obstacles > 0``): a second QP with one slack per constrained step and row slots
for soft, linearised separating half-spaces against other drones' aligned plans; a tick with a
drone near solves it, any other tick the QP above (``_avoid_bounds``, docs/control.md).

State constraints can be unsatisfiable from the measured state (a gust pushed the drone
faster than the box allows, or it is below the altitude floor / descending into it too fast).
Rather than fail every tick, the bounds are *repaired* for that tick only, deterministically:
the acceleration bound on an axis is widened to what braking at the box limit needs, and an
altitude bound is moved out to the fastest achievable climb (descent) trajectory. The result
reports ``bounds_relaxed``.

Fallback ladder: if OSQP does not return "solved" or "solved inaccurate" (iteration cap, time limit,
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
#: OSQP's verdict when its cap ends a solve with the residuals within 10x the tolerances. Taken
#: as an answer (converged=False): the command is clipped to the box and filtered like any other,
#: and in dense traffic (long chains of active slew rows) it was most of the capped solves, each
#: of which otherwise fell back to the previous plan.
_STATUS_NEARLY = int(osqp.SolverStatus.OSQP_SOLVED_INACCURATE)
_STATUS_BAD = {
    int(osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE),
    int(osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE),
    int(osqp.SolverStatus.OSQP_DUAL_INFEASIBLE),
    int(osqp.SolverStatus.OSQP_DUAL_INFEASIBLE_INACCURATE),
    int(osqp.SolverStatus.OSQP_NON_CVX),
    int(osqp.SolverStatus.OSQP_UNSOLVED),
}

_OSQP_INF = 1.0e30  # OSQP_INFTY: what OSQP takes for an infinite bound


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
    osqp_rho: float = 0.1
    osqp_alpha: float = 1.6
    # Warm start from the previous solution as is (default) or advanced one step. Measured in
    # the closed-loop bench the shift does not lower iteration counts, and it is wrong when a
    # tick re-solves (e.g. after a fresh neighbour plan) without time having advanced.
    warm_start_shift: bool = False
    # Command slew limit (m/s^2): |u_t - u_{t-1}| <= this * dt per axis, and the first setpoint
    # within this * command_period_s of the last one sent (the MPC re-plans every tick). An
    # autopilot that shapes its velocity input (ArduCopter: jerk-limited) answers a faster-changing
    # command with an amplitude-dependent lag no linear model holds, so the MPC plans only commands
    # the autopilot can follow (both these rows and the modelled-acceleration rows act: in the
    # ArduCopter-fitted mock the formation settled only with both). None: no slew limit.
    max_command_accel_m_s2: float | None = None
    command_period_s: float | None = None
    # Collision avoidance against other drones' plans (class docstring, docs/control.md
    # "Avoidance in the MPC"). 0: no avoidance rows at all (the QP of formation flight alone).
    max_obstacles: int = 0
    avoid_stride: int = 4              # constrained steps: every this many horizon steps, and the last
    avoid_rows_per_step: int = 6       # drones kept clear of at one step (the nearest, if more)
    avoid_activation_m: float = 1.0    # a drone gets a row where the linearisation plan passes within radius + this
    avoid_slack_weight: float = 100.0  # quadratic penalty of the per-step slack (soft rows: always feasible)
    avoid_slack_linear: float = 30.0   # linear penalty: the slack stays 0 unless the rows cannot be met
    #: Keep right: a row's normal is turned left (about down) by up to this angle, in full when the
    #: drone lies straight between the plan and its reference, so the plan swerves right of it,
    #: as every drone's does (a head-on pair or a ring would otherwise stop dead). 0: off.
    avoid_keep_right_rad: float = 0.0
    #: Climb over: a row against a drone marked to be passed over (``obstacle_climb``) has its
    #: normal's elevation raised by up to this angle, in full when that drone lies straight in the
    #: way to the reference and the reference is beyond it, so the plan goes over it while the
    #: other drone's rows stay level (the pair splits vertically as well as sideways). 0: off.
    avoid_climb_rad: float = 0.0

    def __post_init__(self) -> None:
        ints = ("horizon_steps", "max_neighbours", "max_iter", "check_termination", "adaptive_rho_interval",
                "max_obstacles", "avoid_stride", "avoid_rows_per_step")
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
        if self.max_obstacles < 0 or self.avoid_stride < 1 or self.avoid_rows_per_step < 1:
            raise ValueError("MpcConfig: max_obstacles >= 0, avoid_stride >= 1, avoid_rows_per_step >= 1")
        for name in ("avoid_activation_m", "avoid_slack_weight", "avoid_slack_linear"):
            val = float(getattr(self, name))
            if not (math.isfinite(val) and val > 0.0):
                raise ValueError(f"MpcConfig.{name} must be finite and > 0, got {val!r}")
        positive = ("dt_s", "max_speed_xy_m_s", "max_speed_z_m_s", "max_accel_m_s2", "fc_tau_xy_s",
                    "fc_tau_z_s", "time_limit_s", "eps_abs", "eps_rel")
        for name in positive:
            val = float(getattr(self, name))
            if not (math.isfinite(val) and val > 0.0):
                raise ValueError(f"MpcConfig.{name} must be finite and > 0, got {val!r}")
        for name in ("tracking_weight", "formation_weight_rho", "smoothness_weight", "effort_weight",
                     "fallback_gain_1_s", "avoid_keep_right_rad", "avoid_climb_rad"):
            val = float(getattr(self, name))
            if not (math.isfinite(val) and val >= 0.0):
                raise ValueError(f"MpcConfig.{name} must be finite and >= 0, got {val!r}")
        if self.tracking_weight + self.effort_weight <= 0.0:
            raise ValueError("MpcConfig: tracking_weight + effort_weight must be > 0 (else the QP is unbounded)")
        if not (math.isfinite(self.min_altitude_m) and math.isfinite(self.max_altitude_m)
                and self.min_altitude_m < self.max_altitude_m):
            raise ValueError("MpcConfig: need finite min_altitude_m < max_altitude_m")
        if (self.max_command_accel_m_s2 is None) != (self.command_period_s is None):
            raise ValueError("MpcConfig: max_command_accel_m_s2 and command_period_s are set together")
        for name in ("max_command_accel_m_s2", "command_period_s"):
            val = getattr(self, name)
            if val is not None and not (math.isfinite(val) and val > 0.0):
                raise ValueError(f"MpcConfig.{name} must be finite and > 0, got {val!r}")


@dataclass(frozen=True, slots=True)
class MpcResult:
    """One tick's answer. Arrays are NED. ``plan_*`` has H rows: t+1 .. t+H steps ahead.

    ``source``: "mpc" (OSQP solved, or nearly: ``converged`` False), "shifted" (previous plan, one step on) or "consensus".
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
    #: Avoidance rows in use this tick, and the largest slack the solution needed (m; 0: every
    #: row met, i.e. the plan keeps every given radius at every constrained step).
    avoid_rows: int = 0
    avoid_slack_m: float = 0.0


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
    """A drone's local MPC. ``solve`` once per tick; the OSQP problem is set up once in __init__.

    Condensed formulation: the decision vector is the H velocity setpoints per axis, stored
    axis-major (``z[k*H + t] = u_t[k]``); positions and velocities are affine in it,
    ``p_k = f_k(v0) + Gp_k u_k``, ``v_k = g_k(v0) + Gv_k u_k`` (relative to p0). The axes are
    decoupled, so P is block diagonal (three dense H x H blocks) and A holds the input box
    (identity), the acceleration rows (lower triangular) and the altitude rows.
    """

    def __init__(self, config: MpcConfig) -> None:
        self.config = config
        c = config
        h = c.horizon_steps
        self._h = h
        self._n = 3 * h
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
        self._solver = self._setup(self._P, self._A, self._l0, self._u0)
        self._raw = _RawSolver(self._solver)
        self._solver_av: osqp.OSQP | None = None
        if self._avoid:  # the QP with avoidance rows, for the ticks a drone comes near
            self._solver_av = self._setup(self._P_av, self._A_av, self._l0_av, self._u0_av)
            self._raw_av = _RawSolver(self._solver_av)
        self._build_hot()
        self._ones = [np.ones(k) for k in range(c.max_neighbours + 1)]  # default weights, read-only
        for arr in self._ones:
            arr.flags.writeable = False
        self._weight_sum = 0.0
        self.reset()

    # ------------------------------------------------------------------ construction
    def _build_prediction(self) -> None:
        """Per-axis prediction matrices of the exact ZOH lag model (positions relative to p0)."""
        h = self._h
        self._gp = np.zeros((3, h, h))  # p_t+1 = fp[t] v0 + sum_s gp[t, s] u_s
        self._gv = np.zeros((3, h, h))
        self._fp = np.zeros((3, h))
        self._fv = np.zeros((3, h))
        for k in range(3):
            ad = np.array([[1.0, self._apv[k]], [0.0, self._a[k]]])
            bd = np.array([self._bp[k], self._bv[k]])
            powers = [np.eye(2)]
            for _ in range(h):
                powers.append(ad @ powers[-1])
            for t in range(h):
                self._fp[k, t] = powers[t + 1][0, 1]
                self._fv[k, t] = powers[t + 1][1, 1]
                for s in range(t + 1):
                    g = powers[t - s] @ bd
                    self._gp[k, t, s] = g[0]
                    self._gv[k, t, s] = g[1]
        self._gp_t = np.ascontiguousarray(self._gp.transpose(0, 2, 1))
        # Acceleration rows: v_{t+1} - v_t for t = 0..H-1 (v_0 measured).
        diff = np.eye(h) - np.eye(h, k=-1)
        self._acc = np.array([diff @ self._gv[k] for k in range(3)])
        self._acc_f = np.array([diff @ self._fv[k] - np.eye(h)[0] for k in range(3)])  # x v0_k
        n = 3 * h
        # Hot-path matrices. "tm" = time-major (t*3 + axis), the layout of (H, 3) arrays.
        self._gtm = np.zeros((n, n))  # (Gp^T lin) for a time-major lin, axis-major result
        self._gf = np.zeros((n, 3))  # Gp^T (fp * v0)
        self._e0 = np.zeros((n, 3))  # picks u_0 of each axis
        self._ftm = np.zeros((n, 3))  # free response fp * v0, time-major
        for k in range(3):
            self._gtm[k * h:(k + 1) * h, k::3] = self._gp[k].T
            self._gf[k * h:(k + 1) * h, k] = self._gp[k].T @ self._fp[k]
            self._e0[k * h, k] = 1.0
            self._ftm[k::3, k] = self._fp[k]
        # Plan prediction: states (time-major rows t*6 + [p, v]) = gbig @ u + fbig @ v0.
        self._gbig = np.zeros((6 * h, n))
        self._fbig = np.zeros((6 * h, 3))
        for k in range(3):
            self._gbig[k::6, k * h:(k + 1) * h] = self._gp[k]
            self._gbig[3 + k::6, k * h:(k + 1) * h] = self._gv[k]
            self._fbig[k::6, k] = self._fp[k]
            self._fbig[3 + k::6, k] = self._fv[k]
        # Receding-horizon shift of the axis-major solution (last step repeated).
        idx = np.arange(n).reshape(3, h)
        self._x_shift = np.concatenate([idx[:, 1:], idx[:, -1:]], axis=1).reshape(-1)

    def _build_qp(self) -> None:
        c = self.config
        h, n = self._h, self._n
        diff = np.eye(h) - np.eye(h, k=-1)  # (u_t - u_{t-1}); u_{-1} enters q
        tri_r, tri_c = np.triu_indices(h)
        # P = W_pos * G1 + G2 on a fixed pattern: full upper triangle of each axis block, stored
        # even where a value is zero, so ``update(Px=)`` never changes the sparsity.
        rows = np.concatenate([tri_r + k * h for k in range(3)])
        cols = np.concatenate([tri_c + k * h for k in range(3)])
        g1 = np.concatenate([(2.0 * self._gp[k].T @ self._gp[k])[tri_r, tri_c] for k in range(3)])
        g2_blk = 2.0 * (c.smoothness_weight * diff.T @ diff + c.effort_weight * np.eye(h))
        g2 = np.tile(g2_blk[tri_r, tri_c], 3)
        # Avoidance: one slack variable per constrained step, after the 3H setpoints.
        self._avoid = c.max_obstacles > 0
        steps = np.arange(c.avoid_stride - 1, h, c.avoid_stride) if self._avoid else np.zeros(0, dtype=int)
        if self._avoid and steps[-1] != h - 1:
            steps = np.append(steps, h - 1)
        self._av_steps = steps
        n_slack = len(steps)
        nx = n + n_slack
        self._nx = nx
        slack_idx = np.arange(n, nx)
        rows = np.concatenate([rows, slack_idx])
        cols = np.concatenate([cols, slack_idx])
        g1 = np.concatenate([g1, np.zeros(n_slack)])
        g2 = np.concatenate([g2, np.full(n_slack, 2.0 * c.avoid_slack_weight)])
        order = np.lexsort((rows, cols))  # CSC order: by column, then row (the slacks last)
        rows, cols, g1, g2 = rows[order], cols[order], g1[order], g2[order]
        nnz = rows.size - n_slack  # the setpoints' entries; the slack diagonal follows them
        self._g1, self._g2 = g1[:nnz], g2[:nnz]
        self._g1_av, self._g2_av = g1, g2
        indptr = np.searchsorted(cols[:nnz], np.arange(n + 1))
        self._P = sp.csc_matrix((c.tracking_weight * self._g1 + self._g2, rows[:nnz], indptr), shape=(n, n))
        indptr_av = np.searchsorted(cols, np.arange(nx + 1))
        self._P_av = sp.csc_matrix((c.tracking_weight * g1 + g2, rows, indptr_av), shape=(nx, nx))
        # A: input box (3H, identity) | acceleration (3H, lower-triangular blocks) | altitude (H)
        #    | command slew (3H, bidiagonal: u_0, u_t - u_{t-1}), only with max_command_accel.
        box = sp.identity(n, format="csc")
        acc = sp.block_diag([sp.csc_matrix(self._acc[k]) for k in range(3)], format="csc")
        alt = sp.hstack([sp.csc_matrix((h, 2 * h)), sp.csc_matrix(self._gp[2])], format="csc")
        blocks = [box, acc, alt]
        self._slew = c.max_command_accel_m_s2 is not None
        if self._slew:
            blocks.append(sp.block_diag([sp.csc_matrix(diff)] * 3, format="csc"))
        a_mat = sp.vstack(blocks, format="csc")
        a_mat.sort_indices()
        m_base = a_mat.shape[0]
        self._A = a_mat
        self._m = m_base
        if self._avoid:
            a_av = sp.vstack([sp.hstack([a_mat, sp.csc_matrix((m_base, n_slack))]), self._avoid_rows()],
                             format="csc")
            a_av.sort_indices()
            self._A_av = a_av
            self._m_av = a_av.shape[0]
            self._row_avoid = m_base + n_slack
            self._map_avoid_entries()
        self._row_acc = n
        self._row_alt = 2 * n
        self._row_slew = 2 * n + h
        l0 = np.empty(self._m)
        u0 = np.empty(self._m)
        umax = np.repeat(self._umax, h)
        l0[:n] = -umax
        u0[:n] = umax
        l0[n: 2 * n] = -self._dv_max
        u0[n: 2 * n] = self._dv_max
        self._alt_lo = -c.max_altitude_m  # p_z >= -ceiling
        self._alt_hi = -c.min_altitude_m  # p_z <= -floor
        l0[2 * n: 2 * n + h] = self._alt_lo
        u0[2 * n: 2 * n + h] = self._alt_hi
        if self._slew:
            step = c.max_command_accel_m_s2 * c.dt_s
            l0[self._row_slew:m_base] = -step
            u0[self._row_slew:m_base] = step
            self._slew_first_s = c.max_command_accel_m_s2 * c.command_period_s
            # per axis, as Python numbers: the row of u_0, the box, the reach of one step's accel
            self._slew_first_axes = tuple(
                (self._row_slew + h * k, float(self._umax[k]), self._dv_max / float(self._bv[k])) for k in range(3))
        self._l0, self._u0 = l0, u0
        if self._avoid:  # slacks >= 0; the slots start unused (no bound at all)
            self._l0_av = np.concatenate([l0, np.zeros(n_slack), np.full(self._m_av - self._row_avoid, -_OSQP_INF)])
            self._u0_av = np.concatenate([u0, np.full(self._m_av - m_base, _OSQP_INF)])
        self._umax_rows = umax
        # Row offsets that are affine in the measured state x0 = (p0, v0): bounds -= moff @ x0.
        moff = np.zeros((self._m, 6))
        for k in range(3):
            moff[n + k * h: n + (k + 1) * h, 3 + k] = self._acc_f[k]
        moff[2 * n: 2 * n + h, 2] = 1.0
        moff[2 * n: 2 * n + h, 5] = self._fp[2]
        self._moff = moff
        rows_y = np.arange(self._m).reshape(-1, h)  # every row block is (axis or altitude) x time
        self._y_shift = np.concatenate([rows_y[:, 1:], rows_y[:, -1:]], axis=1).reshape(-1)
        self._y_keep = np.ones((rows_y.shape[0], h))
        self._y_keep[:, -1] = 0.0
        self._y_keep = self._y_keep.reshape(-1)
        self._set_alpha(c.tracking_weight)

    def _setup(self, p_mat: sp.csc_matrix, a_mat: sp.csc_matrix, l0: NDArray, u0: NDArray) -> osqp.OSQP:
        c = self.config
        solver = osqp.OSQP()
        solver.setup(
            p_mat, np.zeros(p_mat.shape[0]), a_mat, l0.copy(), u0.copy(),
            verbose=False, warm_starting=True, polishing=False,
            eps_abs=c.eps_abs, eps_rel=c.eps_rel, max_iter=c.max_iter, time_limit=c.time_limit_s,
            check_termination=c.check_termination, adaptive_rho=True,
            adaptive_rho_interval=c.adaptive_rho_interval, rho=c.osqp_rho, alpha=c.osqp_alpha,
        )
        self.setup_count += 1
        return solver

    def _avoid_rows(self) -> sp.csc_matrix:
        """The slack box (T rows), then S row slots per constrained step t for
        ``n . (p_t - p0) + s_t >= b``, ``n`` a unit normal away from one drone.

        A slot's pattern is fixed (all three axes of u_0..u_t, and s_t) and its values start at
        zero; a tick that uses slots writes their normals into A (``_avoid_bounds``), which OSQP
        refactors numerically on the same pattern. Unused slots keep zero normals and a bound no
        plan reaches.
        """
        c = self.config
        h, n = self._h, self._n
        steps = self._av_steps
        n_slack = len(steps)
        per = c.avoid_rows_per_step
        ri: list[NDArray] = []
        ci: list[NDArray] = []
        for ti, t in enumerate(steps):
            for slot in range(per):
                r = ti * per + slot
                for k in range(3):
                    ri.append(np.full(t + 1, r))
                    ci.append(k * h + np.arange(t + 1))
                ri.append(np.array([r]))
                ci.append(np.array([n + ti]))
        r_all, c_all = np.concatenate(ri), np.concatenate(ci)
        rows = sp.csc_matrix((np.ones(r_all.size), (r_all, c_all)), shape=(n_slack * per, n + n_slack))
        rows.sort_indices()
        slack_box = sp.hstack([sp.csc_matrix((n_slack, n)), sp.identity(n_slack, format="csc")])
        # Positions at the constrained steps, for the linearisation: p_t - p0 = G u + F v0.
        pos_rows = (6 * steps[:, None] + np.arange(3)[None, :]).reshape(-1)
        self._av_g = np.ascontiguousarray(self._gbig[pos_rows])
        self._av_f = np.ascontiguousarray(self._fbig[pos_rows])
        self._av_fp = np.ascontiguousarray(self._fp[:, steps].T)  # (T, 3): free response per unit v0
        self._av_t_s = (steps + 1) * c.dt_s
        return sp.vstack([slack_box, rows], format="csc")

    def _map_avoid_entries(self) -> None:
        """Where each slot's normal coefficients sit in A.data (CSC), for ``update_data_mat``, and
        the padded index arrays that let a tick fill every slot in use with one scatter."""
        c = self.config
        a_mat = self._A_av
        per = c.avoid_rows_per_step
        pos = {}
        for col in range(a_mat.shape[1]):
            for j in range(a_mat.indptr[col], a_mat.indptr[col + 1]):
                pos[(int(a_mat.indices[j]), col)] = j
        h = self._h
        steps = self._av_steps
        av_idx = []  # per step: (per, 3, t+1) positions of the normal's coefficients
        base = self._row_avoid
        for ti, t in enumerate(steps):
            idx = np.empty((per, 3, t + 1), dtype=np.int64)
            for slot in range(per):
                r = base + ti * per + slot
                for k in range(3):
                    for s_ in range(t + 1):
                        idx[slot, k, s_] = pos[(r, k * h + s_)]
            av_idx.append(idx)
        all_idx = np.concatenate([i.reshape(-1) for i in av_idx])
        # A slot g = ti * per + slot: its coefficients n_k gp[k, t, s] (k < 3, s <= t) go to
        # vals[pos_pad[g, k, s]]; the padding (s > t) to one spare element past the end.
        self._av_coef_pad = np.zeros((len(steps), 3, h))
        self._av_pos_pad = np.full((len(steps) * per, 3, h), all_idx.size, dtype=np.intp)
        start = 0
        for ti, t in enumerate(steps):
            self._av_coef_pad[ti, :, :t + 1] = self._gp[:, t, :t + 1]
            seg = start + np.arange(per * 3 * (t + 1)).reshape(per, 3, t + 1)
            self._av_pos_pad[ti * per:(ti + 1) * per, :, :t + 1] = seg
            start += seg.size
        # Set up with a representative normal in every slot; the first tick with rows overwrites
        # them all. OSQP 1.x re-runs its scaling on every matrix update (unscale, update, Ruiz,
        # full refactorisation), so the scaling fitted to these at setup does not stay.
        for ti, idx in enumerate(av_idx):
            coef = self._av_coef_pad[ti, :, :idx.shape[2]]
            a_mat.data[idx] = (coef / math.sqrt(2.0))[None, :, :] * np.array([1.0, 1.0, 0.0])[None, :, None]
        self._av_all_idx = all_idx.astype(np.int32)
        self._av_vals_pad = np.zeros(all_idx.size + 1)
        self._av_vals = self._av_vals_pad[:-1]  # a view: what OSQP gets

    def _set_alpha(self, alpha: float) -> None:
        """q = mq @ [lin_tm; v0; u_last] for the current weight alpha of |p_t|^2."""
        r_w = self.config.smoothness_weight
        self._mq = np.hstack([-2.0 * self._gtm, 2.0 * alpha * self._gf, -2.0 * r_w * self._e0])
        self._alpha = alpha

    def _build_hot(self) -> None:
        """Buffers and matrices of the per-tick path, laid out so a tick is a few numpy calls.

        z = [lin_tm (3H); v0; u_last; p0]: q is ``mq @ z[:3H+6]``, both bound vectors come from
        one product of the stacked row offsets with z's tail. X (row 0: reference - p0, rows
        1..k: where each neighbour wants us, time-major) holds the targets, whose weighted
        squares give the constant, sum_i ww_i |X_i|^2 with ww = [q_w, rho w_1, ..]. The q, bound
        and plan arithmetic is the same, operation for operation, as the straightforward
        formulation (so OSQP gets bit-identical data); only allocations and calls are saved.
        """
        c = self.config
        h, n, m = self._h, self._n, self._m
        kmax = c.max_neighbours
        self._x_buf = np.zeros((kmax + 1, n))
        self._x_buf3 = self._x_buf.reshape(kmax + 1, h, 3)  # a view of the same memory
        self._z = np.zeros(n + 9)
        self._z_lin = self._z[:n]
        self._z_q = self._z[:n + 6]
        self._z_tail = self._z[n:]
        self._ftm_t = np.ascontiguousarray(self._ftm.T)
        self._ww_default = []
        for k in range(kmax + 1):
            ww = np.empty(k + 1)
            ww[0] = c.tracking_weight
            ww[1:] = c.formation_weight_rho
            ww.flags.writeable = False
            self._ww_default.append(ww)
        self._ww_uniform = c.tracking_weight == c.formation_weight_rho
        moff9 = np.zeros((m, 9))  # row offsets on z's tail (v0, u_last, p0)
        moff9[:, 0:3] = self._moff[:, 3:6]
        moff9[:, 6:9] = self._moff[:, 0:3]
        self._moff_lu = np.vstack([moff9, moff9])
        self._lu0 = np.concatenate([self._l0, self._u0])
        self._neg_umax_rows = -self._umax_rows
        if self._avoid:  # the avoidance QP's buffers: [setpoints; slacks], [base rows; slacks; slots]
            self._q_av = np.full(self._nx, c.avoid_slack_linear)
            self._lo_av, self._up_av = self._l0_av.copy(), self._u0_av.copy()
            self._lo_av_slots = self._lo_av[self._row_avoid:]  # a view: the slots' lower bounds
            self._av_count = np.arange(c.max_obstacles * len(self._av_steps))
        self._no_obstacles = (np.zeros((0, h, 3)), np.zeros(0))
        self._free2 = [float(self._fp[k] @ self._fp[k]) for k in range(3)]  # |ftm e_k|^2
        # floats of the bound repair's no-op test (the common case)
        bv = self._bv.tolist()
        self._repair_floats = (
            float(self._umax[0]), float(self._umax[2]), bv, float(self._a[2]), float(self._apv[2]),
            float(self._bp[2]), float(c.dt_s))

    # ------------------------------------------------------------------ public
    def reset(self) -> None:
        """Forget the previous plan and the warm start (e.g. after a mode change or a long gap)."""
        self._prev_u: NDArray[np.float64] | None = None  # (H, 3) inputs of the last accepted plan
        self._shifts = 0
        self._ws_x: NDArray[np.float64] | None = None
        self._ws_y: NDArray[np.float64] | None = None
        self._raw.warm_start(np.zeros(self._n), np.zeros(self._m))
        if self._solver_av is not None:
            self._raw_av.warm_start(np.zeros(self._nx), np.zeros(self._m_av))

    def set_solver_limits(self, max_iter: int | None = None, time_limit_s: float | None = None) -> None:
        """Change OSQP's iteration cap / time limit in place (e.g. to the tick's remaining budget).

        A settings update, not a new ``setup``: the factorisation and warm start are kept.
        """
        kw: dict[str, float | int] = {}
        if max_iter is not None:
            if int(max_iter) != max_iter or max_iter < 1:
                raise ValueError(f"max_iter must be an integer >= 1, got {max_iter!r}")
            kw["max_iter"] = int(max_iter)
        if time_limit_s is not None:
            if not (math.isfinite(time_limit_s) and time_limit_s > 0.0):
                raise ValueError(f"time_limit_s must be finite and > 0, got {time_limit_s!r}")
            kw["time_limit"] = float(time_limit_s)
        if kw:
            self._solver.update_settings(**kw)
            if self._solver_av is not None:
                self._solver_av.update_settings(**kw)

    def predict(self, pos_ned_m: NDArray, vel_ned_m_s: NDArray, inputs_ned_m_s: NDArray
                ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The model's (H, 3) positions and velocities for an (H, 3) setpoint sequence."""
        u_ax = np.asarray(inputs_ned_m_s, dtype=np.float64).T  # (3, H)
        v0 = np.asarray(vel_ned_m_s, dtype=np.float64)
        pos = np.einsum("kts,ks->tk", self._gp, u_ax) + (self._fp * v0[:, None]).T + pos_ned_m
        vel = np.einsum("kts,ks->tk", self._gv, u_ax) + (self._fv * v0[:, None]).T
        return pos, vel

    def solve(
        self,
        pos_ned_m: ArrayLike,
        vel_ned_m_s: ArrayLike,
        reference_ned_m: ArrayLike,
        neighbour_plans_ned_m: ArrayLike | None = None,
        neighbour_offsets_ned_m: ArrayLike | None = None,
        neighbour_weights: ArrayLike | None = None,
        last_command_ned_m_s: ArrayLike | None = None,
        obstacle_plans_ned_m: ArrayLike | None = None,
        obstacle_radii_m: ArrayLike | None = None,
        obstacle_climb: ArrayLike | None = None,
    ) -> MpcResult:
        """One tick. Raises ValueError on malformed/non-finite input (the runtime validates upstream).

        ``reference_ned_m``: (H, 3) for p_1..p_H or (3,) held over the horizon.
        ``neighbour_plans_ned_m``: (k, H, 3), row t at the same instant as our p_{t+1}.
        ``neighbour_offsets_ned_m``: (k, 3), delta_ij = slot_i - slot_j.
        ``last_command_ned_m_s``: u_{-1} for the smoothness term; defaults to the measured velocity.
        ``obstacle_plans_ned_m``: (k, H, 3) other drones' plans aligned like the neighbours' (any
        drone to keep clear of, formation neighbour or not), with ``obstacle_radii_m`` (k,) the
        centre distance to keep from each; needs ``max_obstacles >= k``. ``obstacle_climb``: (k,)
        bool, the drones whose rows climb over them (``avoid_climb_rad``); None: none.
        """
        c = self.config
        h, n = self._h, self._n
        p0 = _vec3(pos_ned_m, "pos_ned_m")
        v0 = _vec3(vel_ned_m_s, "vel_ned_m_s")
        ref = np.asarray(reference_ned_m, dtype=np.float64)
        if ref.shape != (h, 3) and ref.shape != (3,):
            raise ValueError(f"reference must be (3,) or ({h}, 3), got {ref.shape}")
        # Finiteness of the reference and the plans is checked through the targets built from
        # them below (one test instead of three reductions); errors keep their order and text.
        try:
            plans, offs, w = self._neighbours(neighbour_plans_ned_m, neighbour_offsets_ned_m,
                                              neighbour_weights, check_finite=False)
        except ValueError:
            _check_finite_reference(ref)
            raise

        # Posed relative to p0 (translation invariance): the data stay O(1) wherever the swarm
        # is, which keeps OSQP's tolerances and scaling meaningful.
        # lin (H, 3) = sum over the position terms of weight x target:
        #   q_w (r_t - p0) + rho sum_j w_j (pj_t + delta_j - p0);  X holds those targets row-wise.
        k = w.shape[0]
        xb = self._x_buf[:k + 1]
        np.subtract(ref, p0, out=self._x_buf3[0])  # a (3,) reference is held over the horizon
        lin = self._z_lin  # lin_tm, written in place: z = [lin_tm; v0; u_last; p0]
        np.multiply(self._x_buf[0], c.tracking_weight, out=lin)
        if k:
            d = self._x_buf[1:k + 1]  # (k, 3H): where each neighbour wants us
            np.add(plans, (offs - p0)[:, None, :], out=self._x_buf3[1:k + 1])
            lin += c.formation_weight_rho * (w @ d)
            if w is self._ones[k]:
                ww = self._ww_default[k]
                wsum = float(k)
            else:
                ww = np.empty(k + 1)
                ww[0] = c.tracking_weight
                np.multiply(w, c.formation_weight_rho, out=ww[1:])
                wsum = float(w.sum())
        else:
            ww = self._ww_default[0]
            wsum = 0.0
        # constant of the objective (for the reported cost): sum_i ww_i |X_i|^2 + ...
        if ww is self._ww_default[k] and self._ww_uniform:
            c0 = c.tracking_weight * float(np.vdot(xb, xb))
        else:
            c0 = float(ww @ np.einsum("ij,ij->i", xb, xb))
        if not math.isfinite(c0):  # a non-finite input makes c0 NaN/inf (weights are finite, >= 0)
            _check_finite_reference(ref)
            if k and not math.isfinite(float(plans.sum()) + float(offs.sum())):
                raise ValueError("neighbour plans/offsets contain non-finite values")
        u_last = v0 if last_command_ned_m_s is None else _vec3(last_command_ned_m_s, "last_command_ned_m_s")
        if abs(wsum - self._weight_sum) > 1e-12:
            alpha = c.tracking_weight + c.formation_weight_rho * wsum
            self._solver.update(Px=alpha * self._g1 + self._g2)
            if self._solver_av is not None:
                self._solver_av.update(Px=alpha * self._g1_av + self._g2_av)
            self._set_alpha(alpha)
            self._weight_sum = wsum
            self.matrix_update_count += 1
        z = self._z
        z[n:n + 3] = v0
        z[n + 3:n + 6] = u_last
        z[n + 6:] = p0
        q = self._mq @ self._z_q  # = mq @ [lin_tm; v0; u_last]
        g0, g1, g2 = (self._ftm_t @ lin).tolist()
        vx, vy, vz = v0.tolist()
        ux, uy, uz = u_last.tolist()
        f2 = self._free2
        # ... + R |u_-1|^2 + alpha |free|^2 - 2 free . lin_tm, with free = ftm v0
        const = c0 + c.smoothness_weight * (ux * ux + uy * uy + uz * uz) \
            + self._alpha * (f2[0] * vx * vx + f2[1] * vy * vy + f2[2] * vz * vz) \
            - 2.0 * (vx * g0 + vy * g1 + vz * g2)

        lu = self._lu0 - self._moff_lu @ self._z_tail  # nominal bounds minus the state offsets
        m = self._m
        lo = lu[:m]
        up = lu[m:]
        relaxed = False
        if self._slew:  # the first setpoint within one tick's slew of the last one sent
            relaxed = self._first_slew_bounds(v0, u_last, lo, up)
        relaxed = self._repair_bounds(p0, v0, lo, up) or relaxed
        avoid_rows = 0
        if self._avoid:
            obs, radii = self._obstacles(obstacle_plans_ned_m, obstacle_radii_m)
            if obs.shape[0]:
                climb = None if obstacle_climb is None else np.asarray(obstacle_climb, dtype=bool).reshape(-1)
                if climb is not None and climb.shape != (obs.shape[0],):
                    raise ValueError(f"obstacle_climb must be ({obs.shape[0]},), got {climb.shape}")
                avoid_rows = self._avoid_bounds(p0, v0, obs, radii, self._x_buf3[0], climb)
        elif obstacle_plans_ned_m is not None and np.asarray(obstacle_plans_ned_m).size:
            raise ValueError("obstacle plans given to an MPC built with max_obstacles=0")
        # Ticks without a drone near solve the QP without avoidance rows (formation flight costs
        # what it did before them); the others the QP with them, same base data.
        use_av = avoid_rows > 0
        raw = self._raw_av if use_av else self._raw
        if use_av:
            self._q_av[:n] = q
            self._lo_av[:m] = lo
            self._up_av[:m] = up
            q, lo, up = self._q_av, self._lo_av, self._up_av
        if self._ws_x is not None:
            raw.warm_start(*self._warm_start_for(use_av))
            self._ws_x = None
        raw.update_data_vec(q, lo, up)
        raw.solve()
        info = raw.info
        status_val = int(info.status_val)
        iters = int(info.iter)
        solve_time = float(info.solve_time)
        sol = raw.solution
        x = sol.x  # a fresh copy
        finite = math.isfinite(float(x.sum()))
        if (status_val == _STATUS_SOLVED or status_val == _STATUS_NEARLY) and finite:
            xu = x[:n] if use_av else x  # the setpoints (then the slacks)
            # Exactly inside the box (OSQP meets it only to its tolerance).
            np.minimum(np.maximum(xu, self._neg_umax_rows, out=xu), self._umax_rows, out=xu)
            states = (self._gbig @ xu + self._fbig @ v0).reshape(h, 6)
            x.flags.writeable = False  # shared by the result and the shifted fallback
            states.flags.writeable = False
            u_plan = xu.reshape(3, h).T
            self._prev_u = u_plan
            self._shifts = 0
            if c.warm_start_shift and not use_av:
                self._ws_x = x[self._x_shift]
                self._ws_y = sol.y[self._y_shift] * self._y_keep
            elif not c.warm_start_shift:
                self._ws_x, self._ws_y = x, sol.y
            return MpcResult(
                command_vel_ned_m_s=xu[::h].copy(),
                plan_pos_ned_m=states[:, :3] + p0,
                plan_vel_ned_m_s=states[:, 3:],
                converged=status_val == _STATUS_SOLVED,
                status=str(info.status),
                source="mpc",
                iterations=iters,
                solve_time_s=solve_time,
                cost=float(info.obj_val) + const,
                bounds_relaxed=relaxed,
                plan_cmd_ned_m_s=u_plan,
                avoid_rows=avoid_rows,
                avoid_slack_m=float(x[n:].max()) if avoid_rows else 0.0,
            )
        if status_val in _STATUS_BAD or not finite:
            # Do not warm-start the next tick from a diverged or infeasible iterate.
            self._ws_x, self._ws_y = np.zeros(x.size), np.zeros(sol.y.size)
        ref0 = ref if ref.ndim == 1 else ref[0]
        return self._fallback(p0, v0, ref0, plans, offs, w, str(info.status), iters, solve_time, relaxed)

    # ------------------------------------------------------------------ internals
    def _warm_start_for(self, use_av: bool) -> tuple[NDArray, NDArray]:
        """The kept warm start, in the shape of the QP about to be solved: the setpoints' part
        and the base rows' duals carry over between the two QPs; slacks and slots start at 0."""
        wx, wy = self._ws_x, self._ws_y
        assert wx is not None and wy is not None
        if use_av and wx.size == self._n:
            wx = np.concatenate([wx, np.zeros(self._nx - self._n)])
            wy = np.concatenate([wy, np.zeros(self._m_av - self._m)])
        elif not use_av and wx.size != self._n:
            wx, wy = wx[:self._n], wy[:self._m]
        return wx, wy

    def _obstacles(self, plans: ArrayLike | None, radii: ArrayLike | None
                   ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        if plans is None or radii is None:
            if plans is not None or radii is not None:
                raise ValueError("obstacle plans and radii must be given together")
            return self._no_obstacles
        pl = np.asarray(plans, dtype=np.float64)
        rad = np.asarray(radii, dtype=np.float64).reshape(-1)
        if pl.ndim != 3 or pl.shape[1:] != (self._h, 3):
            raise ValueError(f"obstacle plans must be (k, {self._h}, 3), got {pl.shape}")
        k = pl.shape[0]
        if rad.shape != (k,):
            raise ValueError(f"obstacle radii must be ({k},), got {rad.shape}")
        if k > self.config.max_obstacles:
            raise ValueError(f"{k} obstacles exceed max_obstacles={self.config.max_obstacles}")
        if not math.isfinite(float(pl.sum()) + float(rad.sum())) or (k and float(rad.min()) < 0.0):
            raise ValueError("obstacle plans/radii must be finite, radii >= 0")
        return pl, rad

    def _avoid_bounds(self, p0: NDArray, v0: NDArray, obs: NDArray, radii: NDArray, ref_rel: NDArray,
                      climb: NDArray | None = None) -> int:
        """Fill this tick's avoidance slots (normals into the avoidance QP's A, bounds into its
        lower bounds); returns how many are in use (0: this tick solves the QP without them).

        Linearised about the previous plan re-propagated from the measured state (constant
        velocity without one): where that plan passes within radius + activation of a drone at
        a constrained step, the step gets the half-space ``n . p_t >= n . pj_t + radius``, n the
        unit vector from the drone's plan point to ours (the tangent plane of the radius sphere,
        so a plan can slide along it). Such a half-space is a sufficient condition for
        ``|p_t - pj_t| >= radius`` and keeps the QP convex. With ``avoid_keep_right_rad`` the
        normal's horizontal part is turned left by that angle times how squarely the drone stands
        between the plan point and the reference (``ref_rel``, (H, 3) relative to p0): any unit
        normal keeps the condition sufficient, and this one makes the plan swerve right of it.
        With ``avoid_climb_rad`` the rows against the drones ``climb`` marks are raised the same
        way (`_climb_over`), so the plan passes over them.
        """
        c = self.config
        if self._prev_u is not None:
            pbar = (self._av_g @ self._prev_u.T.reshape(-1) + self._av_f @ v0).reshape(-1, 3) + p0
        else:
            pbar = p0 + self._av_t_s[:, None] * v0
        pj = obs[:, self._av_steps, :]  # (k, T, 3)
        diff = pbar[None, :, :] - pj
        dist = np.sqrt(np.einsum("kti,kti->kt", diff, diff))
        gap = dist - radii[:, None]
        near = gap < c.avoid_activation_m
        if not near.any():
            return 0
        ks, ti, slots = self._avoid_selection(near, gap)
        # Gathers by ndarray.take (a fraction of fancy indexing's per-call cost at these sizes).
        at = ks * len(self._av_steps) + ti  # each row's (drone, step) in the flattened (k, T) arrays
        pj_rows = pj.reshape(-1, 3).take(at, axis=0)
        nrm = self._avoid_normals(p0, pbar, diff.reshape(-1, 3).take(at, axis=0), dist.reshape(-1).take(at),
                                  pj_rows, ti, ref_rel, None if climb is None else climb.take(ks))
        pad = self._av_vals_pad
        pad.fill(0.0)  # unused slots: zero normals
        pad[self._av_pos_pad.take(slots, axis=0)] = nrm[:, :, None] * self._av_coef_pad.take(ti, axis=0)
        lo = self._lo_av_slots
        lo.fill(-_OSQP_INF)  # unused slots: no bound
        free = p0 + self._av_fp.take(ti, axis=0) * v0  # the free response at the rows' steps: rows are relative to it
        lo[slots] = np.einsum("si,si->s", nrm, pj_rows - free) + radii.take(ks)
        self._raw_av.update_data_mat(self._av_vals, self._av_all_idx)
        self.matrix_update_count += 1
        return int(slots.size)

    def _avoid_selection(self, near: NDArray, gap: NDArray) -> tuple[NDArray, NDArray, NDArray]:
        """The rows of this tick, step by step: (drone, constrained step, slot) per row.

        At a step with at most ``avoid_rows_per_step`` drones near, all of them in index order;
        with more, the ones of smallest gap (ties in index order: a stable sort). Batched over the
        steps: a per-step loop cost more in numpy calls than the arithmetic.
        """
        per = self.config.avoid_rows_per_step
        ti, ks = np.nonzero(near.T)  # step-major, each step's drones in index order
        rank = self._av_count[:ti.size] - np.searchsorted(ti, ti)  # place among its step's near drones
        if ti.size > per and int(rank.max()) >= per:
            return self._crowded_selection(near, gap)
        return ks, ti, ti * per + rank

    def _crowded_selection(self, near: NDArray, gap: NDArray) -> tuple[NDArray, NDArray, NDArray]:
        """`_avoid_selection` when a step has more drones near than rows: one stable argsort
        over all steps, by gap at the crowded steps, by index (a tie everywhere) at the others."""
        per = self.config.avoid_rows_per_step
        count = near.sum(axis=0)  # (T,)
        key = np.where(near, np.where(count > per, gap, 0.0), np.inf)
        order = np.argsort(key, axis=0, kind="stable")[:per]  # (s, T): row r of each step
        ti, rank = np.nonzero(np.arange(order.shape[0])[None, :] < count[:, None])  # step-major
        return order[rank, ti], ti, ti * per + rank

    def _avoid_normals(self, p0: NDArray, pbar: NDArray, d: NDArray, length: NDArray, pj_rows: NDArray,
                       ti: NDArray, ref_rel: NDArray, climb_rows: NDArray | None = None) -> NDArray:
        """(s, 3) unit normals of the rows, from the drone's plan point to the linearisation point
        (``d``, ``length``: that difference and its length, copies, changed here), raised for
        climb over (the rows ``climb_rows`` marks) and turned for keep right."""
        # A plan point on the drone's own point has no direction: push away from where it is now.
        flat = length < 1e-9
        if flat.any():
            d[flat] = p0 - pj_rows[flat]
            length[flat] = np.maximum(np.linalg.norm(d[flat], axis=1), 1e-9)
        nrm = d / length[:, None]
        c = self.config
        climbing = c.avoid_climb_rad > 0.0 and climb_rows is not None and bool(climb_rows.any())
        if c.avoid_keep_right_rad > 0.0 or climbing:
            to_ref = (ref_rel[self._av_steps] + p0 - pbar).take(ti, axis=0)  # (s, 3)
            reach = _reach(to_ref, d)
            if climbing:  # before keep right: how squarely the drone blocks the way, unturned
                _climb_over(nrm, to_ref, climb_rows, c.avoid_climb_rad, reach)
            if c.avoid_keep_right_rad > 0.0:
                _keep_right(nrm, to_ref, c.avoid_keep_right_rad * reach)
        return nrm

    def _neighbours(
        self, plans: ArrayLike | None, offs: ArrayLike | None, weights: ArrayLike | None,
        check_finite: bool = True,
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
            w = self._ones[k]
        else:
            w = np.asarray(weights, dtype=np.float64).reshape(-1)
            if w.shape != (k,):
                raise ValueError(f"neighbour weights must be ({k},), got {w.shape}")
            if not math.isfinite(float(w.sum())) or (k and float(w.min()) < 0.0):
                raise ValueError("neighbour weights must be finite and >= 0")
        if check_finite and not math.isfinite(float(pl.sum()) + float(of.sum())):
            raise ValueError("neighbour plans/offsets contain non-finite values")
        return pl, of, w

    def set_command_period(self, command_period_s: float) -> None:
        """How long the first command stands before the next solve may change it (s): the first
        setpoint's slew window is max_command_accel_m_s2 times this (the runtime solves every
        tick in traffic, one tick in k otherwise). No-op without a slew limit."""
        if not (math.isfinite(command_period_s) and command_period_s > 0.0):
            raise ValueError(f"command_period_s must be finite and > 0, got {command_period_s!r}")
        if self._slew:
            self._slew_first_s = self.config.max_command_accel_m_s2 * command_period_s

    def _first_slew_bounds(self, v0: NDArray, u_last: NDArray, lo: NDArray, up: NDArray) -> bool:
        """The first setpoint's slew window, u_last +- one tick's slew, reaching at least to the
        setpoints the acceleration rows allow from the measured velocity (v0 +- dv / bv, in the
        box). A last command far from the velocity (the safety filter braked hard, or the vehicle
        was pushed) would otherwise leave slew and acceleration rows with nothing in common, and
        every tick infeasible. Returns True when a window was widened."""
        s1 = self._slew_first_s
        widened = False
        for (row, umax, reach), vk, uk in zip(self._slew_first_axes, v0.tolist(), u_last.tolist()):
            acc_lo = max(vk - reach, -umax)
            acc_hi = min(vk + reach, umax)
            lo_k, up_k = uk - s1, uk + s1
            if up_k < acc_lo:
                up_k, widened = acc_lo, True
            elif lo_k > acc_hi:
                lo_k, widened = acc_hi, True
            lo[row] = lo_k
            up[row] = up_k
        return widened

    def _repair_bounds(self, p0: NDArray, v0: NDArray, lo: NDArray, up: NDArray) -> bool:
        """Repair the per-tick state-constraint bounds so they are satisfiable from (p0, v0).

        ``lo``/``up`` arrive with the nominal bounds already shifted by the state-dependent row
        offsets. Returns True when a bound had to be moved (rare: an overspeed or a threatened
        altitude limit), so the common case costs a few float comparisons.
        """
        h, n = self._h, self._n
        relaxed = False
        vx, vy, vz0 = v0.tolist()
        pz0 = float(p0[2])
        umax_xy, umax_z, bv, a, apv, bp, dt = self._repair_floats
        dv = self._dv_max
        if (abs(vx) - umax_xy) * bv[0] <= dv and (abs(vy) - umax_xy) * bv[1] <= dv \
                and (abs(vz0) - umax_z) * bv[2] <= dv:
            # the common case: no axis needs its acceleration bound widened (test as below)
            decel = max(min(dv, bv[2] * umax_z), 1e-12)
            vdn = vz0 if vz0 > 0.0 else 0.0
            vup = -vz0 if vz0 < 0.0 else 0.0
            if (pz0 + dt * vdn * (vdn / decel + 1.0) < self._alt_hi - 1e-9
                    and -pz0 + dt * vup * (vup / decel + 1.0) < -self._alt_lo - 1e-9):
                return False
        dvs = [dv, dv, dv]
        # Box + accel are jointly feasible iff |v0_k| <= umax_k + dv/(1-a_k) (braking at the box).
        for k, (vk, um) in enumerate(((vx, umax_xy), (vy, umax_xy), (vz0, umax_z))):
            need = (abs(vk) - um) * bv[k]
            if need > dv:
                dvs[k] = need * (1.0 + 1e-9) + 1e-9
                rows = slice(n + k * h, n + (k + 1) * h)
                lo[rows] -= dvs[k] - dv
                up[rows] += dvs[k] - dv
                relaxed = True
        bvz = bv[2]
        dvz = dvs[2]
        decel = max(min(dvz, bvz * umax_z), 1e-12)
        cprime = dvz / bvz
        for sign, arr, bound in ((1.0, up, self._alt_hi), (-1.0, lo, self._alt_lo)):
            # sign=+1: floor (p_z <= alt_hi) threatened by v_z > 0 (down); sign=-1: the ceiling.
            pz, vz = sign * pz0, sign * vz0
            vpos = vz if vz > 0.0 else 0.0
            # Upper bound on how far the fastest reversal still travels toward the bound.
            if pz + dt * vpos * (vpos / decel + 1.0) < sign * bound - 1e-9:
                continue
            # Greedy reversal (as hard as box and accel allow) minimises every sign*p_z,t at once.
            shift = pz0 + self._fp[2] * vz0  # the row offset already applied to this bound
            for t in range(h):
                u = max(-umax_z, vz - cprime)
                pz = pz + apv * vz + bp * u
                vz = a * vz + bvz * u
                reach = sign * (pz + 1e-7) - shift[t]
                r = 2 * n + t
                if (sign > 0 and reach > arr[r]) or (sign < 0 and reach < arr[r]):
                    arr[r] = reach
                    relaxed = True
        return relaxed

    def _fallback(
        self, p0: NDArray, v0: NDArray, ref0: NDArray, plans: NDArray, offs: NDArray, w: NDArray,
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
            err = c.tracking_weight * (p0 - ref0)
            if w.size:
                err = err + c.formation_weight_rho * (w @ ((p0[None, :] - plans[:, 0, :]) - offs))
            u = -c.fallback_gain_1_s * err
            over = float(np.max(np.abs(u) / self._umax))
            if over > 1.0:
                u = u / over  # direction-preserving saturation to the per-axis box
            u_seq = np.repeat(u[None, :], h, axis=0)
            self._prev_u = None
            source = "consensus"
        u_seq = np.clip(u_seq, -self._umax, self._umax)
        pos, vel = self.predict(p0, v0, u_seq)
        return MpcResult(
            command_vel_ned_m_s=u_seq[0].copy(),
            plan_pos_ned_m=pos,
            plan_vel_ned_m_s=vel,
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
        if self._ext is not None:  # the extension's own bound methods: no Python frame per call
            self.update_data_vec = self._ext.update_data_vec
            self.warm_start = self._ext.warm_start
            self.solve = self._ext.solve

    def update_data_vec(self, q: NDArray, l: NDArray, u: NDArray) -> None:
        if self._ext is not None:
            self._ext.update_data_vec(q, l, u)
        else:
            self._pub.update(q=q, l=l, u=u)

    def update_data_mat(self, a_x: NDArray, a_idx: NDArray) -> None:
        """Replace the A entries at data positions ``a_idx`` (same pattern; OSQP refactors)."""
        if self._ext is not None:
            self._ext.update_data_mat(None, None, a_x, a_idx)
        else:
            self._pub.update(Ax=a_x, Ax_idx=a_idx)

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


def _keep_right(nrm: NDArray[np.float64], to_ref: NDArray[np.float64],
                max_rad: float | NDArray[np.float64]) -> None:
    """Turn each row normal (s, 3; unit, from the drone to the plan point) left about the down
    axis, in place, by max_rad x how squarely the drone blocks the way to the reference: 1 when
    the normal points straight back along `to_ref` (horizontal parts), 0 when it is beside it or
    behind. Turning the normal left tilts the tangent plane so the reference's pull slides the
    plan to its own right, past the drone; the normal stays unit, so the row stays sufficient.
    ``to_ref``: (3,) for every row, or (s, 3) one per row; ``max_rad``: one angle, or (s,) one
    per row. A row whose way to the reference has no horizontal length is left as it is."""
    ref = to_ref.reshape(-1, 3)  # one row broadcasts over all the normals
    # math.hypot, not np.hypot: the two differ in the last bit, and the rows were made with this
    glen = np.array([math.hypot(gx, gy) for gx, gy in ref[:, :2].tolist()])
    turn = glen >= 1e-9
    if turn.all():
        _turn_left(nrm, ref[:, 0], ref[:, 1], glen, max_rad)
    elif turn.any():  # only with one way per row
        part = nrm[turn]
        rad = max_rad[turn] if isinstance(max_rad, np.ndarray) else max_rad
        _turn_left(part, ref[turn, 0], ref[turn, 1], glen[turn], rad)
        nrm[turn] = part


def _turn_left(nrm: NDArray[np.float64], gx: NDArray[np.float64], gy: NDArray[np.float64],
               glen: NDArray[np.float64], max_rad: float | NDArray[np.float64]) -> None:
    """`_keep_right`'s rotation of the rows, in place, for ways to the reference (gx, gy) of
    horizontal length glen > 0."""
    nh = np.hypot(nrm[:, 0], nrm[:, 1])
    ok = nh > 1e-9
    ang = -max_rad * np.clip(_squarely(nrm, gx, gy, nh, glen, ok), 0.0, 1.0)  # negative: a left turn about down (NED)
    cs, sn = np.cos(ang), np.sin(ang)
    n0 = nrm[:, 0].copy()
    nrm[:, 0] = cs * n0 - sn * nrm[:, 1]
    nrm[:, 1] = sn * n0 + cs * nrm[:, 1]


def _squarely(nrm: NDArray[np.float64], gx: NDArray[np.float64], gy: NDArray[np.float64], nh: NDArray[np.float64],
              glen: NDArray[np.float64], ok: NDArray[np.bool_]) -> NDArray[np.float64]:
    """How squarely each row's drone blocks the way to the reference, from the horizontal parts:
    1 when the normal (horizontal length ``nh``) points straight back along the way (gx, gy; length
    ``glen``), negative behind; 0 where not ``ok``. Keep right and climb over judge it alike."""
    return np.where(ok, -(nrm[:, 0] * gx + nrm[:, 1] * gy) / (np.where(ok, nh, 1.0) * np.where(ok, glen, 1.0)), 0.0)


def _climb_over(nrm: NDArray[np.float64], to_ref: NDArray[np.float64], rows: NDArray[np.bool_],
                max_rad: float, reach: NDArray[np.float64]) -> None:
    """Raise the elevation of the marked row normals (s, 3; unit, from the drone to the plan
    point) in place, capped at straight up, by max_rad x how squarely the drone blocks the way
    to the reference (as `_keep_right` judges it, horizontally) x ``reach`` (s,), how far that
    way reaches towards the drone (`_reach`). The normal stays unit, so the row stays
    sufficient; raised, it lets the reference's pull lift the plan over the drone. Without the
    reach a drone parked next to a higher id's goal hovers above its goal instead of on it. A
    row with no horizontal part (already above or below) or no horizontal way is left as it is."""
    nh = np.hypot(nrm[:, 0], nrm[:, 1])
    glen = np.hypot(to_ref[:, 0], to_ref[:, 1])
    ok = rows & (nh > 1e-9) & (glen > 1e-9)
    if not ok.any():
        return
    nh_s = np.where(ok, nh, 1.0)
    squarely = _squarely(nrm, to_ref[:, 0], to_ref[:, 1], nh, glen, ok)
    rise = max_rad * np.clip(squarely, 0.0, 1.0) * reach
    ok &= rise > 0.0  # a row not in the way keeps its bits
    elev = np.minimum(np.arctan2(-nrm[:, 2], nh) + rise, 0.5 * math.pi)  # up is -z (NED)
    scale = np.where(ok, np.cos(elev) / nh_s, 1.0)
    nrm[:, 0] *= scale
    nrm[:, 1] *= scale
    nrm[:, 2] = np.where(ok, -np.sin(elev), nrm[:, 2])


def _reach(to_ref: NDArray[np.float64], from_drone: NDArray[np.float64]) -> NDArray[np.float64]:
    """(s,) how far each row's way to the reference reaches towards its drone: the way's
    horizontal length over the drone's horizontal distance, at most 1. Keep right and climb over
    act by it, so near the goal, where the way is short and points anywhere, a drone beside it
    keeps a plain (level, unturned) row: a tilted one asks for more room than the radius (the
    radius over cos of the angle)."""
    glen = np.hypot(to_ref[:, 0], to_ref[:, 1])
    return np.minimum(glen / np.maximum(np.hypot(from_drone[:, 0], from_drone[:, 1]), 1e-9), 1.0)


def _check_finite_reference(ref: NDArray[np.float64]) -> None:
    if not math.isfinite(float(ref.sum())):
        raise ValueError("reference contains non-finite values")


def _vec3(x: ArrayLike, name: str) -> NDArray[np.float64]:
    a = np.asarray(x, dtype=np.float64)
    if a.shape != (3,):
        raise ValueError(f"{name} must be a (3,) NED vector, got shape {a.shape}")
    e0, e1, e2 = a.tolist()
    if not math.isfinite(e0 + e1 + e2):  # any NaN/inf makes the sum non-finite
        raise ValueError(f"{name} contains non-finite values")
    return a
