"""One drone's agent: wires the flight controller, the swarm bus and the control core.

Tasks on one event loop, none of which can stop another:
  * the control loop (fixed rate; compute in a worker thread),
  * the mission task (connect, wait ready, coordinated start, take off, fly, land),
  * health publication at 1 Hz (also systemd STATUS),
  * the flight controller's own heartbeat / reception tasks (inside `FlightController`).
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import os
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

from agent.control import graph as graphs
from agent.control.formation import formation_slots
from agent.control.landing import landing_spot_velocity
from agent.control.mpc import DistributedMpc, MpcConfig
from agent.control.overload import Caution, OverloadPolicy, assess, decayed_max
from agent.control.response import ResponseIdentifier, ResponseProbe, VelocityResponse
from agent.control.safety import LAG_MARGIN_FLOOR_M, SafetyConfig, SafetyFilter, make_safety_filter
from agent.control.traffic import JamConfig, JamDetector, Peer, give_way
from agent.coordinator import DroneView, MissionCoordinator
from agent.runtime.clock import Clock
from agent.runtime.control_step import ControlStep, NeighbourInput, StepInput, StepOutput, hold_output
from agent.runtime.loop import ControlLoop, Runner, TickPlan
from agent.runtime.mission import Phase, initial_reference, mission_steps
from agent.runtime.reference import FormationGeometry, FormationReference
from agent.runtime.stats import LoopStats, TickTiming
from agent.runtime.vehicle_response import ResponseModel
from agent.wire import ControlMode, HealthMsg, MissionCmdMsg, ReferenceMsg, StateFlag, StateMsg, WirePhase

log = logging.getLogger(__name__)

MISSION_PERIOD_S = 0.1
#: How long a lost neighbour's last position is still avoided, and the data age its safety
#: radius is grown with (its autopilot's failsafe keeps it near there; a longer memory would
#: only block airspace a landed drone has left).
LOST_OBSTACLE_MEMORY_S = 60.0
LOST_OBSTACLE_AGE_S = 0.3
#: The compute worker running this long past a deadline counts as hung for the systemd watchdog.
WORKER_STUCK_S = 0.5
#: A failsafe mode entered this soon after our FC link was lost is the autopilot's offboard-loss
#: failsafe, ours to undo (later, the same mode is a pilot's choice).
FAILSAFE_AFTER_LOSS_S = 30.0
#: One landing attempt may take this long (5 m at PX4's 0.7 m/s is ~7 s; generous for 60 m).
LAND_TIMEOUT_S = 120.0
#: Before landing straight down a drone moves off any other drone's spot: horizontally clear of
#: every neighbour by the safety distance plus this margin (m), at this speed, for at most this long.
LANDING_CLEAR_MARGIN_M = 0.5
LANDING_CLEAR_SPEED_M_S = 0.5
LANDING_CLEAR_TIMEOUT_S = 15.0
#: An overload is said to be over once the loop stayed normal this long (s).
OVERLOAD_LOG_PERIOD_S = 5.0
_OVERLOAD_RANK = {"": 0, "cap": 1, "hold": 2}


_CONTROL_MODES = {
    "mpc": ControlMode.MPC,
    "shifted": ControlMode.SHIFTED,
    "consensus": ControlMode.CONSENSUS,
    "hold": ControlMode.HOLD,
    "probe": ControlMode.PROBE,
}


def _phase_of(code: int) -> Phase:
    try:
        return Phase[WirePhase(code).name]
    except (ValueError, KeyError):
        return Phase.CONNECT


def neighbour_log_rows(views: Iterable[Any]) -> list[dict[str, Any]]:
    """The flight log's row per neighbour view of a bus snapshot. Built only for the ticks the log
    takes (one in `logging.mcap_every_ticks`), not in every plan."""
    return [
        {"id": nb.drone_id, "age_s": nb.age_s if math.isfinite(nb.age_s) else None, "state": str(nb.status.value)
         if hasattr(nb.status, "value") else str(nb.status), "used": nb.status != "lost" and nb.state is not None}
        for nb in views
    ]


def reference_from_msg(
    msg: ReferenceMsg, current: FormationReference | None, now_s: float, default_speed_m_s: float,
    drone_count: int,
) -> FormationReference:
    """A coordinator reference: the new shape at once; the centre moves to the new one at its speed.

    The coordinator's slot assignment is taken only if it covers exactly this swarm's drones; a
    coordinator configured for another swarm size gets identity slots (and a warning), the same on
    every drone, so the drones still agree.
    """
    slot_of = msg.slot_of
    if slot_of and len(slot_of) != drone_count:
        log.warning("reference %d assigns %d slots for %d drones: ignoring the assignment",
                    msg.ref_version, len(slot_of), drone_count)
        slot_of = ()
    start = current.centre_at(now_s) if current is not None else np.array(msg.centre_ned_m, dtype=float)
    goal = np.array(msg.centre_ned_m, dtype=float)
    speed = msg.speed_m_s or default_speed_m_s
    delta = goal - start
    dist = float(np.linalg.norm(delta))
    vel = (0.0, 0.0) if dist < 1e-9 else (float(delta[0] / dist * speed), float(delta[1] / dist * speed))
    return FormationReference(
        shape=msg.shape,
        spacing_m=msg.spacing_m,
        heading_rad=math.radians(msg.heading_deg),
        altitude_m=msg.altitude_m,
        centre_ne_m=(float(start[0]), float(start[1])),
        centre_vel_ne_m_s=vel,
        centre_goal_ne_m=(float(goal[0]), float(goal[1])),
        stamp_s=now_s,
        points_ned_m=tuple(msg.points),
        slot_of=tuple(slot_of),
        version=msg.ref_version,
    )


def avoid_radius_m(cfg: Any) -> float:
    """The centre distance the MPC plans to keep from every other drone: the safety filter's
    radius at rest (safety distance + its lag margin floor) plus the planning margin."""
    return cfg.safety.safety_distance_m + LAG_MARGIN_FLOOR_M + cfg.traffic.avoid_margin_m


def give_way_band_d_m(safety: Any) -> tuple[float, float]:
    """The down coordinates a drone may climb or sink to while it gives way: the altitude limits
    and the geofence's down range, LAG_MARGIN_FLOOR_M inside them (the filter's position
    barriers act on the lead point, so a hold point on a limit would press against it)."""
    lo_d, hi_d = -safety.max_altitude_m, -safety.min_altitude_m
    if safety.geofence_ned_m is not None:
        lo_d, hi_d = max(lo_d, safety.geofence_ned_m[2][0]), min(hi_d, safety.geofence_ned_m[2][1])
    return lo_d + LAG_MARGIN_FLOOR_M, hi_d - LAG_MARGIN_FLOOR_M


def response_prior(cfg: Any, profile_name: str) -> tuple[VelocityResponse, str]:
    """The starting vehicle model for an autopilot profile: pinned in config, else the profile's."""
    from agent.fc.profiles import profile_named

    profile_model = profile_named(profile_name).velocity_response
    pin = getattr(cfg.response, profile_name, None)
    if pin is not None:
        accel = profile_model.command_accel_m_s2 if pin.command_accel_m_s2 is None else pin.command_accel_m_s2
        return VelocityResponse(pin.tau_xy_s, pin.dead_time_xy_s, pin.tau_z_s, pin.dead_time_z_s, accel), "config"
    return profile_model, f"profile {profile_name}"


