import math

import numpy as np
import pytest

from agent.runtime.reference import FormationGeometry, FormationReference


def _ref(**kw) -> FormationReference:
    base = dict(shape="polygon", spacing_m=4.0, heading_rad=0.0, altitude_m=5.0, centre_ne_m=(0.0, 0.0))
    base.update(kw)
    return FormationReference(**base)


def test_centre_moves_at_its_speed_and_stops_at_the_goal() -> None:
    ref = _ref(centre_vel_ne_m_s=(2.0, 0.0), centre_goal_ne_m=(30.0, 0.0), stamp_s=10.0)
    assert np.allclose(ref.centre_at(10.0), [0, 0])
    assert np.allclose(ref.centre_at(15.0), [10, 0])
    assert np.allclose(ref.centre_at(100.0), [30, 0])
    rebased = ref.rebased(100.0)
    assert rebased.centre_vel_ne_m_s == (0.0, 0.0)
    assert np.allclose(rebased.centre_at(200.0), [30, 0])


def test_slot_trajectory_offsets_and_error_are_consistent() -> None:
    geo = FormationGeometry((3, 1, 2, 5, 4))
    ref = _ref(centre_vel_ne_m_s=(1.0, 0.0), stamp_s=0.0)
    traj = geo.slot_trajectory(ref, 1, t0_s=0.0, dt_s=0.05, steps=20)
    assert traj.shape == (20, 3)
    assert np.allclose(np.diff(traj[:, 0]), 0.05)
    assert np.allclose(traj[:, 2], -5.0)
    slots = geo.slots_ned_m(ref)
    off = geo.offsets_ned_m(ref, 1, [2, 5])
    assert np.allclose(off[0], slots[0] - slots[1]) and np.allclose(off[1], slots[0] - slots[4])
    positions = {i: slots[geo.index_of(i)] + [0.0, 0.0, 0.0] for i in geo.ids}
    assert geo.formation_error_m(ref, positions, 0.0) == pytest.approx(0.0, abs=1e-12)
    shifted = {i: p + [1.0, 0.0, 0.0] for i, p in positions.items()}
    assert geo.formation_error_m(ref, shifted, 0.0) == pytest.approx(1.0)
    assert math.isnan(geo.formation_error_m(ref, {}, 0.0))


def test_slot_assignment_permutes_slots() -> None:
    geo = FormationGeometry((1, 2, 3))
    ref = _ref(shape="line", spacing_m=2.0)
    plain = geo.slots_ned_m(ref)
    swapped = geo.slots_ned_m(_ref(shape="line", spacing_m=2.0, slot_of=(2, 1, 0)))
    assert np.allclose(swapped[0], plain[2]) and np.allclose(swapped[2], plain[0])


def test_vectorised_centres_match_scalar_centre() -> None:
    ref = _ref(centre_vel_ne_m_s=(1.2, -0.5), centre_goal_ne_m=(6.0, -2.5), stamp_s=3.0)
    times = np.linspace(0.0, 20.0, 401)
    assert np.allclose(ref.centres_at(times), np.stack([ref.centre_at(t) for t in times]), atol=1e-9)
    free = _ref(centre_vel_ne_m_s=(1.0, 1.0), stamp_s=0.0)
    assert np.allclose(free.centres_at(times), np.stack([free.centre_at(t) for t in times]))
