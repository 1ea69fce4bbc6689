"""The traffic battery of issue 10: dense crossings, swaps and goal shuffles, in a virtual swarm.

Each scenario is a set of drones with a start and a goal each, flown closed-loop on the real
`Agent` tick path (agent.sim.virtual: plan -> MPC -> filter -> send -> publish, the mock's
multirotor model, 50 Hz telemetry, the wire format over a 5 ms bus) with formation coupling off:
no drone is any drone's formation neighbour, every drone it hears is an avoidance neighbour.

How the goals are given, through the product's own path (a coordinator's `ReferenceMsg`, shape
`points`: one NED offset per drone, decoded by the wire and taken by `Coordination.update` at
the mission task's 10 Hz):

* ``held``: the slots jump to the goals at t = 0 (what a `form` step gives);
* ``line``: the coordinator republishes the slots every 0.1 s, each moved from its start toward
  its goal along a straight line at `LINE_SPEED_M_S`. The reference machinery has one centre
  velocity for the whole formation, so a per-drone moving slot cannot be expressed as motion:
  each drone sees its slot as a (held) point that steps forward 0.2 m every 0.1 s.

The drones hover at their starts (the config's formation, shape `points`) after a take-off on
the model; t = 0 is when the goals are given.

Judged on the vehicle models' true positions (`score`): minimum separation and the samples below
`safety.safety_distance_m`; arrival (within `ARRIVE_M` of the goal, and staying there to the end);
the deadline T = 20 s + 2 x (longest straight trip) / (cruise speed), cruise speed =
`control.max_speed_xy_m_s` for held goals, the line speed for line goals; path length over
straight-line length; jam episodes (`JAM_*`); the agents' output sources. A scenario passes when
every drone that is not lost arrived by T and no sample was below the safety distance.

Pure of any clock: everything here is deterministic for a given scenario (seeded).
"""

from __future__ import annotations

import dataclasses
import fnmatch
import math
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import yaml

from agent import wire
from agent.config import load_config_text
from agent.runtime.clock import VirtualClock
from agent.sim.virtual import (
    HEALTH_PERIOD_S,
    MISSION_PERIOD_S,
    flying_swarm,
    health_tick,
    mission_tick,
    swarm_tick,
)

REPO = Path(__file__).resolve().parents[2]
SHIPPED_CONFIG = REPO / "config" / "swarm.yaml"

ARRIVE_M = 0.3
#: A drone is jammed while it is farther than JAM_AWAY_M from its goal and its distance to the
#: goal has not decreased by JAM_PROGRESS_M over the last JAM_WINDOW_S, its goal still all that time.
JAM_AWAY_M = 0.5
JAM_PROGRESS_M = 0.2
JAM_WINDOW_S = 2.0
#: Jam episodes separated by less than this are one episode (the progress test flickers).
JAM_MERGE_S = 1.0
#: Metrics that need a history (jams) are sampled at this period.
SAMPLE_PERIOD_S = 0.1
#: The run stops early once every drone that is not lost has been within ARRIVE_M of its goal,
#: slower than SETTLE_SPEED_M_S, for SETTLE_S (and every goal is still): nothing moves after that.
SETTLE_S = 1.0
SETTLE_SPEED_M_S = 0.1
DEADLINE_BASE_S = 20.0
LINE_SPEED_M_S = 2.0
BASE_ALTITUDE_M = 5.0
MIN_SPACING_M = 3.0
#: A perturbed copy of a scenario moves each start by up to this much, horizontally (m).
PERTURB_JITTER_M = 0.1


@dataclass(frozen=True)
class Loss:
    """Drone `drone_id`'s agent stops ticking at `at_s`: its vehicle is sent zero velocity then (as
    the autopilot's offboard-loss hold would do) and nothing more. `liveliness`: "hung" (its token
    goes when the Zenoh lease expires, `zenoh.lease_s` later) or "crashed" (at once)."""

    drone_id: int
    at_s: float
    liveliness: str = "hung"


@dataclass(frozen=True)
class Scenario:
    name: str
    family: str
    #: (N, 3) starts and goals: north, east (m, shared NED) and altitude (m), in drone-id order (ids 1..N).
    starts: np.ndarray
    goals: np.ndarray
    mode: str = "held"  # "held" | "line"
    line_speed_m_s: float = LINE_SPEED_M_S
    loss: Loss | None = None
    seed: int | None = None
    #: Control rate override (Hz); None: the shipped config's.
    rate_hz: float | None = None
    note: str = ""

    @property
    def n(self) -> int:
        return int(self.starts.shape[0])

    @property
    def ids(self) -> tuple[int, ...]:
        return tuple(range(1, self.n + 1))


