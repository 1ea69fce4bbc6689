"""Neighbour graphs and the lambda_2 certificate of the consensus law.

The consensus law ``u = -k L x`` converges (every disagreement mode decays at a rate of at
least ``k * lambda_2``) exactly when the undirected graph is connected, i.e. when the
algebraic connectivity ``lambda_2`` of its Laplacian is positive. This module builds the
graphs a swarm is configured with, and turns an adjacency matrix into that certificate,
also for the subset of drones that are currently alive (the runtime recomputes it when a
neighbour is lost).

Only undirected graphs with non-negative (optionally weighted) edges are accepted: for a
directed or signed graph the symmetric-Laplacian spectrum is not a convergence proof, so
such input is refused with a ``ValueError`` rather than certified wrongly. Pure: numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "GraphCertificate",
    "algebraic_connectivity",
    "certify",
    "certify_heard",
    "certify_subset",
    "complete",
    "components",
    "convergence_rate",
    "from_edges",
    "heard_adjacency",
    "is_connected",
    "k_nearest",
    "laplacian",
    "neighbours",
    "path",
    "proximity",
    "ring",
    "subgraph",
    "validate_adjacency",
]

# Eigenvalues below this (relative to the largest degree) are treated as zero: a split graph
# has lambda_2 = 0 exactly in theory, ~1e-16 in floating point.
_ZERO_TOL = 1e-9


@dataclass(frozen=True, slots=True)
class GraphCertificate:
    """What the topology alone guarantees about the consensus law on it.

    ``rate_1_s`` = gain * lambda_2 is the slowest disagreement decay rate (1/s) of
    ``u = -gain * L x``; zero when the graph is split (``connected`` False), in which case
    ``components`` lists the pieces that will each settle on their own.
    """

    lambda_2: float
    connected: bool
    components: tuple[tuple[int, ...], ...]
    rate_1_s: float


def validate_adjacency(adjacency: ArrayLike) -> NDArray[np.float64]:
    """Return ``adjacency`` as a float (n, n) array, or raise ValueError saying why not.

    Refused: non-square, non-finite, negative weights, asymmetric (directed) graphs.
    The diagonal (self-loops) is ignored for the Laplacian, so it is zeroed here.
    """
    a = np.asarray(adjacency, dtype=np.float64)
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise ValueError(f"adjacency must be a square (n, n) matrix, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("adjacency contains non-finite entries")
    if np.any(a < 0.0):
        raise ValueError("adjacency has negative weights: signed graphs are not supported")
    if not np.allclose(a, a.T, rtol=1e-12, atol=1e-12):
        raise ValueError(
            "adjacency is asymmetric (a directed graph): only undirected graphs are supported; "
            "symmetrise it explicitly (e.g. max(A, A.T)) if the links are really two-way"
        )
    a = 0.5 * (a + a.T)
    np.fill_diagonal(a, 0.0)
    return a


def _empty(n: int) -> NDArray[np.float64]:
    if int(n) != n or n < 0:
        raise ValueError(f"number of nodes must be a non-negative integer, got {n!r}")
    return np.zeros((int(n), int(n)))


def ring(n: int) -> NDArray[np.float64]:
    """Cycle graph: drone i talks to i-1 and i+1 (mod n). The chapter's default."""
    a = _empty(n)
    if n < 2:
        return a
    idx = np.arange(n)
    a[idx, (idx + 1) % n] = 1.0
    a[(idx + 1) % n, idx] = 1.0
    np.fill_diagonal(a, 0.0)
    return a


def path(n: int) -> NDArray[np.float64]:
    """Path graph 0-1-...-(n-1): a ring with one edge cut (still connected)."""
    a = _empty(n)
    idx = np.arange(max(n - 1, 0))
    a[idx, idx + 1] = 1.0
    a[idx + 1, idx] = 1.0
    return a


def complete(n: int) -> NDArray[np.float64]:
    """Every drone talks to every other one (lambda_2 = n)."""
    a = np.ones((n, n)) if n > 0 else _empty(0)
    np.fill_diagonal(a, 0.0)
    return a


