"""Dead-time prediction against a brute-force simulation of the same model."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.control.response import VelocityResponse, predict_path


def _brute(pos, vel, t0, query, d, tau, cmd_t, cmds, dt=1e-3):
    """Small exact steps of the same model, stepping onto every switch time (an independent path)."""
    p, v, t = np.array(pos, float), np.array(vel, float), t0
    held = np.array(vel, float)
    acts = np.asarray(cmd_t) + d
    out_p, out_v = [], []
    for q in query:
        while t < q - 1e-12:
            nxt = acts[acts > t + 1e-12]
            h = min(dt, q - t, (nxt[0] - t) if nxt.size else np.inf)
            k = np.searchsorted(acts, t + 1e-12, side="right") - 1
            u = held if k < 0 else cmds[k]
            a = np.exp(-h / tau)
            p = p + tau * (1 - a) * v + (h - tau * (1 - a)) * u
            v = a * v + (1 - a) * u
            t += h
        out_p.append(p.copy())
        out_v.append(v.copy())
    return np.array(out_p), np.array(out_v)


@settings(max_examples=60, deadline=None)
@given(
    d=st.floats(0.0, 0.5),
    tau_xy=st.floats(0.05, 1.5),
    tau_z=st.floats(0.05, 1.0),
    n_cmd=st.integers(0, 30),
    seed=st.integers(0, 10_000),
)
def test_matches_a_brute_force_simulation(d, tau_xy, tau_z, n_cmd, seed) -> None:
    rng = np.random.default_rng(seed)
    t0 = 10.0
    cmd_t = np.sort(rng.uniform(t0 - d - 0.05, t0 + 0.3, n_cmd))
    cmds = rng.uniform(-3, 3, (n_cmd, 3))
    pos, vel = rng.uniform(-5, 5, 3), rng.uniform(-2, 2, 3)
    query = np.sort(rng.uniform(t0, t0 + 0.3 + d, 4))
    tau = np.array([tau_xy, tau_xy, tau_z])
    p, v = predict_path(pos, vel, t0, query, d, tau, cmd_t, cmds)
    bp, bv = _brute(pos, vel, t0, query, d, tau, cmd_t, cmds)
    assert np.allclose(v, bv, atol=1e-6) and np.allclose(p, bp, atol=1e-6)


def test_a_step_sent_now_acts_only_after_the_dead_time() -> None:
    tau = np.array([0.5, 0.5, 0.25])
    q = np.array([0.0, 0.38, 0.38 + 0.5, 3.0])
    p, v = predict_path(np.zeros(3), np.zeros(3), 0.0, q, 0.38, tau, np.array([0.0]), np.array([[2.0, 0.0, 0.0]]))
    assert v[1, 0] == pytest.approx(0.0) and p[1, 0] == pytest.approx(0.0)
    assert v[2, 0] == pytest.approx(2.0 * (1 - np.exp(-1.0)))  # one time constant after the dead time
    assert v[3, 0] == pytest.approx(2.0 * (1 - np.exp(-(3.0 - 0.38) / 0.5)))
    assert np.allclose(v[:, 1:], 0.0)


def test_response_validates() -> None:
    VelocityResponse(0.5, 0.38, 0.25, 0.0)
    with pytest.raises(ValueError, match="tau_xy_s"):
        VelocityResponse(0.0, 0.1, 0.2, 0.1)
    with pytest.raises(ValueError, match="dead_time_z_s"):
        VelocityResponse(0.5, 0.1, 0.2, -0.1)


# ----------------------------------------------------------------------------- identification
from agent.control.response import ResponseIdentifier  # noqa: E402


def _fly(ident, tau, d, *, amp=1.5, seconds=15.0, rng=None, order2=None, tick=0.01, meas=0.02, noise=0.0):
    """Feed `ident` a vehicle (first order + dead time, or second order) flown by random steps."""
    rng = rng or np.random.default_rng(0)
    t, v, acc = 0.0, np.zeros(3), np.zeros(3)
    hist_t, hist_u = [], []
    u = np.zeros(3)
    next_step, next_meas = 0.0, 0.0
    dt = 0.001
    while t < seconds:
        if t >= next_step:
            u = rng.uniform(-amp, amp, 3) * np.array([1, 1, 0.3])
            next_step = t + rng.uniform(0.8, 2.5)
        if not hist_t or t - hist_t[-1] >= tick - 1e-9:
            hist_t.append(t); hist_u.append(u.copy())  # noqa: E702
            ident.add_command(t, u)
        k = np.searchsorted(hist_t, t - d, side="right") - 1
        ud = hist_u[k] if k >= 0 else np.zeros(3)
        if order2 is None:
            v = v + dt * (ud - v) / tau
        else:
            wn, zeta = order2
            acc = acc + dt * (wn * wn * (ud - v) - 2 * zeta * wn * acc)
            v = v + dt * acc
        t += dt
        if t >= next_meas:
            ident.add_measurement(t, np.round(v + noise * rng.standard_normal(3), 2))  # cm/s, like GPI
            next_meas = t + meas * rng.uniform(0.8, 1.2)
    return t


@pytest.mark.parametrize("tau, d", [(0.5, 0.38), (0.7, 0.08), (0.25, 0.0), (1.2, 0.2)])
def test_identifies_tau_and_dead_time_of_a_stepped_vehicle(tau, d) -> None:
    ident = ResponseIdentifier()
    now = _fly(ident, tau, d, noise=0.01)
    fits = ident.fit(now)
    for axis in ("north", "east"):
        f = fits[axis]
        assert f is not None and f.accepted, f
        assert f.tau_s == pytest.approx(tau, rel=0.1), f
        assert f.dead_time_s == pytest.approx(d, abs=0.03), f
        assert f.gain == pytest.approx(1.0, abs=0.05)


def test_hover_is_not_mistaken_for_information() -> None:
    ident = ResponseIdentifier()
    now = _fly(ident, 0.5, 0.3, amp=0.05, noise=0.01)
    fits = ident.fit(now)
    assert all(f is not None and not f.accepted and f.reason == "not excited" for f in fits.values())


def test_too_little_data_gives_nothing() -> None:
    ident = ResponseIdentifier()
    assert all(f is None for f in ident.fit(0.0).values())
    now = _fly(ident, 0.5, 0.3, seconds=1.0)
    assert all(f is None for f in ident.fit(now).values())


def test_an_underdamped_second_order_vehicle_is_fitted_or_refused_never_wildly_off() -> None:
    ident = ResponseIdentifier()
    now = _fly(ident, 0.0, 0.1, order2=(4.0, 0.5))
    f = ident.fit(now)["north"]
    assert f is not None
    if f.accepted:  # then it must describe the response's time scale
        assert 0.1 < f.tau_s < 1.0 and f.dead_time_s < 0.4


def test_window_forgets_old_data() -> None:
    ident = ResponseIdentifier(window_s=5.0)
    now = _fly(ident, 0.5, 0.3, seconds=30.0)
    assert len(ident._meas_t) < 700 and len(ident._cmd_t) < 1300  # 30 s would be 1500 and 3000
    assert ident.fit(now)["north"].accepted
