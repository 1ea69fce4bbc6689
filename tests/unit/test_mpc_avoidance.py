"""The MPC's own collision avoidance (agent.control.mpc, max_obstacles > 0): plain and property tests."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.control.mpc import DistributedMpc, MpcConfig, _keep_right

H = 20
RADIUS_M = 2.3


def _fly(mpc: DistributedMpc, p: np.ndarray, goal: np.ndarray, obstacle: np.ndarray, ticks: int
         ) -> tuple[np.ndarray, float, list]:
    """Closed loop on the MPC's own model (one 10 ms tick = a fifth of a 50 ms step)."""
    v = np.zeros(3)
    plans = np.repeat(obstacle[None, None, :], H, axis=1)
    closest = np.inf
    results = []
    for _ in range(ticks):
        r = mpc.solve(p, v, goal, obstacle_plans_ned_m=plans, obstacle_radii_m=np.array([RADIUS_M]))
        results.append(r)
        pos, vel = mpc.predict(p, v, np.repeat(r.command_vel_ned_m_s[None], H, axis=0))
        p, v = p + (pos[0] - p) * 0.2, v + (vel[0] - v) * 0.2
        closest = min(closest, float(np.linalg.norm(p - obstacle)))
    return p, closest, results


def test_a_plan_goes_round_a_drone_in_the_way_and_keeps_the_radius() -> None:
    # no wall-clock limit: only the iteration cap ends a solve (load-independent)
    mpc = DistributedMpc(MpcConfig(max_speed_xy_m_s=3.0, max_obstacles=4, time_limit_s=1.0))
    end, closest, results = _fly(mpc, np.array([0.0, 0.0, -5.0]), np.array([10.0, 0.0, -5.0]),
                                 np.array([4.0, 0.8, -5.0]), 500)
    assert np.linalg.norm(end - [10.0, 0.0, -5.0]) < 0.3  # through, to the goal
    assert closest > RADIUS_M - 0.15, closest  # soft rows, linearised: within a few cm of the radius
    solved = [r for r in results if r.source == "mpc"]
    assert len(solved) > 0.9 * len(results)
    assert max(r.avoid_rows for r in solved) > 0
    # without the avoidance rows the same flight runs straight through the drone
    plain = DistributedMpc(MpcConfig(max_speed_xy_m_s=3.0))
    p, v = np.array([0.0, 0.0, -5.0]), np.zeros(3)
    closest_plain = np.inf
    for _ in range(500):
        r = plain.solve(p, v, np.array([10.0, 0.0, -5.0]))
        pos, vel = plain.predict(p, v, np.repeat(r.command_vel_ned_m_s[None], H, axis=0))
        p, v = p + (pos[0] - p) * 0.2, v + (vel[0] - v) * 0.2
        closest_plain = min(closest_plain, float(np.linalg.norm(p - [4.0, 0.8, -5.0])))
    assert closest_plain < 1.0


def test_drones_out_of_reach_leave_the_answer_as_without_avoidance() -> None:
    cfg = dict(max_speed_xy_m_s=3.0, eps_abs=1e-6, eps_rel=1e-6, max_iter=4000, time_limit_s=1.0)
    with_rows = DistributedMpc(MpcConfig(max_obstacles=4, **cfg))
    without = DistributedMpc(MpcConfig(**cfg))
    p, v, goal = np.array([0.0, 0.0, -5.0]), np.array([1.0, 0.0, 0.0]), np.array([5.0, 2.0, -6.0])
    far = np.repeat(np.array([[[-30.0, 0.0, -5.0]], [[0.0, 40.0, -5.0]]]), H, axis=1)
    a = with_rows.solve(p, v, goal, obstacle_plans_ned_m=far, obstacle_radii_m=np.full(2, RADIUS_M))
    b = without.solve(p, v, goal)
    assert a.source == b.source == "mpc" and a.avoid_rows == 0
    assert np.allclose(a.command_vel_ned_m_s, b.command_vel_ned_m_s, atol=1e-3)
    assert np.allclose(a.plan_pos_ned_m, b.plan_pos_ned_m, atol=1e-2)


@settings(max_examples=40, deadline=None)
@given(lateral=st.floats(-1.5, 1.5), ahead=st.floats(3.0, 6.0), speed=st.floats(0.0, 2.5))
def test_every_solved_plan_keeps_the_radius_at_its_constrained_steps(lateral, ahead, speed) -> None:
    """Where the rows are met (slack 0), each constrained plan point is at least the radius from the
    drone's plan point: a half-space tangent to the sphere implies the distance."""
    mpc = DistributedMpc(MpcConfig(max_speed_xy_m_s=3.0, max_obstacles=4, max_iter=2000, time_limit_s=1.0))
    p, v = np.array([0.0, 0.0, -5.0]), np.array([speed, 0.0, 0.0])
    obstacle = np.repeat(np.array([[[ahead, lateral, -5.0]]]), H, axis=1)
    for _ in range(3):  # the second and third solves linearise about the previous plan
        r = mpc.solve(p, v, np.array([12.0, 0.0, -5.0]), obstacle_plans_ned_m=obstacle,
                      obstacle_radii_m=np.array([RADIUS_M]))
    if r.source != "mpc" or r.avoid_slack_m > 1e-3:
        return
    steps = np.arange(3, H, 4)  # every 4th step, the last included (the default stride)
    assert steps[-1] == H - 1
    d = np.linalg.norm(r.plan_pos_ned_m[steps] - obstacle[0, steps], axis=1)
    assert (d >= RADIUS_M - 2e-3).all(), d


