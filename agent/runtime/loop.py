"""The fixed-rate control loop: absolute deadlines, the compute inline, hold on any gap.

Per tick: plan (the input), compute, send, publish, record, all on the event-loop thread.
A tick that solves the MPC (TickPlan.solve) runs the handler's `compute` (MPC + filter); the
ticks between solves run its `between` (the latest plan's command through the safety filter).
No thread hand-off: OSQP and the filter hold the GIL, so a worker bought no concurrency, and
the hand-off (a future, a thread wake-up, a GIL handover at the next GIL-releasing call) cost
1-3.7 points of a core at 100 Hz (docs/bench.md "bench/io_floor.py").

What bounds the compute instead of a worker that can be abandoned at its deadline:
  * the MPC: OSQP's own wall-clock limit (`control.mpc_time_limit_s`, 3 ms shipped, checked in
    its iterations) and `max_iter`; a solve that hits either returns its best iterate and the
    step's ladder judges it;
  * the safety filter: an exact incremental solve over a few half-spaces (agent.control.
    _active_set: no iteration tolerance, no factorisation), its work bounded by its rows (the
    speed polytope and the few neighbours), so it ends in tens of microseconds;
  * the glue: no waits, no I/O, no loops over anything but the few neighbours.
Only rebuilding the MPC for a new vehicle model (an OSQP setup, about 7 ms of CPU on the
2-core bench machine, a handful of times a flight) is not bounded by the time limit: that tick
may end past its period and fall back, and the slot after it may be skipped.

The fallback ladder, judged on the clock after the compute:
  * a compute that returns inside its share of the period (COMPUTE_SHARE) is sent;
  * one seen past its share but inside the period is sent too (it answers this tick's input,
    and computing a fallback would only add work to a tick that is already late);
  * one that returns past the period is thrown away, never sent: the tick falls back, on the
    same thread, to the previous plan shifted to now, else the consensus law, through the
    safety filter (a fresh, filtered command, so the reciprocal avoidance never stops);
  * a compute that raises falls back the same way;
  * only when even the fallback cannot run (no own state, or it raises) does the tick send
    hold (zero velocity).
A compute that overran takes the time of the slots it covered: the schedule skips them (no
catch-up burst), and agent.runtime.overload_watch sees the gap and caps the speed or holds. A
compute hung for good stops the event loop, so the systemd watchdog (fed per tick) is not fed
and restarts the agent, and the autopilot's own setpoint timeout stops the vehicle.

A thread runner (`thread_runner`) is still injectable: it runs the compute in one worker, so a
compute that could hang is abandoned at its share and the event loop stays free
(`worker_stuck_s` tells the watchdog). bench/io_floor.py `--runner thread` compares the two.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
from dataclasses import dataclass
from typing import Callable, Protocol

from agent.runtime.clock import Clock, DeadlineExceeded
from agent.runtime.control_step import StepInput, StepOutput
from agent.runtime.schedule import DeadlineSchedule, TickSlot
from agent.runtime.stats import LoopStats, TickTiming
from agent.threads import name_os_thread

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class TickPlan:
    """What the handler wants this tick: 'off' (send nothing), 'hold' or 'control' (with input).
    A control tick either solves (`solve`: the handler's `compute`) or is one between solves
    (the handler's `between`)."""

    mode: str
    inp: StepInput | None = None
    solve: bool = True


class TickHandler(Protocol):
    def plan(self, now_s: float, lateness_s: float) -> TickPlan:
        """This tick's input; `lateness_s`: how late the tick started against its slot."""

    def compute(self, inp: StepInput) -> StepOutput: ...

    def fallback(self, inp: StepInput) -> StepOutput: ...

    def between(self, inp: StepInput) -> StepOutput:
        """A tick between solves (TickPlan.solve False): inline, bounded, filtered."""

    def hold_output(self) -> StepOutput: ...

    def send(self, out: StepOutput, now_s: float) -> None: ...

    def publish(self, out: StepOutput | None, now_s: float, tick: int) -> None: ...


#: Share of the period the compute gets (the rest: fallback, send, publish). Inline, a compute
#: past it is still sent if the period has not ended; a thread runner's is abandoned at it.
COMPUTE_SHARE = 0.6

Runner = Callable[[Callable[[StepInput], StepOutput], StepInput], "concurrent.futures.Future[StepOutput]"]


def thread_runner() -> tuple[Runner, Callable[[], None]]:
    """A one-thread executor for the compute stage, and its shutdown (not what the agent ships:
    see the module docstring)."""
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="control",
                                                 initializer=name_os_thread, initargs=("control",))
    return pool.submit, lambda: pool.shutdown(wait=False, cancel_futures=True)


def inline_runner(fn: Callable[[StepInput], StepOutput], inp: StepInput) -> concurrent.futures.Future[StepOutput]:
    """Runs the compute synchronously behind a future: the inline semantics through the runner
    interface (a test runner that wraps it). ControlLoop's own inline path (runner None) has no
    future."""
    fut: concurrent.futures.Future[StepOutput] = concurrent.futures.Future()
    try:
        fut.set_result(fn(inp))
    except Exception as exc:  # surfaced to the loop like a worker-thread failure
        fut.set_exception(exc)
    return fut


class ControlLoop:
    def __init__(
        self,
        handler: TickHandler,
        clock: Clock,
        period_s: float,
        runner: Runner | None = None,
        stats: LoopStats | None = None,
        on_tick: Callable[[TickTiming, str], None] | None = None,
    ) -> None:
        self._handler = handler
        self._clock = clock
        self._period_s = period_s
        self._runner = runner
        self.stats = stats or LoopStats()
        self._on_tick = on_tick
        self._busy: concurrent.futures.Future[StepOutput] | None = None
        self._busy_since_s: float | None = None
        self.schedule: DeadlineSchedule | None = None
        self.late_computes = 0
        #: Computes that finished past their share of the period and were still sent.
        self.late_results = 0

    def worker_stuck_s(self, now_s: float) -> float:
        """How long the compute worker has been running past a deadline (0 if it is not)."""
        if self._busy is None or self._busy.done() or self._busy_since_s is None:
            return 0.0
        return now_s - self._busy_since_s

    async def run(self, stop: asyncio.Event) -> None:
        self.schedule = DeadlineSchedule(self._period_s, self._clock.now())
        while not stop.is_set():
            slot = self.schedule.next_slot(self._clock.now())
            self.stats.skipped_ticks = self.schedule.skipped
            await self._clock.sleep_until(slot.start_s)
            if stop.is_set():
                break
            await self.run_tick(slot)

    async def run_tick(self, slot: TickSlot) -> None:
        clock, handler = self._clock, self._handler
        start = clock.now()
        plan = handler.plan(start, start - slot.start_s)
        t_snap = clock.now()
        out: StepOutput | None = None
        source = plan.mode
        if plan.mode == "control" and plan.inp is not None:
            out = self._compute(plan.inp, slot) if plan.solve else self._between(plan.inp, slot)
            source = out.source
        elif plan.mode in ("control", "hold"):
            out = handler.hold_output()
            source = "hold"
        t_comp = clock.now()
        if out is not None:
            try:
                handler.send(out, t_comp)
            except Exception:  # a send failure must not end the loop; the FC failsafe covers us
                log.exception("sending the setpoint failed")
        t_send = clock.now()
        try:
            handler.publish(out, t_send, slot.index)
        except Exception:
            log.exception("publishing state failed")
        end = clock.now()
        mpc_s = out.mpc_s if out is not None else 0.0
        filter_s = out.filter_s if out is not None else 0.0
        timing = TickTiming(
            index=slot.index,
            lateness_s=start - slot.start_s,
            compute_s=end - start,
            stages_s=(t_snap - start, mpc_s, filter_s, t_send - t_comp, end - t_send),
            deadline_missed=end > slot.deadline_s,
        )
        if timing.deadline_missed:
            log.debug("tick %d missed its deadline by %.2f ms", slot.index, (end - slot.deadline_s) * 1e3)
        self.stats.record(timing, source)
        if self._on_tick is not None:
            self._on_tick(timing, source)

    def _compute(self, inp: StepInput, slot: TickSlot) -> StepOutput:
        """The solve, inline (runner None, what the agent ships) or in the runner; fall back in
        this tick if it fails, ends past the period, or (runner) is busy or past its share."""
        if self._runner is None:
            try:
                out = self._handler.compute(inp)
            except Exception:
                log.exception("tick %d: control compute failed", slot.index)
                return self._fallback(inp, slot, "compute failed")
            return self._judge(out, inp, slot)
        if self._busy is not None and not self._busy.done():
            return self._fallback(inp, slot, "worker still busy")
        self._busy = None
        self._busy_since_s = None
        fut = self._runner(self._handler.compute, inp)
        compute_deadline = slot.start_s + COMPUTE_SHARE * self._period_s
        try:
            out = self._clock.result_by(fut, compute_deadline)
        except DeadlineExceeded:
            self._busy = fut
            self._busy_since_s = slot.start_s
            return self._fallback(inp, slot, "compute still running at its deadline")
        except Exception:
            log.exception("tick %d: control compute failed", slot.index)
            return self._fallback(inp, slot, "compute failed")
        return self._judge(out, inp, slot)

    def _judge(self, out: StepOutput, inp: StepInput, slot: TickSlot) -> StepOutput:
        """A compute's answer, seen now: sent, unless the period has ended (then the fallback)."""
        now = self._clock.now()
        compute_deadline = slot.start_s + COMPUTE_SHARE * self._period_s
        if now > slot.deadline_s:
            return self._fallback(inp, slot, "compute finished past the tick's deadline")
        if now > compute_deadline:
            # Done inside the period, but seen past the compute share (this thread was
            # preempted, or the compute overran a little). The answer is for this tick's input,
            # the input a fallback would use, and it is better than a fallback; computing one
            # would only add work to a tick that is already late, the feedback that turns a
            # busy machine into an overloaded one.
            self.late_results += 1
        return out

    def _between(self, inp: StepInput, slot: TickSlot) -> StepOutput:
        """A tick between solves. While a thread runner's late solve still runs (it shares the
        step's filter and command memory), the fallback instead."""
        if self._busy is not None and not self._busy.done():
            return self._fallback(inp, slot, "worker still busy")
        try:
            return self._handler.between(inp)
        except Exception:
            log.exception("tick %d: the command between solves failed", slot.index)
            return self._fallback(inp, slot, "between failed")

    def _fallback(self, inp: StepInput, slot: TickSlot, why: str) -> StepOutput:
        self.late_computes += 1
        log.debug("tick %d: %s; falling back", slot.index, why)
        try:
            return self._handler.fallback(inp)
        except Exception:
            log.exception("tick %d: fallback failed; holding", slot.index)
            return self._handler.hold_output()
