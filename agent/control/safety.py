"""Always-on safety filter: reciprocal CBF (default) or ORCA, with a certificate (pure Python).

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

No I/O, no clock, no allocation-heavy work: called at 100-200 Hz.  The QP has 3 variables and a
few rows, so the rows, the solve and the tie-break are computed on Python floats (one numpy call
costs more than a row's arithmetic); numpy only converts the inputs and holds the result, and
the ORCA construction stays vectorised (agent.control.orca).  tests/unit/test_safety.py checks
the float code against the vectorised numpy formulation it replaced.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import cos, inf, isfinite, pi, sin, sqrt
from typing import NamedTuple, Sequence

import numpy as np

from agent.control._active_set import VIOLATION_TOL, Row, Vec, lp3, minimax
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
#: The filter's default lag margin at zero relative velocity (m): its radius at rest is D0 + this.
LAG_MARGIN_FLOOR_M = 0.5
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
    lag_margin_floor_m: float = LAG_MARGIN_FLOOR_M  # eps in sqrt(|tau v_ij|^2 + eps^2): >= |tau v_ij|, smooth, buffer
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
    rows: list[Row]             # n . u >= b: speed rows, accel rows, neighbours, boxes
    n_speed: int
    n_hard: int
    ud: Vec                     # requested velocity (finite)
    degenerate: bool
    ids: list[int]
    nb_index: list[int]         # neighbour index of each neighbour row
    rel: list[Vec]              # q_i - q_j of each neighbour row
    min_barrier: float
    clearances: tuple[tuple[int, float], ...]


def _as_vec3(x: object, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {a.shape}")
    return a


def _desc(viol: list[float], base: int = 0) -> list[int]:
    """Indices of viol, largest first, ties in index order (= np.argsort(-viol, kind="stable"))."""
    order = sorted(range(len(viol)), key=viol.__getitem__, reverse=True)  # reverse keeps stability
    return [i + base for i in order] if base else order


class SafetyFilter:
    """Reciprocal CBF or ORCA filter (per `config.kind`); one instance per drone, stateless per call.

    The per-tick work is on Python floats: the QP has 3 variables and a few rows, for which one
    numpy call costs more than the whole arithmetic of a row (see _active_set).  Everything that
    depends only on the config is computed here, once.
    """

    __slots__ = ("config", "_tau_xy", "_tau_z", "_speed_rows", "_radius", "_box_names", "_box",
                 "_accel_delta", "_cbf", "_d0", "_eps2", "_nb_speed", "_gamma", "_share", "_inside2",
                 "_inside_z", "_clear2", "_clear_z")

    def __init__(self, config: SafetyConfig) -> None:
        self.config = config
        tz = config.fc_tau_s if config.fc_tau_z_s is None else config.fc_tau_z_s
        self._tau_xy = float(config.fc_tau_s)
        self._tau_z = float(tz)
        self._cbf = config.kind == "cbf"
        self._d0 = float(config.safety_distance_m)
        self._eps2 = float(config.lag_margin_floor_m) ** 2
        self._nb_speed = float(config.neighbour_max_speed_m_s)
        self._gamma = float(config.cbf_rate_1_s)
        self._share = float(config.reciprocal_share)
        m = int(config.speed_polygon_sides)
        r_in = config.max_speed_xy_m_s * cos(pi / m)  # vertices on the circle, at 0, 2pi/m, ...
        rows: list[Row] = []
        for k in range(m):
            th = pi / m + 2.0 * pi * k / m              # face normals between the vertices
            rows.append((-cos(th), -sin(th), 0.0, -r_in))  # (cos, sin) . u_xy <= r_in
        rows.append((0.0, 0.0, -1.0, -config.max_speed_z_m_s))
        rows.append((0.0, 0.0, 1.0, -config.max_speed_z_m_s))
        self._speed_rows = tuple(tuple(float(x) for x in r) for r in rows)
        # Inside the polygon's inscribed disc and the vertical limits no speed row is violated
        # (|n . u_xy| <= |u_xy| <= r_in); 1e-6 further in, none is within _ACTIVE_TOL of active.
        # These tests let the common tick skip the speed rows' dot products.
        self._inside2, self._inside_z = r_in * r_in, float(config.max_speed_z_m_s)
        r_clear = max(r_in - 1e-6, 0.0)
        self._clear2, self._clear_z = r_clear * r_clear, float(config.max_speed_z_m_s) - 1e-6
        # auxiliary ball of the LP: strictly contains the speed polytope, so never active
        self._radius = 1.01 * sqrt(config.max_speed_xy_m_s ** 2 + config.max_speed_z_m_s ** 2) + 1e-6
        # position barriers as (axis, sign, limit, normal): h = sign * (q[axis] - limit) >= 0
        box: list[tuple[int, float, float, Vec]] = []
        names: list[str] = []

        def add(ax: int, sign: float, lim: float, name: str) -> None:
            nrm = [0.0, 0.0, 0.0]
            nrm[ax] = sign
            box.append((ax, sign, float(lim), (nrm[0], nrm[1], nrm[2])))
            names.append(name)

        if config.min_altitude_m is not None:   # -q_d - alt_min >= 0
            add(2, -1.0, -config.min_altitude_m, "floor")
        if config.max_altitude_m is not None:   # q_d + alt_max >= 0
            add(2, 1.0, -config.max_altitude_m, "ceiling")
        if config.geofence_ned_m is not None:
            for ax, (lo, hi) in enumerate(config.geofence_ned_m):
                add(ax, 1.0, lo, _GEOFENCE_NAMES[ax][0])
                add(ax, -1.0, hi, _GEOFENCE_NAMES[ax][1])
        self._box_names = tuple(names)
        self._box = tuple(box)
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
        res, feasible, rows, n_hard, _ = self._solve_with_tie_break(pr)
        ux, uy, uz = res
        u = np.array(res)
        u.flags.writeable = False                          # results are values, not buffers
        n_speed = pr.n_speed
        n_nb = len(pr.nb_index)
        active: list[str] = []
        first = 0
        if ux * ux + uy * uy <= self._clear2 and -self._clear_z <= uz <= self._clear_z:
            first = n_speed                                # no speed row can be active
        for i in range(first, len(rows)):
            nx, ny, nz, b = rows[i]
            if nx * ux + ny * uy + nz * uz - b <= _ACTIVE_TOL:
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
        dx, dy, dz = ux - pr.ud[0], uy - pr.ud[1], uz - pr.ud[2]
        cert = SafetyCertificate(
            min_barrier=pr.min_barrier,
            active=tuple(active),
            correction_m_s=sqrt(dx * dx + dy * dy + dz * dz),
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
                 + [f"neighbour:{pr.ids[j]}" for j in pr.nb_index] + list(self._box_names))
        rows = np.array(pr.rows, dtype=float).reshape(-1, 4)
        return SafetyConstraints(normals=rows[:, :3].copy(), lower=rows[:, 3].copy(),
                                 names=tuple(names), n_hard=pr.n_hard, target_ned_m_s=np.array(target),
                                 degenerate=pr.degenerate)

    def _build(self, pos_ned_m: object, vel_ned_m_s: object, desired_vel_ned_m_s: object,
               nb_ids: Sequence[int], nb_pos_ned_m: object, nb_vel_ned_m_s: object,
               nb_age_s: object) -> _Problem:
        """Validate inputs and assemble every constraint row  n . u >= b  (hard rows first)."""
        px, py, pz = _as_vec3(pos_ned_m, "pos_ned_m").tolist()
        vx, vy, vz = _as_vec3(vel_ned_m_s, "vel_ned_m_s").tolist()
        udx, udy, udz = _as_vec3(desired_vel_ned_m_s, "desired_vel_ned_m_s").tolist()
        if not isfinite(px + py + pz + (vx + vy + vz)):
            raise ValueError("own position/velocity must be finite")
        if not isfinite(udx + udy + udz):
            udx = udy = udz = 0.0                          # no usable request: hold
        ids = list(map(int, nb_ids))
        k = len(ids)
        if k:
            nbp = np.asarray(nb_pos_ned_m, dtype=float)
            nbv = np.asarray(nb_vel_ned_m_s, dtype=float)
            age_a = np.asarray(nb_age_s, dtype=float)
            if nbp.shape != (k, 3) or nbv.shape != (k, 3) or age_a.shape != (k,):
                raise ValueError(f"neighbour arrays must be ({k},3), ({k},3), ({k},) for {k} ids: got "
                                 f"{nbp.shape}, {nbv.shape}, {age_a.shape}")
            fp = nbp.ravel().tolist()
            fv = nbv.ravel().tolist()
            age = age_a.tolist()
            if not isfinite(sum(fp) + sum(fv) + sum(age)):
                raise ValueError("neighbour positions/velocities/ages must be finite")

        txy, tz = self._tau_xy, self._tau_z
        qx, qy, qz = px + txy * vx, py + txy * vy, pz + tz * vz   # own lead point, q' = u
        degenerate = False
        rows: list[Row] = list(self._speed_rows)
        n_speed = len(rows)
        dl = self._accel_delta
        if dl is not None:
            rows += ((1.0, 0.0, 0.0, vx - dl[0]), (-1.0, 0.0, 0.0, -vx - dl[0]),
                     (0.0, 1.0, 0.0, vy - dl[1]), (0.0, -1.0, 0.0, -vy - dl[1]),
                     (0.0, 0.0, 1.0, vz - dl[2]), (0.0, 0.0, -1.0, -vz - dl[2]))
        n_hard = len(rows)
        min_barrier = inf
        clearances: tuple[tuple[int, float], ...] = ()
        nb_index: list[int] = []
        rel: list[Vec] = []
        if k:
            d0, eps2, vnb = self._d0, self._eps2, self._nb_speed
            gamma, share, cbf = self._gamma, self._share, self._cbf
            clear: list[float] = []
            geo: list[tuple[float, ...]] = []              # per neighbour, for ORCA
            add_row, add_index, add_rel, add_clear = rows.append, nb_index.append, rel.append, clear.append
            ip, iv = iter(fp), iter(fv)
            for j, ((pjx, pjy, pjz), (wjx, wjy, wjz), a_j) in enumerate(zip(zip(ip, ip, ip),
                                                                            zip(iv, iv, iv), age)):
                rx = qx - (pjx + txy * wjx)                 # q_i - q_j
                ry = qy - (pjy + txy * wjy)
                rz = qz - (pjz + tz * wjz)
                vrx = vx - wjx                              # v_i - v_j
                vry = vy - wjy
                vrz = vz - wjz
                tvx = txy * vrx
                tvy = txy * vry
                tvz = tz * vrz
                s = sqrt(tvx * tvx + tvy * tvy + tvz * tvz + eps2)
                d_eff = d0 + s + (a_j if a_j > 0.0 else 0.0) * vnb
                dist2 = rx * rx + ry * ry + rz * rz
                h = dist2 - d_eff * d_eff
                add_clear(sqrt(dist2) - d_eff)
                if h < min_barrier:
                    min_barrier = h
                if not cbf:
                    geo.append((rx, ry, rz, vrx, vry, vrz, d_eff, dist2))
                    continue
                # reciprocal CBF row  a . u_i >= -share * c  (normalised), see docs/control.md;
                # w = tau v_ij / s:  d/dt sqrt(|tau v_ij|^2 + eps^2) = w . (u_ij - v_ij)
                wx = tvx / s
                wy = tvy / s
                wz = tvz / s
                ax = 2.0 * (rx - d_eff * wx)
                ay = 2.0 * (ry - d_eff * wy)
                az = 2.0 * (rz - d_eff * wz)
                rhs = -share * (gamma * h + 2.0 * d_eff * (wx * vrx + wy * vry + wz * vrz))
                na = sqrt(ax * ax + ay * ay + az * az)
                if na > _DEGENERATE:
                    add_row((ax / na, ay / na, az / na, rhs / na))
                    add_index(j)
                    add_rel((rx, ry, rz))
                elif rhs > 0.0:
                    # a degenerate row with rhs <= 0 is satisfied by any u: just drop it, not a failure
                    degenerate = True
            clearances = tuple(zip(ids, clear))
            if geo:
                degenerate = self._orca_rows((vx, vy, vz), geo, rows, nb_index, rel)
        if self._box:
            # altitude floor / ceiling / geofence on the lead point: h = sign*(q[ax]-lim), hdot = sign*u[ax]
            q = (qx, qy, qz)
            neg_gamma = -self._gamma
            for ax_i, sign, lim, nrm in self._box:
                hb = sign * (q[ax_i] - lim)
                if hb < min_barrier:
                    min_barrier = hb
                rows.append((nrm[0], nrm[1], nrm[2], neg_gamma * hb))
        return _Problem(rows, n_speed, n_hard, (udx, udy, udz), degenerate, ids, nb_index, rel,
                        min_barrier, clearances)

    def _solve_with_tie_break(self, pr: _Problem) -> tuple[Vec, bool, list[Row], int, Vec]:
        """Solve; if a neighbour barrier blocks the request, turn it right and solve again."""
        res, feasible, rows, n_hard = self._solve(pr.rows, pr.n_speed, pr.n_hard, pr.ud, pr.degenerate)
        target = pr.ud
        if feasible and pr.nb_index and self.config.tie_break_bias > 0.0:
            turned = self._tie_break(pr, res, rows, n_hard)
            if turned is not None:
                target = turned
                res, feasible, rows, n_hard = self._solve(pr.rows, pr.n_speed, pr.n_hard, turned,
                                                          pr.degenerate)
        return res, feasible, rows, n_hard, target

    # ------------------------------------------------------------------ internals
    def _solve(self, rows: list[Row], n_speed: int, n_hard: int, opt: Vec,
               degenerate: bool) -> tuple[Vec, bool, list[Row], int]:
        """Closest point over all rows; infeasible -> minimax brake over the soft (barrier) rows.

        Rows are offered to the incremental solver most-violated first (any order is exact; this
        one usually makes the first rows the active ones, so later rows need no recursion).
        Returns (u, feasible, rows, n_hard), rows without the acceleration box if it was dropped.
        """
        radius = self._radius
        ox, oy, oz = opt
        if ox * ox + oy * oy <= self._inside2 and -self._inside_z <= oz <= self._inside_z:
            # no speed row is violated: test the others first
            viol = [b - (nx * ox + ny * oy + nz * oz) for nx, ny, nz, b in rows[n_speed:]]
            if not viol or max(viol) <= VIOLATION_TOL:     # request already safe: untouched
                return opt, not degenerate, rows, n_hard
            viol = [b - (nx * ox + ny * oy + nz * oz) for nx, ny, nz, b in rows[:n_speed]] + viol
        else:
            viol = [b - (nx * ox + ny * oy + nz * oz) for nx, ny, nz, b in rows]
            if max(viol) <= VIOLATION_TOL:                 # request already safe: untouched
                return opt, not degenerate, rows, n_hard
        m = len(rows)
        res, fail = lp3([rows[i] for i in _desc(viol)], radius, opt)
        if fail == m:
            return res, not degenerate, rows, n_hard
        # infeasible: hard rows first (each group most-violated first), so lp3's partial result
        # satisfies every hard row and minimax can start from it
        for attempt in range(2):
            order = _desc(viol[:n_hard]) + _desc(viol[n_hard:], n_hard)
            ordered = [rows[i] for i in order]
            res, fail = lp3(ordered, radius, opt)
            if fail < n_hard and n_hard > n_speed and attempt == 0:
                # speed and acceleration boxes conflict (|v| above the limit): drop the accel box
                rows = rows[:n_speed] + rows[n_hard:]
                viol = viol[:n_speed] + viol[n_hard:]
                n_hard = n_speed
                continue
            break
        if fail == len(ordered):
            return res, not degenerate, rows, n_hard
        res = minimax(ordered, n_hard, max(fail, n_hard), radius, res)
        return res, False, rows, n_hard

    def _orca_rows(self, v: Vec, geo: list[tuple[float, ...]], rows: list[Row], nb_index: list[int],
                   rel: list[Vec]) -> bool:
        """Append the ORCA half-spaces (RVO2-3D construction) on the lead points, radius D_eff.

        Vectorised over the neighbours (agent.control.orca); returns True if a row was dropped.
        """
        cfg = self.config
        g = np.array(geo)
        r = g[:, 0:3]
        nrm, point, ok = orca_halfspaces(
            rel_pos=-r, rel_vel=g[:, 3:6], own_vel=np.array(v), radius=g[:, 6], dist2=g[:, 7],
            time_horizon_s=cfg.orca_time_horizon_s, recovery_time_s=cfg.orca_recovery_time_s,
            share=cfg.reciprocal_share)
        b = (nrm * point).sum(1)
        for j, (n3, bj, okj) in enumerate(zip(nrm.tolist(), b.tolist(), ok.tolist())):
            if okj:
                rows.append((n3[0], n3[1], n3[2], bj))
                nb_index.append(j)
                rel.append(geo[j][:3])
        return not all(ok.tolist())

    def _tie_break(self, pr: _Problem, res: Vec, rows: list[Row], n_hard: int) -> Vec | None:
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
        udx, udy, udz = pr.ud
        sp2 = udx * udx + udy * udy + udz * udz
        if sp2 < 1e-12:
            return None
        ux, uy, uz = res
        b = 1.0 - sqrt(ux * ux + uy * uy + uz * uz) / sqrt(sp2)
        if b < 0.02:
            return None
        b = min(b, 1.0)
        horizontal = False
        vertical: list[tuple[float, float]] = []           # (n_d, n_e) of near-vertical active rows
        for j, (nx, ny, nz, bj) in enumerate(rows[n_hard:n_hard + len(pr.nb_index)]):
            if nx * ux + ny * uy + nz * uz - bj <= 1e-6:   # active at u1
                rx, ry, rz = pr.rel[j]
                ln = max(sqrt(rx * rx + ry * ry + rz * rz), 1e-12)
                n0, n1, n2 = -rx / ln, -ry / ln, -rz / ln   # unit, towards j
                if n0 * n0 + n1 * n1 < 0.09:
                    vertical.append((n2, n1))
                else:
                    horizontal = True
        if not horizontal and not vertical:
            return None
        bias = self.config.tie_break_bias
        ox, oy, oz = udx, udy, udz
        if horizontal:
            th = bias * (0.5 * pi) * b
            c, s_ = cos(th), sin(th)
            ox = c * udx - s_ * udy
            oy = s_ * udx + c * udy
        if vertical:
            sy = sz = 0.0
            scale = bias * b * sqrt(sp2)
            for n2, n1 in vertical:                        # side = north x n = (0, -n_d, n_e)
                f = scale / max(sqrt(n2 * n2 + n1 * n1), 1e-12)
                sy += f * -n2
                sz += f * n1
            oy += sy
            oz += sz
        return (ox, oy, oz)


def make_safety_filter(config: SafetyConfig) -> SafetyFilter:
    """The filter selected by `config.kind` ("cbf" or "orca")."""
    return SafetyFilter(config)
