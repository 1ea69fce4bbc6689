"""Deadline behaviour of the control loop, under a virtual clock: exact, in no wall time."""

from __future__ import annotations

import asyncio
import threading
import time

import numpy as np

from agent.runtime.clock import MonotonicClock, VirtualClock
from agent.runtime.control_step import StepInput, StepOutput, hold_output
from agent.runtime.loop import ControlLoop, TickPlan, inline_runner, thread_runner

PERIOD_S = 0.01


def _input(now: float) -> StepInput:
    z = np.zeros(3)
    return StepInput(now, z, z, np.zeros((20, 3)), np.empty((0, 3)), ())


class ScriptedHandler:
    """Compute 'takes' the scripted virtual time; records what was sent and when."""

    def __init__(self, clock: VirtualClock, durations_s: dict[int, float], default_s: float = 0.002) -> None:
        self.clock = clock
        self.durations_s = durations_s
        self.default_s = default_s
        self.calls = 0
        self.sent: list[tuple[float, str, np.ndarray]] = []
        self.tick_starts: list[float] = []
        self.fallback_fails = False

    def plan(self, now_s: float, lateness_s: float = 0.0) -> TickPlan:
        self.tick_starts.append(now_s)
        return TickPlan("control", _input(now_s))

    def compute(self, inp: StepInput) -> StepOutput:
        self.clock.advance(self.durations_s.get(self.calls, self.default_s))
        self.calls += 1
        out = hold_output()
        return StepOutput(np.array([1.0, 0.0, 0.0]), out.requested_vel_ned_m_s, np.zeros((20, 3)), "mpc", "solved", 10, False, None, 0.0, 0.0)

    def fallback(self, inp: StepInput) -> StepOutput:
        if self.fallback_fails:
            raise RuntimeError("no fallback either")
        return StepOutput(np.array([0.0, 0.5, 0.0]), np.zeros(3), np.zeros((20, 3)), "fallback", "late", 0, True,
                          None, 0.0, 0.0)

    def hold_output(self) -> StepOutput:
        return hold_output()

    def send(self, out: StepOutput, now_s: float) -> None:
        self.sent.append((now_s, out.source, out.command_vel_ned_m_s))

    def publish(self, out, now_s, tick) -> None:
        pass


async def _run_ticks(loop: ControlLoop, handler: ScriptedHandler, n: int) -> None:
    stop = asyncio.Event()

    async def stopper() -> None:
        while len(handler.tick_starts) < n:
            await asyncio.sleep(0)
        stop.set()

    await asyncio.gather(loop.run(stop), stopper())


def test_ticks_start_on_absolute_deadlines_without_drift() -> None:
    clock = VirtualClock(start_s=50.0)
    handler = ScriptedHandler(clock, {}, default_s=0.0037)
    loop = ControlLoop(handler, clock, PERIOD_S)  # inline, as the agent ships
    asyncio.run(_run_ticks(loop, handler, 500))
    starts = np.array(handler.tick_starts[:500])
    assert np.allclose(starts - 50.0, np.arange(500) * PERIOD_S, atol=1e-9)
    assert loop.stats.deadline_misses == 0 and loop.stats.skipped_ticks == 0
    assert all(source == "mpc" for _, source, _ in handler.sent)


def test_slow_tick_is_counted_falls_back_in_the_same_tick_and_causes_no_burst() -> None:
    clock = VirtualClock(start_s=0.0)
    handler = ScriptedHandler(clock, {3: 0.035})  # the 4th compute stalls for 3.5 periods
    loop = ControlLoop(handler, clock, PERIOD_S)  # inline, as the agent ships
    asyncio.run(_run_ticks(loop, handler, 10))
    # the late result is not sent: that tick sends the (filtered) fallback instead
    assert handler.sent[3][1] == "fallback"
    assert np.array_equal(handler.sent[3][2], [0.0, 0.5, 0.0])
    # the first tick after the stall starts 5 ms into its slot: its compute ends past the share
    # but inside the period, so its own answer is sent
    assert handler.sent[4][1] == "mpc"
    assert loop.late_computes == 1 and loop.late_results == 1
    assert loop.stats.deadline_misses == 1
    assert loop.stats.skipped_ticks == 2  # slots 4 and 5 passed during the stall
    starts = np.array(handler.tick_starts)
    # after the stall the next tick starts in slot 6 (late), then the schedule resumes: no burst
    assert abs(starts[4] - 0.065) < 1e-9
    assert np.allclose(starts[5:9], [0.07, 0.08, 0.09, 0.10])
    gaps = np.diff(starts[4:])
    assert np.all(gaps >= PERIOD_S / 2 - 1e-9)
    assert all(source == "mpc" for _, source, _ in handler.sent[5:])
    assert loop.stats.deadline_miss_ratio > 0


def test_compute_that_finishes_just_past_its_share_is_sent_not_replaced_by_a_fallback() -> None:
    """The answer exists and is for this tick's input: a fallback would only add work to a late tick."""
    clock = VirtualClock(start_s=0.0)
    handler = ScriptedHandler(clock, {2: 0.0065})  # on time for the tick, late for the compute share
    loop = ControlLoop(handler, clock, PERIOD_S)  # inline, as the agent ships
    asyncio.run(_run_ticks(loop, handler, 5))
    assert [s for _, s, _ in handler.sent[:4]] == ["mpc", "mpc", "mpc", "mpc"]
    assert np.array_equal(handler.sent[2][2], [1.0, 0.0, 0.0])
    assert abs(handler.sent[2][0] - (0.02 + 0.0065)) < 1e-9  # sent as soon as it was there
    assert loop.late_results == 1 and loop.late_computes == 0
    assert loop.stats.deadline_misses == 0


