"""The configured neighbour graph of the swarm, and its certificate over the drones one agent sees."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from agent.control import graph as graphs
from agent.control.formation import formation_slots

log = logging.getLogger(__name__)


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
            log.error("GRAPH SPLIT in the configured graph: components %s; lambda_2 = 0", cert.components)

    def check(self, alive_neighbours: frozenset[int], view: Any) -> None:
        """A changed set of live graph neighbours: the certificate over what this drone can see
        (itself and its live graph neighbours, plus every other drone assumed alive: it cannot
        see them, they are not its concern) into `view`, logged."""
        if alive_neighbours == view.alive:
            return
        view.alive = alive_neighbours
        present = [self.own_id, *alive_neighbours]
        lost = set(self.neighbours) - alive_neighbours
        alive_ids = [i for i in self.ids if i not in lost]
        index = {d: k for k, d in enumerate(self.ids)}
        cert = graphs.certify_subset(self.adjacency, [index[i] for i in alive_ids], self.consensus_gain)
        view.lambda_2 = cert.lambda_2
        was_split = view.graph_split
        view.graph_split = not cert.connected
        if cert.connected:
            level = logging.INFO if not was_split else logging.WARNING
            log.log(level, "neighbour set %s (lost %s): lambda_2 = %.3f", sorted(present), sorted(lost), cert.lambda_2)
        else:
            log.error(
                "GRAPH SPLIT: lost neighbours %s, components %s; lambda_2 = %.3f: formation is not certified",
                sorted(lost), cert.components, cert.lambda_2,
            )
