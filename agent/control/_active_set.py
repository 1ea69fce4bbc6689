"""Exact closest-point / minimax solver over a few 3-D half-spaces (pure Python floats).

Problem (the safety filter's QP):  minimise |u - u_opt|^2  s.t.  n_k . u >= b_k  (|n_k| = 1), |u| <= radius.

The method is the incremental (Seidel-type) algorithm RVO2-3D uses, written from its published
description: constraints are added one at a time; when the current optimum violates constraint i,
the new optimum lies *on* plane i, so the problem is re-solved on that plane (a 2-D closest-point
problem against the earlier constraints, which become lines), which recurses to a 1-D interval on
a line.  Each recursion level fixes one more active constraint, so it is an active-set method that
finds the active set by construction; it is exact (no iteration tolerance) and needs no
factorisation.  The ball |u| <= radius keeps every sub-problem bounded; callers pass a radius that
is never active at the optimum (the speed polytope is inside it) so the result equals the
polytope-constrained QP that OSQP solves in the tests.

If the constraints are infeasible, `minimax` returns the point that minimises the largest
violation  max_k (b_k - n_k . u)  over the *soft* rows while keeping the *hard* rows (speed and
acceleration limits) exactly: each soft row's violation is equalised with the worst one through
bisector planes (RVO2-3D's linearProgram4).

Why pure Python floats: for 3-vectors a Python multiply-add is ~10x cheaper than a numpy call,
and the recursion touches only a handful of rows per tick.
"""

from __future__ import annotations

from math import sqrt
from typing import Sequence

Row = tuple[float, float, float, float]  # (nx, ny, nz, b): constraint n . u >= b, |n| = 1
Vec = tuple[float, float, float]

VIOLATION_TOL = 1e-10  # a row counts as violated only beyond this (avoids re-solving on round-off)
_PARALLEL_EPS = 1e-12


def _lp1(rows: Sequence[Row], count: int, p: Vec, d: Vec, radius: float, opt: Vec,
         direction_opt: bool) -> Vec | None:
    """Best point on the line p + t d (|d| = 1) within the ball and rows[:count]."""
    px, py, pz = p
    dx, dy, dz = d
    dot = px * dx + py * dy + pz * dz
    disc = dot * dot + radius * radius - (px * px + py * py + pz * pz)
    if disc < 0.0:
        return None
    s = sqrt(disc)
    t_left = -dot - s
    t_right = -dot + s
    for k in range(count):
        nx, ny, nz, b = rows[k]
        num = b - (nx * px + ny * py + nz * pz)
        den = nx * dx + ny * dy + nz * dz
        if den * den <= _PARALLEL_EPS:
            if num > VIOLATION_TOL:
                return None
            continue
        t = num / den
        if den > 0.0:
            if t > t_left:
                t_left = t
        elif t < t_right:
            t_right = t
        if t_left > t_right + VIOLATION_TOL:
            return None
    if direction_opt:
        t = t_right if (opt[0] * dx + opt[1] * dy + opt[2] * dz) > 0.0 else t_left
    else:
        t = dx * (opt[0] - px) + dy * (opt[1] - py) + dz * (opt[2] - pz)
        if t < t_left:
            t = t_left
        elif t > t_right:
            t = t_right
    return (px + t * dx, py + t * dy, pz + t * dz)


def _lp2(rows: Sequence[Row], i: int, radius: float, opt: Vec, direction_opt: bool) -> Vec | None:
    """Best point on plane i within the ball and rows[:i]."""
    nx, ny, nz, b = rows[i]
    rr = radius * radius
    if b * b > rr:
        return None
    plane_rr = rr - b * b
    cx, cy, cz = b * nx, b * ny, b * nz  # plane centre (closest point to the origin)
    if direction_opt:
        k = opt[0] * nx + opt[1] * ny + opt[2] * nz
        ox, oy, oz = opt[0] - k * nx, opt[1] - k * ny, opt[2] - k * nz
        l2 = ox * ox + oy * oy + oz * oz
        if l2 <= _PARALLEL_EPS:
            res = (cx, cy, cz)
        else:
            f = sqrt(plane_rr / l2)
            res = (cx + f * ox, cy + f * oy, cz + f * oz)
    else:
        k = b - (opt[0] * nx + opt[1] * ny + opt[2] * nz)
        rx, ry, rz = opt[0] + k * nx, opt[1] + k * ny, opt[2] + k * nz
        if rx * rx + ry * ry + rz * rz > rr:
            ox, oy, oz = rx - cx, ry - cy, rz - cz
            l2 = ox * ox + oy * oy + oz * oz
            f = sqrt(plane_rr / l2) if l2 > 0.0 else 0.0
            rx, ry, rz = cx + f * ox, cy + f * oy, cz + f * oz
        res = (rx, ry, rz)
    for j in range(i):
        mx, my, mz, bj = rows[j]
        if bj - (mx * res[0] + my * res[1] + mz * res[2]) > VIOLATION_TOL:
            # line = plane i  intersect  plane j
            ex, ey, ez = my * nz - mz * ny, mz * nx - mx * nz, mx * ny - my * nx  # n_j x n_i
            e2 = ex * ex + ey * ey + ez * ez
            if e2 <= _PARALLEL_EPS:
                return None  # parallel and opposite: j excludes all of plane i
            e = sqrt(e2)
            dx, dy, dz = ex / e, ey / e, ez / e
            lx, ly, lz = dy * nz - dz * ny, dz * nx - dx * nz, dx * ny - dy * nx  # d x n_i (in plane i)
            den = lx * mx + ly * my + lz * mz
            t = (bj - (mx * cx + my * cy + mz * cz)) / den
            p = (cx + t * lx, cy + t * ly, cz + t * lz)
            r = _lp1(rows, j, p, (dx, dy, dz), radius, opt, direction_opt)
            if r is None:
                return None
            res = r
    return res


