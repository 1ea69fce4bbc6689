"""The network lab's scenario files, timeline and state (pure: no namespaces, no clock)."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.sim.netlab_scenario import (
    GROUND,
    Dark,
    Due,
    HostNet,
    KillRouter,
    Loss,
    Medium,
    NetState,
    Partition,
    Rate,
    ScenarioClock,
    ScenarioError,
    parse_scenario,
)

IDS = (1, 2, 3, 4, 5)
REPO = Path(__file__).resolve().parents[2]


def parse(doc: str | dict):
    raw = yaml.safe_load(doc) if isinstance(doc, str) else doc
    return parse_scenario(raw, IDS, "s.yaml")


def test_the_issues_example_parses_into_triggers_and_actions():
    s = parse("""
name: example
events:
  - {at: launch, loss: {hosts: all, pct: 20}}
  - {at_s: 25, for_s: 15, partition: [[1, 2], [3, 4, 5]]}
  - {at: launch, rate: {hosts: all, kbit_s: 128}}
  - {step: move, after_s: 2, for_s: 10, dark: {hosts: [3]}}
  - {step: form, nth: 2, medium: {kbit_s: 1000}}
  - {at_s: 30, kill_router: 2}
""")
    assert s.name == "example"
    kinds = [(e.trigger.kind, type(e.action).__name__) for e in s.events]
    assert kinds == [("launch", "Loss"), ("mission", "Partition"), ("launch", "Rate"), ("step", "Dark"),
                     ("step", "Medium"), ("mission", "KillRouter")]
    assert s.events[0].action == Loss((GROUND, 1, 2, 3, 4, 5), 20.0, "both")
    assert s.events[1].action == Partition(((1, 2), (3, 4, 5))) and s.events[1].for_s == 15
    assert s.events[3].trigger.step == "move" and s.events[3].trigger.at_s == 2
    assert s.events[4].trigger.nth == 2
    assert s.needs_routers == 2


@pytest.mark.parametrize("doc, where", [
    ("events: [{at_s: 1, loss: {hosts: all, pct: 120}}]", "events[0].loss.pct: must be <= 100"),
    ("events: [{at_s: 1, loss: {hosts: all, pc: 20}}]", "events[0].loss.pc: unknown key"),
    ("events: [{at_s: 1, loss: {hosts: [9], pct: 20}}]", "events[0].loss.hosts[0]: 9 is not a host"),
    ("events: [{at_s: 1, partition: [[1, 2], [2, 3]]}]", "is in two groups"),
    ("events: [{at_s: 1, partition: [[1, 2]]}]", "at least two groups"),
    ("events: [{at_s: 1, rate: {kbit_s: 2}}]", "events[0].rate.kbit_s: must be >= 8"),
    ("events: [{at_s: -1, dark: {hosts: [1]}}]", "events[0].at_s: must be >= 0"),
    ("events: [{at: later, dark: {hosts: [1]}}]", "events[0].at: only `launch`"),
    ("events: [{at_s: 1, step: move, dark: {hosts: [1]}}]", "exactly one trigger"),
    ("events: [{at_s: 1}]", "exactly one action"),
    ("events: [{at_s: 1, dark: {hosts: [1]}, loss: {pct: 1}}]", "exactly one action"),
    ("events: [{at_s: 1, after_s: 2, dark: {hosts: [1]}}]", "after_s and nth go with a step trigger"),
    ("events: [{at_s: 1, kill_router: 3}]", "events[0].kill_router: router 1 or 2"),
    ("events: [{at_s: 1, for_s: 3, kill_router: 1}]", "a killed router stays dead"),
    ("events: [{at_s: 1, whenever: 2, dark: {hosts: [1]}}]", "events[0].whenever: unknown key"),
    ("events: {at_s: 1}", "events: must be a list"),
    ("evnts: []", "evnts: unknown key"),
    ("events: [{step: 0, dark: {hosts: [1]}}]", "events[0].step"),
    ("events: [{at_s: .nan, dark: {hosts: [1]}}]", "must be a finite number"),
])
def test_a_bad_field_is_named(doc, where):
    with pytest.raises(ScenarioError) as e:
        parse(doc)
    assert str(e.value).startswith("s.yaml: ") and where in str(e.value), str(e.value)


def test_the_shipped_scenarios_parse():
    for path in sorted((REPO / "config" / "netlab").glob("*.yaml")):
        raw = yaml.safe_load(path.read_text())
        if "steps" in raw:  # a mission file lives there too
            continue
        assert parse_scenario(raw, IDS, str(path)).events


def test_events_fire_once_at_their_mission_time_and_revert_after_for_s():
    s = parse("events: [{at_s: 25, for_s: 15, partition: [[1, 2], [3, 4, 5]]}, {at: launch, dark: {hosts: [4]}}]")
    c = ScenarioClock(s)
    launch = c.launch(100.0)
    assert [(d.event.index, d.revert, d.planned_s) for d in launch] == [(1, False, 100.0)]
    assert c.due(200.0) == []  # the mission has not started: mission times mean nothing yet
    c.mission_started(210.0)
    c.mission_started(300.0)  # only the first start counts
    assert c.due(234.9) == []
    due = c.due(235.0)
    assert [(d.event.index, d.revert, d.planned_s) for d in due] == [(0, False, 235.0)]
    assert c.due(249.0) == []
    late = c.due(260.0)  # a late tick: the revert is reported with when it was due
    assert [(d.event.index, d.revert, d.planned_s) for d in late] == [(0, True, 250.0)]
    assert c.due(400.0) == [] and c.pending() == []


def test_a_late_tick_gets_apply_and_revert_together_in_order():
    c = ScenarioClock(parse("events: [{at_s: 1, for_s: 2, dark: {hosts: [1]}}]"))
    c.mission_started(0.0)
    assert [(d.revert, d.planned_s) for d in c.due(10.0)] == [(False, 1.0), (True, 3.0)]


def test_step_triggers_by_kind_phase_name_number_and_occurrence():
    s = parse("""