def test_the_same_ladder_through_a_runner_that_wraps_the_inline_compute() -> None:
    """inline_runner (a future around the inline compute, what test runners wrap) judges alike."""
    clock = VirtualClock(start_s=0.0)
    handler = ScriptedHandler(clock, {2: 0.0065, 3: 0.035})
    loop = ControlLoop(handler, clock, PERIOD_S, inline_runner)
    asyncio.run(_run_ticks(loop, handler, 6))
    assert [s for _, s, _ in handler.sent[:5]] == ["mpc", "mpc", "mpc", "fallback", "mpc"]
    assert loop.late_results == 2 and loop.late_computes == 1 and loop.stats.skipped_ticks == 2


class RaisingHandler(ScriptedHandler):
    def compute(self, inp: StepInput) -> StepOutput:
        n = self.calls
        out = super().compute(inp)
        if n == 1:
            raise RuntimeError("solver blew up")
        return out


def test_a_compute_that_raises_falls_back_in_the_same_tick() -> None:
    clock = VirtualClock(start_s=0.0)
    handler = RaisingHandler(clock, {})
    loop = ControlLoop(handler, clock, PERIOD_S)
    asyncio.run(_run_ticks(loop, handler, 4))
    assert [s for _, s, _ in handler.sent[:3]] == ["mpc", "fallback", "mpc"]
    assert loop.late_computes == 1 and loop.stats.deadline_misses == 0
    assert loop.worker_stuck_s(clock.now()) == 0.0  # inline: no worker to be stuck


def test_hold_when_even_the_fallback_fails() -> None:
    clock = VirtualClock(start_s=0.0)
    handler = ScriptedHandler(clock, {1: 0.02})
    handler.fallback_fails = True
    loop = ControlLoop(handler, clock, PERIOD_S)  # inline, as the agent ships
    asyncio.run(_run_ticks(loop, handler, 4))
    assert handler.sent[1][1] == "hold" and np.array_equal(handler.sent[1][2], np.zeros(3))


class BlockingHandler(ScriptedHandler):
    """Compute blocks the worker thread until released (a hung solver)."""

    def __init__(self, clock, release: threading.Event, block_on: int) -> None:
        super().__init__(clock, {})
        self.release = release
        self.block_on = block_on

    def compute(self, inp: StepInput) -> StepOutput:
        n = self.calls
        self.calls += 1
        if n == self.block_on:
            self.release.wait(5.0)
        return StepOutput(np.array([1.0, 0.0, 0.0]), np.zeros(3), np.zeros((20, 3)), "mpc", "solved", 1, False, None, 0.0, 0.0)


def test_hung_compute_holds_every_tick_while_other_tasks_keep_running() -> None:
    """Under a thread runner (not what the agent ships: its compute is bounded inline), a solver
    that hangs in its worker thread: each tick falls back; the event loop stays free."""

    async def scenario() -> tuple[list, int, ControlLoop]:
        release = threading.Event()
        handler = BlockingHandler(MonotonicClock(), release, block_on=5)
        run, shutdown = thread_runner()
        loop = ControlLoop(handler, MonotonicClock(), PERIOD_S, run)
        stop = asyncio.Event()
        beats = 0

        async def heartbeat() -> None:  # stands in for the FC heartbeat task on the same loop
            nonlocal beats
            while not stop.is_set():
                beats += 1
                await asyncio.sleep(0.02)

        stuck_seen: list[float] = []

        async def stall_then_release() -> None:
            await asyncio.sleep(0.6)
            stuck_seen.append(loop.worker_stuck_s(time.monotonic()))
            release.set()
            await asyncio.sleep(0.2)
            stop.set()

        t0 = time.monotonic()
        await asyncio.gather(loop.run(stop), heartbeat(), stall_then_release())
        shutdown()
        assert time.monotonic() - t0 < 3.0
        # the hang is visible to whoever feeds the systemd watchdog, and clears afterwards
        assert stuck_seen and stuck_seen[0] > 0.4
        assert loop.worker_stuck_s(time.monotonic()) == 0.0
        return handler.sent, beats, loop

    sent, beats, loop = asyncio.run(scenario())
    sources = [s for _, s, _ in sent]
    # before the stall the worker answers (on a loaded machine a tick may already fall back);
    # during it: the in-tick fallback, never the stale command, never a hold
    assert "mpc" in sources[:5] and "hold" not in sources
    held = sources[5:]
    assert held.count("fallback") >= 20
    first_after = next(i for i, s in enumerate(held) if s == "mpc")
    assert all(s == "fallback" for s in held[:first_after])
    # the heartbeat stand-in kept ticking at roughly its 50 Hz while the solver hung for 0.6 s
    assert beats >= 15
    assert loop.stats.fallbacks["fallback"] >= 20 and loop.late_computes >= 20
