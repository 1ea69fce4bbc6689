"""agent.control: the pure control core (no I/O, no asyncio, no clock). Frame: NED, SI units.

- ``graph``: neighbour graphs, Laplacian, lambda_2 certificate (also over the alive subset).
- ``formation``: shapes -> slots, offsets delta_ij, the offset consensus law, slot assignment.
- ``mpc``: one drone's distributed MPC on OSQP (built once, vectors updated per tick).
- ``safety``: the always-on safety filter (reciprocal CBF / ORCA), re-exported lazily below.

Equations: docs/control.md (graph, formation, MPC, safety filter).
"""

from __future__ import annotations

from typing import Any

from agent.control.formation import (
    SHAPES,
    assign_slots,
    consensus_velocity,
    disagreement_rms,
    formation_error_rms,
    formation_slots,
    neighbour_offsets,
    offsets,
)
from agent.control.graph import (
    GraphCertificate,
    algebraic_connectivity,
    certify,
    certify_subset,
    complete,
    components,
    convergence_rate,
    from_edges,
    is_connected,
    k_nearest,
    laplacian,
    neighbours,
    path,
    proximity,
    ring,
    subgraph,
)
from agent.control.mpc import DistributedMpc, MpcConfig, MpcResult

# The safety filter's public names, imported on first use so that this package never fails
# to import because of (or pays the import cost of) the filter module when it is not needed.
_SAFETY_NAMES = ("SafetyConfig", "SafetyCertificate", "SafetyResult", "SafetyFilter", "make_safety_filter")

__all__ = [
    "SHAPES",
    "DistributedMpc",
    "GraphCertificate",
    "MpcConfig",
    "MpcResult",
    "algebraic_connectivity",
    "assign_slots",
    "certify",
    "certify_subset",
    "complete",
    "components",
    "consensus_velocity",
    "convergence_rate",
    "disagreement_rms",
    "formation_error_rms",
    "formation_slots",
    "from_edges",
    "is_connected",
    "k_nearest",
    "laplacian",
    "neighbour_offsets",
    "neighbours",
    "offsets",
    "path",
    "proximity",
    "ring",
    "subgraph",
    *_SAFETY_NAMES,
]


def __getattr__(name: str) -> Any:
    if name in _SAFETY_NAMES:
        from agent.control import safety

        return getattr(safety, name)
    raise AttributeError(f"module 'agent.control' has no attribute {name!r}")
