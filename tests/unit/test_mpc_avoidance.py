"""The MPC's own collision avoidance (agent.control.mpc, max_obstacles > 0): plain and property tests."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st

from agent.control.mpc import DistributedMpc, MpcConfig, _climb_over, _keep_right, _reach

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


# ---------------------------------------------------------------- the batched rows = the per-step loop
_INF = 1.0e30  # OSQP_INFTY


def _keep_right_before(nrm: np.ndarray, to_ref: np.ndarray, max_rad: float | np.ndarray) -> None:
    """Reference: `_keep_right` before the batch, one way to the reference for all rows (and one
    angle for all, or one per row)."""
    gx, gy = float(to_ref[0]), float(to_ref[1])
    glen = math.hypot(gx, gy)
    if glen < 1e-9:
        return
    nh = np.hypot(nrm[:, 0], nrm[:, 1])
    ok = nh > 1e-9
    squarely = np.where(ok, -(nrm[:, 0] * gx + nrm[:, 1] * gy) / (np.where(ok, nh, 1.0) * glen), 0.0)
    ang = -max_rad * np.clip(squarely, 0.0, 1.0)
    cs, sn = np.cos(ang), np.sin(ang)
    n0 = nrm[:, 0].copy()
    nrm[:, 0] = cs * n0 - sn * nrm[:, 1]
    nrm[:, 1] = sn * n0 + cs * nrm[:, 1]


def _avoid_bounds_before(mpc: DistributedMpc, p0: np.ndarray, v0: np.ndarray, obs: np.ndarray,
                         radii: np.ndarray, ref_rel: np.ndarray) -> tuple[np.ndarray, np.ndarray, int] | None:
    """Reference: `DistributedMpc._avoid_bounds` before the batch (a Python loop over the constrained
    steps), as (the A values of every slot, the slots' lower bounds, rows used) without touching
    OSQP; None when no drone is near (the tick leaves A and the bounds alone)."""
    c = mpc.config
    steps = mpc._av_steps
    per = c.avoid_rows_per_step
    if mpc._prev_u is not None:
        pbar = (mpc._av_g @ mpc._prev_u.T.reshape(-1) + mpc._av_f @ v0).reshape(-1, 3) + p0
    else:
        pbar = p0 + mpc._av_t_s[:, None] * v0
    pj = obs[:, steps, :]
    diff = pbar[None, :, :] - pj
    dist = np.sqrt(np.einsum("kti,kti->kt", diff, diff))
    gap = dist - radii[:, None]
    near = gap < c.avoid_activation_m
    if not near.any():
        return None
    offsets = np.cumsum([0] + [per * 3 * (t + 1) for t in steps])
    vals = np.zeros(offsets[-1])
    lo = np.full(len(steps) * per, -_INF)
    free = p0 + mpc._av_fp * v0
    used = 0
    for ti in np.nonzero(near.any(axis=0))[0].tolist():
        ks = np.nonzero(near[:, ti])[0]
        if ks.size > per:
            ks = ks[np.argsort(gap[ks, ti], kind="stable")[:per]]
        d = diff[ks, ti]
        length = dist[ks, ti][:, None]
        flat = length[:, 0] < 1e-9
        if flat.any():
            d[flat] = p0 - pj[ks[flat], ti]
            length[flat, 0] = np.maximum(np.linalg.norm(d[flat], axis=1), 1e-9)
        nrm = d / length
        if c.avoid_keep_right_rad > 0.0:  # turned by the way's reach towards each drone, at most 1
            to_ref = ref_rel[steps[ti]] + p0 - pbar[ti]
            reach = np.minimum(np.hypot(to_ref[0], to_ref[1]) / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9), 1.0)
            _keep_right_before(nrm, to_ref, c.avoid_keep_right_rad * reach)
        t = steps[ti]
        seg = nrm[:, :, None] * mpc._gp[None, :, t, :t + 1]
        vals[offsets[ti]:offsets[ti] + seg.size] = seg.reshape(-1)
        lo[ti * per + np.arange(ks.size)] = np.einsum("si,si->s", nrm, pj[ks, ti] - free[ti]) + radii[ks]
        used += ks.size
    return vals, lo, used


class _MatRecorder:
    """Stands in for OSQP's matrix update: keeps what the MPC would have written into A."""

    def __init__(self) -> None:
        self.calls: list[tuple[np.ndarray, np.ndarray]] = []

    def __call__(self, a_x: np.ndarray, a_idx: np.ndarray) -> None:
        self.calls.append((a_x.copy(), a_idx.copy()))


_MPCS: dict[tuple, DistributedMpc] = {}


def _linearisation_points(mpc: DistributedMpc, p0: np.ndarray, v0: np.ndarray) -> np.ndarray:
    """(T, 3) the plan points the rows are linearised about, as `_avoid_bounds` makes them."""
    if mpc._prev_u is not None:
        return (mpc._av_g @ mpc._prev_u.T.reshape(-1) + mpc._av_f @ v0).reshape(-1, 3) + p0
    return p0 + mpc._av_t_s[:, None] * v0


def _recording_mpc(h: int, stride: int, per: int, max_obstacles: int, keep_right: bool) -> DistributedMpc:
    key = (h, stride, per, max_obstacles, keep_right)
    if key not in _MPCS:
        mpc = DistributedMpc(MpcConfig(horizon_steps=h, max_obstacles=max_obstacles, avoid_stride=stride,
                                       avoid_rows_per_step=per,
                                       avoid_keep_right_rad=math.radians(30.0) if keep_right else 0.0))
        mpc._raw_av.update_data_mat = _MatRecorder()
        _MPCS[key] = mpc
    return _MPCS[key]


@st.composite
def _obstacle_sets(draw: st.DrawFn) -> tuple:
    h = draw(st.sampled_from([6, 20]))
    stride = draw(st.sampled_from([1, 3, 4]))
    per = draw(st.integers(1, 6))
    k = draw(st.integers(1, 16))
    keep_right = draw(st.booleans())
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    grid = draw(st.booleans())  # integer coordinates and speeds: exact ties in distance and gap
    spread_m = draw(st.sampled_from([1.0, 3.0, 40.0]))  # 40: mostly no drone near
    mpc = _recording_mpc(h, stride, per, k + 2, keep_right)
    p0 = rng.integers(-3, 4, 3).astype(float) if grid else rng.normal(size=3) * 5.0
    still = draw(st.booleans())  # at rest, no plan: the plan points are the drone's own point
    v0 = np.zeros(3) if still else rng.integers(-1, 2, 3).astype(float) if grid else rng.normal(size=3)
    prev_u = None if still or grid or draw(st.booleans()) else rng.normal(size=(h, 3))
    mpc._prev_u = prev_u
    pbar = _linearisation_points(mpc, p0, v0)
    pbar_h = np.zeros((h, 3))
    pbar_h[mpc._av_steps] = pbar
    if grid:
        obs = pbar_h[None] + rng.integers(-2, 3, (k, h, 3)).astype(float)
        radii = rng.integers(0, 3, k).astype(float)
    else:
        obs = pbar_h[None] + rng.normal(size=(k, h, 3)) * spread_m
        radii = rng.uniform(0.0, 3.0, k)
    for j in range(k):  # some drones a copy of another (tied gaps), some on the plan point (flat)
        kind = draw(st.sampled_from(["own", "own", "copy", "flat"]))
        if kind == "copy" and j:
            obs[j], radii[j] = obs[j - 1], radii[j - 1]
        elif kind == "flat":
            obs[j, mpc._av_steps] = pbar
    ref_rel = rng.normal(size=(h, 3)) * draw(st.sampled_from([0.0, 1.0, 10.0]))
    above = rng.random(h) < draw(st.sampled_from([0.0, 0.5, 1.0]))
    ref_rel[above, :2] = pbar_h[above, :2] - p0[:2]  # straight above or below: no way to turn for
    return mpc, p0, v0, obs, radii, ref_rel


def _what_it_covers(mpc: DistributedMpc, p0: np.ndarray, v0: np.ndarray, obs: np.ndarray, radii: np.ndarray,
                    ref_rel: np.ndarray) -> list[str]:
    """Labels for hypothesis' statistics: the cases the batch has to get right."""
    pbar = _linearisation_points(mpc, p0, v0)
    dist = np.linalg.norm(pbar[None] - obs[:, mpc._av_steps], axis=2)
    gap = dist - radii[:, None]
    near = gap < mpc.config.avoid_activation_m
    crowded = near.sum(axis=0) > mpc.config.avoid_rows_per_step
    if not near.any():
        return ["no drone near"]
    out = []
    if crowded.any():
        out.append("more drones near than rows at a step")
        tied = [len(set(gap[near[:, t], t].tolist())) < near[:, t].sum() for t in np.nonzero(crowded)[0]]
        if any(tied):
            out.append("tied gaps at a crowded step")
    if (near & (dist < 1e-9)).any():
        out.append("a drone's plan point on the linearisation point (no direction)")
    if near.any(axis=0).sum() > 1:
        out.append("rows at more than one step")
    if mpc.config.avoid_keep_right_rad > 0.0:
        to_ref = ref_rel[mpc._av_steps] + p0 - pbar
        level = np.hypot(to_ref[:, 0], to_ref[:, 1])[near.any(axis=0)] < 1e-9
        out.append("keep right, " + ("some steps without a way to turn for" if level.any() else "every step turns"))
    return out


@settings(max_examples=400, deadline=None)
@given(case=_obstacle_sets())
def test_the_batched_avoidance_rows_are_the_per_step_loop_bit_for_bit(case: tuple) -> None:
    mpc, p0, v0, obs, radii, ref_rel = case
    want = _avoid_bounds_before(mpc, p0, v0, obs, radii, ref_rel)
    recorder = mpc._raw_av.update_data_mat
    recorder.calls.clear()
    lo_before = mpc._lo_av.copy()
    used = mpc._avoid_bounds(p0, v0, obs, radii, ref_rel)
    for label in _what_it_covers(mpc, p0, v0, obs, radii, ref_rel):
        event(label)
    if want is None:
        assert used == 0 and not recorder.calls
        assert mpc._lo_av.tobytes() == lo_before.tobytes()
        return
    vals, lo, used_want = want
    assert used == used_want
    (a_x, a_idx), = recorder.calls
    assert np.array_equal(a_idx, mpc._av_all_idx)
    assert a_x.tobytes() == vals.tobytes()  # bits, signed zeros included
    assert mpc._lo_av[mpc._row_avoid:].tobytes() == lo.tobytes()
    assert mpc._lo_av[:mpc._row_avoid].tobytes() == lo_before[:mpc._row_avoid].tobytes()


@settings(max_examples=200, deadline=None)
@given(rows=st.integers(1, 12), seed=st.integers(0, 2**32 - 1), deg=st.floats(0.0, 60.0),
       scale=st.sampled_from([0.0, 1e-10, 1.0, 10.0]), per_row=st.booleans())
def test_keep_right_with_one_way_per_row_is_the_rows_one_at_a_time(rows: int, seed: int, deg: float,
                                                                    scale: float, per_row: bool) -> None:
    rng = np.random.default_rng(seed)
    nrm = rng.normal(size=(rows, 3))
    nrm /= np.linalg.norm(nrm, axis=1)[:, None]
    nrm[rng.random(rows) < 0.2, :2] = 0.0  # straight up or down: no horizontal part
    to_ref = rng.normal(size=(rows, 3)) * scale
    rad = math.radians(deg) * (rng.random(rows) if per_row else np.ones(rows))  # one angle per row, or one for all
    got = nrm.copy()
    _keep_right(got, to_ref, rad if per_row else float(rad[0]))
    for r in range(rows):
        want = nrm[r:r + 1].copy()
        _keep_right_before(want, to_ref[r], float(rad[r]))
        assert got[r].tobytes() == want[0].tobytes()


def test_a_flight_with_the_batched_rows_is_the_flight_with_the_per_step_loop() -> None:
    """End to end, keep right on, a drone dead ahead and two beside the way: the same QP data every
    tick, so OSQP's answers are the same bits."""
    def make() -> DistributedMpc:
        return DistributedMpc(MpcConfig(max_speed_xy_m_s=3.0, max_obstacles=4, avoid_rows_per_step=2,
                                        time_limit_s=1.0, avoid_keep_right_rad=math.radians(30.0)))

    new, old = make(), make()

    def before(p0, v0, obs, radii, ref_rel, climb=None) -> int:  # noqa: ANN001 - _avoid_bounds' signature
        assert climb is None  # no climb marks in this flight
        out = _avoid_bounds_before(old, p0, v0, obs, radii, ref_rel)
        if out is None:
            return 0
        vals, lo, used = out
        old._lo_av[old._row_avoid:] = lo
        old._raw_av.update_data_mat(vals, old._av_all_idx)
        return used

    old._avoid_bounds = before
    goal = np.array([10.0, 0.0, -5.0])
    drones = np.array([[4.0, 0.0, -5.0], [5.0, 1.5, -5.0], [5.0, -1.5, -5.2]])
    plans = np.repeat(drones[:, None, :], H, axis=1)
    radii = np.full(3, RADIUS_M)
    p, v = np.array([0.0, 0.0, -5.0]), np.zeros(3)
    rows = 0
    for _ in range(150):
        a = new.solve(p, v, goal, obstacle_plans_ned_m=plans, obstacle_radii_m=radii)
        b = old.solve(p, v, goal, obstacle_plans_ned_m=plans, obstacle_radii_m=radii)
        assert (a.source, a.status, a.iterations, a.avoid_rows) == (b.source, b.status, b.iterations, b.avoid_rows)
        assert a.plan_cmd_ned_m_s.tobytes() == b.plan_cmd_ned_m_s.tobytes()
        rows += a.avoid_rows
        pos, vel = new.predict(p, v, np.repeat(a.command_vel_ned_m_s[None], H, axis=0))
        p, v = p + (pos[0] - p) * 0.2, v + (vel[0] - v) * 0.2
    assert rows > 150  # the rows were in use: more than one per tick on average


# ---------------------------------------------------------------- climb over
@settings(max_examples=200, deadline=None)
@given(n=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)),
       g=st.tuples(st.floats(-10, 10), st.floats(-10, 10), st.floats(-10, 10)),
       deg=st.floats(0.0, 60.0), marked=st.booleans(), dist_m=st.floats(0.1, 6.0))
