"""Formation shapes, neighbour offsets, the offset consensus law, and slot assignment.

A formation is given to each drone as neighbour-relative offsets
``delta_ij = slot_i - slot_j`` (NED, metres); the consensus law
``u_i = -k * sum_j w_ij ((x_i - x_j) - delta_ij)`` drives the realised offsets to them, so the
team converges to the shape up to a common translation without anyone holding global state.

Shape conventions (all 3D NED, z down, altitude = -z; heading is measured from north toward
east, so in the formation's own frame "forward" is (cos h, sin h) and "right" is
(-sin h, cos h) in (north, east)):

* ``circle``  : n slots on a circle of radius ``spacing_m``; slot i at angle h + 2 pi i / n.
* ``polygon`` : the same regular n-gon, but ``spacing_m`` is the *side length*
  (radius = spacing / (2 sin(pi / n))).
* ``line``    : line abreast (side by side along "right"), ``spacing_m`` apart, centred.
* ``wedge``   : a V with slot 0 at the apex in front, then alternately right/left arms
  swept back 45 degrees, consecutive slots on an arm ``spacing_m`` apart; centred on its centroid.
* ``grid``    : ceil(sqrt(n)) columns along "right", rows going back, ``spacing_m`` pitch,
  filled row by row from the front, centred on its centroid.
* ``points``  : explicit (n, 2) or (n, 3) offsets in the formation frame (forward, right[, down]),
  rotated by the heading and placed at the centre and altitude; not re-centred.

Every shape except ``points`` has its centroid at ``center_ne_m``; all slots are at
``-altitude_m`` (plus the explicit down offsets of ``points``). Pure: numpy/scipy only.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linear_sum_assignment

from agent.control.graph import validate_adjacency

__all__ = [
    "SHAPES",
    "assign_slots",
    "consensus_velocity",
    "disagreement_rms",
    "formation_error_rms",
    "formation_slots",
    "neighbour_offsets",
    "offsets",
    "saturate_norm",
]

SHAPES = ("circle", "polygon", "line", "wedge", "grid", "points")
DEFAULT_ALTITUDE_M = 10.0


def _local_offsets(shape: str, n: int, spacing_m: float, points: ArrayLike | None) -> NDArray[np.float64]:
    """Slots in the formation frame: columns (forward, right, down), before rotation."""
    out = np.zeros((n, 3))
    if shape in ("circle", "polygon"):
        if n == 1:
            return out
        radius = spacing_m if shape == "circle" else spacing_m / (2.0 * math.sin(math.pi / n))
        ang = 2.0 * np.pi * np.arange(n) / n
        out[:, 0] = radius * np.cos(ang)
        out[:, 1] = radius * np.sin(ang)
        return out
    if shape == "line":
        out[:, 1] = (np.arange(n) - 0.5 * (n - 1)) * spacing_m
        return out
    if shape == "wedge":
        k = np.arange(n)
        rank = (k + 1) // 2
        side = np.where(k % 2 == 1, 1.0, -1.0)
        s = spacing_m * math.sqrt(0.5)
        out[:, 0] = -rank * s
        out[:, 1] = np.where(k == 0, 0.0, side * rank * s)
    elif shape == "grid":
        cols = int(math.ceil(math.sqrt(n)))
        k = np.arange(n)
        out[:, 0] = -(k // cols) * spacing_m
        out[:, 1] = (k % cols) * spacing_m
    else:  # points
        if points is None:
            raise ValueError("shape 'points' needs points=(n, 2) or (n, 3) offsets")
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[0] != n or pts.shape[1] not in (2, 3):
            raise ValueError(f"points must be ({n}, 2) or ({n}, 3), got shape {pts.shape}")
        if not np.all(np.isfinite(pts)):
            raise ValueError("points contain non-finite values")
        out[:, : pts.shape[1]] = pts
        return out
    out[:, :2] -= out[:, :2].mean(axis=0)
    return out


def formation_slots(
    shape: str,
    n: int,
    spacing_m: float,
    heading_rad: float = 0.0,
    altitude_m: float = DEFAULT_ALTITUDE_M,
    points: ArrayLike | None = None,
    center_ne_m: Sequence[float] = (0.0, 0.0),
) -> NDArray[np.float64]:
    """(n, 3) NED slot positions for a named shape (see the module docstring for conventions)."""
    if shape not in SHAPES:
        raise ValueError(f"unknown formation shape {shape!r}; expected one of {SHAPES}")
    if int(n) != n or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    n = int(n)
    for name, val in (("spacing_m", spacing_m), ("heading_rad", heading_rad), ("altitude_m", altitude_m)):
        if not math.isfinite(val):
            raise ValueError(f"{name} must be finite, got {val!r}")
    if shape != "points" and spacing_m <= 0.0 and n > 1:
        raise ValueError(f"spacing_m must be > 0, got {spacing_m!r}")
    c = np.asarray(center_ne_m, dtype=np.float64)
    if c.shape != (2,) or not np.all(np.isfinite(c)):
        raise ValueError(f"center_ne_m must be a finite (north, east) pair, got {center_ne_m!r}")
    local = _local_offsets(shape, n, float(spacing_m), points)
    ch, sh = math.cos(heading_rad), math.sin(heading_rad)
    slots = np.empty((n, 3))
    slots[:, 0] = c[0] + local[:, 0] * ch - local[:, 1] * sh
    slots[:, 1] = c[1] + local[:, 0] * sh + local[:, 1] * ch
    slots[:, 2] = -float(altitude_m) + local[:, 2]
    return slots


def offsets(slots_ned_m: ArrayLike) -> NDArray[np.float64]:
    """All pairwise desired offsets: ``delta[i, j] = slot_i - slot_j``, shape (n, n, 3)."""
    s = _as_points(slots_ned_m, "slots")
    return s[:, None, :] - s[None, :, :]


def neighbour_offsets(slots_ned_m: ArrayLike, i: int, neighbour_ids: Sequence[int]) -> NDArray[np.float64]:
    """Drone i's offsets to the given neighbours, (k, 3): row j is slot_i - slot_nb[j]."""
    s = _as_points(slots_ned_m, "slots")
    ids = np.asarray(list(neighbour_ids), dtype=np.intp)
    return s[int(i)][None, :] - s[ids]


