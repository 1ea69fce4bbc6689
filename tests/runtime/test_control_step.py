"""The control step's fallback ladder with the real MPC and the real safety filter.

The only fake is time: the MPC is wrapped so that it "takes" a scripted amount of virtual
time, which is how an over-budget solve is produced deterministically.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.control.mpc import DistributedMpc, MpcConfig
from agent.control.safety import SafetyConfig, make_safety_filter
from agent.runtime.clock import VirtualClock
from agent.runtime.control_step import (_FD_S, ControlStep, NeighbourInput, StepInput, _Predicted,
                                        filter_picture, neighbour_picture)

H, DT = 20, 0.05


class SlowMpc:
    def __init__(self, mpc: DistributedMpc, clock: VirtualClock) -> None:
        self.mpc, self.clock, self.delay_s = mpc, clock, 0.0

    def solve(self, *args, **kwargs):
        result = self.mpc.solve(*args, **kwargs)
        self.clock.advance(self.delay_s)
        return result


def _step(clock: VirtualClock) -> tuple[ControlStep, SlowMpc]:
    mpc = SlowMpc(DistributedMpc(MpcConfig(horizon_steps=H, dt_s=DT, max_neighbours=2, max_speed_xy_m_s=3.0, max_iter=4000, time_limit_s=0.5)), clock)
    safety = make_safety_filter(SafetyConfig(safety_distance_m=1.5, max_speed_xy_m_s=3.0, min_altitude_m=1.0))
    step = ControlStep(mpc, safety, clock, horizon_steps=H, dt_s=DT, max_neighbours=2,
                       consensus_gain=1.0, max_speed_m_s=3.0, mpc_budget_s=0.004)
    return step, mpc


def _input(now: float, pos, neighbours=()) -> StepInput:
    ref = np.tile([10.0, 0.0, -5.0], (H, 1))
    coupled = [nb for nb in neighbours if nb.formation_neighbour]
    offsets = np.array([[0.0, -4.0, 0.0]] * len(coupled)).reshape(-1, 3)
    return StepInput(now, np.asarray(pos, float), np.zeros(3), ref, offsets, tuple(neighbours))


def test_on_budget_mpc_command_is_used_and_filtered() -> None:
    clock = VirtualClock()
    step, mpc = _step(clock)
    out = step.run(_input(clock.now(), [0.0, 0.0, -5.0]))
    assert out.source == "mpc" and not out.mpc_over_budget
    assert out.command_vel_ned_m_s[0] > 0.5  # toward the reference, north
    assert out.plan_pos_ned_m.shape == (H, 3)
    assert out.certificate is not None and out.certificate.feasible


def test_over_budget_mpc_falls_back_in_the_same_tick() -> None:
    clock = VirtualClock()
    step, mpc = _step(clock)
    # first tick without a previous plan: the fallback is the consensus law
    mpc.delay_s = 0.010
    out = step.run(_input(clock.now(), [0.0, 0.0, -5.0]))
    assert out.mpc_over_budget and out.source == "consensus"
    assert np.linalg.norm(out.command_vel_ned_m_s) <= 3.0 * np.sqrt(3) + 1e-9
    # a good tick, then a late one: the previous plan, shifted, is used
    mpc.delay_s = 0.0
    good = step.run(_input(clock.now(), [0.0, 0.0, -5.0]))
    assert good.source == "mpc"
    clock.advance(DT)
    mpc.delay_s = 0.010
    late = step.run(_input(clock.now(), [0.1, 0.0, -5.0]))
    assert late.source == "shifted"
    # the shifted command is the good plan's next velocity, still passed through the filter
    assert late.certificate is not None


def test_no_own_state_holds_with_zero_velocity() -> None:
    clock = VirtualClock()
    step, _ = _step(clock)
    inp = StepInput(clock.now(), None, None, np.zeros((H, 3)), np.empty((0, 3)), ())
    out = step.run(inp)
    assert out.source == "hold" and np.array_equal(out.command_vel_ned_m_s, np.zeros(3))


def test_filter_overrides_an_mpc_command_toward_a_neighbour() -> None:
    clock = VirtualClock()
    step, _ = _step(clock)
    # a drone sits 2 m north, right on our path to the reference, and is not a formation neighbour
    blocker = NeighbourInput(9, np.array([2.0, 0.0, -5.0]), np.zeros(3), np.empty((0, 3)), DT, 0.0, False)
    pos = np.array([0.0, 0.0, -5.0])
    for _ in range(3):
        out = step.run(_input(clock.now(), pos, [blocker]))
        clock.advance(0.01)
    assert out.certificate is not None
    assert "neighbour:9" in out.certificate.active or out.certificate.correction_m_s > 0
    # the filtered closing speed toward the blocker is below what the MPC asked for
    to_blocker = (blocker.pos_ned_m - pos) / 2.0
    assert out.command_vel_ned_m_s @ to_blocker < out.requested_vel_ned_m_s @ to_blocker


def test_align_plan_shifts_by_age_and_extrapolates() -> None:
    plan = np.array([[float(k + 1), 0.0, 0.0] for k in range(H)])  # 1 m per plan step of 0.05 s
    nb = NeighbourInput(2, np.zeros(3), np.array([20.0, 0.0, 0.0]), plan, DT, 0.1, True)
    aligned = neighbour_picture([nb], DT, H).aligned_ned_m[0]
    # my step 0 is at age + dt = 0.15 s after its send time: its plan index 2 (3 m)
    assert aligned[0, 0] == pytest.approx(3.0)
    assert aligned[-1, 0] == pytest.approx(plan[-1, 0] + 20.0 * 0.1)
    no_plan = NeighbourInput(2, np.zeros(3), np.array([1.0, 0.0, 0.0]), np.empty((0, 3)), DT, 0.0, True)
    assert neighbour_picture([no_plan], DT, H).aligned_ned_m[0, 0, 0] == pytest.approx(DT)


def test_fallback_without_the_worker_is_filtered_and_uses_the_last_plan() -> None:
    clock = VirtualClock()
    step, mpc = _step(clock)
    pos = [0.0, 0.0, -5.0]
    cold = step.fallback(_input(clock.now(), pos))
    assert cold.source == "consensus" and cold.certificate is not None
    good = step.run(_input(clock.now(), pos))
    assert good.source == "mpc"
    clock.advance(DT)
    late = step.fallback(_input(clock.now(), pos))
    assert late.source == "shifted" and late.certificate is not None and late.mpc_over_budget
    no_state = step.fallback(StepInput(clock.now(), None, None, np.zeros((H, 3)), np.empty((0, 3)), ()))
    assert no_state.source == "hold"


def test_an_overload_cap_slows_the_request_and_the_own_age_widens_the_margin() -> None:
    from dataclasses import replace

    clock = VirtualClock()
    step, _ = _step(clock)
    free = step.run(_input(clock.now(), [0.0, 0.0, -5.0]))
    assert np.linalg.norm(free.command_vel_ned_m_s) > 1.0
    step2, _ = _step(clock)
    capped = step2.run(replace(_input(clock.now(), [0.0, 0.0, -5.0]), speed_cap_m_s=0.5))
    assert np.linalg.norm(capped.command_vel_ned_m_s) <= 0.5 + 1e-6
    # a neighbour 2.5 m ahead: with the own state 0.2 s old the filter keeps more distance
    nb = NeighbourInput(2, np.array([2.5, 0.0, -5.0]), np.zeros(3), np.empty((0, 3)), 0.0, 0.0, False)
    fresh = _step(clock)[0].run(_input(clock.now(), [0.0, 0.0, -5.0], [nb]))
    stale = _step(clock)[0].run(replace(_input(clock.now(), [0.0, 0.0, -5.0], [nb]), extra_age_s=0.2))
    assert stale.command_vel_ned_m_s[0] < fresh.command_vel_ned_m_s[0]
    assert stale.certificate.clearances_m[0][1] < fresh.certificate.clearances_m[0][1]


def _plan_positions_at(nb: NeighbourInput, times: np.ndarray) -> np.ndarray:
    """Reference: one neighbour's plan read at `times`, the formulation before the batch."""
    plan = nb.plan_pos_ned_m
    if plan.size == 0 or nb.plan_dt_s <= 0:
        return nb.pos_ned_m + times[:, None] * nb.vel_ned_m_s
    knots = np.vstack([nb.pos_ned_m, plan])
    last = knots.shape[0] - 1
    x = times / nb.plan_dt_s
    i0 = np.minimum(np.floor(x).astype(int), last)
    i1 = np.minimum(i0 + 1, last)
    frac = np.clip(x - i0, 0.0, 1.0)[:, None]
    out = knots[i0] + frac * (knots[i1] - knots[i0])
    beyond = x > last
    out[beyond] = knots[last] + (times[beyond] - last * nb.plan_dt_s)[:, None] * nb.vel_ned_m_s
    return out


