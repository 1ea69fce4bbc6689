"""The graph certificate each drone keeps (agent.runtime.swarm_graph): its own view and the
others' reports of whom they hear, so both sides of a network split see lambda_2 = 0."""

from __future__ import annotations

import logging
from types import SimpleNamespace

import pytest

from agent.control import graph as graphs
from agent.runtime.swarm_graph import SwarmGraph, heard_reports
from agent.swarm_bus import Received
from agent.wire import HealthMsg

IDS = (1, 2, 3, 4, 5)
RING = graphs.ring(5)  # 1-2-3-4-5-1


def _graph(own: int) -> SwarmGraph:
    me = IDS.index(own)
    return SwarmGraph(own, IDS, RING, [IDS[j] for j in graphs.neighbours(RING, me)], 1.0)


def _view() -> SimpleNamespace:
    return SimpleNamespace(alive=None, lambda_2=float("nan"), graph_split=False)


def _check(own: int, alive: set[int], reports: dict[int, set[int]]) -> SimpleNamespace:
    g, view = _graph(own), _view()
    g.note_reports(reports)
    g.check(frozenset(alive), view)
    return view


def test_both_sides_of_a_two_three_split_see_lambda_2_zero_and_name_the_drones(caplog) -> None:
    caplog.set_level(logging.INFO, logger="agent.runtime.swarm_graph")
    # {1, 2} | {3, 4, 5}: drone 1 hears 2 only, and 2 says it hears 1 only (3, 4, 5 are out of reach)
    left = _check(1, {2}, {2: {1}})
    assert left.graph_split and left.lambda_2 == pytest.approx(0.0, abs=1e-9)
    assert "components [[1, 2], [3, 4, 5]]" in caplog.text  # drone ids, not graph indices
    caplog.clear()
    right = _check(4, {3, 5}, {3: {4}, 5: {4}})
    assert right.graph_split and right.lambda_2 == pytest.approx(0.0, abs=1e-9)
    assert "components [[1, 2], [3, 4, 5]]" in caplog.text


def test_the_local_view_alone_misses_the_split_that_the_reports_show() -> None:
    # without 2's report, drone 1 cannot know the link 2-3 is down: it assumes the rest is whole
    assert not _check(1, {2}, {}).graph_split
    assert _check(1, {2}, {2: {1}}).graph_split


def test_a_drone_cut_off_alone_is_split_from_its_side_and_gone_from_the_others() -> None:
    alone = _check(1, set(), {})
    assert alone.graph_split and alone.lambda_2 == pytest.approx(0.0, abs=1e-9)
    # the four: nobody hears 1 and it reports nothing: left out, they certify the path 2-3-4-5
    rest = _check(2, {3}, {3: {2, 4}, 4: {3, 5}, 5: {4}})
    assert not rest.graph_split
    assert rest.lambda_2 == pytest.approx(graphs.certify(graphs.path(4)).lambda_2)


def test_a_report_from_a_lost_neighbour_is_out_of_date() -> None:
    # drone 5 says (from before it was lost) that it hears 1 and 4: drone 1 lost it, so it does not count
    view = _check(1, {2}, {2: {1, 3}, 3: {2, 4}, 4: {3}, 5: {1, 4}})
    assert not view.graph_split  # 5 is gone (4 and 1 no longer hear it): the path 1-2-3-4
    assert view.lambda_2 == pytest.approx(graphs.certify(graphs.path(4)).lambda_2)


def test_new_reports_recertify_and_the_heal_is_logged(caplog) -> None:
    caplog.set_level(logging.INFO, logger="agent.runtime.swarm_graph")
    g, view = _graph(1), _view()
    g.note_reports({2: {1, 3}, 3: {2, 4}, 4: {3, 5}, 5: {4, 1}})
    g.check(frozenset({2, 5}), view)
    assert not view.graph_split and view.lambda_2 == pytest.approx(1.382, abs=1e-3)
    g.note_reports({2: {1}, 5: {1}, 3: {4}, 4: {3}})  # 2-3 and 4-5 down: {1, 2, 5} | {3, 4}
    g.check(frozenset({2, 5}), view)  # the same neighbours: the reports alone re-certify
    assert view.graph_split
    caplog.clear()
    g.note_reports({2: {1, 3}, 3: {2, 4}, 4: {3, 5}, 5: {4, 1}})
    g.check(frozenset({2, 5}), view)
    assert not view.graph_split
    assert any(r.levelno == logging.WARNING and "lambda_2 = 1.382" in r.getMessage() for r in caplog.records)


def test_a_drone_that_never_heard_anyone_is_starting_up_not_cut_off() -> None:
    g, view = _graph(1), _view()
    g.note_reports({2: {1, 3}, 3: set(), 4: set(), 5: {1, 4}})  # 3 and 4 still starting
    g.check(frozenset({2, 5}), view)
    assert not view.graph_split and view.lambda_2 == pytest.approx(1.382, abs=1e-3)
    g.note_reports({2: {1}, 3: {4}, 4: {3}, 5: {1}})  # they joined: now 2-3 and 4-5 are down
    g.check(frozenset({2, 5}), view)
    assert view.graph_split
    g.note_reports({2: {1}, 3: set(), 4: {3}, 5: {1}})  # 3 joined once: hearing nobody now counts
    g.check(frozenset({2, 5}), view)
    assert view.graph_split


def test_only_recent_health_counts_as_a_report() -> None:
    health = {2: Received(HealthMsg(2, 1, 0.0, heard_ids=(1, 3)), 10.0),
              3: Received(HealthMsg(3, 1, 0.0, heard_ids=(2,)), 6.0)}
    assert heard_reports(health, 12.0) == {2: (1, 3)}
