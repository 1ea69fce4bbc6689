"""After each tick: the process counters, the systemd watchdog, and the flight log's row."""

from __future__ import annotations

import time
from typing import Any, Callable

import numpy as np

from agent.runtime.mission import Phase
from agent.runtime.neighbours import neighbour_log_rows
from agent.runtime.reference import FormationGeometry
from agent.runtime.stats import LoopStats, TickTiming
from agent.runtime.view import SharedView

#: A thread runner's compute running this long past a deadline counts as hung for the systemd
#: watchdog (inline, a hung compute stops the loop, and with it the watchdog's feed).
WORKER_STUCK_S = 0.5


#: The process counters (CPU time, bus and link totals) are noted one tick in this many, and at
#: the first tick in and out of flight: their rates are over a window of thousands of ticks, so a
#: note a tick only cost a CPU-clock syscall and a dict a tick.
COUNTER_EVERY_TICKS = 10


class TickRecorder:
    """`ControlLoop`'s on_tick hook. The flight log takes one tick in `logging.mcap_every_ticks`
    and every tick that shows something going on (a fallback or hold, a missed deadline, an
    active safety constraint other than speed); the loop figures count every tick."""

    def __init__(self, cfg: Any, fc: Any, bus: Any, *, view: SharedView, geometry: FormationGeometry,
                 stats: LoopStats, last_neighbours: Callable[[], Any], worker_stuck_s: Callable[[float], float],
                 now: Callable[[], float], flightlog: Any = None, watchdog: Any = None, origin: Any = None) -> None:
        self.id = cfg.drone_id
        self.period_s = 1.0 / cfg.control.rate_hz
        self.mcap_every_ticks = cfg.logging.mcap_every_ticks
        self.fc = fc
        self.bus = bus
        self.view = view
        self.geometry = geometry
        self.stats = stats
        self._last_neighbours = last_neighbours
        self._worker_stuck_s = worker_stuck_s
        self._now = now
        self.flightlog = flightlog
        self.watchdog = watchdog
        self.origin = origin
        self._noted_in_flight: bool | None = None

    def __call__(self, timing: TickTiming, source: str) -> None:
        now = self._now()
        in_flight = source != "off"
        if timing.index % COUNTER_EVERY_TICKS == 0 or in_flight != self._noted_in_flight:
            self._noted_in_flight = in_flight
            link = getattr(self.fc, "link", None)
            if link is not None:
                # reception polled by the tick's own-state read is already inside `plan`
                polled_s = getattr(link, "rx_polled_cost_s", 0.0)
                self.stats.costs.s["link_rx"] = link.rx_cost_s - polled_s
                self.stats.costs.s["link_rx_polled"] = polled_s
            msgs, nbytes = self.bus.received()
            self.stats.record_counters(time.monotonic(), in_flight, cpu_s=time.process_time(),
                                       bus_rx_messages=msgs, bus_rx_bytes=nbytes)
        if self.watchdog is not None:
            # a tick that only fell back because a thread runner's compute is hung is on time, but the loop
            # is not doing its job: let systemd's watchdog see it (a restart may recover it)
            stuck = self._worker_stuck_s(now) > WORKER_STUCK_S
            self.watchdog.tick(timing, healthy=not timing.deadline_missed and not stuck)
        if self.flightlog is not None and self.view.phase not in (Phase.CONNECT,) and self._worth_logging(
            timing, source
        ):
            own = self.fc.state()
            if own is not None:
                self.flightlog.log_step(
                    time.time_ns(), own, self.view.last_output if source != "off" else None, self.view,
                    timing=timing, period_s=self.period_s, deadline_misses_total=self.stats.deadline_misses,
                    neighbours=neighbour_log_rows(self._last_neighbours().values()), origin=self.origin,
                    formation_error_m=self._formation_error_m(own, now),
                )

    def _worth_logging(self, timing: TickTiming, source: str) -> bool:
        if timing.index % self.mcap_every_ticks == 0 or timing.deadline_missed:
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