events:
  - {step: move, after_s: 2, dark: {hosts: [1]}}
  - {step: form line, dark: {hosts: [2]}}
  - {step: form, nth: 2, dark: {hosts: [3]}}
  - {step: 2, dark: {hosts: [4]}}
  - {step: hold, dark: {hosts: [5]}}
""")
    c = ScenarioClock(s)
    c.mission_started(0.0)
    for index, kind, phase, t in [(0, "takeoff", "takeoff", 0.0), (1, "form", "form polygon", 10.0),
                                  (2, "move", "move", 20.0), (3, "form", "form line", 30.0)]:
        c.step_started(index, kind, phase, t)
    fired = {d.event.index: d.planned_s for d in c.due(100.0)}
    assert fired == {0: 22.0, 1: 30.0, 2: 30.0, 3: 10.0}
    assert [e.index for e in c.pending()] == [4]  # no hold step: reported, not silently dropped


def test_state_folds_actions_and_a_revert_removes_only_its_own():
    s = parse("""
events:
  - {at: launch, loss: {hosts: all, pct: 20}}
  - {at: launch, loss: {hosts: [3], pct: 40, direction: out}}
  - {at: launch, rate: {hosts: drones, kbit_s: 128, queue_ms: 50}}
  - {at: launch, partition: [[ground, 1, 2], [3, 4, 5]]}
  - {at: launch, dark: {hosts: [5]}}
  - {at: launch, medium: {kbit_s: 500}}
""")
    st_ = NetState()
    for e in s.events:
        st_ = st_.apply(Due(e, False, 0.0))
    assert st_.host(1) == HostNet(20.0, 20.0, False, 128.0, 50.0, frozenset({3, 4, 5}))
    assert st_.host(3) == HostNet(40.0, 20.0, False, 128.0, 50.0, frozenset({GROUND, 1, 2}))
    assert st_.host(GROUND).rate_kbit_s is None and st_.host(GROUND).cut_from == frozenset({3, 4, 5})
    assert st_.host(5).dark
    assert st_.medium() == Medium(500.0)
    after = st_.apply(Due(s.events[1], True, 1.0))  # drone 3's extra loss ends; the 20 % stays
    assert after.host(3).loss_out_pct == 20.0
    healed = after.apply(Due(s.events[3], True, 2.0))
    assert healed.host(1).cut_from == frozenset() and healed.host(1).loss_in_pct == 20.0
    assert healed.apply(Due(s.events[4], True, 3.0)).host(5) == HostNet(20.0, 20.0, False, 128.0, 50.0)


def test_a_killed_router_changes_no_rule():
    e = parse("events: [{at_s: 1, kill_router: 1}]").events[0]
    assert e.action == KillRouter(1)
    assert NetState().apply(Due(e, False, 1.0)) == NetState()


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 4), st.booleans()), max_size=30))
def test_any_order_of_applies_and_reverts_leaves_exactly_the_active_ones(ops):
    """Whatever the order, the state equals a fresh fold of the events still active."""
    events = parse("""