def saturate_norm(vel_ned_m_s: NDArray[np.float64], max_speed_m_s: float) -> NDArray[np.float64]:
    """Scale a vector down to ``max_speed_m_s`` (Euclidean), keeping its direction."""
    speed = float(np.sqrt(vel_ned_m_s @ vel_ned_m_s))
    if speed > max_speed_m_s:
        return vel_ned_m_s * (max_speed_m_s / speed)
    return vel_ned_m_s


def consensus_velocity(
    x_i: ArrayLike,
    x_neighbours: ArrayLike,
    offsets_ij: ArrayLike,
    gain: float,
    max_speed_m_s: float = math.inf,
    weights: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """Offset consensus law ``u_i = -gain * sum_j w_j ((x_i - x_j) - delta_ij)``, saturated.

    ``x_neighbours`` (k, 3) and ``offsets_ij`` (k, 3) are aligned row by row (row j of
    offsets is delta_ij = slot_i - slot_j). The result is scaled down (direction kept) to a
    Euclidean norm of at most ``max_speed_m_s``. No neighbours -> zero (hold).
    """
    xi = np.asarray(x_i, dtype=np.float64).reshape(3)
    xn = np.asarray(x_neighbours, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(offsets_ij, dtype=np.float64).reshape(-1, 3)
    if xn.shape != d.shape:
        raise ValueError(f"x_neighbours {xn.shape} and offsets {d.shape} must both be (k, 3)")
    if not math.isfinite(gain) or gain < 0.0:
        raise ValueError(f"gain must be finite and >= 0, got {gain!r}")
    if not max_speed_m_s >= 0.0:
        raise ValueError(f"max_speed_m_s must be >= 0, got {max_speed_m_s!r}")
    err = (xi[None, :] - xn) - d
    if weights is None:
        u = -gain * err.sum(axis=0)
    else:
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        if w.shape[0] != xn.shape[0] or np.any(w < 0.0) or not np.all(np.isfinite(w)):
            raise ValueError("weights must be k finite non-negative values")
        u = -gain * (w @ err)
    return saturate_norm(u, max_speed_m_s)


def assign_slots(positions_ned_m: ArrayLike, slots_ned_m: ArrayLike) -> NDArray[np.intp]:
    """Drone-to-slot assignment minimising the total *squared* travel distance.

    Returns ``perm`` with drone i going to ``slots[perm[i]]`` (Hungarian method, scipy
    ``linear_sum_assignment``). Why squared: at the optimum no swap of two goals lowers the
    cost, which is exactly ``(p_i - p_j) . (g_i - g_j) >= 0`` for every pair, so when the drones
    fly straight lines that start and end together, no pair ever comes closer than
    ``min(start separation, goal separation) / sqrt(2)`` (the CAPT result of Turpin et al.).
    A formation change therefore does not send drones through each other needlessly.
    """
    p = _as_points(positions_ned_m, "positions")
    s = _as_points(slots_ned_m, "slots")
    if p.shape != s.shape:
        raise ValueError(f"need as many slots as drones: positions {p.shape}, slots {s.shape}")
    cost = np.sum((p[:, None, :] - s[None, :, :]) ** 2, axis=2)
    rows, cols = linear_sum_assignment(cost)
    perm = np.empty(p.shape[0], dtype=np.intp)
    perm[rows] = cols
    return perm


def formation_error_rms(positions_ned_m: ArrayLike, slots_ned_m: ArrayLike, aligned: bool = True) -> float:
    """RMS distance of drones from their slots (drone i <-> slot i).

    ``aligned=True`` removes the common translation first (the chapter's "shape error":
    consensus fixes the shape, not the location); ``aligned=False`` is the absolute error.
    """
    p = _as_points(positions_ned_m, "positions")
    s = _as_points(slots_ned_m, "slots")
    if p.shape != s.shape:
        raise ValueError(f"positions {p.shape} and slots {s.shape} differ")
    if aligned:
        p = p - p.mean(axis=0)
        s = s - s.mean(axis=0)
    return float(np.sqrt(np.mean(np.sum((p - s) ** 2, axis=1))))


def disagreement_rms(positions_ned_m: ArrayLike, adjacency: ArrayLike, slots_ned_m: ArrayLike) -> float:
    """The chapter's team disagreement: sqrt(sum_ij A_ij |(x_i - x_j) - delta_ij|^2 / sum_ij A_ij).

    Summed over ordered pairs (each undirected edge twice), as Code 39.6.2 does.
    """
    p = _as_points(positions_ned_m, "positions")
    a = validate_adjacency(adjacency)
    d = offsets(slots_ned_m)
    if a.shape[0] != p.shape[0] or d.shape[0] != p.shape[0]:
        raise ValueError("positions, adjacency and slots disagree on the number of drones")
    total = float(a.sum())
    if total == 0.0:
        return 0.0
    err = (p[:, None, :] - p[None, :, :]) - d
    return float(np.sqrt(np.sum(a * np.sum(err**2, axis=2)) / total))


def _as_points(x: ArrayLike, name: str) -> NDArray[np.float64]:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must be (n, 3) NED, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contain non-finite values")
    return a
