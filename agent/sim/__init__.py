"""`swarm-sim`: fly a SITL swarm (K mock vehicles or external autopilots + K agents) with one command.

`run_sim(SimOptions(...)) -> Summary` is the programmatic entry point (tests use it);
`main()` is the console script. See docs/sim.md. Imports are lazy so that
`agent.sim.ports` / `agent.sim.processes` stay cheap (no zenoh, no matplotlib).
"""

from __future__ import annotations

from typing import Any

__all__ = ["SimOptions", "Summary", "main", "run_sim"]


def __getattr__(name: str) -> Any:
    if name in ("SimOptions", "main", "run_sim"):
        from agent.sim import launcher

        return getattr(launcher, name)
    if name == "Summary":
        from agent.sim.runreport import Summary

        return Summary
    raise AttributeError(name)
