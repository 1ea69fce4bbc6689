"""Where a drone may land: off every other drone's spot. Pure."""

from __future__ import annotations

import math


def landing_spot_velocity(own_pos_ned_m: tuple[float, float, float] | list[float],
                          neighbours: list[tuple[int, tuple[float, float, float]]], own_id: int,
                          clearance_m: float, speed_m_s: float) -> tuple[float, float, float] | None:
    """A horizontal velocity that moves the drone off a landing spot another drone is over or on,
    or None when no neighbour is within `clearance_m` horizontally (its spot is clear).

    Why: the autopilot lands straight down. A drone that ended a step above or below another (the
    3-D filter allows stacking) would come down on it. Each drone of such a pair moves away from
    the other, the sum of the pushes (clearance - distance) from all too-close neighbours; two
    drones exactly above each other split by id (the lower id east, the higher west).
    """
    x, y = float(own_pos_ned_m[0]), float(own_pos_ned_m[1])
    px = py = 0.0
    close = False
    for nb_id, p in neighbours:
        dx, dy = x - float(p[0]), y - float(p[1])
        d = math.hypot(dx, dy)
        if d >= clearance_m:
            continue
        close = True
        if d < 1e-3:
            dx, dy, d = 0.0, (1.0 if own_id < nb_id else -1.0), 1.0
        push = clearance_m - d
        px += dx / d * push
        py += dy / d * push
    if not close:
        return None
    norm = math.hypot(px, py)
    if norm < 1e-9:  # pushes cancel (neighbours on every side): sideways by id
        px, py, norm = 0.0, (1.0 if own_id % 2 else -1.0), 1.0
    return (px / norm * speed_m_s, py / norm * speed_m_s, 0.0)
