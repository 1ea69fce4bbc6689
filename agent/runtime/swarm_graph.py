"""The configured neighbour graph of the swarm, and its certificate over the drones one agent sees."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping

import numpy as np

from agent.control import graph as graphs
from agent.control.formation import formation_slots

log = logging.getLogger(__name__)

#: Another drone's report of whom it hears counts for three of its 1 Hz health periods.
REPORT_MAX_AGE_S = 3.0


def build_adjacency(cfg: Any) -> np.ndarray:
    """The configured neighbour graph over the swarm's ids (index = position in sorted ids)."""
    ids = sorted(cfg.swarm.ids)
    n = len(ids)
    kind = cfg.graph.kind
    if kind == "ring":
        return graphs.ring(n)
    if kind == "path":
        return graphs.path(n)
    if kind == "complete":
        return graphs.complete(n)
    if kind == "edges":
        index = {drone_id: k for k, drone_id in enumerate(ids)}
        return graphs.from_edges(n, [(index[a], index[b]) for a, b in cfg.graph.edges])
    if kind in ("k_nearest", "proximity"):
        slots = formation_slots(
            cfg.formation.shape, n, cfg.formation.spacing_m, math.radians(cfg.formation.heading_deg),
            cfg.formation.altitude_m, np.array(cfg.formation.points) if cfg.formation.points else None,
        )
        return graphs.k_nearest(slots, cfg.graph.k) if kind == "k_nearest" else graphs.proximity(slots, cfg.graph.radius_m)
    raise ValueError(f"graph.kind {kind!r} is not supported")


@dataclass
class SwarmGraph:
    """One drone's place in the configured graph. `neighbours` (its graph neighbours' ids) is read
    by the tick, the mission's coordinated start and the subscriptions; the virtual swarm clears
    it to decouple a drone from the formation (agent.sim.virtual.decouple_formation)."""

    own_id: int
    ids: tuple[int, ...]
    adjacency: np.ndarray
    neighbours: list[int]
    consensus_gain: float
    _reports: dict[int, frozenset[int]] = field(default_factory=dict)
    _dirty: bool = False
    _joined: set[int] = field(default_factory=set)

    @classmethod
    def from_config(cls, cfg: Any) -> "SwarmGraph":
        ids = tuple(sorted(cfg.swarm.ids))
        adjacency = build_adjacency(cfg)
        me = ids.index(cfg.drone_id)
        return cls(cfg.drone_id, ids, adjacency, [ids[j] for j in graphs.neighbours(adjacency, me)],
                   cfg.control.consensus_gain)

    def certify_configured(self, view: Any) -> None:
        """The configured graph's certificate into `view` (lambda_2, graph_split); logs a split."""
        cert = graphs.certify(self.adjacency, self.consensus_gain)
        view.lambda_2 = cert.lambda_2
        view.graph_split = not cert.connected
        if not cert.connected:
            log.error("GRAPH SPLIT in the configured graph: components %s; lambda_2 = 0",
                      [[self.ids[k] for k in comp] for comp in cert.components])

    def note_reports(self, reports: Mapping[int, Iterable[int]]) -> None:
        """What the other drones last said they hear (their health's `heard_ids`, only reports at
        most REPORT_MAX_AGE_S old); the next `check` certifies the graph with them. A drone's
        report counts once it has said it hears somebody."""
        reports = {int(i): frozenset(heard) for i, heard in reports.items() if int(i) != self.own_id}
        # A drone that has never heard anyone is starting up, not cut off: no report yet.
        self._joined.update(i for i, heard in reports.items() if heard)
        reports = {i: heard for i, heard in reports.items() if i in self._joined}
        if reports != self._reports:
            self._reports = reports
            self._dirty = True

    def check(self, alive_neighbours: frozenset[int], view: Any) -> None:
        """A changed set of live graph neighbours (or of reports): the certificate of the swarm's
        graph as heard (agent.control.graph.certify_heard) into `view`, logged.

        A link is dead when either end says it does not hear the other (this drone's own view,
        the others' reports). A drone nobody hears, with no report of its own, is gone: left out
        (a drone cut off alone cannot be told from a failed one; its silence disc keeps the others
        clear of it either way). So a partition shows as lambda_2 = 0 on both sides, and a lost
        drone as a smaller lambda_2 of the drones that are left."""
        if alive_neighbours == view.alive and not self._dirty:
            return
        self._dirty = False
        view.alive = alive_neighbours
        present = [self.own_id, *alive_neighbours]
        lost = set(self.neighbours) - alive_neighbours
        # a report from a graph neighbour this drone no longer hears is out of date
        reports = {i: heard for i, heard in self._reports.items() if i not in lost}
        reports[self.own_id] = alive_neighbours
        cert = graphs.certify_heard(self.adjacency, self.ids, reports, self.consensus_gain, leave_out_unheard=True)
        components = [list(comp) for comp in cert.components]
        view.lambda_2 = cert.lambda_2
        was_split = view.graph_split
        view.graph_split = not cert.connected
        if cert.connected:
            level = logging.INFO if not was_split else logging.WARNING
            log.log(level, "neighbour set %s (lost %s): lambda_2 = %.3f", sorted(present), sorted(lost), cert.lambda_2)
        else:
            log.error(
                "GRAPH SPLIT: lost neighbours %s, components %s; lambda_2 = %.3f: formation is not certified",
                sorted(lost), components, cert.lambda_2,
            )


def heard_reports(health: Mapping[int, Any], now_s: float,
                  max_age_s: float = REPORT_MAX_AGE_S) -> dict[int, tuple[int, ...]]:
    """The `heard_ids` of every health message received at most `max_age_s` ago (the bus's
    `latest_health()`: drone id -> Received(msg, received_s))."""
    return {i: tuple(r.msg.heard_ids) for i, r in health.items() if now_s - r.received_s <= max_age_s}