def test_obstacle_input_is_validated() -> None:
    mpc = DistributedMpc(MpcConfig(max_obstacles=1))
    p = np.zeros(3)
    for plans, radii in ((np.zeros((2, H, 3)), np.ones(2)), (np.zeros((1, H - 1, 3)), np.ones(1)),
                         (np.zeros((1, H, 3)), np.ones(2)), (np.full((1, H, 3), np.nan), np.ones(1)),
                         (np.zeros((1, H, 3)), None)):
        try:
            mpc.solve(p, p, p, obstacle_plans_ned_m=plans, obstacle_radii_m=radii)
        except ValueError:
            continue
        raise AssertionError(f"accepted {plans.shape} / {radii}")
    try:
        DistributedMpc(MpcConfig()).solve(p, p, p, obstacle_plans_ned_m=np.zeros((1, H, 3)),
                                          obstacle_radii_m=np.ones(1))
    except ValueError:
        return
    raise AssertionError("an MPC without avoidance rows accepted obstacles")


def _keep_right_mpc(keep_right_deg: float) -> DistributedMpc:
    return DistributedMpc(MpcConfig(max_speed_xy_m_s=3.0, max_obstacles=4, time_limit_s=1.0,
                                    avoid_keep_right_rad=math.radians(keep_right_deg)))


def test_without_keep_right_a_drone_dead_ahead_stops_the_plan_short() -> None:
    # the tangent plane of a drone straight ahead faces straight back: nothing slides the plan round
    end, closest, _ = _fly(_keep_right_mpc(0.0), np.array([0.0, 0.0, -5.0]), np.array([10.0, 0.0, -5.0]),
                           np.array([4.0, 0.0, -5.0]), 500)
    assert np.linalg.norm(end - [10.0, 0.0, -5.0]) > 5.0


@pytest.mark.parametrize("start, goal, obstacle, right_sign", [
    ((0.0, 0.0), (10.0, 0.0), (4.0, 0.0), +1.0),    # north-bound: its right is east
    ((10.0, 0.0), (0.0, 0.0), (6.0, 0.0), -1.0),    # south-bound: west
    ((0.0, 0.0), (0.0, -10.0), (0.0, -4.0), +1.0),  # west-bound: north
])
def test_keep_right_swerves_right_of_a_drone_dead_ahead(start, goal, obstacle, right_sign) -> None:
    p0, g, ob = (np.array([*xy, -5.0]) for xy in (start, goal, obstacle))
    mpc = _keep_right_mpc(30.0)
    p, v = p0.copy(), np.zeros(3)
    plans = np.repeat(ob[None, None, :], H, axis=1)
    along = (g - p0) / np.linalg.norm(g - p0)
    right = np.array([-along[1], along[0], 0.0])  # NED: the right of (n, e) is (-e, n)
    sides, closest = [], np.inf
    for _ in range(500):
        r = mpc.solve(p, v, g, obstacle_plans_ned_m=plans, obstacle_radii_m=np.array([RADIUS_M]))
        pos, vel = mpc.predict(p, v, np.repeat(r.command_vel_ned_m_s[None], H, axis=0))
        p, v = p + (pos[0] - p) * 0.2, v + (vel[0] - v) * 0.2
        closest = min(closest, float(np.linalg.norm(p - ob)))
        if abs(float((p - ob) @ along)) < 0.5:  # abreast of the drone
            sides.append(float((p - ob) @ right))
    assert np.linalg.norm(p - g) < 0.3  # through, to the goal
    assert closest > RADIUS_M - 0.15, closest
    assert sides and min(sides) > 1.5, sides  # abreast of it, on its right side and clear
    east_or_north = right[1] if abs(right[1]) > 0.5 else right[0]
    assert np.sign(east_or_north) == right_sign  # the table's side is the right computed here


@settings(max_examples=200, deadline=None)
@given(n=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)),
       g=st.tuples(st.floats(-10, 10), st.floats(-10, 10), st.floats(-10, 10)),
       deg=st.floats(0.0, 60.0))
def test_keep_right_turns_a_normal_left_by_at_most_the_angle_and_keeps_it_unit(n, g, deg) -> None:
    v = np.array(n)
    if np.linalg.norm(v) < 1e-3:
        return
    v = v / np.linalg.norm(v)
    to_ref = np.array(g)
    nrm = v[None, :].copy()
    _keep_right(nrm, to_ref, math.radians(deg))
    out = nrm[0]
    assert abs(np.linalg.norm(out) - 1.0) < 1e-12  # still a unit normal: the row stays sufficient
    assert out[2] == v[2]  # turned about the down axis only
    h_in, h_out = v[:2], out[:2]
    cross = h_in[0] * h_out[1] - h_in[1] * h_out[0]  # > 0: turned right (north to east), NED
    assert cross <= 1e-12  # never to the right
    turned = math.atan2(abs(cross), float(h_in @ h_out)) if np.linalg.norm(h_in) > 1e-9 else 0.0
    assert turned <= math.radians(deg) + 1e-9
    if float(h_in @ to_ref[:2]) >= 0.0:  # the drone is not in the way to the reference
        assert np.array_equal(out, v)
