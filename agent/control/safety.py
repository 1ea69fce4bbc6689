"""Always-on safety filter: reciprocal CBF (default) or ORCA, with a certificate (pure numpy).

Velocity-level filter for a velocity-controlled multirotor, frame NED (north, east, down), SI units.
Every tick: the command closest to the requested one that satisfies, for every neighbour, a
reciprocal barrier constraint, the altitude floor/ceiling and geofence barriers, and the speed
(and optional acceleration) limits.  Equations: docs/control.md (Safety filter).

Why a *lead point*: the flight controller tracks the velocity command with a first-order lag
(v' = (u - v)/tau per axis), so position does not integrate the command.  The point
q = p + tau * v does: q' = v + tau (u - v)/tau = u, exactly.  The barriers are therefore written on
q (a perfect integrator of the command), and the pairwise radius is inflated by |tau (v_i - v_j)|,
which bounds |p_ij - q_ij| by the triangle inequality, so |q_ij| >= D_eff implies
|p_ij| >= D0 + age margin for the real, lagging vehicle.

No I/O, no clock, no allocation-heavy work: called at 100-200 Hz.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import cos, inf, isfinite, pi, sin, sqrt
from typing import NamedTuple, Sequence

import numpy as np

from agent.control._active_set import VIOLATION_TOL, Row, lp3, minimax
from agent.control.orca import orca_halfspaces

__all__ = [
    "SafetyConfig",
    "SafetyCertificate",
    "SafetyResult",
    "SafetyConstraints",
    "SafetyFilter",
    "make_safety_filter",
]

_DEGENERATE = 1e-9      # |constraint normal| below this: the row has no usable direction
_ACTIVE_TOL = 1e-7      # slack (m/s, normalised rows) under which a row is reported active
_GEOFENCE_NAMES = (("geofence:n_min", "geofence:n_max"), ("geofence:e_min", "geofence:e_max"),
                   ("geofence:d_min", "geofence:d_max"))


@dataclass(frozen=True, slots=True)
class SafetyConfig:
    """Filter parameters.  All distances m, speeds m/s, times s, NED frame."""

    safety_distance_m: float = 2.0        # D0: minimum centre-to-centre separation
    max_speed_xy_m_s: float = 5.0         # horizontal speed limit (inscribed polygon, see sides)
    max_speed_z_m_s: float = 2.0          # vertical speed limit |v_d|
    cbf_rate_1_s: float = 2.0             # gamma in  hdot >= -gamma h
    fc_tau_s: float = 0.5                 # FC horizontal velocity-tracking lag (lead point, margin)
    neighbour_max_speed_m_s: float = 5.0  # grows D with data age: D += age * this
    min_altitude_m: float | None = 1.0    # floor, altitude = -d above the shared origin
    max_altitude_m: float | None = None   # ceiling
    geofence_ned_m: tuple[tuple[float, float], tuple[float, float], tuple[float, float]] | None = None
    reciprocal_share: float = 0.5         # this drone's share of each pairwise barrier budget
    tie_break_bias: float = 1.0           # right turn of a fully blocked request, in quarter turns (0: off)
    kind: str = "cbf"                     # "cbf" | "orca"
    orca_time_horizon_s: float = 2.0
    # --- additions (all optional, defaults keep the API above) ---
    fc_tau_z_s: float | None = None       # FC vertical lag; None -> fc_tau_s
    lag_margin_floor_m: float = 0.5       # eps in sqrt(|tau v_ij|^2 + eps^2): >= |tau v_ij|, smooth, buffer
    speed_polygon_sides: int = 8          # horizontal speed disc -> inscribed regular polygon
    fc_max_accel_xy_m_s2: float | None = None  # if set: keep |u - v| <= tau*a per axis (FC stays linear)
    fc_max_accel_z_m_s2: float | None = None
    orca_recovery_time_s: float = 0.5     # ORCA: time to resolve an existing overlap

    def __post_init__(self) -> None:
        pos = {
            "safety_distance_m": self.safety_distance_m, "max_speed_xy_m_s": self.max_speed_xy_m_s,
            "max_speed_z_m_s": self.max_speed_z_m_s, "cbf_rate_1_s": self.cbf_rate_1_s,
            "orca_time_horizon_s": self.orca_time_horizon_s,
            "orca_recovery_time_s": self.orca_recovery_time_s,
            "lag_margin_floor_m": self.lag_margin_floor_m,
        }
        for name, val in pos.items():
            if not (np.isfinite(val) and val > 0.0):
                raise ValueError(f"SafetyConfig.{name} must be finite and > 0, got {val!r}")
        nonneg = {"fc_tau_s": self.fc_tau_s, "neighbour_max_speed_m_s": self.neighbour_max_speed_m_s,
                  "tie_break_bias": self.tie_break_bias}
        if self.fc_tau_z_s is not None:
            nonneg["fc_tau_z_s"] = self.fc_tau_z_s
        for name, val in nonneg.items():
            if not (np.isfinite(val) and val >= 0.0):
                raise ValueError(f"SafetyConfig.{name} must be finite and >= 0, got {val!r}")
        for name, val in (("fc_max_accel_xy_m_s2", self.fc_max_accel_xy_m_s2),
                          ("fc_max_accel_z_m_s2", self.fc_max_accel_z_m_s2)):
            if val is not None and not (np.isfinite(val) and val > 0.0):
                raise ValueError(f"SafetyConfig.{name} must be None or > 0, got {val!r}")
        if not 0.0 < self.reciprocal_share <= 1.0:
            raise ValueError(f"SafetyConfig.reciprocal_share must be in (0, 1], got {self.reciprocal_share!r}")
        if self.kind not in ("cbf", "orca"):
            raise ValueError(f"SafetyConfig.kind must be 'cbf' or 'orca', got {self.kind!r}")
        if int(self.speed_polygon_sides) != self.speed_polygon_sides or self.speed_polygon_sides < 4:
            raise ValueError(f"SafetyConfig.speed_polygon_sides must be an int >= 4, got {self.speed_polygon_sides!r}")
        if (self.min_altitude_m is not None and self.max_altitude_m is not None
                and not self.min_altitude_m < self.max_altitude_m):
            raise ValueError("SafetyConfig: min_altitude_m must be below max_altitude_m")
        if self.geofence_ned_m is not None:
            gf = self.geofence_ned_m
            if len(gf) != 3 or any(len(ax) != 2 or not (np.isfinite(ax[0]) and np.isfinite(ax[1])
                                                        and ax[0] < ax[1]) for ax in gf):
                raise ValueError(f"SafetyConfig.geofence_ned_m must be ((n_min,n_max),(e_min,e_max),"
                                 f"(d_min,d_max)) with min < max, got {gf!r}")


@dataclass(frozen=True, slots=True)
class SafetyCertificate:
    """What the filter guarantees for this tick (and how hard it had to work)."""

    min_barrier: float                    # min h over constraints: m^2 neighbours, m floor/fence; inf if none
    active: tuple[str, ...]               # e.g. ("neighbour:3", "floor", "speed")
    correction_m_s: float                 # |v_out - v_desired|
    feasible: bool
    braking: bool                         # True when infeasible -> brake (minimax) command
    clearances_m: tuple[tuple[int, float], ...]  # (id, |q_i - q_j| - D_eff): lower bound of |p_ij| - D0 - age margin


@dataclass(frozen=True, slots=True)
class SafetyResult:
    vel_ned_m_s: np.ndarray               # (3,) filtered velocity command, NED m/s (read-only)
    certificate: SafetyCertificate


@dataclass(frozen=True, slots=True)
class SafetyConstraints:
    """The filter's QP:  min |u - target|^2  s.t.  normals @ u >= lower  (rows[:n_hard] = limits)."""

    normals: np.ndarray                   # (m, 3) unit row normals
    lower: np.ndarray                     # (m,)
    names: tuple[str, ...]                # per row: "speed", "accel", "neighbour:<id>", "floor", ...
    n_hard: int                           # speed/accel rows, never relaxed when braking
    target_ned_m_s: np.ndarray            # desired velocity after the tie-break bias
    degenerate: bool                      # a neighbour row had no direction and was dropped


