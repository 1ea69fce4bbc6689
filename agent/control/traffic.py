"""Traffic: when a drone is jammed, and who gives way to whom. Pure (docs/control.md "Traffic").

The MPC plans around every drone in range and the safety filter keeps them apart, but neither
can get a drone past drones that stand in its way: two barriers leave a local minimum, and a
drone parked on its own goal pulls itself straight back into the gap. So a drone that makes no
progress towards a goal that stands still says so on the wire (``StateFlag.JAMMED``, with its
goal), and the drones it outranks that stand in its path get out of the way until it is through.

Rank is a strict total order every drone computes alike from what is on the wire:
a jammed drone outranks every drone that is not jammed, and between two drones of the same kind
the lower id ranks higher. A drone gives way to the highest-ranked jammed drone whose path (the
segment from its position to its goal, ahead of it) passes within ``radius_m`` of it: it holds
``width_m`` above a level path (below it when there is no room above), else beside the path,
clear of every path of a jammed drone that outranks it. The highest-ranked jammed drone gives
way to nobody, so every drone in its path gets out of the way and it gets through; the argument
is in docs/control.md.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Sequence

__all__ = ["GiveWay", "JamConfig", "JamDetector", "Peer", "give_way", "in_path", "level", "outranks", "under_path"]

Vec3 = tuple[float, float, float]

#: How often the detector keeps a sample of the distance to the goal (s): the window needs a
#: handful of points, not one per tick.
_SAMPLE_PERIOD_S = 0.1


@dataclass(frozen=True, slots=True)
class JamConfig:
    """Jammed: farther than ``distance_m`` from a goal that moved less than ``progress_m`` in
    the last ``after_s``, not ``progress_m`` nearer to it than then, and less than
    ``travel_m`` from where it was then (a drone flying a detour round others is not stuck).
    Released on arrival (within ``distance_m``) or after ``release_m`` of progress from where
    the jam began."""

    after_s: float = 3.0
    distance_m: float = 0.5
    progress_m: float = 0.2
    release_m: float = 4.0
    travel_m: float = 1.0


class JamDetector:
    """One drone's jam verdict, updated every tick from its position and its goal."""

    def __init__(self, config: JamConfig) -> None:
        self.config = config
        self._samples: deque[tuple[float, float, Vec3, Vec3]] = deque()  # (t, distance, goal, position)
        self.jammed = False
        self.episodes = 0
        self._jam_distance_m = math.inf

    def reset(self) -> None:
        """Forget the window and any jam (while the drone is away from its goal on purpose)."""
        self._samples.clear()
        self.jammed = False

    def update(self, now_s: float, pos_ned_m: Sequence[float], goal_ned_m: Sequence[float]) -> bool:
        c = self.config
        goal = (float(goal_ned_m[0]), float(goal_ned_m[1]), float(goal_ned_m[2]))
        dist = _dist(pos_ned_m, goal)
        samples = self._samples
        if samples and _dist(samples[0][2], goal) > c.progress_m:
            samples.clear()  # a goal that moves is being followed, not blocked: start over
            self.jammed = False
        if not samples or now_s - samples[-1][0] >= _SAMPLE_PERIOD_S:
            samples.append((now_s, dist, goal, (float(pos_ned_m[0]), float(pos_ned_m[1]), float(pos_ned_m[2]))))
        while len(samples) > 1 and now_s - samples[1][0] >= c.after_s:
            samples.popleft()  # keep the newest sample at least after_s old as the window's start
        if self.jammed:
            if dist <= c.distance_m or dist <= self._jam_distance_m - c.release_m:
                self.jammed = False
        else:
            t0, d0, _, p0 = samples[0]
            if (now_s - t0 >= c.after_s and dist > c.distance_m and d0 - dist < c.progress_m
                    and _dist(pos_ned_m, p0) < c.travel_m):
                self.jammed = True
                self.episodes += 1
                self._jam_distance_m = dist
        return self.jammed


@dataclass(frozen=True, slots=True)
class Peer:
    """Another drone as its last state message tells it."""

    drone_id: int
    pos_ned_m: Vec3
    goal_ned_m: Vec3
    jammed: bool


def outranks(a_id: int, a_jammed: bool, b_id: int, b_jammed: bool) -> bool:
    """Does drone a rank above drone b? Jammed first, then the lower id (a strict total order)."""
    return (a_jammed, -a_id) > (b_jammed, -b_id)


def in_path(point: Sequence[float], peer: Peer, radius_m: float) -> bool:
    """Is `point` within radius_m of the peer's path, ahead of the peer (not behind it)?"""
    s, closest = _on_segment(point, peer.pos_ned_m, peer.goal_ned_m)
    return s > 0.0 and _dist(point, closest) < radius_m


def level(peer: Peer) -> bool:
    """Is the peer's path mostly level (it climbs or sinks less than it travels across)? Drones
    give way to a level path by changing altitude, to a steep one by stepping aside."""
    dn, de = peer.goal_ned_m[0] - peer.pos_ned_m[0], peer.goal_ned_m[1] - peer.pos_ned_m[1]
    return abs(peer.goal_ned_m[2] - peer.pos_ned_m[2]) < math.hypot(dn, de)