# ----------------------------------------------------------------------------- scenarios


def _alt(points_ne: np.ndarray, altitude_m: float = BASE_ALTITUDE_M) -> np.ndarray:
    return np.column_stack([points_ne, np.full(len(points_ne), altitude_m)])


def circle_radius_m(n: int, min_radius_m: float = 5.0) -> float:
    """The circle's radius: neighbouring starts >= MIN_SPACING_M apart, and at least `min_radius_m`."""
    if n < 2:
        return min_radius_m
    return max(min_radius_m, MIN_SPACING_M / (2.0 * math.sin(math.pi / n)))


def circle_swap(n: int, mode: str = "held") -> Scenario:
    """n drones on a circle, each flying to the antipodal point (all through the centre)."""
    r = circle_radius_m(n)
    ang = 2.0 * np.pi * np.arange(n) / n
    starts = _alt(r * np.column_stack([np.cos(ang), np.sin(ang)]))
    goals = starts.copy()
    goals[:, :2] *= -1.0
    return Scenario(f"circle_{n}_{mode}", "circle", starts, goals, mode, note=f"radius {r:.2f} m")


def head_on(pairs: int = 1, mode: str = "held", half_length_m: float = 10.0) -> Scenario:
    """`pairs` head-on pairs on parallel east-west lanes MIN_SPACING_M apart, each pair swapping."""
    starts, goals = [], []
    for k in range(pairs):
        north = (k - 0.5 * (pairs - 1)) * MIN_SPACING_M
        starts += [(north, -half_length_m), (north, half_length_m)]
        goals += [(north, half_length_m), (north, -half_length_m)]
    name = "headon_pair" if pairs == 1 else f"headon_{pairs}pairs"
    return Scenario(f"{name}_{mode}", "head_on", _alt(np.array(starts)), _alt(np.array(goals)), mode)


def crossing(per_line: int = 5, mode: str = "held", half_length_m: float = 10.0, climb_m: float = 0.0,
             name: str | None = None) -> Scenario:
    """Two lines abreast of `per_line` drones, MIN_SPACING_M apart, crossing at 90 degrees: line A
    flies north, line B flies east, both through the centre at the same time. `climb_m` > 0 (3D):
    line A climbs by it and line B descends by it, so they meet at mid-altitude."""
    offs = (np.arange(per_line) - 0.5 * (per_line - 1)) * MIN_SPACING_M
    lo, hi = BASE_ALTITUDE_M, BASE_ALTITUDE_M + climb_m
    a_start = np.column_stack([np.full(per_line, -half_length_m), offs, np.full(per_line, lo)])
    a_goal = np.column_stack([np.full(per_line, half_length_m), offs, np.full(per_line, hi)])
    b_start = np.column_stack([offs, np.full(per_line, -half_length_m), np.full(per_line, hi)])
    b_goal = np.column_stack([offs, np.full(per_line, half_length_m), np.full(per_line, lo)])
    label = name or (f"cross_2x{per_line}" if climb_m == 0.0 else f"cross3d_2x{per_line}")
    return Scenario(f"{label}_{mode}", "crossing" if climb_m == 0.0 else "crossing_3d",
                    np.vstack([a_start, b_start]), np.vstack([a_goal, b_goal]), mode,
                    note="" if climb_m == 0.0 else f"line A climbs {climb_m:g} m, line B descends {climb_m:g} m")


def cube_swap(side_m: float = 4.0, mode: str = "held") -> Scenario:
    """8 drones on the corners of a cube (side `side_m`, centre 5 m + side/2 up), each flying to
    the opposite corner: all eight diagonals cross at the centre, in 3D."""
    h = 0.5 * side_m
    centre_alt = BASE_ALTITUDE_M + h
    corners = np.array([(sn * h, se * h, centre_alt + sz * h) for sn in (-1, 1) for se in (-1, 1) for sz in (-1, 1)])
    goals = corners.copy()
    goals[:, :2] *= -1.0
    goals[:, 2] = 2.0 * centre_alt - corners[:, 2]
    return Scenario(f"cube_swap_8_{mode}", "swap_3d", corners, goals, mode, note=f"cube side {side_m:g} m")


