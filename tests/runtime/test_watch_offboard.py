"""Taking the vehicle back from the autopilot's failsafe, but never from a pilot."""

from __future__ import annotations

import asyncio
from pathlib import Path
from types import SimpleNamespace

from agent.config import config_for_drone, load_config
from agent.fc import profiles as pf
from agent.runtime.app import Agent
from agent.runtime.clock import VirtualClock

REPO = Path(__file__).resolve().parents[2]


class Fc:
    def __init__(self, mode: str, last_loss_s: float | None) -> None:
        self.profile = pf.PX4
        self.link_up = True
        self.armed = True
        self.mode = mode
        self.link = SimpleNamespace(last_loss_s=last_loss_s)
        self.offboard_starts = 0

    async def start_offboard(self) -> None:
        self.offboard_starts += 1
        self.mode = "OFFBOARD"


def _agent(fc: Fc, clock: VirtualClock) -> Agent:
    cfg = config_for_drone(load_config(REPO / "config" / "swarm.yaml"), 1)
    return Agent(cfg, fc, SimpleNamespace(subscribe_neighbours=lambda ids: None), clock, runner=None)


def test_failsafe_modes_are_taken_back_after_our_link_loss_a_pilots_choice_is_not(caplog) -> None:
    clock = VirtualClock(start_s=100.0)
    # PX4's offboard-loss failsafe (Position mode) right after our FC link dropped: ours to undo
    fc = Fc("POSCTL", last_loss_s=95.0)
    asyncio.run(_agent(fc, clock).mission.watch_offboard())
    assert fc.offboard_starts == 1
    # the same mode with no link loss, or a long time after one: a pilot chose it
    for last_loss in (None, 10.0):
        fc = Fc("POSCTL", last_loss_s=last_loss)
        agent = _agent(fc, clock)
        with caplog.at_level("ERROR"):
            asyncio.run(agent.mission.watch_offboard())
            asyncio.run(agent.mission.watch_offboard())
        assert fc.offboard_starts == 0
        assert sum("a pilot or ground station has the vehicle" in r.getMessage() for r in caplog.records) >= 1
        caplog.clear()
    # the stack's hold mode is always the failsafe's
    fc = Fc("AUTO.LOITER", last_loss_s=None)
    asyncio.run(_agent(fc, clock).mission.watch_offboard())
    assert fc.offboard_starts == 1