events:
  - {at: launch, loss: {hosts: [1, 2], pct: 10}}
  - {at: launch, rate: {hosts: [2], kbit_s: 64}}
  - {at: launch, dark: {hosts: [3]}}
  - {at: launch, partition: [[1], [2, 3]]}
  - {at: launch, medium: {kbit_s: 100}}
""").events
    state = NetState()
    active: list[int] = []
    for idx, revert in ops:
        state = state.apply(Due(events[idx], revert, 0.0))
        if idx in active:
            active.remove(idx)
        if not revert:
            active.append(idx)
    fresh = NetState()
    for idx in active:
        fresh = fresh.apply(Due(events[idx], False, 0.0))
    for h in (GROUND, 1, 2, 3):
        assert state.host(h) == fresh.host(h)
    assert state.medium() == fresh.medium()


def test_partition_cut_sets_and_unnamed_hosts():
    p = Partition(((1, 2), (3,), (4, 5)))
    assert p.cut_from(1) == {3, 4, 5} and p.cut_from(3) == {1, 2, 4, 5}
    assert p.cut_from(GROUND) == frozenset()  # in no group: keeps every link
    assert Dark((1,)) != Rate((1,), 128)


# ----------------------------------------------------------------------------- the rogue host
def test_a_rogue_event_is_parsed_and_kept_apart_from_the_network_events() -> None:
    from agent.sim.netlab_scenario import Rogue

    raw = {"events": [{"at": "launch", "loss": {"hosts": "all", "pct": 5}},
                      {"step": "move", "for_s": 20, "rogue": {"mode": "fuzz", "count": 10000, "rate_hz": 1000,
                                                              "targets": [2], "seed": 7}},
                      {"at_s": 40, "rogue": {"mode": "spoof", "count": 500, "rate_hz": 50, "targets": [2],
                                             "ahead_of": 1}}]}
    sc = parse_scenario(raw, [1, 2, 3])
    assert sc.needs_rogue
    fuzz = sc.events[1].action
    assert fuzz == Rogue("fuzz", 5.0, 10000, 1000.0, (2,), None, 2.0, 7)
    assert sc.events[1].describe() == "rogue fuzz 10000 at 1000/s on 2"
    net, rogue = sc.split_rogue()
    assert [e.index for e in net.events] == [0] and [e.index for e in rogue.events] == [1, 2]
    assert not net.needs_rogue and not parse_scenario({"events": raw["events"][:1]}, [1, 2, 3]).needs_rogue


@pytest.mark.parametrize("body, message", [
    ({"mode": "sing"}, "events[0].rogue.mode: one of listen, fuzz, flood, spoof, replay (got 'sing')"),
    ({"mode": "fuzz"}, "events[0].rogue: an attack needs count or the event's for_s"),
    ({"mode": "fuzz", "count": 0}, "events[0].rogue.count: an integer in [1, 1000000000] (got 0)"),
    ({"mode": "fuzz", "count": 5, "targets": [9]}, "events[0].rogue.targets[0]: 9 is not a host"),
    ({"mode": "spoof", "count": 5, "targets": [2], "ahead_of": 2}, "events[0].rogue.ahead_of: another drone"),
    ({"mode": "fuzz", "count": 5, "rate_hz": 0}, "events[0].rogue.rate_hz: must be > 0 (got 0)"),
    ({"mode": "fuzz", "count": 5, "colour": 1}, "events[0].rogue.colour: unknown key"),
])
def test_a_bad_rogue_event_is_named(body, message) -> None:
    with pytest.raises(ScenarioError) as e:
        parse_scenario({"events": [{"at_s": 1, "rogue": body}]}, [1, 2, 3], "s.yaml")
    assert message in str(e.value)


def test_a_rogue_event_changes_no_host_rules() -> None:
    sc = parse_scenario({"events": [{"at_s": 1, "for_s": 5, "rogue": {"mode": "flood", "rate_hz": 10000}}]}, [1, 2])
    clock = ScenarioClock(sc)
    clock.mission_started(0.0)
    state = NetState()
    for d in clock.due(10.0):
        state = state.apply(d)
    assert state.active == () and state.host(1) == HostNet()