def vertical_circle_swap(n: int = 6, radius_m: float = 4.0, mode: str = "held") -> Scenario:
    """n drones on a vertical circle (the north-up plane, centre at 5 m + radius), each flying to
    the antipodal point through the centre: crossings at different altitudes."""
    ang = 2.0 * np.pi * np.arange(n) / n + 0.5 * np.pi / n
    centre_alt = BASE_ALTITUDE_M + radius_m
    starts = np.column_stack([radius_m * np.cos(ang), np.zeros(n), centre_alt + radius_m * np.sin(ang)])
    goals = np.column_stack([-starts[:, 0], np.zeros(n), 2.0 * centre_alt - starts[:, 2]])
    return Scenario(f"vcircle_swap_{n}_{mode}", "swap_3d", starts, goals, mode,
                    note=f"radius {radius_m:g} m, north-up plane")


def spread_points(n: int, side_m: float, rng: np.random.Generator, min_dist_m: float = MIN_SPACING_M,
                  iterations: int = 4000) -> np.ndarray:
    """n points uniformly drawn in a side_m square (centred on the origin), then pushed apart
    until every pair is at least min_dist_m apart (a few hundred relaxation sweeps; random
    sequential placement jams well below the densities asked for). Deterministic for an rng."""
    half = 0.5 * side_m
    p = rng.uniform(-half, half, size=(n, 2))
    target = min_dist_m * 1.02
    for _ in range(iterations):
        d = p[:, None, :] - p[None, :, :]
        dist = np.linalg.norm(d, axis=2) + np.eye(n) * 1e9
        if dist.min() >= min_dist_m:
            return p
        overlap = np.clip(target - dist, 0.0, None)
        push = (d / dist[:, :, None] * overlap[:, :, None]).sum(axis=1) * 0.5
        p = np.clip(p + push + rng.normal(0.0, 1e-3, size=p.shape), -half, half)
    raise ValueError(f"could not spread {n} points {min_dist_m} m apart in a {side_m} m square")


def shuffle(n: int, seed: int, density_m2: float = 9.0, mode: str = "held") -> Scenario:
    """n drones in a square box of area n x density_m2 (one drone per 9 m^2), starts and goals
    each drawn independently (each set >= 3 m apart), drone k to goal k (no assignment)."""
    side = math.sqrt(n * density_m2)
    rng = np.random.default_rng(1000 * n + seed)
    starts = spread_points(n, side, rng)
    goals = spread_points(n, side, rng)
    return Scenario(f"shuffle_{n}_s{seed}_{mode}", "shuffle", _alt(starts), _alt(goals), mode, seed=seed,
                    note=f"box {side:.2f} m square")


def lost_centre(liveliness: str = "hung") -> Scenario:
    """A drone hovering at the centre is lost at t = 0.5 s (a still obstacle); four drones on a
    circle (radius 8 m) swap through the centre around it."""
    r = 8.0
    ang = 2.0 * np.pi * np.arange(4) / 4
    ring = r * np.column_stack([np.cos(ang), np.sin(ang)])
    starts = _alt(np.vstack([[0.0, 0.0], ring]))
    goals = _alt(np.vstack([[0.0, 0.0], -ring]))
    return Scenario(f"lost_centre_circle4_{liveliness}", "lost", starts, goals, "held",
                    loss=Loss(1, 0.5, liveliness), note="drone 1 lost at t = 0.5 s at the centre")


def lost_in_crossing(liveliness: str = "hung") -> Scenario:
    """Two lines of 5 crossing (cross_2x5): the middle drone of line A is lost just before the
    centre (t = 3 s, about 7 m into its 20 m trip), the others must pass it."""
    base = crossing(5)
    return Scenario(f"lost_mid_cross_2x5_{liveliness}", "lost", base.starts, base.goals, "held",
                    loss=Loss(3, 3.0, liveliness), note="drone 3 (line A's middle) lost at t = 3 s")