def from_edges(n: int, edges: Iterable[Sequence[float]]) -> NDArray[np.float64]:
    """Undirected graph from ``(i, j)`` or weighted ``(i, j, w)`` edges (w >= 0).

    A repeated edge keeps the last weight given; self-loops and out-of-range ids are errors.
    """
    a = _empty(n)
    for edge in edges:
        if len(edge) not in (2, 3):
            raise ValueError(f"edge must be (i, j) or (i, j, weight), got {edge!r}")
        i, j = int(edge[0]), int(edge[1])
        w = float(edge[2]) if len(edge) == 3 else 1.0
        if not (0 <= i < n and 0 <= j < n):
            raise ValueError(f"edge {edge!r} refers to a node outside 0..{n - 1}")
        if i == j:
            raise ValueError(f"self-loop {edge!r} is not an edge")
        if not np.isfinite(w) or w < 0.0:
            raise ValueError(f"edge {edge!r} has a negative or non-finite weight")
        a[i, j] = w
        a[j, i] = w
    return a


def k_nearest(slots_ned_m: ArrayLike, k: int) -> NDArray[np.float64]:
    """Each drone linked to its k nearest slots (by slot position), symmetrised (OR).

    Built from the *formation slots*, not live positions, so the graph is fixed for a shape.
    Ties are broken by the lower index (stable sort), so the result is deterministic.
    """
    s = np.asarray(slots_ned_m, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] != 3:
        raise ValueError(f"slots must be (n, 3) NED, got shape {s.shape}")
    n = s.shape[0]
    if k < 0 or int(k) != k:
        raise ValueError(f"k must be a non-negative integer, got {k!r}")
    k = min(int(k), max(n - 1, 0))
    a = _empty(n)
    if n < 2 or k == 0:
        return a
    d2 = np.sum((s[:, None, :] - s[None, :, :]) ** 2, axis=2)
    np.fill_diagonal(d2, np.inf)
    order = np.argsort(d2, axis=1, kind="stable")[:, :k]
    rows = np.repeat(np.arange(n), k)
    a[rows, order.ravel()] = 1.0
    return np.maximum(a, a.T)


def proximity(pos_ned_m: ArrayLike, radius_m: float) -> NDArray[np.float64]:
    """Drones within ``radius_m`` of each other (3D distance) are linked: a disc graph."""
    p = np.asarray(pos_ned_m, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"positions must be (n, 3) NED, got shape {p.shape}")
    if not np.isfinite(radius_m) or radius_m < 0.0:
        raise ValueError(f"radius must be finite and >= 0, got {radius_m!r}")
    d2 = np.sum((p[:, None, :] - p[None, :, :]) ** 2, axis=2)
    a = (d2 <= radius_m * radius_m).astype(np.float64)
    np.fill_diagonal(a, 0.0)
    return a


def laplacian(adjacency: ArrayLike) -> NDArray[np.float64]:
    """L = D - A for an undirected, non-negatively weighted graph."""
    a = validate_adjacency(adjacency)
    return np.diag(a.sum(axis=1)) - a


def algebraic_connectivity(adjacency: ArrayLike) -> float:
    """lambda_2, the second-smallest Laplacian eigenvalue (numpy.linalg.eigvalsh).

    0 for a split graph (clamped: rounding can give -1e-16); 0 for n < 2 by convention.
    """
    lap = laplacian(adjacency)
    if lap.shape[0] < 2:
        return 0.0
    eig = np.linalg.eigvalsh(lap)
    lam2 = float(eig[1])
    scale = max(1.0, float(np.max(np.diag(lap))))
    return 0.0 if lam2 < _ZERO_TOL * scale else lam2


def components(adjacency: ArrayLike) -> list[list[int]]:
    """Connected components, each sorted, ordered by their smallest node (BFS; exact, no eigs)."""
    a = validate_adjacency(adjacency)
    n = a.shape[0]
    seen = np.zeros(n, dtype=bool)
    out: list[list[int]] = []
    for start in range(n):
        if seen[start]:
            continue
        seen[start] = True
        frontier = [start]
        comp = [start]
        while frontier:
            node = frontier.pop()
            for nb in np.flatnonzero(a[node] > 0.0):
                if not seen[nb]:
                    seen[nb] = True
                    frontier.append(int(nb))
                    comp.append(int(nb))
        out.append(sorted(comp))
    return out


def is_connected(adjacency: ArrayLike) -> bool:
    """True when the graph has exactly one component (a single node counts as connected)."""
    return len(components(adjacency)) <= 1


def convergence_rate(adjacency: ArrayLike, gain: float) -> float:
    """Slowest decay rate (1/s) of disagreement under ``u = -gain * L x``: gain * lambda_2."""
    if not np.isfinite(gain) or gain < 0.0:
        raise ValueError(f"gain must be finite and >= 0, got {gain!r}")
    return float(gain) * algebraic_connectivity(adjacency)


