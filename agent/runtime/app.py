"""One drone's agent: builds its parts from the config and runs them as tasks on one event loop.

  * the control loop (agent.runtime.loop) running the tick pipeline (agent.runtime.tick: plan,
    compute, send, publish), with the tick recorder (agent.runtime.tick_record) after each tick;
  * the mission task (agent.runtime.mission_task: connect, wait ready, coordinated start, take
    off, fly, land), which follows the coordinator or the local mission (agent.runtime.coordination);
  * the health task at 1 Hz (agent.runtime.health: identification, subscriptions, health, STATUS);
  * the flight controller's own heartbeat / reception tasks (inside `FlightController`).

None of them can stop another. They share the `SharedView` (agent.runtime.view).
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import os
import time
from pathlib import Path
from typing import Any

from agent.runtime.clock import Clock
from agent.runtime.coordination import Coordination
from agent.runtime.health import HealthTask
from agent.runtime.identification import Identification
from agent.runtime.loop import ControlLoop, Runner
from agent.runtime.mission import initial_reference
from agent.runtime.mission_task import MissionTask
from agent.runtime.models import build_control_step, response_prior
from agent.runtime.neighbours import Neighbourhood
from agent.runtime.reference import FormationGeometry
from agent.runtime.stats import LoopStats
from agent.runtime.swarm_graph import SwarmGraph, build_adjacency
from agent.runtime.tick import TickPipeline
from agent.runtime.tick_record import TickRecorder
from agent.runtime.vehicle_response import ResponseModel
from agent.runtime.view import SharedView, flightlog_events

__all__ = ["Agent", "build_adjacency"]  # build_adjacency: the launcher and the CLI import it from here

log = logging.getLogger(__name__)


class Agent:
    def __init__(
        self,
        cfg: Any,
        fc: Any,
        bus: Any,
        clock: Clock,
        runner: Runner | None = None,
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
        self.stats_path = stats_path
        self.period_s = 1.0 / cfg.control.rate_hz
        events = flightlog_events(flightlog)
        self.graph = SwarmGraph.from_config(cfg)
        self.geometry = FormationGeometry(self.graph.ids)
        self.view = SharedView(reference=initial_reference(cfg.formation))
        # The vehicle model: the configured profile's prior (PX4's while the profile is "auto" and
        # the autopilot has not said which it is), then what this drone measures of itself.
        prior, source = response_prior(cfg, cfg.fc.profile if cfg.fc.profile != "auto" else "px4")
        self.response_model = ResponseModel(prior, identify=cfg.response.identify, source=source,
                                            slower_only=not cfg.response.adopt_faster)
        self.identification = Identification(cfg, fc, self.response_model, events)
        self.step = build_control_step(cfg, len(self.graph.neighbours), clock, prior, drone_id=self.id)
        self.stats = LoopStats()
        self.neighbourhood = Neighbourhood(cfg, self.geometry, self.graph, bus)
        self.coordination = Coordination(cfg, fc, bus, self.view, self.neighbourhood, events)
        self.tick = TickPipeline(cfg, fc, bus, clock, view=self.view, graph=self.graph, geometry=self.geometry,
                                 step=self.step, response_model=self.response_model,
                                 identification=self.identification, stats=self.stats, events=events)
        self.loop = ControlLoop(self.tick, clock, self.period_s, runner, self.stats, on_tick=self._on_tick)
        self.recorder = TickRecorder(cfg, fc, bus, view=self.view, geometry=self.geometry, stats=self.stats,
                                     last_neighbours=lambda: self.tick.last_neighbours,
                                     worker_stuck_s=self.loop.worker_stuck_s, now=clock.now,
                                     flightlog=flightlog, watchdog=watchdog, origin=origin)
        self.mission = MissionTask(cfg, fc, bus, clock, view=self.view, graph=self.graph,
                                   coordination=self.coordination, response_model=self.response_model,
                                   identification=self.identification, events=events, costs=self.stats.costs,
                                   notifier=notifier)
        self.health = HealthTask(cfg, fc, bus, clock, view=self.view, stats=self.stats,
                                 neighbourhood=self.neighbourhood, identification=self.identification,
                                 notifier=notifier, graph=self.graph, events=events)
        self.neighbourhood.update(self.view.reference)
        self.graph.certify_configured(self.view)
        self._stop = asyncio.Event()
        self._loop_stop = asyncio.Event()

    def _on_tick(self, timing: Any, source: str) -> None:
        t0 = time.perf_counter_ns()
        self.recorder(timing, source)
        self.stats.costs.add_since("record", t0)

    # --- lifecycle -------------------------------------------------------------------------
    def request_stop(self) -> None:
        self._stop.set()

    async def run(self) -> int:
        """Fly until the mission ends or a stop is requested; then the configured safe ending."""
        await self.fc.start()
        loop_task = asyncio.create_task(self.loop.run(self._loop_stop), name="control loop")
        health_task = asyncio.create_task(self.health.run(), name="health")
        mission_task = asyncio.create_task(self.mission.run(), name="mission")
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
                await self.mission.safe_ending()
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

    def write_stats(self) -> None:
        if self.stats_path is None:
            return
        summary = self.stats.summary()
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
                "bus_traffic": self.bus.traffic() if hasattr(self.bus, "traffic") else None,
            }
        )
        self.stats_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.stats_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(summary, indent=2, default=str))
        os.replace(tmp, self.stats_path)