def battery() -> list[Scenario]:
    """Every scenario of the issue's battery, in a fixed order."""
    out: list[Scenario] = []
    for n in (2, 4, 8, 12, 16, 20, 24, 32):
        for mode in ("held", "line"):
            out.append(circle_swap(n, mode))
    for mode in ("held", "line"):
        out.append(head_on(1, mode))
        out.append(crossing(5, mode))
    out.append(head_on(3))
    out.append(crossing(3))
    out.append(crossing(5, climb_m=6.0))
    out.append(cube_swap())
    out.append(vertical_circle_swap())
    for n in (8, 16, 24):
        for seed in (0, 1, 2):
            out.append(shuffle(n, seed))
    out.append(lost_centre("hung"))
    out.append(lost_in_crossing("hung"))
    out.append(lost_in_crossing("crashed"))
    return out


def perturbed(sc: Scenario, copy: int, jitter_m: float = PERTURB_JITTER_M) -> Scenario:
    """Copy `copy` (>= 1) of a scenario with every start moved by up to `jitter_m` horizontally,
    the goals unchanged; seeded by the name and the copy, so it is the same copy every run.

    Why: the battery is chaotic. Whether a crowded scenario gets through turns on small
    differences (a solver that stops one iteration earlier), so one run per scenario says little
    about a change; the pass rate over a few perturbed copies says more.
    """
    if copy < 1:
        raise ValueError(f"perturbed copies are numbered from 1, got {copy}")
    if not (math.isfinite(jitter_m) and jitter_m > 0.0):
        raise ValueError(f"jitter_m must be finite and > 0, got {jitter_m!r}")
    rng = np.random.default_rng([zlib.crc32(sc.name.encode()), copy])
    radius = jitter_m * np.sqrt(rng.uniform(size=sc.n))  # uniform in the disc
    angle = rng.uniform(0.0, 2.0 * math.pi, size=sc.n)
    starts = sc.starts.copy()
    starts[:, 0] += radius * np.cos(angle)
    starts[:, 1] += radius * np.sin(angle)
    note = f"{sc.note}; " if sc.note else ""
    return dataclasses.replace(sc, name=f"{sc.name}~p{copy}", starts=starts,
                               note=f"{note}starts moved by up to {jitter_m} m (copy {copy})")


def select(scenarios: list[Scenario], pattern: str | None) -> list[Scenario]:
    """Scenarios whose name matches a glob (comma-separated globs allowed)."""
    if not pattern:
        return scenarios
    pats = [p.strip() for p in pattern.split(",") if p.strip()]
    return [s for s in scenarios if any(fnmatch.fnmatchcase(s.name, p) for p in pats)]


# ----------------------------------------------------------------------------- config


def scenario_config(sc: Scenario, raw: Mapping[str, Any] | None = None):
    """The shipped config with this scenario's drones, its starts as the formation (shape
    points), a take-off-only mission, and the scenario's control rate if it has one."""
    cfg = yaml.safe_load(SHIPPED_CONFIG.read_text()) if raw is None else dict(raw)
    cfg["swarm"] = dict(cfg["swarm"], ids=list(sc.ids))
    # A valid graph for any n (a ring needs 3); unused, since coupling is off (decouple_formation).
    cfg["graph"] = {"kind": "path"}
    cfg["formation"] = {"shape": "points", "spacing_m": 4.0, "heading_deg": 0.0, "altitude_m": BASE_ALTITUDE_M,
                        "centre_ned_m": [0.0, 0.0], "points": [_offset(p) for p in sc.starts]}
    cfg["mission"] = dict(cfg.get("mission", {}), steps=[{"takeoff": {}}])
    cfg["logging"] = dict(cfg.get("logging", {}), mcap=False)
    if sc.rate_hz is not None:
        control = dict(cfg["control"], rate_hz=sc.rate_hz)
        # keep the state messages at 50 Hz
        control["publish_divisor"] = max(1, int(round(sc.rate_hz / 50.0)))
        cfg["control"] = control
    return load_config_text(yaml.safe_dump(cfg), f"traffic:{sc.name}")


def _offset(p: np.ndarray) -> list[float]:
    """A start or goal (north, east, altitude) as a `points` NED offset from the formation altitude."""
    return [float(p[0]), float(p[1]), float(BASE_ALTITUDE_M - p[2])]


def _reference(version: int, points: np.ndarray, now_s: float) -> wire.ReferenceMsg:
    return wire.ReferenceMsg(sender_id=wire.COORDINATOR_ID, seq=0, stamp_s=now_s, ref_version=version,
                             centre_ned_m=(0.0, 0.0), altitude_m=BASE_ALTITUDE_M, heading_deg=0.0, shape="points",
                             spacing_m=4.0, points=tuple(tuple(_offset(p)) for p in points))