class _Problem(NamedTuple):
    rows: np.ndarray            # (m, 4): n . u >= b; speed rows, accel rows, neighbours, boxes
    n_speed: int
    n_hard: int
    ud: np.ndarray              # requested velocity (finite)
    degenerate: bool
    ids: list
    nb_index: np.ndarray        # neighbour index of each neighbour row
    rel: np.ndarray             # q_i - q_j of each neighbour row
    min_barrier: float
    clearances: tuple[tuple[int, float], ...]


def _as_vec3(x: object, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {a.shape}")
    return a


class SafetyFilter:
    """Reciprocal CBF or ORCA filter (per `config.kind`); one instance per drone, stateless per call."""

    __slots__ = ("config", "_tau", "_speed_arr", "_radius", "_box_names", "_box_ax", "_box_sign",
                 "_box_lim", "_box_n", "_accel_delta", "_aranges")

    def __init__(self, config: SafetyConfig) -> None:
        self.config = config
        self._aranges: dict[int, np.ndarray] = {}
        tz = config.fc_tau_s if config.fc_tau_z_s is None else config.fc_tau_z_s
        self._tau = np.array([config.fc_tau_s, config.fc_tau_s, tz])
        m = int(config.speed_polygon_sides)
        r_in = config.max_speed_xy_m_s * cos(pi / m)  # vertices on the circle, at 0, 2pi/m, ...
        rows: list[Row] = []
        for k in range(m):
            th = pi / m + 2.0 * pi * k / m              # face normals between the vertices
            rows.append((-cos(th), -sin(th), 0.0, -r_in))  # (cos, sin) . u_xy <= r_in
        rows.append((0.0, 0.0, -1.0, -config.max_speed_z_m_s))
        rows.append((0.0, 0.0, 1.0, -config.max_speed_z_m_s))
        self._speed_arr = np.array(rows)
        # auxiliary ball of the LP: strictly contains the speed polytope, so never active
        self._radius = 1.01 * sqrt(config.max_speed_xy_m_s ** 2 + config.max_speed_z_m_s ** 2) + 1e-6
        # position barriers as (axis, sign, limit, name): h = sign * (q[axis] - limit) >= 0
        box: list[tuple[int, float, float]] = []
        names: list[str] = []
        if config.min_altitude_m is not None:   # -q_d - alt_min >= 0
            box.append((2, -1.0, -config.min_altitude_m)); names.append("floor")
        if config.max_altitude_m is not None:   # q_d + alt_max >= 0
            box.append((2, 1.0, -config.max_altitude_m)); names.append("ceiling")
        if config.geofence_ned_m is not None:
            for ax, (lo, hi) in enumerate(config.geofence_ned_m):
                box.append((ax, 1.0, float(lo))); names.append(_GEOFENCE_NAMES[ax][0])
                box.append((ax, -1.0, float(hi))); names.append(_GEOFENCE_NAMES[ax][1])
        self._box_names = tuple(names)
        if box:
            self._box_ax = np.array([b[0] for b in box])
            self._box_sign = np.array([b[1] for b in box])
            self._box_lim = np.array([b[2] for b in box])
            self._box_n = np.zeros((len(box), 3))
            self._box_n[np.arange(len(box)), self._box_ax] = self._box_sign
        else:
            self._box_ax = self._box_sign = self._box_lim = self._box_n = None
        if config.fc_max_accel_xy_m_s2 is None and config.fc_max_accel_z_m_s2 is None:
            self._accel_delta = None
        else:
            big = 1e6
            axy = config.fc_max_accel_xy_m_s2
            az = config.fc_max_accel_z_m_s2
            dxy = big if axy is None else config.fc_tau_s * axy / sqrt(2.0)  # box inside the norm disc
            dz = big if az is None else tz * az
            self._accel_delta = (max(dxy, 1e-3), max(dxy, 1e-3), max(dz, 1e-3))

    # ------------------------------------------------------------------ public
    def filter(self, pos_ned_m: object, vel_ned_m_s: object, desired_vel_ned_m_s: object,
               nb_ids: Sequence[int], nb_pos_ned_m: object, nb_vel_ned_m_s: object,
               nb_age_s: object) -> SafetyResult:
        """Return the safe command closest to `desired_vel_ned_m_s` and its certificate.

        pos/vel: own state (3,) NED; nb_*: k neighbours' last reported state (k, 3) and the age
        of that report (k,) s.  A non-finite desired velocity is treated as zero (hold); a
        non-finite state or mis-shaped input is a ValueError (nothing can be certified from it).
        """
        pr = self._build(pos_ned_m, vel_ned_m_s, desired_vel_ned_m_s, nb_ids, nb_pos_ned_m,
                         nb_vel_ned_m_s, nb_age_s)
        res, feasible, rows_arr, n_hard, _ = self._solve_with_tie_break(pr)
        u = np.array(res)
        u.flags.writeable = False                          # results are values, not buffers
        n_speed = pr.n_speed
        slack = rows_arr[:, :3] @ u - rows_arr[:, 3]
        active: list[str] = []
        n_nb = pr.nb_index.shape[0]
        for i in np.flatnonzero(slack <= _ACTIVE_TOL).tolist():
            if i < n_speed:
                name = "speed"
            elif i < n_hard:
                name = "accel"
            elif i < n_hard + n_nb:
                name = f"neighbour:{pr.ids[pr.nb_index[i - n_hard]]}"
            else:
                name = self._box_names[i - n_hard - n_nb]
            if name not in active:
                active.append(name)
        corr = u - pr.ud
        cert = SafetyCertificate(
            min_barrier=pr.min_barrier,
            active=tuple(active),
            correction_m_s=sqrt(float(corr @ corr)),
            feasible=feasible,
            braking=not feasible,
            clearances_m=pr.clearances,
        )
        return SafetyResult(vel_ned_m_s=u, certificate=cert)

    def constraints(self, pos_ned_m: object, vel_ned_m_s: object, desired_vel_ned_m_s: object,
                    nb_ids: Sequence[int], nb_pos_ned_m: object, nb_vel_ned_m_s: object,
                    nb_age_s: object) -> SafetyConstraints:
        """The QP `filter` solves (rows and final target), for inspection and reference solvers."""
        pr = self._build(pos_ned_m, vel_ned_m_s, desired_vel_ned_m_s, nb_ids, nb_pos_ned_m,
                         nb_vel_ned_m_s, nb_age_s)
        _, _, _, _, target = self._solve_with_tie_break(pr)
        names = (["speed"] * pr.n_speed + ["accel"] * (pr.n_hard - pr.n_speed)
                 + [f"neighbour:{pr.ids[j]}" for j in pr.nb_index.tolist()] + list(self._box_names))
        return SafetyConstraints(normals=pr.rows[:, :3].copy(), lower=pr.rows[:, 3].copy(),
                                 names=tuple(names), n_hard=pr.n_hard, target_ned_m_s=np.array(target),
                                 degenerate=pr.degenerate)

    def _build(self, pos_ned_m: object, vel_ned_m_s: object, desired_vel_ned_m_s: object,
               nb_ids: Sequence[int], nb_pos_ned_m: object, nb_vel_ned_m_s: object,
               nb_age_s: object) -> _Problem:
        """Validate inputs and assemble every constraint row  n . u >= b  (hard rows first)."""
        cfg = self.config
        p = _as_vec3(pos_ned_m, "pos_ned_m")
        v = _as_vec3(vel_ned_m_s, "vel_ned_m_s")
        ud = _as_vec3(desired_vel_ned_m_s, "desired_vel_ned_m_s")
        if not isfinite(float(p.sum() + v.sum())):
            raise ValueError("own position/velocity must be finite")
        if not isfinite(float(ud.sum())):
            ud = np.zeros(3)                               # no usable request: hold
        ids = [int(i) for i in nb_ids]
        k = len(ids)
        if k:
            nbp = np.asarray(nb_pos_ned_m, dtype=float)
            nbv = np.asarray(nb_vel_ned_m_s, dtype=float)
            age = np.asarray(nb_age_s, dtype=float)
            if nbp.shape != (k, 3) or nbv.shape != (k, 3) or age.shape != (k,):
                raise ValueError(f"neighbour arrays must be ({k},3), ({k},3), ({k},) for {k} ids: got "
                                 f"{nbp.shape}, {nbv.shape}, {age.shape}")
            if not isfinite(float(nbp.sum() + nbv.sum() + age.sum())):
                raise ValueError("neighbour positions/velocities/ages must be finite")
            age = np.maximum(age, 0.0)

        tau = self._tau
        qi = p + tau * v                                   # own lead point, q' = u
        degenerate = False
        blocks = [self._speed_arr]
        n_speed = self._speed_arr.shape[0]
        if self._accel_delta is not None:
            dl = self._accel_delta
            blocks.append(np.array([[1.0, 0.0, 0.0, v[0] - dl[0]], [-1.0, 0.0, 0.0, -v[0] - dl[0]],
                                    [0.0, 1.0, 0.0, v[1] - dl[1]], [0.0, -1.0, 0.0, -v[1] - dl[1]],
                                    [0.0, 0.0, 1.0, v[2] - dl[2]], [0.0, 0.0, -1.0, -v[2] - dl[2]]]))
        n_hard = n_speed + (6 if self._accel_delta is not None else 0)
        min_barrier = inf
        clearances: tuple[tuple[int, float], ...] = ()
        nb_index = np.zeros(0, dtype=int)
        rel = np.zeros((0, 3))
        if k:
            qj = nbp + tau * nbv
            r = qi - qj                                    # q_i - q_j, (k, 3)
            vr = v - nbv                                   # v_i - v_j
            tv = tau * vr
            s = np.sqrt((tv * tv).sum(1) + cfg.lag_margin_floor_m ** 2)
            d_eff = cfg.safety_distance_m + s + age * cfg.neighbour_max_speed_m_s
            dist2 = (r * r).sum(1)
            dist = np.sqrt(dist2)
            h = dist2 - d_eff * d_eff
            clear = dist - d_eff
            min_barrier = float(h.min())
            clearances = tuple(zip(ids, clear.tolist()))
            if cfg.kind == "cbf":
                nrm, b, ok, degenerate = self._cbf_rows(r, vr, tv, s, d_eff, h)
            else:
                nrm, b, ok, degenerate = self._orca_rows(v, r, vr, d_eff, dist2)
            nb_rows = np.concatenate([nrm, b[:, None]], axis=1)
            if degenerate or not ok.all():
                nb_rows = nb_rows[ok]
                nb_index = np.flatnonzero(ok)
            else:
                nb_index = self._arange(k)
            blocks.append(nb_rows)
            rel = r if nb_index.shape[0] == k else r[nb_index]
        if self._box_n is not None:
            # altitude floor / ceiling / geofence on the lead point: h = sign*(q[ax]-lim), hdot = sign*u[ax]
            hb = self._box_sign * (qi[self._box_ax] - self._box_lim)
            min_barrier = min(min_barrier, float(hb.min()))
            blocks.append(np.concatenate([self._box_n, (-cfg.cbf_rate_1_s * hb)[:, None]], axis=1))
        rows_arr = np.concatenate(blocks, axis=0)

        return _Problem(rows_arr, n_speed, n_hard, ud, degenerate, ids, nb_index, rel,
                        min_barrier, clearances)

    def _solve_with_tie_break(self, pr: _Problem
                              ) -> tuple[tuple[float, float, float], bool, np.ndarray, int, np.ndarray]:
        """Solve; if a neighbour barrier blocks the request, turn it right and solve again."""
        res, feasible, rows_arr, n_hard = self._solve(pr.rows, pr.n_speed, pr.n_hard, pr.ud, pr.degenerate)
        target = pr.ud
        if feasible and pr.nb_index.shape[0] and self.config.tie_break_bias > 0.0:
            turned = self._tie_break(pr, res, rows_arr, n_hard)
            if turned is not None:
                target = turned
                res, feasible, rows_arr, n_hard = self._solve(pr.rows, pr.n_speed, pr.n_hard, turned,
                                                              pr.degenerate)
        return res, feasible, rows_arr, n_hard, target

    # ------------------------------------------------------------------ internals
    def _arange(self, k: int) -> np.ndarray:
        a = self._aranges.get(k)
        if a is None:
            a = self._aranges[k] = np.arange(k)
            a.flags.writeable = False
        return a

    def _solve(self, rows_arr: np.ndarray, n_speed: int, n_hard: int, u_opt: np.ndarray,
               degenerate: bool) -> tuple[tuple[float, float, float], bool, np.ndarray, int]:
        """Closest point over all rows; infeasible -> minimax brake over the soft (barrier) rows.

        Rows are offered to the incremental solver most-violated first (any order is exact; this
        one usually makes the first rows the active ones, so later rows need no recursion).
        """
        radius = self._radius
        opt = (float(u_opt[0]), float(u_opt[1]), float(u_opt[2]))
        viol = rows_arr[:, 3] - rows_arr[:, :3] @ u_opt
        if viol.max() <= VIOLATION_TOL:                    # request already safe: untouched
            return opt, not degenerate, rows_arr, n_hard
        m = rows_arr.shape[0]
        rows = rows_arr[np.argsort(-viol, kind="stable")].tolist()
        res, fail = lp3(rows, radius, opt)
        if fail == m:
            return res, not degenerate, rows_arr, n_hard
        # infeasible: hard rows first (each group most-violated first), so lp3's partial result
        # satisfies every hard row and minimax can start from it
        for attempt in range(2):
            vh, vs = viol[:n_hard], viol[n_hard:]
            rows = (rows_arr[:n_hard][np.argsort(-vh, kind="stable")].tolist()
                    + rows_arr[n_hard:][np.argsort(-vs, kind="stable")].tolist())
            res, fail = lp3(rows, radius, opt)
            if fail < n_hard and n_hard > n_speed and attempt == 0:
                # speed and acceleration boxes conflict (|v| above the limit): drop the accel box
                rows_arr = np.concatenate([rows_arr[:n_speed], rows_arr[n_hard:]], axis=0)
                viol = np.concatenate([viol[:n_speed], viol[n_hard:]])
                n_hard = n_speed
                continue
            break
        if fail == len(rows):
            return res, not degenerate, rows_arr, n_hard
        res = minimax(rows, n_hard, max(fail, n_hard), radius, res)
        return res, False, rows_arr, n_hard

    def _cbf_rows(self, r: np.ndarray, vr: np.ndarray, tv: np.ndarray, s: np.ndarray,
                  d_eff: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
        """Reciprocal CBF rows  a . u_i >= -share * c  (normalised), see docs/control.md."""
        cfg = self.config
        w = tv / s[:, None]                                # d/dt sqrt(|tau v_ij|^2+eps^2) = w.(u_ij - v_ij)
        a = 2.0 * (r - d_eff[:, None] * w)
        c = cfg.cbf_rate_1_s * h + 2.0 * d_eff * (w * vr).sum(1)
        rhs = -cfg.reciprocal_share * c
        na = np.sqrt((a * a).sum(1))
        ok = na > _DEGENERATE
        if ok.all():                                       # the normal case
            return a / na[:, None], rhs / na, ok, False
        # a degenerate row with rhs <= 0 is satisfied by any u: just drop it, not a failure
        bad = ~ok & (rhs > 0.0)
        safe_na = np.where(ok, na, 1.0)
        return a / safe_na[:, None], rhs / safe_na, ok, bool(bad.any())

    def _orca_rows(self, v: np.ndarray, r: np.ndarray, vr: np.ndarray, d_eff: np.ndarray,
                   dist2: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
        """ORCA half-spaces (RVO2-3D construction) on the lead points, radius D_eff."""
        cfg = self.config
        nrm, point, ok = orca_halfspaces(
            rel_pos=-r, rel_vel=vr, own_vel=v, radius=d_eff, dist2=dist2,
            time_horizon_s=cfg.orca_time_horizon_s, recovery_time_s=cfg.orca_recovery_time_s,
            share=cfg.reciprocal_share)
        b = (nrm * point).sum(1)
        return nrm, b, ok, bool((~ok).any())

    def _tie_break(self, pr: _Problem, res: tuple[float, float, float], rows_arr: np.ndarray,
                   n_hard: int) -> np.ndarray | None:
        """Consistent right-hand turn of a request that a neighbour barrier blocks.

        A projection filter stops a symmetric jam dead: two drones head-on, or a ring converging
        on one point, each get the closest safe velocity zero.  Every drone applies the same rule:
        with u1 the first solution, stalled b = clip(1 - |u1| / |ud|, 0, 1), if a neighbour row
        is active at u1 the horizontal request is turned right (positive rotation about the down
        axis) by theta = tie_break_bias * pi/2 * b and the QP is solved again.  Fully blocked
        means a quarter turn, a tangential request, which a jammed ring can always partly follow
        (outward-tangential), so rings rotate like a roundabout and pairs pass; mirror-symmetric
        drones turn in opposite world directions.  For an active neighbour almost straight above
        or below, |ud| b unit(north x n_j) is added (odd in n_j).  Only the request changes,
        never a constraint: the safety guarantee is untouched.
        """
        ud = pr.ud
        sp2 = float(ud @ ud)
        if sp2 < 1e-12:
            return None
        b = 1.0 - sqrt(res[0] * res[0] + res[1] * res[1] + res[2] * res[2]) / sqrt(sp2)
        if b < 0.02:
            return None
        b = min(b, 1.0)
        n_nb = pr.nb_index.shape[0]
        nb = rows_arr[n_hard:n_hard + n_nb]
        act = (nb[:, :3] @ np.asarray(res) - nb[:, 3]) <= 1e-6
        if not act.any():
            return None
        bias = self.config.tie_break_bias
        rel = pr.rel[act]
        n = -rel / np.maximum(np.sqrt((rel * rel).sum(1)), 1e-12)[:, None]   # unit, towards j
        vert = n[:, 0] ** 2 + n[:, 1] ** 2 < 0.09
        out = ud.copy()
        if not vert.all():
            th = bias * (0.5 * pi) * b
            c, s_ = cos(th), sin(th)
            out[0] = c * ud[0] - s_ * ud[1]
            out[1] = s_ * ud[0] + c * ud[1]
        if vert.any():
            nv = n[vert]
            side = np.stack([np.zeros(nv.shape[0]), -nv[:, 2], nv[:, 1]], axis=1)   # north x n
            sl = np.sqrt((side * side).sum(1))
            out += ((bias * b * sqrt(sp2) / np.maximum(sl, 1e-12))[:, None] * side).sum(0)
        return out


def make_safety_filter(config: SafetyConfig) -> SafetyFilter:
    """The filter selected by `config.kind` ("cbf" or "orca")."""
    return SafetyFilter(config)