def build_adjacency(cfg: Any) -> np.ndarray:
    """The configured neighbour graph over the swarm's ids (index = position in sorted ids)."""
    ids = sorted(cfg.swarm.ids)
    n = len(ids)
    kind = cfg.graph.kind
    if kind == "ring":
        return graphs.ring(n)
    if kind == "path":
        return graphs.path(n)
    if kind == "complete":
        return graphs.complete(n)
    if kind == "edges":
        index = {drone_id: k for k, drone_id in enumerate(ids)}
        return graphs.from_edges(n, [(index[a], index[b]) for a, b in cfg.graph.edges])
    if kind == "k_nearest":
        slots = formation_slots(
            cfg.formation.shape, n, cfg.formation.spacing_m, math.radians(cfg.formation.heading_deg),
            cfg.formation.altitude_m, np.array(cfg.formation.points) if cfg.formation.points else None,
        )
        return graphs.k_nearest(slots, cfg.graph.k)
    if kind == "proximity":
        slots = formation_slots(
            cfg.formation.shape, n, cfg.formation.spacing_m, math.radians(cfg.formation.heading_deg),
            cfg.formation.altitude_m, np.array(cfg.formation.points) if cfg.formation.points else None,
        )
        return graphs.proximity(slots, cfg.graph.radius_m)
    raise ValueError(f"graph.kind {kind!r} is not supported")


@dataclass
class SharedView:
    """What the mission task and the tick share (both on the event-loop thread)."""

    phase: Phase = Phase.CONNECT
    reference: FormationReference | None = None
    mission_step: int = -1
    command: str = "wait"
    coordinator_seen: bool = False
    alive: frozenset[int] | None = None  # None: not judged yet
    lambda_2: float = math.nan
    graph_split: bool = False
    last_output: StepOutput | None = None


