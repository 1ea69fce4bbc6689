"""ORCA half-spaces in 3-D (van den Berg et al.; construction as in RVO2-3D), vectorised over neighbours.

For each neighbour j the truncated velocity obstacle VO^tau = {relative velocity that brings the
two spheres (combined radius R) into contact within the time horizon tau_h} is a cone with a
spherical cap at rel_pos / tau_h.  u_j is the smallest change of the current relative velocity
that leaves VO^tau, n_j the outward normal there; drone i takes `share` of it:

    ORCA_ij = { v : (v - (v_i + share * u_j)) . n_j >= 0 }.

Already overlapping (|rel_pos| <= R): the same construction with the cap at rel_pos / t_rec
(resolve the overlap within the recovery time), as RVO2 does with its time step.

Degenerate exact head-on geometry (relative velocity on the cone axis) has no unique nearest
boundary point; it is resolved by a tiny relative-velocity rotation about the down axis that is
odd in rel_pos, so the two drones of the pair pick mirrored, consistent half-spaces (both veer
to their right).
"""

from __future__ import annotations

import numpy as np

_TINY = 1e-9


def _odd_perp(rel_pos: np.ndarray) -> np.ndarray:
    """Unit vector perpendicular to rel_pos, odd in rel_pos (down x rel_pos, else north x rel_pos)."""
    x, y, z = rel_pos[:, 0], rel_pos[:, 1], rel_pos[:, 2]
    p = np.stack([-y, x, np.zeros_like(x)], axis=1)         # (0,0,1) x rel_pos
    alt = np.stack([np.zeros_like(x), -z, y], axis=1)       # (1,0,0) x rel_pos
    use_alt = (p * p).sum(1) < 1e-12
    p = np.where(use_alt[:, None], alt, p)
    n = np.sqrt((p * p).sum(1))
    return p / np.where(n > 0.0, n, 1.0)[:, None]


def _velocity_obstacle(rel_pos: np.ndarray, rel_vel: np.ndarray, radius: np.ndarray,
                       dist2: np.ndarray, inv_th: float, inv_ts: float
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    r2 = radius * radius
    collide = dist2 <= r2
    # cut-off cap (no collision yet)
    w = rel_vel - inv_th * rel_pos
    wl2 = (w * w).sum(1)
    dp = (w * rel_pos).sum(1)
    cutoff = ~collide & (dp < 0.0) & (dp * dp > r2 * wl2)
    # cone legs
    b = (rel_pos * rel_vel).sum(1)
    vv = (rel_vel * rel_vel).sum(1)
    cross2 = np.maximum(dist2 * vv - b * b, 0.0)            # |rel_pos x rel_vel|^2 (Lagrange identity)
    den = np.where(collide, 1.0, dist2 - r2)
    c = vv - cross2 / den
    disc = np.maximum(b * b - dist2 * c, 0.0)
    t = (b + np.sqrt(disc)) / np.where(dist2 > 0.0, dist2, 1.0)
    w_cone = rel_vel - t[:, None] * rel_pos
    # overlap: cap at rel_pos / t_rec
    w_col = rel_vel - inv_ts * rel_pos
    w_sel = np.where(collide[:, None], w_col, np.where(cutoff[:, None], w, w_cone))
    wl = np.sqrt((w_sel * w_sel).sum(1))
    ok = wl > _TINY
    unit = w_sel / np.where(ok, wl, 1.0)[:, None]
    scale = np.where(collide, radius * inv_ts, np.where(cutoff, radius * inv_th, radius * t))
    u = (scale - wl)[:, None] * unit
    return unit, u, ok


def orca_halfspaces(rel_pos: np.ndarray, rel_vel: np.ndarray, own_vel: np.ndarray,
                    radius: np.ndarray, dist2: np.ndarray, time_horizon_s: float,
                    recovery_time_s: float, share: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ORCA planes for k neighbours.

    rel_pos = p_j - p_i (k,3), rel_vel = v_i - v_j (k,3), own_vel (3,), radius (k,) combined radius,
    dist2 = |rel_pos|^2.  Returns (normal (k,3) unit, point (k,3), ok (k,) bool); the allowed set is
    normal . (v - point) >= 0.  ok is False only when no direction exists (coincident and at rest).
    """
    inv_th = 1.0 / time_horizon_s
    inv_ts = 1.0 / recovery_time_s
    normal, u, ok = _velocity_obstacle(rel_pos, rel_vel, radius, dist2, inv_th, inv_ts)
    if not ok.all():
        bad = ~ok
        scale = 1e-3 * (np.sqrt((rel_vel[bad] * rel_vel[bad]).sum(1)) + 1e-3)
        nudge = np.zeros_like(rel_vel)
        nudge[bad] = scale[:, None] * _odd_perp(rel_pos[bad])
        normal, u, ok = _velocity_obstacle(rel_pos, rel_vel + nudge, radius, dist2, inv_th, inv_ts)
        # the nudge is part of the pair's correction (both take their share of it), so the two
        # half-spaces still add up to the velocity obstacle's tangent plane
        u = u + nudge
    point = own_vel[None, :] + share * u
    return normal, point, ok