def certify(adjacency: ArrayLike, gain: float = 1.0) -> GraphCertificate:
    """The topology's guarantee: lambda_2, connectivity, components and decay rate.

    ``connected`` comes from the exact component search, not from a floating-point
    threshold on lambda_2, so a barely connected graph is never reported split.
    """
    comps = components(adjacency)
    connected = len(comps) <= 1
    lam2 = algebraic_connectivity(adjacency) if connected else 0.0
    if connected and lam2 == 0.0 and len(comps[0] if comps else []) > 1:
        # Exactly connected but numerically tiny: keep the true (tiny, positive) value.
        lam2 = max(float(np.linalg.eigvalsh(laplacian(adjacency))[1]), 0.0)
    return GraphCertificate(
        lambda_2=lam2,
        connected=connected,
        components=tuple(tuple(c) for c in comps),
        rate_1_s=float(gain) * lam2 if connected else 0.0,
    )


def subgraph(adjacency: ArrayLike, ids_alive: Iterable[int]) -> NDArray[np.float64]:
    """Adjacency restricted to the alive ids, in the order given (duplicates are errors)."""
    a = validate_adjacency(adjacency)
    ids = [int(i) for i in ids_alive]
    if len(set(ids)) != len(ids):
        raise ValueError(f"ids_alive has duplicates: {ids}")
    for i in ids:
        if not 0 <= i < a.shape[0]:
            raise ValueError(f"id {i} outside 0..{a.shape[0] - 1}")
    return a[np.ix_(ids, ids)]


def certify_subset(adjacency: ArrayLike, ids_alive: Iterable[int], gain: float = 1.0) -> GraphCertificate:
    """Certificate of the graph over the currently alive drones only.

    ``components`` are reported in the *original* ids, so the runtime can name the drones
    that have been cut off from each other.
    """
    ids = [int(i) for i in ids_alive]
    cert = certify(subgraph(adjacency, ids), gain)
    comps = tuple(tuple(sorted(ids[k] for k in comp)) for comp in cert.components)
    comps = tuple(sorted(comps, key=lambda c: c[0]))
    return GraphCertificate(cert.lambda_2, cert.connected, comps, cert.rate_1_s)


def heard_adjacency(adjacency: ArrayLike, ids: Sequence[int], reports: Mapping[int, Iterable[int]]) -> NDArray[np.float64]:
    """The configured graph over `ids` without the links somebody reports dead.

    `reports[i]`: the ids drone i hears now (this drone's own view, and what the others last
    said in their health). A link i-j is dead when i reports it does not hear j, or j reports
    it does not hear i; a link nobody reports on (both ends out of reach) is kept: this drone
    cannot know, and the cut that matters shows in the reports of the drones it does hear.
    """
    a = validate_adjacency(adjacency).copy()
    index = {int(d): k for k, d in enumerate(ids)}
    for i, heard in reports.items():
        if int(i) not in index:
            continue
        k = index[int(i)]
        heard_k = {index[int(j)] for j in heard if int(j) in index}
        for m in np.flatnonzero(a[k] > 0.0):
            if int(m) not in heard_k:
                a[k, m] = a[m, k] = 0.0
    return a


def certify_heard(adjacency: ArrayLike, ids: Sequence[int], reports: Mapping[int, Iterable[int]],
                  gain: float = 1.0, *, leave_out_unheard: bool = False) -> GraphCertificate:
    """Certificate of the whole swarm's graph as the reports show it (`heard_adjacency`).

    A network split shows as lambda_2 = 0 on both sides: each side hears its own drones say
    they no longer hear the other side. ``components`` are in the original ids.
    `leave_out_unheard`: a drone that reports nothing and whose every link is dead is left out
    (it may have failed: the certificate is then of the drones that are left).
    """
    ids = [int(i) for i in ids]
    heard = heard_adjacency(adjacency, ids, reports)
    kept = [k for k, d in enumerate(ids) if not leave_out_unheard or d in reports or heard[k].any()]
    cert = certify(subgraph(heard, kept), gain)
    comps = tuple(sorted((tuple(sorted(ids[kept[k]] for k in comp)) for comp in cert.components), key=lambda c: c[0]))
    return GraphCertificate(cert.lambda_2, cert.connected, comps, cert.rate_1_s)


def neighbours(adjacency: ArrayLike, i: int) -> list[int]:
    """Ids j with an edge i-j (sorted)."""
    a = validate_adjacency(adjacency)
    return [int(j) for j in np.flatnonzero(a[int(i)] > 0.0)]