def _plan_point_at(nb: NeighbourInput, t_s: float) -> np.ndarray:
    """Reference: the filter's reading of one plan at one time, before the batch."""
    plan, dt = nb.plan_pos_ned_m, nb.plan_dt_s
    n = plan.shape[0]
    x = max(t_s, 0.0) / dt
    if x >= n:
        return plan[n - 1] + (t_s - n * dt) * nb.vel_ned_m_s
    i = int(x)
    start = nb.pos_ned_m if i == 0 else plan[i - 1]
    return start + (x - i) * (plan[i] - start)


def _state_at(nb: NeighbourInput, lead: float) -> tuple[np.ndarray, np.ndarray]:
    t = nb.age_s + lead
    if nb.plan_pos_ned_m.size == 0 or nb.plan_dt_s <= 0:
        return nb.pos_ned_m + t * nb.vel_ned_m_s, nb.vel_ned_m_s
    p0 = _plan_point_at(nb, t)
    return p0, (_plan_point_at(nb, t + _FD_S) - p0) / _FD_S


@st.composite
def _neighbours(draw: st.DrawFn) -> list[NeighbourInput]:
    rng = np.random.default_rng(draw(st.integers(0, 10_000)))
    out = []
    for j in range(draw(st.integers(1, 8))):
        n = draw(st.sampled_from([0, 1, 5, H, H, 2 * H]))
        plan_dt = draw(st.sampled_from([DT, DT, 0.02, 0.1, 0.0]))
        # ages on the knots (whole plan steps) as well as between them
        age = draw(st.one_of(st.floats(0.0, 1.5), st.integers(0, 45).map(lambda m: m * DT)))
        out.append(NeighbourInput(j, rng.normal(size=3), rng.normal(size=3), rng.normal(size=(n, 3)), plan_dt, age,
                                  True))
    return out


