"""This drone's part in traffic: is it jammed on its goal, and must it give way (agent.control.traffic)."""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np

from agent.control.traffic import JamConfig, JamDetector, Peer, give_way
from agent.runtime.models import avoid_radius_m, give_way_band_d_m
from agent.runtime.view import EventSink
from agent.wire import StateFlag

log = logging.getLogger(__name__)


class TrafficRole:
    """Judges this drone's jam on its goal (published as StateFlag.JAMMED with the goal), and
    while it stands in the path of a jammed drone that outranks it, holds a point above (or
    beside) that path instead of its reference."""

    def __init__(self, cfg: Any, events: EventSink) -> None:
        self._id = cfg.drone_id
        t = cfg.traffic
        self._avoid_radius_m = avoid_radius_m(cfg)
        self.jam = JamDetector(JamConfig(t.jam_after_s, t.jam_distance_m, t.jam_progress_m,
                                         release_m=2.0 * self._avoid_radius_m))
        self._width_m = self._avoid_radius_m + t.give_way_clearance_m
        self._band_d_m = give_way_band_d_m(cfg.safety)
        self._events = events
        #: The goal published with the state (the reference's first point), None outside flight.
        self.goal: tuple[float, float, float] | None = None
        self._giving_way_to: int | None = None

    @property
    def jammed(self) -> bool:
        return self.jam.jammed

    def off(self) -> None:
        """Outside flight: jams are judged in flight only, and no goal is published."""
        if self.jam.jammed or self.goal is not None:
            self.jam.reset()
            self.goal = None

    def reference(self, now_s: float, own_pos: np.ndarray, reference: np.ndarray, views: Any) -> np.ndarray:
        """The reference to fly this tick: `reference` (H, 3), or a give-way point held over the
        horizon. `views`: the bus snapshot's neighbour views."""
        goal = reference[0]
        self.goal = (float(goal[0]), float(goal[1]), float(goal[2]))
        jammed_peers = [
            Peer(nb.drone_id, nb.state.pos_ned_m, nb.state.goal(), True)
            for nb in views
            if nb.state is not None and nb.status != "lost" and nb.state.flags & StateFlag.JAMMED
        ]
        gw = None
        if jammed_peers:
            gw = give_way(self._id, self.jam.jammed, own_pos, jammed_peers, self._avoid_radius_m,
                          self._width_m, self.goal, self._band_d_m)
        to = gw.to_id if gw is not None else None
        if to != self._giving_way_to:
            text = f"giving way to drone {to}" if to is not None else f"done giving way to drone {self._giving_way_to}"
            log.info("traffic: %s", text)
            self._events("traffic", text)
            self._giving_way_to = to
        if gw is not None:
            # Away from its goal on purpose: not a jam. The detector starts over afterwards.
            self.jam.reset()
            return np.repeat(np.asarray(gw.target_ned_m, dtype=float)[None, :], reference.shape[0], axis=0)
        was = self.jam.jammed
        if self.jam.update(now_s, own_pos, self.goal) != was:
            text = (f"jammed {math.dist(own_pos, self.goal):.1f} m from the goal" if not was
                    else f"jam over, {math.dist(own_pos, self.goal):.1f} m from the goal")
            log.info("traffic: %s", text)
            self._events("traffic", text)
        return reference