class Agent:
    def __init__(
        self,
        cfg: Any,
        fc: Any,
        bus: Any,
        clock: Clock,
        runner: Runner,
        *,
        notifier: Any = None,
        flightlog: Any = None,
        stats_path: Path | None = None,
        watchdog: Any = None,
        origin: Any = None,
    ) -> None:
        self.cfg = cfg
        self.id = cfg.drone_id
        self.fc = fc
        self.bus = bus
        self.clock = clock
        self.notifier = notifier
        self.flightlog = flightlog
        self.stats_path = stats_path
        self.watchdog = watchdog
        ids = tuple(sorted(cfg.swarm.ids))
        self.ids = ids
        self.geometry = FormationGeometry(ids)
        self.adjacency = build_adjacency(cfg)
        me = ids.index(self.id)
        self.graph_neighbours = [ids[j] for j in graphs.neighbours(self.adjacency, me)]
        self.view = SharedView(reference=initial_reference(cfg.formation))
        steps = mission_steps(cfg.mission.steps, cfg.formation.altitude_m)
        self.takeoff_altitude_m = next(
            (s.altitude_m for s in steps if s.kind == "takeoff" and s.altitude_m), cfg.formation.altitude_m
        )
        self.local_mission = MissionCoordinator(
            steps,
            ids,
            self.view.reference,
            settle_error_m=cfg.mission.step_settle_error_m,
            step_timeout_s=cfg.mission.step_timeout_s,
            # Slot re-assignment needs every drone to agree on one assignment, which views that
            # differ from drone to drone cannot give: without a coordinator, slots stay in id order.
            reassign_slots=False,
        )
        c = cfg.control
        self.mpc_dt_s = c.mpc_dt_s
        self.horizon = c.horizon_steps
        # The vehicle model: the configured profile's prior (PX4's while the profile is "auto" and
        # the autopilot has not said which it is), then what this drone measures of itself.
        prior, source = response_prior(cfg, cfg.fc.profile if cfg.fc.profile != "auto" else "px4")
        self.response_model = ResponseModel(prior, identify=cfg.response.identify, source=source,
                                            slower_only=not cfg.response.adopt_faster)
        self.identifier = ResponseIdentifier()
        self._ident_cmd_s = -math.inf
        self._ident_meas_s = -math.inf
        r = cfg.response
        self.probe = ResponseProbe(r.probe_speed_m_s, r.probe_step_s) if r.identify and r.probe_speed_m_s > 0 else None
        self._probe_started_s: float | None = None  # set when offboard flight begins
        self.avoid_radius_m = avoid_radius_m(cfg)
        mpc, safety = self._build_models(prior)
        self.step = ControlStep(
            mpc,
            safety,
            clock,
            horizon_steps=c.horizon_steps,
            dt_s=c.mpc_dt_s,
            max_neighbours=max(1, len(self.graph_neighbours)),
            consensus_gain=c.consensus_gain,
            max_speed_m_s=c.max_speed_xy_m_s,
            mpc_budget_s=c.stage_budget_s.mpc,
            fallback_safety=self._build_filter(prior),
            response=prior,
            models=self._build_models,
            command_period_s=1.0 / c.rate_hz,
            max_obstacles=cfg.traffic.avoid_max_drones,
            avoid_radius_m=self.avoid_radius_m,
            avoid_age_speed_m_s=cfg.safety.neighbour_max_speed_m_s,
            drone_id=self.id,
        )
        self.period_s = 1.0 / c.rate_hz
        self.default_speed_m_s = min(2.0, c.max_speed_xy_m_s)
        self.loop = ControlLoop(self, clock, self.period_s, runner, LoopStats(), on_tick=self._on_tick)
        self.overload = OverloadPolicy(cfg.safety.blind_travel_m, cfg.safety.overload_hold_s)
        self.max_speed_m_s = max(c.max_speed_xy_m_s, c.max_speed_z_m_s)
        self._recent_lateness_s = 0.0
        self._lateness_at_s = 0.0
        self._last_tick_s: float | None = None
        self._tick_gap_s = self.period_s
        self._overload_said = ""  # the worst overload state the log has been told of since it was over
        self._overload_last_s = 0.0
        #: While moving off another drone's landing spot: the velocity plan() requests instead.
        self._spot_override: np.ndarray | None = None
        t = cfg.traffic
        self.jam = JamDetector(JamConfig(t.jam_after_s, t.jam_distance_m, t.jam_progress_m,
                                         release_m=2.0 * self.avoid_radius_m))
        self._give_way_width_m = self.avoid_radius_m + t.give_way_clearance_m
        self._give_way_band_d_m = give_way_band_d_m(cfg.safety)
        self._goal: tuple[float, float, float] | None = None  # published with the state
        self._giving_way_to: int | None = None
        self.subscribed: frozenset[int] = frozenset()
        self._ref_version_seen = -1
        #: The last plan's neighbour views (agent.swarm_bus.NeighbourView by id), for the flight log.
        self._last_neighbours: Mapping[int, Any] = {}
        self.origin = origin
        self._last_command_key: tuple | None = None
        self._subscribe_for(self.view.reference)
        cert = graphs.certify(self.adjacency, c.consensus_gain)
        self.view.lambda_2 = cert.lambda_2
        self.view.graph_split = not cert.connected
        if not cert.connected:
            log.error("GRAPH SPLIT in the configured graph: components %s; lambda_2 = 0", cert.components)
        self._stop = asyncio.Event()
        self._loop_stop = asyncio.Event()
        self._publish_count = 0
        self._pilot_warned = False

    def _build_models(self, response: VelocityResponse) -> tuple[DistributedMpc, SafetyFilter]:
        """The MPC and a safety filter for a vehicle model (ControlStep rebuilds with this)."""
        return self._build_mpc(response), self._build_filter(response)

    def _build_mpc(self, response: VelocityResponse) -> DistributedMpc:
        c, s = self.cfg.control, self.cfg.safety
        return DistributedMpc(
            MpcConfig(
                horizon_steps=c.horizon_steps,
                dt_s=c.mpc_dt_s,
                max_neighbours=max(1, len(self.graph_neighbours)),
                tracking_weight=c.tracking_weight,
                formation_weight_rho=c.formation_weight_rho,
                smoothness_weight=c.smoothness_weight,
                max_speed_xy_m_s=c.max_speed_xy_m_s,
                max_speed_z_m_s=c.max_speed_z_m_s,
                max_accel_m_s2=c.max_accel_m_s2,
                min_altitude_m=s.min_altitude_m,
                max_altitude_m=s.max_altitude_m,
                fc_tau_xy_s=response.tau_xy_s,
                fc_tau_z_s=response.tau_z_s,
                max_iter=c.mpc_max_iter,
                time_limit_s=c.mpc_time_limit_s,
                max_command_accel_m_s2=response.command_accel_m_s2,
                command_period_s=1.0 / c.rate_hz,
                max_obstacles=self.cfg.traffic.avoid_max_drones,
                avoid_keep_right_rad=math.radians(self.cfg.traffic.keep_right_deg),
                avoid_climb_rad=math.radians(self.cfg.traffic.climb_over_deg),
            )
        )

    def _build_filter(self, response: VelocityResponse) -> SafetyFilter:
        c, s = self.cfg.control, self.cfg.safety
        return make_safety_filter(
            SafetyConfig(
                safety_distance_m=s.safety_distance_m,
                max_speed_xy_m_s=c.max_speed_xy_m_s,
                max_speed_z_m_s=c.max_speed_z_m_s,
                cbf_rate_1_s=s.cbf_rate_1_s,
                fc_tau_s=response.tau_xy_s,
                fc_tau_z_s=response.tau_z_s,
                neighbour_max_speed_m_s=s.neighbour_max_speed_m_s,
                min_altitude_m=s.min_altitude_m,
                max_altitude_m=s.max_altitude_m,
                geofence_ned_m=s.geofence_ned_m,
                kind=s.filter,
            )
        )

    # --- TickHandler -----------------------------------------------------------------------
    def plan(self, now_s: float) -> TickPlan:
        # How long the previous command was in force: a stalled loop skips slots, so the tick
        # after a stall starts almost on time and only this gap shows the stall.
        self._tick_gap_s = now_s - self._last_tick_s if self._last_tick_s is not None else self.period_s
        self._last_tick_s = now_s
        view = self.view
        if view.phase not in (Phase.FLY,):
            if self.jam.jammed or self._goal is not None:
                self.jam.reset()  # jams are judged in flight only
                self._goal = None
            return TickPlan("off")
        own = self.fc.state() if self.fc.link_up else None
        if own is None:
            return TickPlan("hold")
        caution = self._caution(now_s, now_s - own.stamp_s)
        if caution.hold:
            return TickPlan("hold")
        response = self.response_model.current
        lead = response.dead_time_s
        override = self._probe_command(now_s)
        ref = view.reference
        assert ref is not None
        snapshot = self.bus.snapshot(now_s)
        neighbours: list[NeighbourInput] = []
        coupled_ids: list[int] = []
        ages = []
        for nb in snapshot.neighbours.values():
            if nb.state is None:
                continue
            st = nb.state
            if nb.status == "lost":
                # A lost drone's autopilot holds (or lands) where it was: keep avoiding its last
                # position as a still obstacle, but never couple the formation to it.
                if nb.age_s <= LOST_OBSTACLE_MEMORY_S:
                    neighbours.append(
                        NeighbourInput(nb.drone_id, np.asarray(st.pos_ned_m, dtype=float), np.zeros(3),
                                       np.empty((0, 3)), 0.0, min(float(nb.age_s), LOST_OBSTACLE_AGE_S), False)
                    )
                continue
            is_formation = nb.drone_id in self.graph_neighbours
            neighbours.append(
                NeighbourInput(
                    drone_id=nb.drone_id,
                    pos_ned_m=np.asarray(st.pos_ned_m, dtype=float),
                    vel_ned_m_s=np.asarray(st.vel_ned_m_s, dtype=float),
                    plan_pos_ned_m=np.asarray(st.plan_pos_ned_m, dtype=float).reshape(-1, 3),
                    plan_dt_s=float(st.plan_dt_s),
                    age_s=float(nb.age_s),
                    formation_neighbour=is_formation,
                )
            )
            if math.isfinite(nb.age_s):
                ages.append(nb.age_s)
            if is_formation:
                coupled_ids.append(nb.drone_id)
        override_source = "probe"
        if self._spot_override is not None:
            override, override_source = self._spot_override, "clear_spot"
        # formation neighbours first, in the order the offsets are built
        neighbours.sort(key=lambda n: (not n.formation_neighbour, coupled_ids.index(n.drone_id) if n.formation_neighbour else 0))
        self.loop.stats.record_neighbour_ages(ages)
        self._last_neighbours = snapshot.neighbours
        self._check_graph(frozenset(
            nb.drone_id for nb in snapshot.neighbours.values()
            if nb.status != "lost" and nb.state is not None and nb.drone_id in self.graph_neighbours
        ))
        # Everything the MPC plans against is taken at now + dead time, where it starts planning.
        reference = self.geometry.slot_trajectory(ref, self.id, now_s + lead, self.mpc_dt_s, self.horizon)
        reference = self._traffic(now_s, own.pos_ned_m, reference, snapshot)
        offsets = self.geometry.offsets_ned_m(ref, self.id, coupled_ids)
        cmd_t, cmds = self.fc.setpoint_log.since(own.stamp_s - lead)
        inp = StepInput(
            now_s=now_s,
            own_pos_ned_m=np.asarray(own.pos_ned_m, dtype=float),
            own_vel_ned_m_s=np.asarray(own.vel_ned_m_s, dtype=float),
            reference_ned_m=reference,
            offsets_ned_m=offsets,
            neighbours=tuple(neighbours),
            own_stamp_s=own.stamp_s,
            command_times_s=cmd_t,
            commands_ned_m_s=cmds,
            response=response,
            request_override_ned_m_s=override,
            override_source=override_source,
            speed_cap_m_s=caution.speed_cap_m_s,
            extra_age_s=caution.extra_age_s,
        )
        return TickPlan("control", inp)

    def _traffic(self, now_s: float, own_pos: np.ndarray, reference: np.ndarray, snapshot) -> np.ndarray:
        """Judge this drone's jam on its goal, and while it stands in the path of a jammed drone
        that outranks it, hold a point above (or beside) that path instead (agent.control.traffic)."""
        goal = reference[0]
        self._goal = (float(goal[0]), float(goal[1]), float(goal[2]))
        jammed_peers = [
            Peer(nb.drone_id, nb.state.pos_ned_m, nb.state.goal(), True)
            for nb in snapshot.neighbours.values()
            if nb.state is not None and nb.status != "lost" and nb.state.flags & StateFlag.JAMMED
        ]
        gw = None
        if jammed_peers:
            gw = give_way(self.id, self.jam.jammed, own_pos, jammed_peers, self.avoid_radius_m,
                          self._give_way_width_m, self._goal, self._give_way_band_d_m)
        to = gw.to_id if gw is not None else None
        if to != self._giving_way_to:
            text = f"giving way to drone {to}" if to is not None else f"done giving way to drone {self._giving_way_to}"
            log.info("traffic: %s", text)
            self._event("traffic", text)
            self._giving_way_to = to
        if gw is not None:
            # Away from its goal on purpose: not a jam. The detector starts over afterwards.
            self.jam.reset()
            return np.repeat(np.asarray(gw.target_ned_m, dtype=float)[None, :], reference.shape[0], axis=0)
        was = self.jam.jammed
        if self.jam.update(now_s, own_pos, self._goal) != was:
            text = (f"jammed {math.dist(own_pos, self._goal):.1f} m from the goal" if not was
                    else f"jam over, {math.dist(own_pos, self._goal):.1f} m from the goal")
            log.info("traffic: %s", text)
            self._event("traffic", text)
        return reference

    def landing_spot_velocity(self, now_s: float) -> np.ndarray | None:
        """The velocity off every other drone's landing spot (agent.control.landing), None when
        the spot is clear; from the own state and everyone the bus knows of, lost ones included."""
        own = self.fc.state()
        if own is None:
            return None  # nothing to move with: the autopilot lands where it is
        snapshot = self.bus.snapshot(now_s)
        others = [(nb.drone_id, tuple(nb.state.pos_ned_m)) for nb in snapshot.neighbours.values()
                  if nb.state is not None and (nb.status != "lost" or nb.age_s <= LOST_OBSTACLE_MEMORY_S)]
        vel = landing_spot_velocity(own.pos_ned_m, others, self.id,
                                    self.cfg.safety.safety_distance_m + LANDING_CLEAR_MARGIN_M,
                                    LANDING_CLEAR_SPEED_M_S)
        return None if vel is None else np.asarray(vel)

    def _caution(self, now_s: float, own_age_s: float) -> Caution:
        """How careful this tick must be (agent.control.overload); says so when that changes."""
        lateness_s = max(self.loop.lateness_s, self._tick_gap_s - self.period_s)
        self._recent_lateness_s = decayed_max(self._recent_lateness_s, now_s - self._lateness_at_s, lateness_s)
        self._lateness_at_s = now_s
        caution = assess(own_age_s, self._recent_lateness_s, self.period_s, self.max_speed_m_s, self.overload)
        self.loop.stats.record_own_state_age(own_age_s, caution.overloaded, caution.hold)
        kind = "hold" if caution.hold else "cap" if caution.overloaded else ""
        # An overloaded loop flips between capped and not many times a second. Say it when it gets
        # worse (capped, then holding), and that it is over once it stayed normal for
        # OVERLOAD_LOG_PERIOD_S; the tick counts are in loop_stats.
        if kind:
            self._overload_last_s = now_s
        if _OVERLOAD_RANK[kind] > _OVERLOAD_RANK[self._overload_said]:
            text = caution.reason + ("; holding" if caution.hold else "")
            log.warning("overload: %s", text)
            self._event("overload", text)
            self._overload_said = kind
        elif not kind and self._overload_said and now_s - self._overload_last_s >= OVERLOAD_LOG_PERIOD_S:
            log.info("overload over: flying normally for %.0f s", now_s - self._overload_last_s)
            self._event("overload", "over")
            self._overload_said = ""
        return caution

    def _probe_command(self, now_s: float) -> np.ndarray | None:
        """The probe's velocity while it runs; at its end, fit it and adopt what it shows."""
        if self.probe is None or self._probe_started_s is None:
            return None
        cmd = self.probe.command(now_s - self._probe_started_s)
        if cmd is None:
            self._probe_started_s = None
            self._finish_probe(now_s)
        return cmd

    def _finish_probe(self, now_s: float) -> None:
        self._feed_identifier()
        fits = self.identifier.fit(now_s)
        changed = self.response_model.update(fits, now_s, probe=True)
        text = ", ".join(f"{a}: " + (f"tau {f.tau_s:.2f} s, dead time {f.dead_time_s:.2f} s, gain {f.gain:.2f}"
                                     if f is not None and f.accepted else (f.reason if f is not None else "no data"))
                         for a, f in fits.items())
        log.info("response probe done: %s%s", text, "" if changed else "; model unchanged")
        self._event("response", f"probe: {text}")

    def compute(self, inp: StepInput) -> StepOutput:
        return self.step.run(inp)

    def fallback(self, inp: StepInput) -> StepOutput:
        return self.step.fallback(inp)

    def hold_output(self) -> StepOutput:
        return hold_output()

    def send(self, out: StepOutput, now_s: float) -> None:
        self.fc.send_velocity_ned(out.command_vel_ned_m_s)
        self.view.last_output = out

    def publish(self, out: StepOutput | None, now_s: float, tick: int) -> None:
        self._publish_count += 1
        if self._publish_count % self.cfg.control.publish_divisor:
            return
        own = self.fc.state()  # its flags; a prediction copies them
        if own is None:
            return
        if out is not None and out.state_now is not None:
            pos, vel = out.state_now  # predicted with the setpoints already sent, not at constant velocity
        else:
            predicted = self.fc.predicted_state(now_s)
            pos, vel = predicted.pos_ned_m, predicted.vel_ned_m_s
        plan = out.plan_pos_ned_m if out is not None and out.plan_pos_ned_m.size else np.empty((0, 3))
        flags = 0
        if own.armed:
            flags |= StateFlag.ARMED
        if own.in_air:
            flags |= StateFlag.IN_AIR
        if own.landed:
            flags |= StateFlag.LANDED
        if self.fc.link_up:
            flags |= StateFlag.FC_LINK_UP
        if plan.size:
            flags |= StateFlag.PLAN_VALID
        if self.jam.jammed:
            flags |= StateFlag.JAMMED
        self.bus.publish_state(
            StateMsg(
                sender_id=self.id,
                seq=0,
                stamp_s=now_s,
                pos_ned_m=tuple(float(x) for x in pos),
                vel_ned_m_s=tuple(float(x) for x in vel),
                plan_dt_s=self.mpc_dt_s,
                plan_pos_ned_m=plan,
                phase=int(WirePhase[self.view.phase.name]),
                mode=int(_CONTROL_MODES.get(out.source if out is not None else "none", ControlMode.NONE)),
                flags=int(flags),
                goal_ned_m=self._goal,
            )
        )

    def _on_tick(self, timing: TickTiming, source: str) -> None:
        now = self.clock.now()
        msgs, nbytes = self.bus.received()
        self.loop.stats.record_counters(time.monotonic(), source != "off", cpu_s=time.process_time(),
                                        bus_rx_messages=msgs, bus_rx_bytes=nbytes)
        if self.watchdog is not None:
            # a tick that only held because the compute worker is hung is on time, but the loop
            # is not doing its job: let systemd's watchdog see it (a restart may recover it)
            stuck = self.loop.worker_stuck_s(now) > WORKER_STUCK_S
            self.watchdog.tick(timing, healthy=not timing.deadline_missed and not stuck)
        if self.flightlog is not None and self.view.phase not in (Phase.CONNECT,) and self._worth_logging(
            timing, source
        ):
            own = self.fc.state()
            if own is not None:
                self.flightlog.log_step(
                    time.time_ns(), own, self.view.last_output if source != "off" else None, self.view,
                    timing=timing, period_s=self.period_s, deadline_misses_total=self.loop.stats.deadline_misses,
                    neighbours=neighbour_log_rows(self._last_neighbours.values()), origin=self.origin,
                    formation_error_m=self._formation_error_m(own, now),
                )

    def _worth_logging(self, timing: TickTiming, source: str) -> bool:
        """One tick in `logging.mcap_every_ticks`, and every tick that shows something going on:
        a fallback or hold, a missed deadline, an active safety constraint other than speed."""
        if timing.index % self.cfg.logging.mcap_every_ticks == 0 or timing.deadline_missed:
            return True
        if source == "off":
            return False
        if source != "mpc":  # a fallback or a hold
            return True
        out = self.view.last_output
        cert = out.certificate if out is not None else None
        return cert is not None and (cert.braking or any(a != "speed" for a in cert.active))

    def _formation_error_m(self, own: Any, now_s: float) -> float | None:
        """This drone's distance from its slot (what it can judge alone)."""
        ref = self.view.reference
        if ref is None or not self.view.phase.airborne:
            return None
        return self.geometry.formation_error_m(ref, {self.id: np.asarray(own.pos_ned_m)}, now_s)

    # --- graph certificate -----------------------------------------------------------------
    def _check_graph(self, alive_neighbours: frozenset[int]) -> None:
        if alive_neighbours == self.view.alive:
            return
        self.view.alive = alive_neighbours
        present = [self.id, *alive_neighbours]
        # The certificate over what this drone can see: itself and its live graph neighbours,
        # plus every other drone assumed alive (it cannot see them; they are not its concern).
        lost = set(self.graph_neighbours) - alive_neighbours
        alive_ids = [i for i in self.ids if i not in lost]
        index = {d: k for k, d in enumerate(self.ids)}
        cert = graphs.certify_subset(self.adjacency, [index[i] for i in alive_ids], self.cfg.control.consensus_gain)
        self.view.lambda_2 = cert.lambda_2
        was_split = self.view.graph_split
        self.view.graph_split = not cert.connected
        if cert.connected:
            level = logging.INFO if not was_split else logging.WARNING
            log.log(level, "neighbour set %s (lost %s): lambda_2 = %.3f", sorted(present), sorted(lost), cert.lambda_2)
        else:
            log.error(
                "GRAPH SPLIT: lost neighbours %s, components %s; lambda_2 = %.3f: formation is not certified",
                sorted(lost), cert.components, cert.lambda_2,
            )

    # --- mission ----------------------------------------------------------------------------
    def _drone_views(self, now_s: float) -> dict[int, DroneView]:
        views: dict[int, DroneView] = {}
        own = self.fc.predicted_state(now_s)
        if own is not None:
            views[self.id] = DroneView(np.asarray(own.pos_ned_m), self.view.phase.airborne, own.landed)
        for nb in self.bus.snapshot(now_s).neighbours.values():
            if nb.status == "lost" or nb.state is None:
                continue
            phase = _phase_of(nb.state.phase)
            views[nb.drone_id] = DroneView(
                np.asarray(nb.state.pos_ned_m), phase.airborne, bool(nb.state.flags & StateFlag.LANDED)
            )
        return views

    def _update_mission(self, now_s: float, run_local: bool = True) -> None:
        """Follow the coordinator if one speaks; otherwise run the mission locally (when
        run_local: on the ground a drone first listens for a coordinator for a while)."""
        ref_msg = self.bus.latest_reference()
        cmds = self.bus.pop_mission_cmds()
        if (ref_msg is not None or cmds) and not self.view.coordinator_seen:
            log.info("coordinator present: following its reference and commands")
            self.view.coordinator_seen = True
        if self.view.coordinator_seen:
            if ref_msg is not None and ref_msg.ref_version != self._ref_version_seen:
                self._ref_version_seen = ref_msg.ref_version
                self._set_reference(reference_from_msg(ref_msg, self.view.reference, now_s, self.default_speed_m_s,
                                                      len(self.cfg.swarm.ids)))
            for cmd in cmds:
                self._apply_command(cmd, now_s)
            return
        if not run_local:
            return
        status = self.local_mission.update(now_s, self._drone_views(now_s))
        if status.step_index != self.view.mission_step:
            log.info("mission step %d: %s", status.step_index, status.step.kind)
            self._event("mission", f"step {status.step_index}: {status.step.kind}")
        self.view.mission_step = status.step_index
        self._set_reference(status.reference)
        self.view.command = status.command

    def _apply_command(self, cmd: MissionCmdMsg, now_s: float) -> None:
        if not cmd.applies_to(self.id):
            return
        key = (cmd.cmd, cmd.shape, cmd.spacing_m, cmd.heading_deg, cmd.centre_ned_m, cmd.altitude_m, cmd.speed_m_s)
        if key == self._last_command_key:
            return  # coordinators repeat commands (lossy transport); apply each once
        self._last_command_key = key
        log.info("coordinator command: %s", cmd.cmd)
        self._event("mission", f"coordinator command {cmd.cmd}")
        ref = self.view.reference
        assert ref is not None
        if cmd.cmd == "takeoff":
            self.view.command = "takeoff"
            if cmd.altitude_m is not None:
                self.takeoff_altitude_m = cmd.altitude_m
        elif cmd.cmd == "land":
            self.view.command = "land"
        elif cmd.cmd == "hold":  # the formation stops where it is
            self._set_reference(replace(ref.rebased(now_s), centre_vel_ne_m_s=(0.0, 0.0), centre_goal_ne_m=None))
            if self.view.command != "land":
                self.view.command = "fly" if self.view.phase.airborne else self.view.command
        elif cmd.cmd == "resume":
            if self.view.phase.airborne:
                self.view.command = "fly"
        elif cmd.cmd in ("form", "move"):
            msg = ReferenceMsg(
                sender_id=cmd.sender_id, seq=cmd.seq, stamp_s=cmd.stamp_s, ref_version=ref.version + 1,
                centre_ned_m=cmd.centre_ned_m if cmd.centre_ned_m is not None else
                tuple(float(x) for x in ref.centre_at(now_s)),
                altitude_m=cmd.altitude_m if cmd.altitude_m is not None else ref.altitude_m,
                heading_deg=cmd.heading_deg if cmd.heading_deg is not None else math.degrees(ref.heading_rad),
                shape=cmd.shape or ref.shape, spacing_m=cmd.spacing_m or ref.spacing_m,
                speed_m_s=cmd.speed_m_s or 0.0,
                slot_of=ref.slot_of,  # every drone applies the same command to the same assignment
            )
            self._set_reference(reference_from_msg(msg, ref, now_s, self.default_speed_m_s, len(self.cfg.swarm.ids)))
            if self.view.phase.airborne:
                self.view.command = "fly"

    def _set_reference(self, ref: FormationReference) -> None:
        old = self.view.reference
        self.view.reference = ref
        if old is None or (old.shape, old.spacing_m, old.heading_rad, old.slot_of) != (
            ref.shape, ref.spacing_m, ref.heading_rad, ref.slot_of
        ):
            self._subscribe_for(ref)

    def _subscribe_for(self, ref: FormationReference | None, own: Any = None) -> None:
        """Full-rate state of the drones that matter: formation neighbours, drones whose slots are
        near ours, and drones actually near us now (from everyone's 1 Hz health position). So a
        drone's message load grows with its neighbourhood, not with the swarm, and a drone that
        left its slot (failsafe, dead agent) is still seen by those it drifts toward."""
        wanted = set(self.graph_neighbours)
        radius = self.cfg.neighbours.proximity_radius_m
        if ref is not None:
            slots = self.geometry.slots_ned_m(ref)
            mine = slots[self.geometry.index_of(self.id)]
            for drone_id in self.ids:
                if np.linalg.norm(slots[self.geometry.index_of(drone_id)] - mine) <= radius:
                    wanted.add(drone_id)
        if own is not None:
            here = np.asarray(own.pos_ned_m, dtype=float)
            for drone_id, received in self.bus.latest_health().items():
                if np.linalg.norm(np.asarray(received.msg.pos_ned_m) - here) <= radius + 2.0 * self.cfg.safety.neighbour_max_speed_m_s:
                    wanted.add(drone_id)
        wanted.discard(self.id)
        if frozenset(wanted) != self.subscribed:
            self.subscribed = frozenset(wanted)
            self.bus.subscribe_neighbours(sorted(wanted))

    def _event(self, kind: str, text: str) -> None:
        if self.flightlog is not None:
            self.flightlog.log_event(time.time_ns(), kind, text)

    async def _mission(self) -> None:
        fc, view = self.fc, self.view
        self._set_phase(Phase.CONNECT)
        await fc.wait_connected(None)
        connected_s = self.clock.now()
        if fc.profile is not None:
            prior, source = response_prior(self.cfg, fc.profile.name)
            self.response_model.set_prior(prior, source, connected_s)
        r = self.response_model.current
        self._event("response", f"starting model ({self.response_model.source}): tau_xy {r.tau_xy_s:.2f} s, "
                                f"dead time {r.dead_time_xy_s:.2f} s, tau_z {r.tau_z_s:.2f} s")
        if self.notifier is not None:
            self.notifier.ready(f"drone {self.id}: flight controller and swarm bus up")
        self._set_phase(Phase.WAIT_READY)
        await fc.wait_ready(None)
        self._set_phase(Phase.WAIT_START)
        local_from_s = self.clock.now() + self.cfg.mission.coordinator_wait_s
        while view.command not in ("takeoff", "fly"):
            now = self.clock.now()
            self._update_mission(now, run_local=now >= local_from_s)
            if view.command == "land":
                self._set_phase(Phase.LANDED)
                return
            await asyncio.sleep(MISSION_PERIOD_S)
        await self._coordinated_start()
        try:
            self._set_phase(Phase.TAKEOFF)
            await fc.takeoff(self.takeoff_altitude_m, retry_until_s=connected_s + self._startup_window_s(),
                             on_retry=self._status)
            await fc.start_offboard()
            if self.probe is not None:
                self._probe_started_s = self.clock.now()  # plan() flies it, then fits it
            self._set_phase(Phase.FLY)
            while True:
                self._update_mission(self.clock.now())
                if view.command == "land":
                    break
                await self._watch_offboard()
                await asyncio.sleep(MISSION_PERIOD_S)
        except asyncio.CancelledError:
            raise
        except Exception:
            # Whatever failed (a refused takeoff, a mode change that never confirmed), a vehicle
            # that may be in the air is brought down rather than abandoned.
            log.exception("mission failed in phase %s; landing", view.phase.value)
            if fc.armed:
                await self._land()
            raise
        await self._land()

    async def _coordinated_start(self) -> None:
        """Wait (bounded) until every formation neighbour is alive, so the swarm leaves together."""
        timeout = self.cfg.mission.coordinated_start_timeout_s
        deadline = self.clock.now() + timeout
        while True:
            snap = self.bus.snapshot(self.clock.now())
            ready = [
                nb.drone_id
                for nb in snap.neighbours.values()
                if nb.status != "lost" and nb.state is not None and nb.drone_id in self.graph_neighbours
            ]
            missing = sorted(set(self.graph_neighbours) - set(ready))
            if not missing:
                return
            if self.clock.now() > deadline:
                log.warning("coordinated start: neighbours %s not seen after %.0f s; taking off anyway", missing, timeout)
                return
            await asyncio.sleep(MISSION_PERIOD_S)

    async def _watch_offboard(self) -> None:
        """If the autopilot's offboard-loss failsafe took the vehicle into a holding mode, take it
        back: the hold mode always, one of the profile's other failsafe modes (PX4: POSCTL by
        default, as PX4 SIH did after a 5 s link drop) only shortly after our FC link was lost,
        since otherwise a pilot selected it and must not be fought."""
        fc = self.fc
        profile = fc.profile
        if profile is None or not fc.link_up:
            return
        mode = fc.mode
        if mode == profile.offboard_mode or mode is None:
            self._pilot_warned = False
            return
        last_loss = fc.link.last_loss_s
        after_loss = last_loss is not None and self.clock.now() - last_loss < FAILSAFE_AFTER_LOSS_S
        if fc.armed and (mode == profile.hold_mode or (mode in profile.failsafe_modes and after_loss)):
            log.warning("autopilot is in %s (its failsafe%s); re-entering %s", mode,
                        " after our link loss" if after_loss else "", profile.offboard_mode)
            try:
                await fc.start_offboard()
            except Exception:
                log.exception("re-entering offboard failed; will retry")
        elif mode in (profile.land_mode, profile.rtl_mode):
            log.error("autopilot switched to %s by itself; the mission ends here", mode)
            self.view.command = "land"
        elif not self._pilot_warned:
            self._pilot_warned = True
            log.error("autopilot is in %s, not chosen by us: a pilot or ground station has the vehicle; "
                      "the agent's setpoints are ignored until offboard is selected again", mode)

    async def _clear_landing_spot(self) -> None:
        """Before landing straight down, move off any other drone's spot (bounded, filtered). Judged
        here, at the mission's rate, so a drone that holds under overload still judges it."""
        deadline_s = self.clock.now() + LANDING_CLEAR_TIMEOUT_S
        warned = False
        try:
            while self.fc.link_up:
                vel = self.landing_spot_velocity(self.clock.now())
                if vel is None:
                    if warned:
                        log.info("landing spot clear")
                    return
                if self.clock.now() >= deadline_s:
                    log.warning("landing spot not clear after %.0f s; landing anyway", LANDING_CLEAR_TIMEOUT_S)
                    return
                if not warned:
                    warned = True
                    log.warning("another drone is over or under this one: moving off its landing spot first")
                    self._event("landing", "moving off another drone's landing spot")
                self._spot_override = vel
                await asyncio.sleep(MISSION_PERIOD_S)
        finally:
            self._spot_override = None

    async def _land(self) -> None:
        """Land, and keep at it until the vehicle is down: a lost command must not leave it hovering."""
        if self.view.phase == Phase.FLY:
            await self._clear_landing_spot()
        self._set_phase(Phase.LANDING)
        attempt = 0
        while True:
            attempt += 1
            try:
                await self.fc.land()
                await self.fc.wait_landed(LAND_TIMEOUT_S, disarmed=False)
                break
            except Exception as exc:
                log.error("landing attempt %d did not complete (%s); retrying", attempt, exc)
                await asyncio.sleep(1.0)
        if self.fc.armed:
            try:
                await self.fc.disarm()
            except Exception:
                log.warning("disarm after landing failed; relying on the autopilot's auto-disarm")
        self._set_phase(Phase.LANDED)

    def _startup_window_s(self) -> float:
        """How long after the link came up refused start-up commands are retried."""
        if self.cfg.fc.startup_window_s is not None:
            return self.cfg.fc.startup_window_s
        profile = self.fc.profile
        return profile.startup.startup_window_s if profile is not None else 60.0

    def _status(self, text: str) -> None:
        """A progress line for systemd's STATUS (what `systemctl status` shows)."""
        if self.notifier is not None:
            self.notifier.status(f"drone {self.id}: {self.view.phase.value}: {text}")

    def _set_phase(self, phase: Phase) -> None:
        if phase != self.view.phase:
            log.info("phase %s -> %s", self.view.phase.value, phase.value)
            self._event("phase", f"{self.view.phase.value} -> {phase.value}")
        self.view.phase = phase
        if self.notifier is not None:
            self.notifier.status(f"drone {self.id}: {phase.value}")

    # --- health ----------------------------------------------------------------------------
    def _identify(self, now_s: float) -> None:
        """Once a second in flight: feed the identifier what was sent and measured since the last
        time, fit, and let the response model record it (ResponseModel: closed-loop fits are a
        check, the probe's are adopted). Outside offboard flight the autopilot, not our
        setpoints, moves the vehicle: no data."""
        fc = self.fc
        profile = fc.profile
        flying = self.view.phase is Phase.FLY and profile is not None and fc.mode == profile.offboard_mode
        if not flying:
            self.identifier.reset()
            self._ident_cmd_s = self._ident_meas_s = now_s
            return
        self._feed_identifier()
        if self.response_model.update(self.identifier.fit(now_s), now_s):
            r = self.response_model.current
            self._event("response", f"identified tau_xy {r.tau_xy_s:.2f} s, dead time {r.dead_time_xy_s:.2f} s, "
                                    f"tau_z {r.tau_z_s:.2f} s")

    def _feed_identifier(self) -> None:
        """What was sent and measured since the last feed, into the identifier."""
        fc = self.fc
        cmd_t, cmds = fc.setpoint_log.since(self._ident_cmd_s, include_before=False)
        for t, u in zip(cmd_t, cmds):
            self.identifier.add_command(t, u)
        meas_t, meas = fc.telemetry.velocity_log.since(self._ident_meas_s, include_before=False)
        for t, v in zip(meas_t, meas):
            self.identifier.add_measurement(t, v)
        if cmd_t.size:
            self._ident_cmd_s = float(cmd_t[-1])
        if meas_t.size:
            self._ident_meas_s = float(meas_t[-1])

    async def _health(self) -> None:
        while True:
            await asyncio.sleep(1.0)
            try:
                self._identify(self.clock.now())
            except Exception:
                log.exception("vehicle response identification failed")
            stats = self.loop.stats
            own = self.fc.state()
            self._subscribe_for(self.view.reference, own)
            try:
                self.bus.publish_health(
                    HealthMsg(
                        sender_id=self.id,
                        seq=0,
                        stamp_s=self.clock.now(),
                        tick_rate_hz=1.0 / self.period_s,
                        deadline_miss_ratio=min(1.0, stats.deadline_miss_ratio),
                        tick_p99_ms=stats.compute_s.percentile(99) * 1e3,
                        neighbours_fresh=len(self.view.alive or ()),
                        lambda_2=self.view.lambda_2 if math.isfinite(self.view.lambda_2) else 0.0,
                        fc_link_up=bool(self.fc.link_up),
                        armed=bool(self.fc.armed),
                        mission_phase=int(WirePhase[self.view.phase.name]),
                        skipped_ticks=stats.skipped_ticks,
                        mpc_fallbacks=stats.fallbacks.get("shifted", 0) + stats.fallbacks.get("consensus", 0),
                        pos_ned_m=tuple(float(x) for x in own.pos_ned_m) if own is not None else (0.0, 0.0, 0.0),
                        vel_ned_m_s=tuple(float(x) for x in own.vel_ned_m_s) if own is not None else (0.0, 0.0, 0.0),
                    )
                )
            except Exception:
                log.exception("health publication failed")
            if self.notifier is not None:
                self.notifier.status(
                    f"drone {self.id}: {self.view.phase.value}, fc {'up' if self.fc.link_up else 'DOWN'}, "
                    f"{len(self.view.alive or ())} neighbours, miss {stats.deadline_miss_ratio:.2%}"
                )

    # --- lifecycle -------------------------------------------------------------------------
    def request_stop(self) -> None:
        self._stop.set()

    async def run(self) -> int:
        """Fly until the mission ends or a stop is requested; then the configured safe ending."""
        await self.fc.start()
        loop_task = asyncio.create_task(self.loop.run(self._loop_stop), name="control loop")
        health_task = asyncio.create_task(self._health(), name="health")
        mission_task = asyncio.create_task(self._mission(), name="mission")
        stop_task = asyncio.create_task(self._stop.wait(), name="stop")
        code = 0
        try:
            done, _ = await asyncio.wait({mission_task, stop_task, loop_task}, return_when=asyncio.FIRST_COMPLETED)
            if mission_task in done and mission_task.exception() is not None:
                log.error("mission failed: %s", mission_task.exception())
                code = 1
            if loop_task in done and loop_task.exception() is not None:
                log.error("control loop failed: %s", loop_task.exception())
                code = 1
            if stop_task in done and self.notifier is not None:
                self.notifier.stopping(f"drone {self.id}: stopping ({self.cfg.mission.on_signal})")
            if stop_task in done and not mission_task.done():
                mission_task.cancel()
                await asyncio.gather(mission_task, return_exceptions=True)
                await self._safe_ending()
            elif mission_task in done and code == 0:
                # mission ended (landed): wait for a stop request, keep publishing state
                await self._stop.wait()
        finally:
            self._loop_stop.set()
            health_task.cancel()
            stop_task.cancel()
            await asyncio.gather(loop_task, health_task, stop_task, return_exceptions=True)
            self.write_stats()
        return code

    async def _safe_ending(self) -> None:
        phase = self.view.phase
        if phase in (Phase.TAKEOFF, Phase.FLY, Phase.HOLD, Phase.LANDING):
            if self.cfg.mission.on_signal == "hold":
                log.warning("stop requested in flight: autopilot hold (%s)", phase.value)
                try:
                    await self.fc.hold()
                except Exception:
                    log.exception("could not switch the autopilot to hold")
                self._set_phase(Phase.HOLD)
            else:
                log.warning("stop requested in flight: landing")
                await self._land()

    def write_stats(self) -> None:
        if self.stats_path is None:
            return
        summary = self.loop.stats.summary()
        summary.update(
            {
                "drone_id": self.id,
                "lambda_2": self.view.lambda_2 if math.isfinite(self.view.lambda_2) else None,
                "graph_split": self.view.graph_split,
                "phase": self.view.phase.value,
                "period_s": self.period_s,
                "late_computes": self.loop.late_computes,
                "late_results": self.loop.late_results,
                "fc_counters": dict(getattr(self.fc, "counters", {}) or {}),
                "vehicle_response": self.response_model.summary(),
                "model_rebuilds": self.step.rebuilds,
                "bus_counters": dict(self.bus.dropped()) if hasattr(self.bus, "dropped") else {},
            }
        )
        self.stats_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.stats_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(summary, indent=2, default=str))
        os.replace(tmp, self.stats_path)