def under_path(point: Sequence[float], peer: Peer, radius_m: float, reach_m: float) -> bool:
    """Is `point` within radius_m of the peer's path seen from above, ahead of the peer, and
    less than reach_m above or below it? (A drone that climbed clear of the path is still
    `under_path`, so it stays up until the path is clear.)"""
    flat = (float(point[0]), float(point[1]), 0.0)
    a = (peer.pos_ned_m[0], peer.pos_ned_m[1], 0.0)
    b = (peer.goal_ned_m[0], peer.goal_ned_m[1], 0.0)
    s, closest = _on_segment(flat, a, b)
    if not (s > 0.0 and _dist(flat, closest) < radius_m):
        return False
    t = min(max(s, 0.0), 1.0)
    path_d = peer.pos_ned_m[2] + t * (peer.goal_ned_m[2] - peer.pos_ned_m[2])
    return abs(float(point[2]) - path_d) < reach_m


@dataclass(frozen=True, slots=True)
class GiveWay:
    """Where a drone holds while it gives way, and to which drone."""

    target_ned_m: Vec3
    to_id: int


def give_way(own_id: int, own_jammed: bool, own_pos_ned_m: Sequence[float], peers: Sequence[Peer],
             radius_m: float, width_m: float, own_goal_ned_m: Sequence[float] | None = None,
             band_d_m: tuple[float, float] = (-math.inf, math.inf)) -> GiveWay | None:
    """Whom this drone gives way to and where it holds meanwhile; None when no jammed drone
    that outranks it has it, or its goal, in its path (a drone stepped aside would otherwise
    fly straight back in). The highest-ranked such drone is given way to.

    A level path (`level`) is given way to upwards: the drone holds where it is, ``width_m``
    above the path (below it when the point above is outside ``band_d_m``, the down coordinates
    it may hold at, or in another such drone's way), since a crowd at one altitude leaves room
    above it and seldom beside a path. A steep path, or one with no room above or below, is
    given way to sideways: ``width_m`` beside it at this drone's altitude, on the side this
    drone already is (the path's right, seen along it, when it is on the line), or the other
    side when that one lies in the path of another jammed drone that outranks this one.
    """
    reach_m = width_m + 0.5 * radius_m  # holding width_m above a path is still "in its way"

    def blocks(point: Sequence[float], p: Peer) -> bool:
        return under_path(point, p, radius_m, reach_m) if level(p) else in_path(point, p, radius_m)

    above = [p for p in peers if p.jammed and outranks(p.drone_id, p.jammed, own_id, own_jammed)]
    blocking = [p for p in above if blocks(own_pos_ned_m, p)
                or (own_goal_ned_m is not None and blocks(own_goal_ned_m, p))]
    if not blocking:
        return None
    top = min(blocking, key=lambda p: p.drone_id)  # all jammed: the lowest id ranks highest
    if level(top):
        n, e = float(own_pos_ned_m[0]), float(own_pos_ned_m[1])
        high_d, low_d = min(top.pos_ned_m[2], top.goal_ned_m[2]), max(top.pos_ned_m[2], top.goal_ned_m[2])
        for d in (high_d - width_m, low_d + width_m):
            point = (n, e, d)
            if band_d_m[0] <= d <= band_d_m[1] and not any(
                    p is not top and level(p) and under_path(point, p, radius_m, radius_m) for p in above):
                return GiveWay(point, top.drone_id)
    return GiveWay(_beside(own_pos_ned_m, top, above, radius_m, width_m), top.drone_id)


def _beside(own_pos_ned_m: Sequence[float], top: Peer, above: Sequence[Peer], radius_m: float,
            width_m: float) -> Vec3:
    """The point width_m beside top's path, at this drone's altitude (`give_way`)."""
    _, closest = _on_segment(own_pos_ned_m, top.pos_ned_m, top.goal_ned_m)
    away_n = float(own_pos_ned_m[0]) - closest[0]
    away_e = float(own_pos_ned_m[1]) - closest[1]
    norm = math.hypot(away_n, away_e)
    if norm < 1e-6:  # on the line: its right, seen along the path (NED: right of (n, e) is (-e, n))
        along_n = top.goal_ned_m[0] - top.pos_ned_m[0]
        along_e = top.goal_ned_m[1] - top.pos_ned_m[1]
        away_n, away_e = -along_e, along_n
        norm = math.hypot(away_n, away_e)
        if norm < 1e-6:  # a vertical path: step north of it
            away_n, away_e, norm = 1.0, 0.0, 1.0
    away_n, away_e = away_n / norm, away_e / norm
    alt = float(own_pos_ned_m[2])
    sides = [(closest[0] + away_n * width_m, closest[1] + away_e * width_m, alt),
             (closest[0] - away_n * width_m, closest[1] - away_e * width_m, alt)]
    for side in sides:
        if not any(in_path(side, p, radius_m) for p in above):
            return side
    return sides[0]


def _on_segment(point: Sequence[float], a: Sequence[float], b: Sequence[float]) -> tuple[float, Vec3]:
    """(s, closest): the unclipped parameter of point's projection on a->b (0 at a, 1 at b) and
    the closest point of the segment."""
    ab = (b[0] - a[0], b[1] - a[1], b[2] - a[2])
    ap = (point[0] - a[0], point[1] - a[1], point[2] - a[2])
    length2 = ab[0] * ab[0] + ab[1] * ab[1] + ab[2] * ab[2]
    if length2 < 1e-12:
        return 0.0, (float(a[0]), float(a[1]), float(a[2]))
    s = (ap[0] * ab[0] + ap[1] * ab[1] + ap[2] * ab[2]) / length2
    t = min(max(s, 0.0), 1.0)
    return s, (a[0] + t * ab[0], a[1] + t * ab[1], a[2] + t * ab[2])


def _dist(a: Sequence[float], b: Sequence[float]) -> float:
    return math.sqrt((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2 + (a[2] - b[2]) ** 2)
