"""The FC heartbeat keeps its 1 Hz while the control compute is stalled (real UDP, real link)."""

from __future__ import annotations

import asyncio
import socket
import threading
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agent.fc.client import FlightController
from agent.runtime.clock import MonotonicClock
from agent.runtime.control_step import StepInput, StepOutput, hold_output
from agent.runtime.loop import ControlLoop, TickPlan, thread_runner


class StalledSolver:
    """Every compute blocks its worker thread for `stall_s` (a hung solver)."""

    def __init__(self, stall_s: float) -> None:
        self.stall_s = stall_s
        self.sources: list[str] = []

    def plan(self, now_s: float, lateness_s: float = 0.0) -> TickPlan:
        z = np.zeros(3)
        return TickPlan("control", StepInput(now_s, z, z, np.zeros((20, 3)), np.empty((0, 3)), ()))

    def compute(self, inp: StepInput) -> StepOutput:
        time.sleep(self.stall_s)
        return StepOutput(np.ones(3), np.ones(3), np.zeros((20, 3)), "mpc", "solved", 1, False, None, 0.0, 0.0)

    def fallback(self, inp: StepInput) -> StepOutput:
        return StepOutput(np.zeros(3), np.ones(3), np.zeros((20, 3)), "consensus", "late", 0, True, None, 0.0, 0.0)

    def hold_output(self) -> StepOutput:
        return hold_output()

    def send(self, out: StepOutput, now_s: float) -> None:
        self.sources.append(out.source)

    def publish(self, out, now_s, tick) -> None:
        pass


@pytest.mark.timeout(60)
def test_heartbeat_keeps_1_hz_while_the_mpc_is_stalled() -> None:
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    gcs.settimeout(0.2)
    port = gcs.getsockname()[1]
    beats: list[float] = []
    stop_rx = threading.Event()

    def receive() -> None:
        mav = mavlink.MAVLink(None)
        while not stop_rx.is_set():
            try:
                data = gcs.recv(4096)
            except socket.timeout:
                continue
            for msg in mav.parse_buffer(data) or []:
                if msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 191:
                    beats.append(time.monotonic())

    rx = threading.Thread(target=receive, daemon=True)
    rx.start()

    async def scenario() -> list[str]:
        fc = FlightController(f"udpout:127.0.0.1:{port}")
        await fc.start()
        handler = StalledSolver(stall_s=4.5)
        run, shutdown = thread_runner()
        loop = ControlLoop(handler, MonotonicClock(), 0.01, run)
        stop = asyncio.Event()
        task = asyncio.create_task(loop.run(stop))
        await asyncio.sleep(4.2)
        stop.set()
        await task
        shutdown()
        await fc.close()
        return handler.sources

    t0 = time.monotonic()
    sources = asyncio.run(scenario())
    stop_rx.set()
    rx.join(2)
    gcs.close()
    during = [b for b in beats if b > t0 + 0.5]
    assert len(during) >= 3, beats
    # A heartbeat held up by the 4.5 s stall would leave a gap of 4 s or more. The suite runs this
    # beside the real-autopilot tests, whose simulators and agents run real time: a gap of 1.88 s
    # was seen from that alone (this process not scheduled), so the bound is the period plus 1.5 s.
    assert max(np.diff(during)) < 2.5, np.diff(during)
    # and no stale command went out while the solver hung: only the in-tick fallback
    assert sources and set(sources) == {"consensus"}