def test_climb_over_raises_a_marked_normal_by_at_most_the_angle_and_keeps_it_unit(n, g, deg, marked,
                                                                                  dist_m) -> None:
    v = np.array(n)
    if np.linalg.norm(v) < 1e-3:
        return
    v = v / np.linalg.norm(v)
    to_ref = np.array(g)[None, :]
    nrm = v[None, :].copy()
    _climb_over(nrm, to_ref, np.array([marked]), math.radians(deg), _reach(to_ref, v[None, :] * dist_m))
    out = nrm[0]
    assert abs(np.linalg.norm(out) - 1.0) < 1e-12  # still a unit normal: the row stays sufficient
    assert out[2] <= v[2] + 1e-12  # never lowered (up is -z)
    h_in, h_out = v[:2], out[:2]
    if np.linalg.norm(h_out) > 1e-9 and np.linalg.norm(h_in) > 1e-9:  # same horizontal heading
        assert abs(h_in[0] * h_out[1] - h_in[1] * h_out[0]) < 1e-9 and float(h_in @ h_out) > 0.0
    rise = math.asin(min(1.0, -out[2])) - math.asin(max(-1.0, min(1.0, -v[2])))
    assert rise <= math.radians(deg) + 1e-9
    if np.linalg.norm(h_in) > 1e-9:  # a way shorter than the drone is far reaches it only in part
        reach = min(1.0, float(np.linalg.norm(to_ref[0, :2])) / (dist_m * float(np.linalg.norm(h_in))))
        assert rise <= math.radians(deg) * reach + 1e-9
    if not marked or float(h_in @ to_ref[0, :2]) >= 0.0:  # not marked, or not in the way
        assert np.array_equal(out, v)


