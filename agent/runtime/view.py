"""What the agent's parts share: the mission's view of the flight, and the flight log's event sink.

All of it lives on the event-loop thread (the tick, the mission and the health task are tasks
on one loop), so plain attributes are enough.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from agent.runtime.control_step import StepOutput
from agent.runtime.mission import Phase
from agent.runtime.reference import FormationReference

#: `events(kind, text)`: a line in the flight log's event channel (a no-op without a flight log).
EventSink = Callable[[str, str], None]


@dataclass
class SharedView:
    """What the mission task, the health task and the tick share."""

    phase: Phase = Phase.CONNECT
    reference: FormationReference | None = None
    mission_step: int = -1
    command: str = "wait"
    coordinator_seen: bool = False
    alive: frozenset[int] | None = None  # None: not judged yet
    lambda_2: float = math.nan
    graph_split: bool = False
    last_output: StepOutput | None = None
    #: While moving off another drone's landing spot: the velocity the tick requests instead.
    spot_override_ned_m_s: np.ndarray | None = None
    #: The radio watch's: own state published every publish_divisor x this ticks (1: at the
    #: configured rate; more while the interface refuses sends, agent.runtime.radio_watch).
    publish_slowdown: int = 1


def flightlog_events(flightlog: Any) -> EventSink:
    """The event sink writing to `flightlog` (None: events go nowhere)."""
    if flightlog is None:
        return lambda kind, text: None
    return lambda kind, text: flightlog.log_event(time.time_ns(), kind, text)
