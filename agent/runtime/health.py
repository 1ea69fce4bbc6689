"""The 1 Hz health task: identification, the neighbourhood's subscriptions, the health message, systemd STATUS."""

from __future__ import annotations

import asyncio
import logging
import math
import time
from typing import Any

from agent.runtime.clock import Clock
from agent.runtime.identification import Identification
from agent.runtime.neighbours import Neighbourhood
from agent.runtime.radio_watch import RadioWatch, bus_radio_counters
from agent.runtime.stats import LoopStats
from agent.runtime.swarm_graph import SwarmGraph, heard_reports
from agent.runtime.view import EventSink, SharedView
from agent.wire import HealthMsg, WirePhase

log = logging.getLogger(__name__)

HEALTH_PERIOD_S = 1.0


class HealthTask:
    def __init__(self, cfg: Any, fc: Any, bus: Any, clock: Clock, *, view: SharedView, stats: LoopStats,
                 neighbourhood: Neighbourhood, identification: Identification, notifier: Any = None,
                 graph: SwarmGraph | None = None, events: EventSink = lambda kind, text: None) -> None:
        self.id = cfg.drone_id
        self.period_s = 1.0 / cfg.control.rate_hz
        self.fc = fc
        self.bus = bus
        self.clock = clock
        self.view = view
        self.stats = stats
        self.neighbourhood = neighbourhood
        self.identification = identification
        self.notifier = notifier
        self.graph = graph
        self.radio = RadioWatch(cfg.control.rate_hz / cfg.control.publish_divisor, stats, events, view)

    async def run(self) -> None:
        while True:
            await asyncio.sleep(HEALTH_PERIOD_S)
            t0 = time.perf_counter_ns()
            self.once()
            self.stats.costs.add_since("health", t0)

    def once(self) -> None:
        """One health period's work; a failure in one part does not stop the others."""
        try:
            self.identification.identify(self.clock.now(), self.view.phase)
        except Exception:
            log.exception("vehicle response identification failed")
        stats = self.stats
        own = self.fc.state()
        self.neighbourhood.update(self.view.reference, own)
        if self.graph is not None:  # whom the others hear: the next tick certifies the graph with it
            self.graph.note_reports(heard_reports(self.bus.latest_health(), self.clock.now()))
        try:
            self.radio.note(bus_radio_counters(self.bus, self.clock.now()))
        except Exception:
            log.exception("radio watch failed")
        try:
            self.bus.publish_health(self._message(own))
        except Exception:
            log.exception("health publication failed")
        if self.notifier is not None:
            self.notifier.status(
                f"drone {self.id}: {self.view.phase.value}, fc {'up' if self.fc.link_up else 'DOWN'}, "
                f"{len(self.view.alive or ())} neighbours, miss {stats.deadline_miss_ratio:.2%}"
            )

    def _message(self, own: Any) -> HealthMsg:
        stats, view = self.stats, self.view
        return HealthMsg(
            sender_id=self.id,
            seq=0,
            stamp_s=self.clock.now(),
            tick_rate_hz=1.0 / self.period_s,
            deadline_miss_ratio=min(1.0, stats.deadline_miss_ratio),
            tick_p99_ms=stats.compute_s.percentile(99) * 1e3,
            neighbours_fresh=len(view.alive or ()),
            lambda_2=view.lambda_2 if math.isfinite(view.lambda_2) else 0.0,
            fc_link_up=bool(self.fc.link_up),
            armed=bool(self.fc.armed),
            mission_phase=int(WirePhase[view.phase.name]),
            skipped_ticks=stats.skipped_ticks,
            mpc_fallbacks=stats.fallbacks.get("shifted", 0) + stats.fallbacks.get("consensus", 0),
            pos_ned_m=tuple(float(x) for x in own.pos_ned_m) if own is not None else (0.0, 0.0, 0.0),
            vel_ned_m_s=tuple(float(x) for x in own.vel_ned_m_s) if own is not None else (0.0, 0.0, 0.0),
            heard_ids=tuple(sorted(view.alive or ())),
        )