def goals_at(sc: Scenario, t_s: float) -> np.ndarray:
    """Where the coordinator puts the slots at t_s (north, east, altitude)."""
    if sc.mode == "held":
        return sc.goals
    d = sc.goals - sc.starts
    length = np.linalg.norm(d, axis=1)
    travelled = np.minimum(length, sc.line_speed_m_s * max(0.0, t_s))
    with np.errstate(invalid="ignore", divide="ignore"):
        unit = np.where(length[:, None] > 0, d / np.maximum(length, 1e-12)[:, None], 0.0)
    return sc.starts + unit * travelled[:, None]


def goal_still_from_s(sc: Scenario) -> np.ndarray:
    """Per drone, the time from which its goal no longer moves."""
    if sc.mode == "held":
        return np.zeros(sc.n)
    return np.linalg.norm(sc.goals - sc.starts, axis=1) / sc.line_speed_m_s


def cruise_speed(sc: Scenario, cfg) -> tuple[float, str]:
    if sc.mode == "line":
        return sc.line_speed_m_s, "line speed (the goals' speed)"
    return float(cfg.control.max_speed_xy_m_s), "control.max_speed_xy_m_s (held goals)"


def deadline_s(sc: Scenario, cfg) -> float:
    speed, _ = cruise_speed(sc, cfg)
    return DEADLINE_BASE_S + 2.0 * longest_trip_m(sc) / speed


def longest_trip_m(sc: Scenario) -> float:
    return float(np.linalg.norm(sc.goals - sc.starts, axis=1).max())


# ----------------------------------------------------------------------------- run


@dataclass
class Trace:
    """What a run records for scoring (true positions; distances at SAMPLE_PERIOD_S)."""

    period_s: float
    sample_t: list[float] = field(default_factory=list)
    sample_dist: list[np.ndarray] = field(default_factory=list)  # (N,) distance to the final goal
    sample_pos: list[np.ndarray] = field(default_factory=list)  # (N, 3) NED
    path_m: np.ndarray | None = None
    path_at_arrival_m: dict[int, float] = field(default_factory=dict)
    min_sep_m: float = math.inf
    min_sep_at_s: float = math.nan
    min_sep_pair: tuple[int, int] = (0, 0)
    ticks_below: int = 0
    pair_samples_below: int = 0
    ticks: int = 0
    sources: dict[str, int] = field(default_factory=dict)
    #: OSQP's status on the ticks whose command did not come from the MPC.
    fallback_status: dict[str, int] = field(default_factory=dict)
    end_s: float = 0.0
    stopped: str = "deadline"
    final_pos: np.ndarray | None = None
    final_vel: np.ndarray | None = None


def setup(sc: Scenario, raw_config: Mapping[str, Any] | None = None):
    """The scenario's swarm hovering at its starts, at t = 0, the goals just given: (cfg, agents,
    fcs, net, clock). Everyone's health has been heard (a swarm that has hovered a while has), and
    the coordinator's first reference (the goals, or for line goals the starts) is on every bus."""
    cfg = scenario_config(sc, raw_config)
    clock = VirtualClock(start_s=0.0)
    starts_ned = {i: tuple(sc.starts[k]) for k, i in enumerate(sc.ids)}
    agents, fcs, net = flying_swarm(cfg, clock, starts_ned, probe=False, coupled=False, deterministic=True)
    net.now_s = 0.0
    health_tick(agents, 0.0, prime=True)
    net.publish_reference(_reference(1, goals_at(sc, 0.0), 0.0), at_once=True)
    return cfg, agents, fcs, net, clock


