"""Always-on safety filter: reciprocal CBF (default) or ORCA, with a certificate (pure numpy).

Velocity-level filter for a velocity-controlled multirotor, frame NED (north, east, down), SI units.
Every tick: the command closest to the requested one that satisfies, for every neighbour, a
reciprocal barrier constraint, the altitude floor/ceiling and geofence barriers, and the speed
(and optional acceleration) limits.  Equations: docs/control_safety.md.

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
from math import cos, inf, pi, sin, sqrt
from typing import Sequence

import numpy as np

from agent.control._active_set import VIOLATION_TOL, Row, lp3, minimax
from agent.control.orca import orca_halfspaces

__all__ = [
    "SafetyConfig",
    "SafetyCertificate",
    "SafetyResult",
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
    tie_break_bias: float = 0.25          # sideways (right-hand) bias, fraction of the closing speed
    kind: str = "cbf"                     # "cbf" | "orca"
    orca_time_horizon_s: float = 2.0
    # --- additions (all optional, defaults keep the API above) ---
    fc_tau_z_s: float | None = None       # FC vertical lag; None -> fc_tau_s
    lag_margin_floor_m: float = 0.1       # eps in sqrt(|tau v_ij|^2 + eps^2): smooth, >= |tau v_ij|
    speed_polygon_sides: int = 8          # horizontal speed disc -> inscribed regular polygon
    fc_max_accel_xy_m_s2: float | None = None  # if set: keep |u - v| <= tau*a per axis (FC stays linear)
    fc_max_accel_z_m_s2: float | None = None
    tie_break_range_m: float = 3.0        # bias fades in when barrier clearance < this
    orca_recovery_time_s: float = 0.5     # ORCA: time to resolve an existing overlap

    def __post_init__(self) -> None:
        pos = {
            "safety_distance_m": self.safety_distance_m, "max_speed_xy_m_s": self.max_speed_xy_m_s,
            "max_speed_z_m_s": self.max_speed_z_m_s, "cbf_rate_1_s": self.cbf_rate_1_s,
            "orca_time_horizon_s": self.orca_time_horizon_s,
            "orca_recovery_time_s": self.orca_recovery_time_s,
            "lag_margin_floor_m": self.lag_margin_floor_m, "tie_break_range_m": self.tie_break_range_m,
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
    vel_ned_m_s: np.ndarray               # (3,) filtered velocity command, NED m/s
    certificate: SafetyCertificate


def _as_vec3(x: object, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {a.shape}")
    return a


class SafetyFilter:
    """Reciprocal CBF or ORCA filter (per `config.kind`); one instance per drone, stateless per call."""

    __slots__ = ("config", "_tau", "_speed_rows", "_radius", "_box", "_box_names", "_accel_delta")

    def __init__(self, config: SafetyConfig) -> None:
        self.config = config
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
        self._speed_rows = rows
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
        self._box = box
        self._box_names = tuple(names)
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
        non-finite state is a ValueError (nothing can be certified from it).
        """
        cfg = self.config
        p = _as_vec3(pos_ned_m, "pos_ned_m")
        v = _as_vec3(vel_ned_m_s, "vel_ned_m_s")
        ud = _as_vec3(desired_vel_ned_m_s, "desired_vel_ned_m_s")
        if not (np.isfinite(p).all() and np.isfinite(v).all()):
            raise ValueError("own position/velocity must be finite")
        if not np.isfinite(ud).all():
            ud = np.zeros(3)
        ids = [int(i) for i in nb_ids]
        k = len(ids)
        nbp = np.asarray(nb_pos_ned_m, dtype=float).reshape(-1, 3) if k else np.zeros((0, 3))
        nbv = np.asarray(nb_vel_ned_m_s, dtype=float).reshape(-1, 3) if k else np.zeros((0, 3))
        age = np.asarray(nb_age_s, dtype=float).reshape(-1) if k else np.zeros(0)
        if nbp.shape != (k, 3) or nbv.shape != (k, 3) or age.shape != (k,):
            raise ValueError(f"neighbour arrays must be ({k},3), ({k},3), ({k},): got "
                             f"{nbp.shape}, {nbv.shape}, {age.shape}")
        if k and not (np.isfinite(nbp).all() and np.isfinite(nbv).all() and np.isfinite(age).all()):
            raise ValueError("neighbour positions/velocities/ages must be finite")
        age = np.maximum(age, 0.0)

        tau = self._tau
        qi = p + tau * v                                   # own lead point, q' = u
        degenerate = False
        soft_rows: list[Row] = []
        soft_names: list[str] = []
        min_barrier = inf
        clearances: tuple[tuple[int, float], ...] = ()
        bias = None
        if k:
            qj = nbp + tau * nbv
            r = qi - qj                                    # q_i - q_j, (k, 3)
            vr = v - nbv                                   # v_i - v_j
            tv = tau * vr
            s = np.sqrt(np.einsum("ij,ij->i", tv, tv) + cfg.lag_margin_floor_m ** 2)
            d_eff = cfg.safety_distance_m + s + age * cfg.neighbour_max_speed_m_s
            dist2 = np.einsum("ij,ij->i", r, r)
            dist = np.sqrt(dist2)
            h = dist2 - d_eff * d_eff
            clear = dist - d_eff
            min_barrier = float(h.min())
            clearances = tuple(zip(ids, clear.tolist()))
            if cfg.kind == "cbf":
                nrm, b, ok, degenerate = self._cbf_rows(r, vr, tv, s, d_eff, h)
            else:
                nrm, b, ok, degenerate = self._orca_rows(v, r, vr, d_eff, dist2)
            rows_arr = np.concatenate([nrm, b[:, None]], axis=1)[ok].tolist()
            soft_rows.extend(rows_arr)
            soft_names.extend(f"neighbour:{ids[j]}" for j in np.flatnonzero(ok).tolist())
            bias = self._tie_break(r, clear, ud)
        # position barriers (altitude floor / ceiling / geofence) on the lead point
        gam = cfg.cbf_rate_1_s
        for (ax, sign, lim), name in zip(self._box, self._box_names):
            hb = sign * (float(qi[ax]) - lim)              # h >= 0 inside; hdot = sign * u[ax]
            if hb < min_barrier:
                min_barrier = hb
            row = [0.0, 0.0, 0.0, -gam * hb]
            row[ax] = sign
            soft_rows.append(tuple(row))
            soft_names.append(name)

        u_opt = ud if bias is None else ud + bias
        opt = (float(u_opt[0]), float(u_opt[1]), float(u_opt[2]))
        hard = list(self._speed_rows)
        n_speed = len(hard)
        if self._accel_delta is not None:
            dx, dy, dz = self._accel_delta
            vx, vy, vz = float(v[0]), float(v[1]), float(v[2])
            hard += [(1.0, 0.0, 0.0, vx - dx), (-1.0, 0.0, 0.0, -vx - dx),
                     (0.0, 1.0, 0.0, vy - dy), (0.0, -1.0, 0.0, -vy - dy),
                     (0.0, 0.0, 1.0, vz - dz), (0.0, 0.0, -1.0, -vz - dz)]
        res, feasible, braking, rows, n_hard = self._solve(hard, n_speed, soft_rows, opt, degenerate)

        u = np.array(res)
        active: list[str] = []
        if rows:
            arr = np.asarray(rows)
            slack = arr[:, :3] @ u - arr[:, 3]
            idx = np.flatnonzero(slack <= _ACTIVE_TOL).tolist()
            seen = set()
            for i in idx:
                if i < n_speed:
                    name = "speed"
                elif i < n_hard:
                    name = "accel"
                else:
                    name = soft_names[i - n_hard]
                if name not in seen:
                    seen.add(name)
                    active.append(name)
        corr = u - ud
        cert = SafetyCertificate(
            min_barrier=min_barrier,
            active=tuple(active),
            correction_m_s=float(sqrt(float(corr @ corr))),
            feasible=feasible,
            braking=braking,
            clearances_m=clearances,
        )
        return SafetyResult(vel_ned_m_s=u, certificate=cert)

    # ------------------------------------------------------------------ internals
    def _solve(self, hard: list[Row], n_speed: int, soft: list[Row], opt: tuple[float, float, float],
               degenerate: bool) -> tuple[tuple[float, float, float], bool, bool, list[Row], int]:
        """QP (closest point) over hard+soft rows; infeasible -> minimax brake over soft rows."""
        radius = self._radius
        rows = hard + soft
        n_hard = len(hard)
        arr = np.asarray(rows)
        viol = arr[:, 3] - arr[:, :3] @ np.asarray(opt)
        if viol.max() <= VIOLATION_TOL and opt[0] ** 2 + opt[1] ** 2 + opt[2] ** 2 <= radius * radius:
            res, fail = opt, len(rows)                     # request already safe: untouched
        else:
            res, fail = lp3(rows, radius, opt)
        if fail < n_hard and n_hard > n_speed:
            # speed and acceleration limits conflict (e.g. |v| above the limit): drop the accel box
            hard = hard[:n_speed]
            rows = hard + soft
            n_hard = n_speed
            res, fail = lp3(rows, radius, opt)
        if fail < len(rows):
            res = minimax(rows, n_hard, max(fail, n_hard), radius, res)
            return res, False, True, rows, n_hard
        if degenerate:
            return res, False, True, rows, n_hard
        return res, True, False, rows, n_hard

    def _cbf_rows(self, r: np.ndarray, vr: np.ndarray, tv: np.ndarray, s: np.ndarray,
                  d_eff: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
        """Reciprocal CBF rows  a . u_i >= -share * c  (normalised), see docs/control_safety.md."""
        cfg = self.config
        w = tv / s[:, None]                                # d/dt sqrt(|tau v_ij|^2+eps^2) = w.(u_ij - v_ij)
        a = 2.0 * (r - d_eff[:, None] * w)
        c = cfg.cbf_rate_1_s * h + 2.0 * d_eff * np.einsum("ij,ij->i", w, vr)
        rhs = -cfg.reciprocal_share * c
        na = np.sqrt(np.einsum("ij,ij->i", a, a))
        ok = na > _DEGENERATE
        # a degenerate row with rhs <= 0 is satisfied by any u: just drop it, not a failure
        bad = ~ok & (rhs > 0.0)
        safe_na = np.where(ok, na, 1.0)
        nrm = a / safe_na[:, None]
        b = rhs / safe_na
        return nrm, b, ok, bool(bad.any())

    def _orca_rows(self, v: np.ndarray, r: np.ndarray, vr: np.ndarray, d_eff: np.ndarray,
                   dist2: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
        """ORCA half-spaces (RVO2-3D construction) on the lead points, radius D_eff."""
        cfg = self.config
        nrm, point, ok = orca_halfspaces(
            rel_pos=-r, rel_vel=vr, own_vel=v, radius=d_eff, dist2=dist2,
            time_horizon_s=cfg.orca_time_horizon_s, recovery_time_s=cfg.orca_recovery_time_s,
            share=cfg.reciprocal_share)
        b = np.einsum("ij,ij->i", nrm, point)
        return nrm, b, ok, bool((~ok).any())

    def _tie_break(self, r: np.ndarray, clear: np.ndarray, ud: np.ndarray) -> np.ndarray | None:
        """Right-hand sideways bias, identical rule on every drone, so symmetric jams rotate."""
        cfg = self.config
        if cfg.tie_break_bias <= 0.0:
            return None
        g = 1.0 - clear / cfg.tie_break_range_m
        near = g > 0.0
        if not near.any():
            return None
        to_nb = -r[near, :2]                               # horizontal direction to the neighbour
        l = np.sqrt(np.einsum("ij,ij->i", to_nb, to_nb))
        keep = l > 1e-6
        if not keep.any():
            return None
        nh = to_nb[keep] / l[keep, None]
        closing = np.maximum(nh @ ud[:2], 0.0)            # desired speed toward the neighbour
        wgt = cfg.tie_break_bias * np.minimum(g[near][keep], 1.0) * closing
        right = np.stack([-nh[:, 1], nh[:, 0]], axis=1)    # down x heading: right of travel
        bxy = (wgt[:, None] * right).sum(axis=0)
        return np.array([bxy[0], bxy[1], 0.0])


def make_safety_filter(config: SafetyConfig) -> SafetyFilter:
    """The filter selected by `config.kind` ("cbf" or "orca")."""
    return SafetyFilter(config)