def lp3(rows: Sequence[Row], radius: float, opt: Vec, direction_opt: bool = False) -> tuple[Vec, int]:
    """Closest point to opt (or furthest along unit opt if direction_opt) satisfying all rows.

    Returns (result, fail): fail == len(rows) on success; otherwise the index of the first row that
    could not be added, and result satisfies rows[:fail].
    """
    if direction_opt:
        res = (opt[0] * radius, opt[1] * radius, opt[2] * radius)
    else:
        l2 = opt[0] * opt[0] + opt[1] * opt[1] + opt[2] * opt[2]
        if l2 > radius * radius:
            f = radius / sqrt(l2)
            res = (opt[0] * f, opt[1] * f, opt[2] * f)
        else:
            res = (opt[0], opt[1], opt[2])
    for i in range(len(rows)):
        nx, ny, nz, b = rows[i]
        if b - (nx * res[0] + ny * res[1] + nz * res[2]) > VIOLATION_TOL:
            r = _lp2(rows, i, radius, opt, direction_opt)
            if r is None:
                return res, i
            res = r
    return res, len(rows)


def minimax(rows: Sequence[Row], n_hard: int, begin: int, radius: float, start: Vec) -> Vec:
    """Minimise the largest violation of rows[n_hard:], keeping rows[:n_hard] and the ball exact.

    `start` must satisfy rows[:begin] (begin >= n_hard), as lp3's partial result does.
    """
    res = start
    distance = 0.0
    hard = list(rows[:n_hard])
    for i in range(begin, len(rows)):
        nx, ny, nz, b = rows[i]
        if b - (nx * res[0] + ny * res[1] + nz * res[2]) > distance + VIOLATION_TOL:
            proj = list(hard)
            cx, cy, cz = b * nx, b * ny, b * nz
            for j in range(n_hard, i):
                mx, my, mz, bj = rows[j]
                ex, ey, ez = my * nz - mz * ny, mz * nx - mx * nz, mx * ny - my * nx
                if ex * ex + ey * ey + ez * ez <= _PARALLEL_EPS:
                    if mx * nx + my * ny + mz * nz > 0.0:
                        continue  # same direction: j can never be the worst once i is
                    px, py, pz = 0.5 * (cx + bj * mx), 0.5 * (cy + bj * my), 0.5 * (cz + bj * mz)
                else:
                    lx, ly, lz = ey * nz - ez * ny, ez * nx - ex * nz, ex * ny - ey * nx  # (n_j x n_i) x n_i
                    den = lx * mx + ly * my + lz * mz
                    t = (bj - (mx * cx + my * cy + mz * cz)) / den
                    px, py, pz = cx + t * lx, cy + t * ly, cz + t * lz
                # bisector: violation_j <= violation_i  <=>  (n_j - n_i) . (u - p) >= 0
                gx, gy, gz = mx - nx, my - ny, mz - nz
                g = sqrt(gx * gx + gy * gy + gz * gz)
                gx, gy, gz = gx / g, gy / g, gz / g
                proj.append((gx, gy, gz, gx * px + gy * py + gz * pz))
            r, fail = lp3(proj, radius, (nx, ny, nz), True)
            if fail == len(proj):  # otherwise keep the previous result (numerically degenerate)
                res = r
            distance = b - (nx * res[0] + ny * res[1] + nz * res[2])
    return res