def run(sc: Scenario, raw_config: Mapping[str, Any] | None = None, deadline_factor: float = 1.0,
        progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Fly one scenario to its deadline (or until every drone has settled) and score it."""
    wall0, cpu0 = time.perf_counter(), time.process_time()
    cfg, agents, fcs, net, clock = setup(sc, raw_config)
    ids = sc.ids
    period = agents[ids[0]].period_s
    horizon_s = deadline_s(sc, cfg) * deadline_factor
    n_ticks = int(math.ceil(horizon_s / period - 1e-9))
    mission_every = max(1, int(round(MISSION_PERIOD_S / period)))
    health_every = max(1, int(round(HEALTH_PERIOD_S / period)))
    sample_every = max(1, int(round(SAMPLE_PERIOD_S / period)))
    lease_s = float(cfg.zenoh.lease_s)
    loss = sc.loss
    lost_idx = None if loss is None else ids.index(loss.drone_id)
    lost_ids = frozenset() if loss is None else frozenset({loss.drone_id})

    def runs(i: int, t: float) -> bool:
        return loss is None or i != loss.drone_id or t < loss.at_s

    goals_ned = np.column_stack([sc.goals[:, 0], sc.goals[:, 1], -sc.goals[:, 2]])
    still_from = goal_still_from_s(sc)
    fc_list = [fcs[i] for i in ids]
    trace = Trace(period)
    pos = np.stack([fc.vehicle.pos_ned_m for fc in fc_list]).astype(float)
    trace.path_m = np.zeros(sc.n)
    first_within = np.full(sc.n, np.nan)
    settled_since: float | None = None
    version = 1
    last_published = goals_at(sc, 0.0)
    loss_done = False
    liveliness_dropped = False
    outs: dict[int, Any] = {}
    eye = np.eye(sc.n, dtype=bool)
    d_safe = float(cfg.safety.safety_distance_m)
    for tick in range(n_ticks):
        t = tick * period
        clock._now_s = net.now_s = t
        if loss is not None and not loss_done and t >= loss.at_s:
            fcs[loss.drone_id].send_velocity_ned(np.zeros(3))  # the autopilot's offboard-loss hold
            loss_done = True
        if loss is not None and not liveliness_dropped and t >= loss.at_s + (lease_s if loss.liveliness == "hung" else 0.0):
            net.drop_liveliness(loss.drone_id, t)
            liveliness_dropped = True
        if tick % mission_every == 0:
            if sc.mode == "line" and tick > 0:
                now_goals = goals_at(sc, t)
                if not np.array_equal(now_goals, last_published):
                    version += 1
                    net.publish_reference(_reference(version, now_goals, t))
                    last_published = now_goals
            mission_tick(agents, t, runs)
        if tick % health_every == 0:
            health_tick(agents, t, runs)
        outs.clear()
        swarm_tick(agents, fcs, net, clock, tick, runs, outs)
        for out in outs.values():
            trace.sources[out.source] = trace.sources.get(out.source, 0) + 1
            if out.source != "mpc":
                trace.fallback_status[out.mpc_status] = trace.fallback_status.get(out.mpc_status, 0) + 1
        t_after = t + period
        new_pos = np.stack([fc.vehicle.pos_ned_m for fc in fc_list]).astype(float)
        trace.path_m += np.linalg.norm(new_pos - pos, axis=1)
        pos = new_pos
        trace.ticks += 1
        diff = pos[:, None, :] - pos[None, :, :]
        dist = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
        dist[eye] = np.inf
        k = int(np.argmin(dist))
        dmin = float(dist.flat[k])
        if dmin < trace.min_sep_m:
            trace.min_sep_m, trace.min_sep_at_s = dmin, t_after
            a, b = divmod(k, sc.n)
            trace.min_sep_pair = (ids[min(a, b)], ids[max(a, b)])
        if dmin < d_safe:
            trace.ticks_below += 1
            trace.pair_samples_below += int(np.count_nonzero(dist < d_safe) // 2)
        to_goal = np.linalg.norm(pos - goals_ned, axis=1)
        within = to_goal <= ARRIVE_M
        newly = within & np.isnan(first_within)
        for kk in np.flatnonzero(newly):
            first_within[kk] = t_after
            trace.path_at_arrival_m[ids[kk]] = float(trace.path_m[kk])
        if (tick + 1) % sample_every == 0:
            trace.sample_t.append(t_after)
            trace.sample_dist.append(to_goal.copy())
            trace.sample_pos.append(pos.copy())
        # settled: every drone that is not lost parked at its goal, every goal still
        speeds = np.array([np.linalg.norm(fc.vehicle.vel_ned_m_s) for fc in fc_list])
        active = np.ones(sc.n, dtype=bool)
        if lost_idx is not None:
            active[lost_idx] = False
        if np.all(within[active]) and np.all(speeds[active] < SETTLE_SPEED_M_S) and t_after >= still_from.max():
            settled_since = t_after if settled_since is None else settled_since
            if t_after - settled_since >= SETTLE_S:
                trace.stopped = "settled"
                break
        else:
            settled_since = None
        if progress is not None and tick % int(round(10.0 / period)) == 0 and tick:
            progress(f"{sc.name}: t = {t:.0f} s")
    trace.end_s = trace.ticks * period
    trace.final_pos = pos
    trace.final_vel = np.stack([fc.vehicle.vel_ned_m_s for fc in fc_list]).astype(float)
    result = score(sc, cfg, trace, first_within, lost_ids, horizon_s)
    result["wall_s"] = round(time.perf_counter() - wall0, 2)
    result["cpu_s"] = round(time.process_time() - cpu0, 2)
    result["agent_ticks"] = int(sum(trace.sources.values()))
    return result


# ----------------------------------------------------------------------------- score


def jam_episodes(t: np.ndarray, dist: np.ndarray, still_from_s: float, end_s: float) -> list[dict[str, Any]]:
    """Jam episodes of one drone from its distance-to-goal samples (module constants JAM_*).

    Jammed at sample k: farther than JAM_AWAY_M, its distance JAM_WINDOW_S earlier (goal still
    since then) less than JAM_PROGRESS_M larger than now. An episode starts at the first jammed
    sample (so the stall itself began JAM_WINDOW_S earlier) and ends at the first sample that is
    not jammed; episodes closer than JAM_MERGE_S are merged. Ended: "arrived" (within JAM_AWAY_M
    when it ended), "moved on" (progress again, still away), "unresolved at end"."""
    if t.size == 0:
        return []
    dt = float(t[1] - t[0]) if t.size > 1 else SAMPLE_PERIOD_S
    lag = int(round(JAM_WINDOW_S / dt))
    jammed = np.zeros(t.size, dtype=bool)
    for k in range(lag, t.size):
        if t[k] - JAM_WINDOW_S < still_from_s - 1e-9:
            continue
        jammed[k] = dist[k] > JAM_AWAY_M and dist[k - lag] - dist[k] < JAM_PROGRESS_M
    episodes: list[list[int]] = []  # [first jammed index, first index after]
    k = 0
    while k < t.size:
        if not jammed[k]:
            k += 1
            continue
        j = k
        while j < t.size and jammed[j]:
            j += 1
        if episodes and t[k] - t[episodes[-1][1] - 1] - dt < JAM_MERGE_S:
            episodes[-1][1] = j
        else:
            episodes.append([k, j])
        k = j
    out = []
    for a, b in episodes:
        ended_at = b < t.size
        end = float(t[b]) if ended_at else float(end_s)
        if not ended_at:
            how = "unresolved at end"
        elif dist[b] <= JAM_AWAY_M:
            how = "arrived"
        else:
            how = "moved on"
        out.append({"start_s": round(float(t[a]), 2), "end_s": round(end, 2), "duration_s": round(end - float(t[a]), 2),
                    "ended": how, "distance_to_goal_at_start_m": round(float(dist[a]), 2),
                    "distance_to_goal_at_end_m": round(float(dist[min(b, t.size - 1)]), 2)})
    return out


def _r(x: float, nd: int = 3) -> float | None:
    return round(float(x), nd) if x is not None and math.isfinite(float(x)) else None


def score(sc: Scenario, cfg, trace: Trace, first_within: np.ndarray, lost_ids: frozenset[int],
          horizon_s: float) -> dict[str, Any]:
    ids = sc.ids
    d_safe = float(cfg.safety.safety_distance_m)
    t = np.array(trace.sample_t)
    dist = np.array(trace.sample_dist) if trace.sample_dist else np.zeros((0, sc.n))
    goals_ned = np.column_stack([sc.goals[:, 0], sc.goals[:, 1], -sc.goals[:, 2]])
    final = np.linalg.norm(trace.final_pos - goals_ned, axis=1)
    straight = np.linalg.norm(sc.goals - sc.starts, axis=1)
    deadline = deadline_s(sc, cfg)
    still_from = goal_still_from_s(sc)
    arrived_at: dict[str, float | None] = {}
    ratios: dict[str, float | None] = {}
    jams: list[dict[str, Any]] = []
    stuck: list[dict[str, Any]] = []
    active = [k for k, i in enumerate(ids) if i not in lost_ids]
    for k in active:
        i = ids[k]
        # arrived: the time from which it stayed within ARRIVE_M through the end
        at = None
        if final[k] <= ARRIVE_M and not math.isnan(first_within[k]):
            outside = np.flatnonzero(dist[:, k] > ARRIVE_M) if dist.size else np.zeros(0, dtype=int)
            at = float(first_within[k]) if outside.size == 0 else float(max(first_within[k], t[outside[-1]]))
        arrived_at[str(i)] = _r(at, 2) if at is not None else None
        if straight[k] > 1e-6:
            path = trace.path_at_arrival_m.get(i, float(trace.path_m[k]))
            ratios[str(i)] = _r(path / straight[k])
        for ep in jam_episodes(t, dist[:, k] if dist.size else np.zeros(0), float(still_from[k]), trace.end_s):
            jams.append({"drone": i, **ep})
        if at is None:
            others = np.array([j for j in range(sc.n) if j != k])
            gaps = np.linalg.norm(trace.final_pos[others] - trace.final_pos[k], axis=1)
            near = others[np.argsort(gaps)[:2]]
            stuck.append({
                "drone": i, "distance_to_goal_m": _r(final[k], 2),
                "speed_m_s": _r(np.linalg.norm(trace.final_vel[k]), 3),
                "pos_ned_m": [_r(x, 2) for x in trace.final_pos[k]],
                "goal_ned_m": [_r(x, 2) for x in goals_ned[k]],
                "nearest": [{"drone": ids[j], "gap_m": _r(np.linalg.norm(trace.final_pos[j] - trace.final_pos[k]), 2),
                             "at_its_goal": bool(final[j] <= ARRIVE_M),
                             "speed_m_s": _r(np.linalg.norm(trace.final_vel[j]), 3)} for j in near],
            })
    arrived = [v for v in arrived_at.values() if v is not None and v <= deadline + 1e-9]
    share = len(arrived) / max(1, len(active))
    ratio_vals = [v for k, v in ratios.items() if v is not None and arrived_at.get(k) is not None]
    all_arrived = len(arrived) == len(active)
    passed = all_arrived and trace.ticks_below == 0
    reasons = []
    if not all_arrived:
        reasons.append(f"{len(active) - len(arrived)} of {len(active)} drones not within {ARRIVE_M} m by T")
    if trace.ticks_below:
        reasons.append(f"{trace.ticks_below} samples below the safety distance")
    speed, basis = cruise_speed(sc, cfg)
    return {
        "name": sc.name, "family": sc.family, "mode": sc.mode, "drones": sc.n, "seed": sc.seed, "note": sc.note,
        "lost": None if sc.loss is None else {"drone": sc.loss.drone_id, "at_s": sc.loss.at_s,
                                              "liveliness": sc.loss.liveliness},
        "rate_hz": _r(1.0 / trace.period_s, 1),
        "cruise_speed_m_s": speed, "cruise_basis": basis,
        "longest_trip_m": _r(longest_trip_m(sc), 2), "deadline_s": _r(deadline, 2), "ran_to_s": _r(trace.end_s, 2),
        "run_horizon_s": _r(horizon_s, 2), "stopped": trace.stopped,
        "min_separation_m": _r(trace.min_sep_m), "min_separation_at_s": _r(trace.min_sep_at_s, 2),
        "min_separation_pair": list(trace.min_sep_pair),
        "safety_distance_m": d_safe, "samples_below_safety": trace.ticks_below,
        "pair_samples_below_safety": trace.pair_samples_below, "samples": trace.ticks,
        "arrived_share": _r(share, 3), "arrived": len(arrived), "judged": len(active),
        "arrived_at_s": arrived_at,
        "last_arrival_s": _r(max(arrived), 2) if all_arrived and arrived else None,
        "last_arrival_of_arrived_s": _r(max(arrived), 2) if arrived else None,
        "path_ratio": {"median": _r(float(np.median(ratio_vals))) if ratio_vals else None,
                       "max": _r(max(ratio_vals)) if ratio_vals else None, "per_drone": ratios},
        "jam_episodes": jams, "jam_episode_count": len(jams),
        "jams_unresolved": sum(1 for j in jams if j["ended"] == "unresolved at end"),
        "not_arrived": stuck,
        "sources": dict(sorted(trace.sources.items())),
        "fallback_mpc_status": dict(sorted(trace.fallback_status.items())),
        "pass": passed, "failure_reasons": reasons,
        "starts_ne_alt_m": [[_r(x, 2) for x in p] for p in sc.starts],
        "goals_ne_alt_m": [[_r(x, 2) for x in p] for p in sc.goals],
    }
