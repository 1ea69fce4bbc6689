"""The mission task: connect, wait until ready, leave together, take off, fly, land; and the safe ending.

A task on the event loop beside the tick, at MISSION_PERIOD_S. It moves the flight through its
phases (the tick computes only in phase FLY), keeps the autopilot in offboard mode against its
own failsafes, and never gives up a landing.
"""

from __future__ import annotations

import asyncio
import logging
import time
from typing import Any

import numpy as np

from agent.control.landing import landing_spot_velocity
from agent.runtime.clock import Clock
from agent.runtime.coordination import Coordination
from agent.runtime.identification import Identification
from agent.runtime.mission import Phase
from agent.runtime.models import response_prior
from agent.runtime.neighbours import LOST_OBSTACLE_MEMORY_S
from agent.runtime.stage_costs import StageCosts
from agent.runtime.swarm_graph import SwarmGraph
from agent.runtime.vehicle_response import ResponseModel
from agent.runtime.view import EventSink, SharedView

log = logging.getLogger(__name__)

MISSION_PERIOD_S = 0.1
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


class MissionTask:
    def __init__(self, cfg: Any, fc: Any, bus: Any, clock: Clock, *, view: SharedView, graph: SwarmGraph,
                 coordination: Coordination, response_model: ResponseModel, identification: Identification,
                 events: EventSink, costs: StageCosts, notifier: Any = None) -> None:
        self.cfg = cfg
        self._costs = costs
        self.id = cfg.drone_id
        self.fc = fc
        self.bus = bus
        self.clock = clock
        self.view = view
        self.graph = graph
        self.coordination = coordination
        self.response_model = response_model
        self.identification = identification
        self._events = events
        self.notifier = notifier
        self._pilot_warned = False

    async def run(self) -> None:
        fc, view, coordination = self.fc, self.view, self.coordination
        self.set_phase(Phase.CONNECT)
        await fc.wait_connected(None)
        connected_s = self.clock.now()
        if fc.profile is not None:
            prior, source = response_prior(self.cfg, fc.profile.name)
            self.response_model.set_prior(prior, source, connected_s)
        r = self.response_model.current
        self._events("response", f"starting model ({self.response_model.source}): tau_xy {r.tau_xy_s:.2f} s, "
                                 f"dead time {r.dead_time_xy_s:.2f} s, tau_z {r.tau_z_s:.2f} s")
        await self._limit_setpoint_loss_timeout()
        if self.notifier is not None:
            self.notifier.ready(f"drone {self.id}: flight controller and swarm bus up")
        self.set_phase(Phase.WAIT_READY)
        await fc.wait_ready(None)
        self.set_phase(Phase.WAIT_START)
        local_from_s = self.clock.now() + self.cfg.mission.coordinator_wait_s
        while view.command not in ("takeoff", "fly"):
            now = self.clock.now()
            coordination.update(now, run_local=now >= local_from_s)
            if view.command == "land":
                self.set_phase(Phase.LANDED)
                return
            await asyncio.sleep(MISSION_PERIOD_S)
        await self._coordinated_start()
        try:
            self.set_phase(Phase.TAKEOFF)
            await fc.takeoff(coordination.takeoff_altitude_m, retry_until_s=connected_s + self._startup_window_s(),
                             on_retry=self._status)
            await fc.start_offboard()
            self.identification.start_probe(self.clock.now())  # the tick flies it, then fits it
            self.set_phase(Phase.FLY)
            while True:
                t0 = time.perf_counter_ns()
                coordination.update(self.clock.now())
                if view.command == "land":
                    break
                await self.watch_offboard()
                self._costs.add_since("mission", t0)
                await asyncio.sleep(MISSION_PERIOD_S)
        except asyncio.CancelledError:
            raise
        except Exception:
            # Whatever failed (a refused takeoff, a mode change that never confirmed), a vehicle
            # that may be in the air is brought down rather than abandoned.
            log.exception("mission failed in phase %s; landing", view.phase.value)
            if fc.armed:
                await self.land()
            raise
        await self.land()

    async def _limit_setpoint_loss_timeout(self) -> None:
        """The autopilot stops a drone whose agent died within neighbours.silent_run_on_s: the
        contract the neighbours' silence rule rests on (docs/control.md, "Silent neighbours").
        Not met and not settable: the mission fails here, before anything arms."""
        limit_s = self.cfg.neighbours.silent_run_on_s
        enforce = self.cfg.fc.limit_setpoint_loss_timeout
        got = await self.fc.limit_setpoint_loss_timeout(limit_s, enforce=enforce)
        if got is None:
            log.warning("the %s profile has no setpoint-loss timeout to check", getattr(self.fc.profile, "name", "?"))
            return
        name, before, after = got
        if after != before:
            self._events("fc", f"{name} {before:g} -> {after:g} s (neighbours.silent_run_on_s {limit_s:g} s)")
            log.warning("set %s from %g s to %g s: a drone whose agent dies must stop within "
                        "neighbours.silent_run_on_s", name, before, after)
        elif after > limit_s:
            log.error("%s is %g s, longer than neighbours.silent_run_on_s (%g s), and fc.limit_setpoint_loss_timeout "
                      "is off: if this agent dies, its neighbours under-estimate where this drone can be",
                      name, after, limit_s)
        else:
            log.info("%s %g s: within neighbours.silent_run_on_s (%g s)", name, after, limit_s)

    async def _coordinated_start(self) -> None:
        """Wait (bounded) until every formation neighbour is alive, so the swarm leaves together."""
        timeout = self.cfg.mission.coordinated_start_timeout_s
        deadline = self.clock.now() + timeout
        while True:
            snap = self.bus.snapshot(self.clock.now())
            ready = [
                nb.drone_id
                for nb in snap.neighbours.values()
                if nb.status != "lost" and nb.state is not None and nb.drone_id in self.graph.neighbours
            ]
            missing = sorted(set(self.graph.neighbours) - set(ready))
            if not missing:
                return
            if self.clock.now() > deadline:
                log.warning("coordinated start: neighbours %s not seen after %.0f s; taking off anyway", missing, timeout)
                return
            await asyncio.sleep(MISSION_PERIOD_S)

    async def watch_offboard(self) -> None:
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
                    self._events("landing", "moving off another drone's landing spot")
                self.view.spot_override_ned_m_s = vel
                await asyncio.sleep(MISSION_PERIOD_S)
        finally:
            self.view.spot_override_ned_m_s = None

    async def land(self) -> None:
        """Land, and keep at it until the vehicle is down: a lost command must not leave it hovering."""
        if self.view.phase == Phase.FLY:
            await self._clear_landing_spot()
        self.set_phase(Phase.LANDING)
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
        self.set_phase(Phase.LANDED)

    async def safe_ending(self) -> None:
        """A stop requested in flight: the autopilot's hold or a landing, as `mission.on_signal` says."""
        phase = self.view.phase
        if phase in (Phase.TAKEOFF, Phase.FLY, Phase.HOLD, Phase.LANDING):
            if self.cfg.mission.on_signal == "hold":
                log.warning("stop requested in flight: autopilot hold (%s)", phase.value)
                try:
                    await self.fc.hold()
                except Exception:
                    log.exception("could not switch the autopilot to hold")
                self.set_phase(Phase.HOLD)
            else:
                log.warning("stop requested in flight: landing")
                await self.land()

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

    def set_phase(self, phase: Phase) -> None:
        if phase != self.view.phase:
            log.info("phase %s -> %s", self.view.phase.value, phase.value)
            self._events("phase", f"{self.view.phase.value} -> {phase.value}")
        self.view.phase = phase
        if self.notifier is not None:
            self.notifier.status(f"drone {self.id}: {phase.value}")
