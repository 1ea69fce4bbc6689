"""The tick pipeline: what one control tick does, stage by stage, for `ControlLoop`.

plan (event-loop thread): own state, overload caution, the neighbours from the bus snapshot,
the reference over the horizon (and this drone's part in traffic) -> a `StepInput`;
compute / fallback: the ControlStep (MPC -> ladder -> filter); send: the velocity setpoint;
publish: own state and plan on the bus (every `publish_divisor` ticks, times the radio watch's
slowdown while the radio refuses sends).
Nothing here waits: the slow tasks (mission, health, identification) run beside it.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from agent.control.overload import OverloadPolicy
from agent.runtime.clock import Clock
from agent.runtime.control_step import ControlStep, StepInput, StepOutput, hold_output
from agent.runtime.identification import Identification
from agent.runtime.loop import TickPlan
from agent.runtime.mission import Phase
from agent.runtime.neighbours import alive_graph_neighbours, neighbour_inputs, silence_config
from agent.runtime.overload_watch import OverloadWatch
from agent.runtime.reference import FormationGeometry
from agent.runtime.silence_watch import SilenceWatch
from agent.runtime.stats import LoopStats
from agent.runtime.swarm_graph import SwarmGraph
from agent.runtime.traffic_role import TrafficRole
from agent.runtime.vehicle_response import ResponseModel
from agent.runtime.view import EventSink, SharedView
from agent.wire import ControlMode, StateFlag, StateMsg, WirePhase

_CONTROL_MODES = {
    "mpc": ControlMode.MPC,
    "shifted": ControlMode.SHIFTED,
    "consensus": ControlMode.CONSENSUS,
    "hold": ControlMode.HOLD,
    "probe": ControlMode.PROBE,
}


class TickPipeline:
    """The `TickHandler` of one drone's control loop (agent.runtime.loop)."""

    def __init__(self, cfg: Any, fc: Any, bus: Any, clock: Clock, *, view: SharedView, graph: SwarmGraph,
                 geometry: FormationGeometry, step: ControlStep, response_model: ResponseModel,
                 identification: Identification, stats: LoopStats, events: EventSink) -> None:
        c = cfg.control
        self.id = cfg.drone_id
        self.fc = fc
        self.bus = bus
        self.clock = clock
        self.view = view
        self.graph = graph
        self.geometry = geometry
        self.step = step
        self.response_model = response_model
        self.identification = identification
        self.stats = stats
        self.costs = stats.costs
        self.period_s = 1.0 / c.rate_hz
        self.mpc_dt_s = c.mpc_dt_s
        self.horizon = c.horizon_steps
        self.publish_divisor = c.publish_divisor
        self.overload = OverloadWatch(OverloadPolicy(cfg.safety.blind_travel_m, cfg.safety.overload_hold_s),
                                      self.period_s, max(c.max_speed_xy_m_s, c.max_speed_z_m_s), stats, events)
        self.traffic = TrafficRole(cfg, events)
        self.silence_cfg = silence_config(cfg)
        self.silence = SilenceWatch(stats, events)
        #: The last plan's neighbour views (agent.swarm_bus.NeighbourView by id), for the flight log.
        self.last_neighbours: Any = {}
        self._publish_count = 0
        #: Control ticks since the last one that solved the MPC (None: the last tick did not control).
        self._since_solve: int | None = None

    # --- plan ------------------------------------------------------------------------------
    def plan(self, now_s: float, lateness_s: float = 0.0) -> TickPlan:
        """This tick's input, or 'off' (not flying) / 'hold' (no fresh own state, or overload).
        `lateness_s`: how late the tick started (the overload caution reads it)."""
        self.overload.note_tick(now_s)
        view = self.view
        since_solve, self._since_solve = self._since_solve, None
        if view.phase not in (Phase.FLY,):
            self.traffic.off()
            return TickPlan("off")
        own = self.fc.state() if self.fc.link_up else None
        if own is None:
            return TickPlan("hold")
        caution = self.overload.caution(now_s, now_s - own.stamp_s, lateness_s)
        if caution.hold:
            return TickPlan("hold")
        response = self.response_model.current
        lead = response.dead_time_s
        override = self.identification.probe_command(now_s)
        ref = view.reference
        assert ref is not None
        t0 = time.perf_counter_ns()
        snapshot = self.bus.snapshot(now_s)
        self.costs.add_since("bus_snapshot", t0)
        views = snapshot.neighbours.values()
        nbs = neighbour_inputs(views, self.graph.neighbours, self.silence_cfg)
        self.silence.note(nbs.silence)
        override_source = "probe"
        if view.spot_override_ned_m_s is not None:
            override, override_source = view.spot_override_ned_m_s, "clear_spot"
        self.stats.record_neighbour_ages(nbs.ages_s)
        self.last_neighbours = snapshot.neighbours
        self.graph.check(alive_graph_neighbours(views, self.graph.neighbours), view)
        if nbs.silence.alone:  # its own radio is the likely cause: stop, as a dead agent's autopilot does
            return TickPlan("hold")
        # Everything the MPC plans against is taken at now + dead time, where it starts planning.
        reference = self.geometry.slot_trajectory(ref, self.id, now_s + lead, self.mpc_dt_s, self.horizon)
        reference = self.traffic.reference(now_s, own.pos_ned_m, reference, views)
        offsets = self.geometry.offsets_ned_m(ref, self.id, nbs.coupled_ids)
        cmd_t, cmds = self.fc.setpoint_log.since(own.stamp_s - lead)
        inp = StepInput(
            now_s=now_s,
            own_pos_ned_m=np.asarray(own.pos_ned_m, dtype=float),
            own_vel_ned_m_s=np.asarray(own.vel_ned_m_s, dtype=float),
            reference_ned_m=reference,
            offsets_ned_m=offsets,
            neighbours=nbs.neighbours,
            own_stamp_s=own.stamp_s,
            command_times_s=cmd_t,
            commands_ned_m_s=cmds,
            response=response,
            request_override_ned_m_s=override,
            override_source=override_source,
            speed_cap_m_s=caution.speed_cap_m_s,
            extra_age_s=caution.extra_age_s,
        )
        solve = self._solve_due(since_solve, override is not None, response)
        self._since_solve = 0 if solve else since_solve + 1
        return TickPlan("control", inp, solve)

    def _solve_due(self, since_solve: int | None, override: bool, response: Any) -> bool:
        """Whether this control tick solves the MPC: one in `solve_every_ticks` (every tick in
        traffic: ControlStep.solve_interval_ticks), and always after a tick that did not control
        (off, hold), without a plan to fly, with a new vehicle model (the worker rebuilds for it)
        or with a requested override (the probe, the landing spot)."""
        step = self.step
        return (since_solve is None or since_solve + 1 >= step.solve_interval_ticks or override
                or not step.has_plan or response != step.response)

    # --- compute ---------------------------------------------------------------------------
    def compute(self, inp: StepInput) -> StepOutput:
        t0 = time.perf_counter_ns()
        out = self.step.run(inp)
        costs = self.costs
        costs.add_since("compute", t0)
        costs.add("mpc", out.mpc_s)
        costs.add("filter", out.filter_s)
        return out

    def fallback(self, inp: StepInput) -> StepOutput:
        t0 = time.perf_counter_ns()
        out = self.step.fallback(inp)
        self.costs.add_since("fallback", t0)
        return out

    def between(self, inp: StepInput) -> StepOutput:
        t0 = time.perf_counter_ns()
        out = self.step.between(inp)
        self.costs.add_since("between", t0)
        self.costs.add("filter_between", out.filter_s)
        return out

    def hold_output(self) -> StepOutput:
        return hold_output()

    # --- send, publish ---------------------------------------------------------------------
    def send(self, out: StepOutput, now_s: float) -> None:
        self.fc.send_velocity_ned(out.command_vel_ned_m_s)
        self.view.last_output = out

    def publish(self, out: StepOutput | None, now_s: float, tick: int) -> None:
        self._publish_count += 1
        if self._publish_count % (self.publish_divisor * self.view.publish_slowdown):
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
        if self.traffic.jammed:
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
                goal_ned_m=self.traffic.goal,
            )
        )
