"""Mission progression: each step ends on its condition, references follow the mission."""

import numpy as np
import pytest

from agent.coordinator import DroneView, MissionCoordinator, MissionStep
from agent.runtime.reference import FormationReference

IDS = (1, 2, 3, 4, 5)


def _initial() -> FormationReference:
    return FormationReference("polygon", 4.0, 0.0, 5.0, (0.0, 0.0))


def _at_slots(coord: MissionCoordinator, t: float, airborne=True, landed=False, err=0.0) -> dict[int, DroneView]:
    ref = coord.reference
    slots = coord.geometry.slots_ned_m(ref)
    c = ref.centre_at(t)
    return {
        i: DroneView(slots[coord.geometry.index_of(i)] + [c[0] + err, c[1], 0.0], airborne, landed) for i in IDS
    }


def test_demo_mission_runs_through_every_step() -> None:
    steps = [
        MissionStep("takeoff"),
        MissionStep("form", shape="polygon", spacing_m=4.0),
        MissionStep("move", north_m=30.0, speed_m_s=2.0),
        MissionStep("form", shape="line", spacing_m=3.0),
        MissionStep("hold", duration_s=2.0),
        MissionStep("land"),
    ]
    coord = MissionCoordinator(steps, IDS, _initial(), settle_error_m=0.3, settle_time_s=1.0)
    on_ground = {i: DroneView(np.zeros(3), False, True) for i in IDS}
    status = coord.update(0.0, on_ground)
    assert status.step.kind == "takeoff" and status.command == "takeoff"
    assert coord.update(1.0, on_ground).step_index == 0  # nobody airborne yet
    t = 2.0
    status = coord.update(t, _at_slots(coord, t, err=2.0))
    assert status.step.kind == "form" and status.command == "fly"
    # a large error keeps the formation step going
    for _ in range(5):
        t += 0.5
        assert coord.update(t, _at_slots(coord, t, err=2.0)).step.kind == "form"
    # settled for settle_time_s -> move
    while coord.update(t, _at_slots(coord, t)).step.kind == "form":
        t += 0.2
    status = coord.update(t, _at_slots(coord, t))
    assert status.step.kind == "move"
    t_move = t
    while coord.update(t, _at_slots(coord, t)).step.kind == "move":
        t += 0.2
        assert t - t_move < 30
    # the centre travelled 30 m north at 2 m/s: about 15 s plus the settle time
    assert 15.0 <= t - t_move <= 17.5
    status = coord.update(t, _at_slots(coord, t))
    assert status.step.kind == "form" and status.reference.shape == "line"
    assert np.allclose(status.reference.centre_ne_m, (30.0, 0.0))
    while coord.update(t, _at_slots(coord, t)).step.kind != "land":
        t += 0.2
    status = coord.update(t, _at_slots(coord, t))
    assert status.command == "land" and not status.finished
    landed = {i: DroneView(np.zeros(3), False, True) for i in IDS}
    assert coord.update(t + 1, landed).finished


def test_formation_change_assigns_slots_by_least_travel() -> None:
    steps = [MissionStep("form", shape="line", spacing_m=3.0)]
    coord = MissionCoordinator(steps, (1, 2), FormationReference("line", 3.0, 0.0, 5.0, (0.0, 0.0)))
    # drone 1 sits where slot 1 is, drone 2 where slot 0 is: the assignment swaps them
    from agent.control.formation import formation_slots

    slots = formation_slots("line", 2, 3.0, 0.0, 5.0)
    status = coord.update(0.0, {1: DroneView(slots[1], True, False), 2: DroneView(slots[0], True, False)})
    assert status.reference.slot_of == (1, 0)
    assert status.formation_error_m == pytest.approx(0.0, abs=1e-9)


def test_step_timeout_advances() -> None:
    steps = [MissionStep("form", shape="polygon"), MissionStep("land")]
    coord = MissionCoordinator(steps, IDS, _initial(), step_timeout_s=10.0)
    far = {i: DroneView(np.array([100.0, 0, -5]), True, False) for i in IDS}
    assert coord.update(0.0, far).step.kind == "form"
    assert coord.update(10.5, far).step.kind == "land"


def test_unknown_step_kind_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown mission step"):
        MissionStep("loop-the-loop")


def test_slot_assignment_reaches_the_agents_through_the_wire() -> None:
    """The launcher's reference carries the Hungarian assignment; every agent flies the slot the
    coordinator judges it against (before wire v2 the agents flew id-order slots, and a pentagon ->
    line change crossed paths)."""
    from agent import wire
    from agent.control.formation import formation_slots
    from agent.runtime.coordination import reference_from_msg
    from agent.runtime.reference import FormationGeometry
    from agent.sim.mission_driver import reference_msg

    ids = (1, 2, 3)
    steps = [MissionStep("form", shape="line", spacing_m=3.0)]
    coord = MissionCoordinator(steps, ids, FormationReference("line", 3.0, 0.0, 5.0, (0.0, 0.0)))
    slots = formation_slots("line", 3, 3.0, 0.0, 5.0)
    where = {1: slots[2], 2: slots[0], 3: slots[1]}
    status = coord.update(0.0, {i: DroneView(p, True, False) for i, p in where.items()})
    assert status.reference.slot_of == (2, 0, 1)
    raw = wire.encode(reference_msg(status.reference, "form", 0.0, 1000, None))
    got = reference_from_msg(wire.decode(None, raw, {wire.COORDINATOR_ID}), None, 0.0, 2.0, len(ids))
    geo = FormationGeometry(ids)
    for k, drone_id in enumerate(ids):
        assert np.allclose(geo.slots_ned_m(got)[k], where[drone_id])
    # a coordinator for a swarm of another size: identity slots (all drones agree on that)
    assert reference_from_msg(wire.decode(None, raw, {wire.COORDINATOR_ID}), None, 0.0, 2.0, 4).slot_of == ()