def _climb_mpc(climb_deg: float) -> DistributedMpc:
    return DistributedMpc(MpcConfig(max_speed_xy_m_s=3.0, max_obstacles=4, time_limit_s=1.0,
                                    avoid_keep_right_rad=math.radians(30.0),
                                    avoid_climb_rad=math.radians(climb_deg)))


@pytest.mark.parametrize("climb", [True, False])
def test_climb_over_passes_over_a_drone_marked_and_keeps_level_past_one_not_marked(climb: bool) -> None:
    p, g, ob = np.array([0.0, 0.0, -5.0]), np.array([10.0, 0.0, -5.0]), np.array([4.0, 0.0, -5.0])
    mpc = _climb_mpc(30.0)
    v = np.zeros(3)
    plans = np.repeat(ob[None, None, :], H, axis=1)
    highest, closest = 0.0, np.inf
    for _ in range(500):
        r = mpc.solve(p, v, g, obstacle_plans_ned_m=plans, obstacle_radii_m=np.array([RADIUS_M]),
                      obstacle_climb=np.array([climb]))
        pos, vel = mpc.predict(p, v, np.repeat(r.command_vel_ned_m_s[None], H, axis=0))
        p, v = p + (pos[0] - p) * 0.2, v + (vel[0] - v) * 0.2
        highest = max(highest, -5.0 - float(p[2]))
        closest = min(closest, float(np.linalg.norm(p - ob)))
    assert np.linalg.norm(p - g) < 0.3  # through, to the goal, and back down to its altitude
    assert closest > RADIUS_M - 0.15, closest
    if climb:
        assert highest > 0.5, highest  # went over it, not only round it
    else:
        assert highest < 0.05, highest  # the plain rows: level