@settings(max_examples=300, deadline=None)
@given(nbs=_neighbours(), lead=st.one_of(st.floats(0.0, 0.6), st.sampled_from([0.0, 0.05, 0.1, 0.38])))
def test_the_batched_picture_is_the_per_neighbour_formulation_bit_for_bit(nbs: list[NeighbourInput],
                                                                         lead: float) -> None:
    pic = neighbour_picture(nbs, DT, H, lead)
    for j, nb in enumerate(nbs):
        want = _plan_positions_at(nb, nb.age_s + lead + DT * np.arange(1, H + 1))
        assert pic.aligned_ned_m[j].tobytes() == want.tobytes()  # bits, signed zeros included
        p, v = _state_at(nb, lead) if lead > 0.0 else (nb.pos_ned_m, nb.vel_ned_m_s)
        assert pic.pos_ned_m[j].tobytes() == p.tobytes() and pic.vel_ned_m_s[j].tobytes() == v.tobytes()
    assert np.array_equal(pic.age_s, [nb.age_s for nb in nbs])


@settings(max_examples=300, deadline=None)
@given(nbs=_neighbours(), lead=st.one_of(st.floats(0.0, 0.6), st.sampled_from([0.0, 0.05, 0.1, 0.38])))
def test_the_filters_picture_between_solves_is_the_batch_bit_for_bit(nbs: list[NeighbourInput], lead: float) -> None:
    """filter_picture (the ticks between solves; Python floats for a few neighbours) reads every
    neighbour at now + lead exactly as neighbour_picture does."""
    want = neighbour_picture(nbs, DT, 0, lead)
    got = filter_picture(nbs, lead)
    for name in ("pos_ned_m", "vel_ned_m_s", "age_s"):
        a, b = getattr(got, name), getattr(want, name)
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), name
    assert got.aligned_ned_m.shape == want.aligned_ned_m.shape == (len(nbs), 0, 3)


@settings(max_examples=300, deadline=None)
@given(lead=st.one_of(st.floats(0.0, 1.2), st.integers(0, 25).map(lambda m: m * DT)),
       h=st.sampled_from([1, 5, H, 40]), seed=st.integers(0, 10_000))
def test_the_published_plan_is_np_interp_bit_for_bit(lead: float, h: int, seed: int) -> None:
    """The resampling onto the wire's time base keeps np.interp's arithmetic, on the knots too."""
    rng = np.random.default_rng(seed)
    step, _ = _step(VirtualClock())
    plan, pos = rng.normal(size=(h, 3)), rng.normal(size=3)
    m = math.floor(lead / DT + 1e-9)
    pred = _Predicted(pos, pos, rng.normal(size=(m, 3)), pos, pos, lead)
    got = step._publishable_plan(pred, plan)
    if lead == 0.0:
        assert got is plan
        return
    knots_t, knots = lead + DT * np.arange(h + 1), np.vstack([pos, plan])
    t = DT * np.arange(m + 1, h + 1)
    want = np.vstack([pred.committed, np.stack([np.interp(t, knots_t, knots[:, k]) for k in range(3)], axis=1)])
    assert got.tobytes() == want.tobytes()


