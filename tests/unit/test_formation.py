"""Formation shapes, the offset consensus law (convergence on connected graphs, none on split
ones), and travel-minimising slot assignment."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import assume, given, settings, strategies as st

from agent.control import graph as g
from agent.control import formation as f


def _dists(s: np.ndarray) -> np.ndarray:
    return np.sqrt(np.sum((s[:, None] - s[None]) ** 2, axis=2))


# ----------------------------------------------------------------------------- shapes
def test_circle_radius_polygon_side_and_altitude() -> None:
    c = f.formation_slots("circle", 6, 4.0, altitude_m=12.0)
    assert np.allclose(np.linalg.norm(c[:, :2], axis=1), 4.0)
    assert np.allclose(c[:, 2], -12.0)  # NED: altitude 12 m is z = -12
    assert np.allclose(c[0], [4.0, 0.0, -12.0])  # heading 0: slot 0 due north of the centre
    p = f.formation_slots("polygon", 5, 3.0)
    d = _dists(p)
    assert np.allclose([d[i, (i + 1) % 5] for i in range(5)], 3.0)  # spacing = side length
    assert np.allclose(p.mean(axis=0)[:2], 0.0)


def test_line_wedge_grid_spacing_and_centroid() -> None:
    line = f.formation_slots("line", 4, 2.5)
    assert np.allclose(np.diff(line[:, 1]), 2.5) and np.allclose(line[:, 0], 0.0)  # abreast
    wedge = f.formation_slots("wedge", 5, 2.0)
    d = _dists(wedge)
    assert d[0, 1] == pytest.approx(2.0) and d[0, 2] == pytest.approx(2.0)
    assert d[1, 3] == pytest.approx(2.0) and d[2, 4] == pytest.approx(2.0)
    assert wedge[0, 0] > wedge[1:, 0].max()  # apex in front (north at heading 0)
    grid = f.formation_slots("grid", 6, 3.0)
    assert np.isclose(np.sort(d[d > 0]).min(), 2.0)
    assert np.sort(_dists(grid)[_dists(grid) > 0]).min() == pytest.approx(3.0)
    for s in (line, wedge, grid):
        assert np.allclose(s[:, :2].mean(axis=0), 0.0, atol=1e-12)


@pytest.mark.parametrize("shape", ["circle", "polygon", "line", "wedge", "grid"])
def test_heading_rotates_rigidly_and_center_translates(shape: str) -> None:
    base = f.formation_slots(shape, 7, 2.0)
    turned = f.formation_slots(shape, 7, 2.0, heading_rad=math.pi / 2, center_ne_m=(10.0, -5.0))
    assert np.allclose(_dists(base), _dists(turned))
    assert np.allclose(turned[:, :2].mean(axis=0), [10.0, -5.0])
    # heading pi/2 = facing east: "forward" (north at heading 0) now points east.
    rel = turned[:, :2] - [10.0, -5.0]
    assert np.allclose(rel[:, 1], base[:, 0]) and np.allclose(rel[:, 0], -base[:, 1])


def test_points_shape_is_explicit_and_not_recentred() -> None:
    pts = np.array([[1.0, 0.0], [0.0, 2.0], [0.0, 0.0]])
    s = f.formation_slots("points", 3, 1.0, altitude_m=5.0, points=pts)
    assert np.allclose(s[:, :2], pts) and np.allclose(s[:, 2], -5.0)
    s3 = f.formation_slots("points", 3, 1.0, altitude_m=5.0, points=np.c_[pts, [0.0, -1.0, 1.0]])
    assert np.allclose(s3[:, 2], [-5.0, -6.0, -4.0])
    with pytest.raises(ValueError):
        f.formation_slots("points", 3, 1.0)
    with pytest.raises(ValueError):
        f.formation_slots("points", 2, 1.0, points=pts)


def test_bad_shape_arguments_are_refused() -> None:
    for args in (("hexagon", 3, 1.0), ("circle", 0, 1.0), ("circle", 3, -1.0), ("circle", 3, math.nan)):
        with pytest.raises(ValueError):
            f.formation_slots(*args)


def test_offsets_are_antisymmetric_slot_differences() -> None:
    s = f.formation_slots("wedge", 4, 2.0)
    d = f.offsets(s)
    assert np.allclose(d, -d.transpose(1, 0, 2))
    assert np.allclose(d[1, 3], s[1] - s[3])
    assert np.allclose(f.neighbour_offsets(s, 1, [0, 3]), [s[1] - s[0], s[1] - s[3]])


# ----------------------------------------------------------------------------- consensus law
def test_consensus_velocity_matches_the_law_and_saturates_keeping_direction() -> None:
    xi = np.array([1.0, 2.0, -10.0])
    xn = np.array([[0.0, 0.0, -10.0], [3.0, 1.0, -11.0]])
    d = np.array([[0.5, 0.5, 0.0], [-1.0, 0.0, 0.0]])
    expected = -2.0 * (((xi - xn[0]) - d[0]) + ((xi - xn[1]) - d[1]))
    assert np.allclose(f.consensus_velocity(xi, xn, d, 2.0), expected)
    sat = f.consensus_velocity(xi, xn, d, 2.0, max_speed_m_s=0.5)
    assert np.linalg.norm(sat) == pytest.approx(0.5)
    assert np.allclose(sat / np.linalg.norm(sat), expected / np.linalg.norm(expected))
    w = f.consensus_velocity(xi, xn, d, 1.0, weights=[1.0, 0.0])
    assert np.allclose(w, -((xi - xn[0]) - d[0]))
    assert np.allclose(f.consensus_velocity(xi, np.zeros((0, 3)), np.zeros((0, 3)), 1.0), 0.0)
    with pytest.raises(ValueError):
        f.consensus_velocity(xi, xn, d[:1], 1.0)


def _simulate(adj: np.ndarray, slots: np.ndarray, x0: np.ndarray, dt: float, steps: int,
              gain: float = 1.0) -> np.ndarray:
    """Each drone runs only consensus_velocity on its own neighbours (no global state used)."""
    x = x0.copy()
    d = f.offsets(slots)
    nbs = [g.neighbours(adj, i) for i in range(len(x))]
    for _ in range(steps):
        u = np.array([f.consensus_velocity(x[i], x[nb], d[i, nb], gain, weights=adj[i, nb]) if nb
                      else np.zeros(3) for i, nb in enumerate(nbs)])
        x = x + dt * u
    return x


@st.composite
def _graph(draw: st.DrawFn, n: int, connected: bool) -> np.ndarray:
    """A random weighted graph; connected (random spanning tree + extras) or split in two."""
    if connected:
        parts = [list(range(n))]
    else:
        cut = draw(st.integers(1, n - 1))
        perm = draw(st.permutations(list(range(n))))
        parts = [sorted(perm[:cut]), sorted(perm[cut:])]
    edges = []
    for part in parts:
        for idx in range(1, len(part)):
            edges.append((part[draw(st.integers(0, idx - 1))], part[idx]))
        extra = [p for p in itertools.combinations(part, 2) if p not in edges]
        if extra:
            edges += draw(st.lists(st.sampled_from(extra), unique=True, max_size=3))
    w = draw(st.lists(st.floats(0.3, 2.0), min_size=len(edges), max_size=len(edges)))
    return g.from_edges(n, [(i, j, wi) for (i, j), wi in zip(edges, w)])


_coords = st.floats(-20.0, 20.0, allow_nan=False)


@settings(max_examples=30, deadline=None)
@given(n=st.integers(2, 6), data=st.data())
def test_consensus_on_any_connected_graph_converges_to_the_shape(n: int, data: st.DataObject) -> None:
    adj = data.draw(_graph(n, connected=True))
    slots = np.array(data.draw(st.lists(st.tuples(_coords, _coords, _coords), min_size=n, max_size=n)))
    x0 = np.array(data.draw(st.lists(st.tuples(_coords, _coords, _coords), min_size=n, max_size=n)))
    lam = np.linalg.eigvalsh(g.laplacian(adj))
    dt = 2.0 / (lam[1] + lam[-1])  # forward Euler: the fastest uniform contraction of all modes
    steps = int(math.ceil(math.log(1e8) / -math.log((lam[-1] - lam[1]) / (lam[-1] + lam[1]) + 1e-300))) + 1
    assume(steps < 1500)
    x = _simulate(adj, slots, x0, dt, steps)
    scale = 1.0 + f.formation_error_rms(x0, slots)
    assert f.formation_error_rms(x, slots) < 1e-6 * scale
    # The centroid is invariant (sum_i u_i = 0), so the formation lands where the team was.
    assert np.allclose(x.mean(axis=0), x0.mean(axis=0), atol=1e-9 * scale)
    assert f.disagreement_rms(x, adj, slots) < 1e-6 * scale


@settings(max_examples=30, deadline=None)
@given(n=st.integers(2, 6), data=st.data())
def test_consensus_on_a_split_graph_does_not_converge(n: int, data: st.DataObject) -> None:
    adj = data.draw(_graph(n, connected=False))
    cert = g.certify(adj)
    assert not cert.connected and cert.lambda_2 == 0.0 and len(cert.components) == 2
    slots = np.array(data.draw(st.lists(st.tuples(_coords, _coords, _coords), min_size=n, max_size=n)))
    x0 = np.array(data.draw(st.lists(st.tuples(_coords, _coords, _coords), min_size=n, max_size=n)))
    # Each piece keeps its own centroid, so the pieces settle where they started, each in its
    # own sub-shape: the full shape is reached only if their centroids happen to line up.
    a_ids, b_ids = (list(c) for c in cert.components)
    mismatch = (x0[a_ids].mean(0) - x0[b_ids].mean(0)) - (slots[a_ids].mean(0) - slots[b_ids].mean(0))
    assume(np.linalg.norm(mismatch) > 0.1)
    lam = max(np.linalg.eigvalsh(g.laplacian(adj))[-1], 1e-9)
    slowest = min(np.linalg.eigvalsh(g.laplacian(adj[np.ix_(c, c)]))[1] if len(c) > 1 else lam
                  for c in (a_ids, b_ids))
    dt = 2.0 / (slowest + lam)
    steps = int(math.ceil(math.log(1e8) / -math.log((lam - slowest) / (lam + slowest) + 1e-300))) + 1
    assume(steps < 1500)
    x = _simulate(adj, slots, x0, dt, steps)
    assert f.formation_error_rms(x, slots) > 0.01  # the team never forms the shape
    for ids in (a_ids, b_ids):  # ... but each piece forms its own part of it
        assert f.formation_error_rms(x[ids], slots[ids]) < 1e-6 * (1.0 + f.formation_error_rms(x0, slots))


# ----------------------------------------------------------------------------- assignment
@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 6), data=st.data())
def test_assignment_minimises_total_squared_travel(n: int, data: st.DataObject) -> None:
    pos = np.array(data.draw(st.lists(st.tuples(_coords, _coords, _coords), min_size=n, max_size=n)))
    slots = np.array(data.draw(st.lists(st.tuples(_coords, _coords, _coords), min_size=n, max_size=n)))
    perm = f.assign_slots(pos, slots)
    assert sorted(perm.tolist()) == list(range(n))
    cost = float(np.sum((pos - slots[perm]) ** 2))
    best = min(float(np.sum((pos - slots[list(p)]) ** 2)) for p in itertools.permutations(range(n)))
    assert cost <= best + 1e-9 * (1.0 + best)


@settings(max_examples=40, deadline=None)
@given(n=st.integers(2, 8), data=st.data())
def test_assignment_keeps_synchronised_straight_paths_apart(n: int, data: st.DataObject) -> None:
    """The squared-distance optimum (CAPT): flying straight lines that start and end together,
    every pair stays at least min(start, goal separation) / sqrt(2) apart."""
    pos = np.array(data.draw(st.lists(st.tuples(_coords, _coords, _coords), min_size=n, max_size=n)))
    slots = np.array(data.draw(st.lists(st.tuples(_coords, _coords, _coords), min_size=n, max_size=n)))
    goal = slots[f.assign_slots(pos, slots)]
    s = np.linspace(0.0, 1.0, 201)[:, None, None]
    traj = (1.0 - s) * pos[None] + s * goal[None]  # (T, n, 3)
    for i, j in itertools.combinations(range(n), 2):
        sep = np.linalg.norm(traj[:, i] - traj[:, j], axis=1).min()
        bound = min(np.linalg.norm(pos[i] - pos[j]), np.linalg.norm(goal[i] - goal[j])) / math.sqrt(2.0)
        assert sep >= bound - 1e-9


def test_formation_error_aligned_vs_absolute() -> None:
    s = f.formation_slots("circle", 4, 2.0)
    moved = s + np.array([3.0, 0.0, 0.0])
    assert f.formation_error_rms(moved, s, aligned=True) == pytest.approx(0.0, abs=1e-12)
    assert f.formation_error_rms(moved, s, aligned=False) == pytest.approx(3.0)
    with pytest.raises(ValueError):
        f.assign_slots(s, s[:3])