def test_a_drone_parked_next_to_a_higher_id_stays_level_on_its_goal() -> None:
    """The goal is 2.45 m from a still drone it must climb over: the level row is met there, a
    row raised by the full 30 deg would need 2.3 / cos 30 = 2.66 m and hold the drone 0.3 m up."""
    g = np.array([0.0, 0.0, -5.0])
    p = _park_beside_a_still_drone(_climb_mpc(30.0), g, climb=True)
    # On its goal and level: 0.014 m off. Without the reach it ended 0.55 m off and 0.29 m up,
    # with the reach in climb over only 0.16 m off (keep right's tilted row, sideways).
    assert np.linalg.norm(p - g) < 0.05, p
    assert abs(p[2] - g[2]) < 0.05, p


def test_a_drone_parked_next_to_another_stays_on_its_goal_with_keep_right() -> None:
    """Keep right's row tilted by the full 30 deg needs 2.66 m sideways too: without the reach
    the drone parked 0.16 m off its goal (0.3 m is the battery's arrival), now 0.014 m."""
    g = np.array([0.0, 0.0, -5.0])
    p = _park_beside_a_still_drone(_keep_right_mpc(30.0), g, climb=False)
    assert np.linalg.norm(p - g) < 0.05, p


def _park_beside_a_still_drone(mpc: DistributedMpc, goal: np.ndarray, climb: bool) -> np.ndarray:
    """Fly from 1.5 m short of the goal to it, with a still drone 2.45 m beyond it (marked for
    climb over or not); the position after 400 ticks."""
    ob = goal + np.array([2.45, 0.0, 0.0])
    p, v = goal - np.array([1.5, 0.0, 0.0]), np.zeros(3)
    plans = np.repeat(ob[None, None, :], H, axis=1)
    for _ in range(400):
        r = mpc.solve(p, v, goal, obstacle_plans_ned_m=plans, obstacle_radii_m=np.array([RADIUS_M]),
                      obstacle_climb=np.array([climb]))
        pos, vel = mpc.predict(p, v, np.repeat(r.command_vel_ned_m_s[None], H, axis=0))
        p, v = p + (pos[0] - p) * 0.2, v + (vel[0] - v) * 0.2
    return p


def test_climb_over_marks_are_validated() -> None:
    mpc = _climb_mpc(30.0)
    p = np.array([0.0, 0.0, -5.0])
    plans = np.repeat(np.array([[4.0, 0.0, -5.0]])[:, None, :], H, axis=1)
    with pytest.raises(ValueError, match="obstacle_climb"):
        mpc.solve(p, np.zeros(3), p + [10.0, 0.0, 0.0], obstacle_plans_ned_m=plans,
                  obstacle_radii_m=np.array([RADIUS_M]), obstacle_climb=np.array([True, False]))