def test_the_mpc_plans_round_a_drone_at_the_radius_the_filter_grows_with_its_data_age() -> None:
    """A lost drone is avoided at its last position with a 0.3 s age: the filter keeps
    D0 + 0.5 + 0.3 x neighbour_max_speed from it, so the MPC must plan to that radius too,
    or the filter holds the drone short of a plan that passes it at the radius at rest."""
    radius_m, speed_m_s, age_s = 2.3, 3.0, 0.3
    clock = VirtualClock()
    mpc = DistributedMpc(MpcConfig(horizon_steps=H, dt_s=DT, max_neighbours=2, max_speed_xy_m_s=3.0,
                                   max_iter=4000, time_limit_s=0.5, max_obstacles=4))
    seen: list[np.ndarray] = []
    solve = mpc.solve

    def recording_solve(*args, **kwargs):
        seen.append(np.array(kwargs["obstacle_radii_m"]))
        return solve(*args, **kwargs)

    mpc.solve = recording_solve  # type: ignore[method-assign]
    safety = make_safety_filter(SafetyConfig(safety_distance_m=1.5, max_speed_xy_m_s=3.0, min_altitude_m=1.0,
                                             neighbour_max_speed_m_s=speed_m_s))
    step = ControlStep(mpc, safety, clock, horizon_steps=H, dt_s=DT, max_neighbours=2, consensus_gain=1.0,
                       max_speed_m_s=3.0, mpc_budget_s=1.0, max_obstacles=4, avoid_radius_m=radius_m,
                       avoid_age_speed_m_s=speed_m_s)
    lost = NeighbourInput(9, np.array([5.0, 0.3, -5.0]), np.zeros(3), np.empty((0, 3)), DT, age_s, False)
    fresh = NeighbourInput(8, np.array([4.0, -4.0, -5.0]), np.zeros(3), np.empty((0, 3)), DT, 0.02, False)
    pos = np.array([0.0, 0.0, -5.0])
    inp = _input(clock.now(), pos, [lost, fresh])
    out = step.run(dataclasses.replace(inp, extra_age_s=0.1))
    assert np.allclose(seen[-1], radius_m + speed_m_s * (np.array([age_s, 0.02]) + 0.1))
    # Flown closed loop, the command followed exactly: the drone gets past, and its plans keep
    # the grown radius from the lost drone, not the radius at rest.
    vel = np.zeros(3)
    closest_m = math.inf
    plan_closest_m = math.inf
    ref = np.tile([10.0, 0.0, -5.0], (H, 1))
    for _ in range(300):
        out = step.run(StepInput(clock.now(), pos, vel, ref, np.zeros((0, 3)), (lost,)))
        vel = out.command_vel_ned_m_s
        pos = pos + vel * DT
        closest_m = min(closest_m, float(np.linalg.norm(pos - lost.pos_ned_m)))
        plan_closest_m = min(plan_closest_m, float(np.linalg.norm(out.plan_pos_ned_m - lost.pos_ned_m, axis=1).min()))
        clock.advance(DT)
    assert np.linalg.norm(pos - ref[0]) < 0.5  # past it, at the reference
    assert closest_m > radius_m + speed_m_s * age_s - 0.1
    # (soft rows: the plans came to 3.05 m of the 3.2; 2.10 without the growth)
    assert plan_closest_m > radius_m + 0.5 * speed_m_s * age_s


def test_the_mpc_climbs_over_the_drones_of_higher_id_only() -> None:
    """Of any two drones exactly one climbs over the other: the climb marks go by id."""
    clock = VirtualClock()
    mpc = DistributedMpc(MpcConfig(horizon_steps=H, dt_s=DT, max_neighbours=2, max_speed_xy_m_s=3.0,
                                   max_iter=4000, time_limit_s=0.5, max_obstacles=4,
                                   avoid_climb_rad=math.radians(30.0)))
    marks: list[list[bool]] = []
    solve = mpc.solve

    def recording_solve(*args, **kwargs):
        marks.append(list(kwargs["obstacle_climb"]))
        return solve(*args, **kwargs)

    mpc.solve = recording_solve  # type: ignore[method-assign]
    safety = make_safety_filter(SafetyConfig(safety_distance_m=1.5, max_speed_xy_m_s=3.0, min_altitude_m=1.0))
    step = ControlStep(mpc, safety, clock, horizon_steps=H, dt_s=DT, max_neighbours=2, consensus_gain=1.0,
                       max_speed_m_s=3.0, mpc_budget_s=1.0, max_obstacles=4, avoid_radius_m=2.3, drone_id=5)
    lower = NeighbourInput(2, np.array([4.0, 0.5, -5.0]), np.zeros(3), np.empty((0, 3)), DT, 0.02, False)
    higher = NeighbourInput(9, np.array([4.0, -3.0, -5.0]), np.zeros(3), np.empty((0, 3)), DT, 0.02, False)
    step.run(_input(clock.now(), [0.0, 0.0, -5.0], [lower, higher]))
    assert marks[-1] == [False, True]  # nearest first: drone 2 (not climbed over), then drone 9
