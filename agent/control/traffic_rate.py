"""Whether a drone is in traffic, for multi-rate control: pure, no I/O, no clock.

Multi-rate control (docs/control.md "Multi-rate") solves the MPC on one tick in k and flies the
latest plan between solves, except in traffic, where it solves every tick as with k = 1. The
first rule called a drone in traffic once its last solve had avoidance rows; that switched
up to k - 1 ticks late, and in the dense traffic battery those late ticks lost drones their
deadline (docs/experiments.md "Multi-rate control"). This test is wider and earlier: a
neighbour is traffic when it could come within its avoidance radius plus `margin_m` of this
drone soon, judged two ways, either enough:

* **closing at constant velocity**: the closest approach of the two, both keeping their
  present velocities, within `window_s` (clipped to [0, window_s]; a drone already inside
  the distance counts at once);
* **by the plans**: this drone's latest plan and the neighbour's broadcast plan at the same
  horizon times (how the MPC's avoidance rows see it) pass within the distance.

A settled formation (neighbours at steady offsets, farther than radius + margin) is not
traffic: its relative velocities are near zero and its plans keep their offsets.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

#: A neighbour's distance from its avoidance radius below which it is traffic: where the MPC's
#: avoidance rows activate (MpcConfig.avoid_activation_m, 1.0 m); the closing window makes the
#: test early. The shipped formation spacing (4 m) stays outside radius (2.3 m, plus its growth
#: with data age) + this.
TRAFFIC_MARGIN_M = 1.0
#: How far ahead a closing neighbour counts (s): at two drones' top speed (2 x 3 m/s) 3 s is
#: 18 m, farther than any drone the MPC plans round gets within its 1 s horizon.
TRAFFIC_WINDOW_S = 3.0


def closest_approach_m(rel_pos_m: Sequence[float], rel_vel_m_s: Sequence[float], window_s: float) -> float:
    """The least distance of the relative motion p + t v over t in [0, window_s] (plain floats:
    a handful of neighbours a solve, cheaper than array operations)."""
    px, py, pz = rel_pos_m
    vx, vy, vz = rel_vel_m_s
    vv = vx * vx + vy * vy + vz * vz
    t = 0.0
    if vv > 0.0:
        t = min(max(-(px * vx + py * vy + pz * vz) / vv, 0.0), window_s)
    x, y, z = px + t * vx, py + t * vy, pz + t * vz
    return math.sqrt(x * x + y * y + z * z)


def in_traffic(own_pos_m: np.ndarray, own_vel_m_s: np.ndarray, nb_pos_m: np.ndarray, nb_vel_m_s: np.ndarray,
               radii_m: np.ndarray, *, own_plan_m: np.ndarray | None = None, nb_plans_m: np.ndarray | None = None,
               margin_m: float = TRAFFIC_MARGIN_M, window_s: float = TRAFFIC_WINDOW_S) -> bool:
    """True when some neighbour may come within its radius + `margin_m` soon (module docstring).

    ``own_pos_m``/``own_vel_m_s`` (3,) and ``nb_pos_m``/``nb_vel_m_s`` (k, 3) at one time;
    ``radii_m`` (k,) each neighbour's avoidance radius (grown with its data age by the caller).
    ``own_plan_m`` (H, 3) and ``nb_plans_m`` (k, H, 3): positions at the same H times, or None.
    """
    nb_pos = np.asarray(nb_pos_m, dtype=float).reshape(-1, 3)
    if nb_pos.shape[0] == 0:
        return False
    reach = (np.asarray(radii_m, dtype=float).reshape(-1) + margin_m).tolist()
    ox, oy, oz = np.asarray(own_pos_m, dtype=float).reshape(3).tolist()
    ux, uy, uz = np.asarray(own_vel_m_s, dtype=float).reshape(3).tolist()
    for (nx, ny, nz), (vx, vy, vz), r in zip(nb_pos.tolist(), np.asarray(nb_vel_m_s, dtype=float).reshape(-1, 3).tolist(),
                                             reach):
        if closest_approach_m((nx - ox, ny - oy, nz - oz), (vx - ux, vy - uy, vz - uz), window_s) < r:
            return True
    if own_plan_m is None or nb_plans_m is None:
        return False
    own_plan = np.asarray(own_plan_m, dtype=float)
    plans = np.asarray(nb_plans_m, dtype=float)
    if own_plan.size == 0 or plans.size == 0:
        return False
    h = min(own_plan.shape[0], plans.shape[1])
    diff = plans[:, :h] - own_plan[None, :h]
    dist = np.sqrt(np.einsum("kti,kti->kt", diff, diff))
    return bool((dist.min(axis=1) < reach).any())
