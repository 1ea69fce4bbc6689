"""Neighbour graphs and the lambda_2 certificate: known spectra, refusals, alive subsets."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from agent.control import graph as g
from agent.control.formation import formation_slots


@pytest.mark.parametrize("n", [3, 4, 5, 8, 13])
def test_known_spectra_ring_path_complete(n: int) -> None:
    assert g.algebraic_connectivity(g.ring(n)) == pytest.approx(2 - 2 * math.cos(2 * math.pi / n), abs=1e-12)
    assert g.algebraic_connectivity(g.path(n)) == pytest.approx(2 - 2 * math.cos(math.pi / n), abs=1e-12)
    assert g.algebraic_connectivity(g.complete(n)) == pytest.approx(n, abs=1e-12)


def test_builders_are_symmetric_loop_free_and_have_the_right_degrees() -> None:
    for a, deg in ((g.ring(6), 2), (g.complete(5), 4)):
        assert np.array_equal(a, a.T) and np.all(np.diag(a) == 0)
        assert np.all(a.sum(axis=1) == deg)
    p = g.path(5)
    assert p.sum(axis=1).tolist() == [1, 2, 2, 2, 1]
    assert g.ring(1).shape == (1, 1) and g.ring(2).sum() == 2  # 2-ring is one edge, not a double edge


def test_laplacian_rows_sum_to_zero_and_it_is_psd() -> None:
    lap = g.laplacian(g.from_edges(4, [(0, 1, 2.0), (1, 2), (2, 3, 0.5)]))
    assert np.allclose(lap.sum(axis=1), 0.0)
    assert np.min(np.linalg.eigvalsh(lap)) > -1e-12
    assert lap[0, 1] == -2.0 and lap[0, 0] == 2.0


def test_from_edges_weighted_and_errors() -> None:
    a = g.from_edges(3, [(0, 1, 3.0), (1, 2)])
    assert a[1, 0] == 3.0 and a[2, 1] == 1.0
    for bad in ([(0, 3)], [(1, 1)], [(0, 1, -1.0)], [(0, 1, float("nan"))], [(0,)]):
        with pytest.raises(ValueError):
            g.from_edges(3, bad)


def test_directed_negative_and_malformed_adjacency_are_refused_clearly() -> None:
    directed = np.zeros((3, 3))
    directed[0, 1] = 1.0
    with pytest.raises(ValueError, match="asymmetric"):
        g.algebraic_connectivity(directed)
    with pytest.raises(ValueError, match="negative"):
        g.laplacian(-g.ring(4))
    with pytest.raises(ValueError, match="square"):
        g.certify(np.ones((2, 3)))
    with pytest.raises(ValueError, match="non-finite"):
        g.is_connected(np.full((2, 2), np.nan))


def test_k_nearest_is_symmetrised_and_deterministic() -> None:
    slots = formation_slots("line", 6, 2.0)
    a = g.k_nearest(slots, 1)
    assert np.array_equal(a, a.T)
    # On a line each drone's single nearest neighbour is adjacent: a connected path results.
    assert g.is_connected(a) and np.all(a[np.arange(5), np.arange(1, 6)] == 1)
    a2 = g.k_nearest(formation_slots("circle", 7, 3.0), 2)
    assert np.array_equal(a2, g.ring(7))
    assert np.array_equal(g.k_nearest(slots, 50), g.complete(6))


def test_proximity_uses_3d_distance() -> None:
    pos = np.array([[0.0, 0.0, -10.0], [0.0, 0.0, -12.5], [3.0, 0.0, -10.0]])
    a = g.proximity(pos, 2.6)
    assert a[0, 1] == 1 and a[0, 2] == 0 and a[1, 2] == 0
    assert g.components(a) == [[0, 1], [2]]


def test_split_graph_is_reported_split_with_its_components() -> None:
    a = g.from_edges(5, [(0, 1), (2, 3), (3, 4)])
    cert = g.certify(a, gain=2.0)
    assert not cert.connected and cert.lambda_2 == 0.0 and cert.rate_1_s == 0.0
    assert cert.components == ((0, 1), (2, 3, 4))
    assert not g.is_connected(a)


def test_certificate_rate_is_gain_times_lambda_2() -> None:
    cert = g.certify(g.ring(5), gain=0.5)
    assert cert.connected and cert.components == ((0, 1, 2, 3, 4),)
    assert cert.rate_1_s == pytest.approx(0.5 * (2 - 2 * math.cos(2 * math.pi / 5)))
    assert g.convergence_rate(g.ring(5), 0.5) == pytest.approx(cert.rate_1_s)
    with pytest.raises(ValueError):
        g.convergence_rate(g.ring(5), -1.0)


def test_certify_subset_over_alive_drones_names_original_ids() -> None:
    ring = g.ring(5)
    one_lost = g.certify_subset(ring, [0, 1, 3, 4])  # drone 2 lost: ring -> path 3-4-0-1
    assert one_lost.connected
    assert one_lost.lambda_2 == pytest.approx(2 - 2 * math.cos(math.pi / 4))
    two_lost = g.certify_subset(ring, [0, 2, 4])  # 1 and 3 lost: 4-0 linked, 2 alone
    assert not two_lost.connected and two_lost.components == ((0, 4), (2,))
    assert g.certify_subset(ring, [3]).connected
    with pytest.raises(ValueError):
        g.certify_subset(ring, [0, 0])
    with pytest.raises(ValueError):
        g.certify_subset(ring, [7])


def test_neighbours() -> None:
    assert g.neighbours(g.ring(5), 0) == [1, 4]


@settings(max_examples=60, deadline=None)
@given(n=st.integers(2, 8), data=st.data())
def test_lambda_2_positive_exactly_when_connected(n: int, data: st.DataObject) -> None:
    pairs = list(itertools.combinations(range(n), 2))
    chosen = data.draw(st.lists(st.sampled_from(pairs), unique=True, max_size=len(pairs)))
    weights = data.draw(st.lists(st.floats(0.1, 5.0), min_size=len(chosen), max_size=len(chosen)))
    a = g.from_edges(n, [(i, j, w) for (i, j), w in zip(chosen, weights)])
    cert = g.certify(a)
    assert cert.connected == (len(cert.components) == 1)
    assert (cert.lambda_2 > 1e-9) == cert.connected
    assert sorted(i for comp in cert.components for i in comp) == list(range(n))


# --- the whole swarm's graph as the drones' reports show it (a network split) -------------------

RING5_IDS = [1, 2, 3, 4, 5]


def test_a_partition_shows_as_lambda_2_zero_from_the_reports_of_one_side():
    a = g.ring(5)  # 1-2-3-4-5-1
    # drone 1's view: it hears 2, not 5; drone 2 says it hears 1, not 3; 3, 4, 5 say nothing
    cert = g.certify_heard(a, RING5_IDS, {1: {2}, 2: {1}})
    assert not cert.connected and cert.lambda_2 == 0.0
    assert cert.components == ((1, 2), (3, 4, 5))
    # the other side sees the same split
    other = g.certify_heard(a, RING5_IDS, {3: {4}, 4: {3, 5}, 5: {4}})
    assert other.components == ((1, 2), (3, 4, 5))


def test_a_healthy_swarm_is_certified_and_unreported_links_are_kept():
    a = g.ring(5)
    full = g.certify(a)
    cert = g.certify_heard(a, RING5_IDS, {1: {2, 5}, 2: {1, 3}})
    assert cert.connected and cert.lambda_2 == pytest.approx(full.lambda_2)
    assert g.certify_heard(a, RING5_IDS, {}).lambda_2 == pytest.approx(full.lambda_2)


def test_a_drone_its_neighbours_no_longer_hear_is_cut_off():
    a = g.ring(5)
    cert = g.certify_heard(a, RING5_IDS, {2: {1}, 4: {5}})
    assert cert.components == ((1, 2, 4, 5), (3,))
    # ... or, reporting nothing itself, left out as maybe failed: the rest is the path 2-1-5-4
    left = g.certify_heard(a, RING5_IDS, {2: {1}, 4: {5}}, leave_out_unheard=True)
    assert left.connected and left.components == ((1, 2, 4, 5),)
    assert left.lambda_2 == pytest.approx(g.certify(g.path(4)).lambda_2)
    # a drone that still reports is never left out, however cut off
    assert not g.certify_heard(a, RING5_IDS, {2: {1}, 4: {5}, 3: set()}, leave_out_unheard=True).connected
    # one side's word is enough: 2 no longer hears 3, though 3 (stale) still said it hears 2
    assert not g.certify_heard(g.path(2), [1, 2], {1: set(), 2: {1}}).connected


def test_reports_about_drones_outside_the_swarm_are_ignored():
    a = g.ring(5)
    cert = g.certify_heard(a, RING5_IDS, {9: {1}, 1: {2, 5, 9}})
    assert cert.connected
