"""The chapter's own numbers (Code 39.6.2, Output 39.6.2, Exercise 39.6.2), reproduced with
agent.control's graph, formation and consensus functions, in 2D embedded in 3D NED."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.control import graph as g
from agent.control import formation as f

N, DT, GAIN, STEPS = 5, 0.05, 1.0, 400
ALT_M = 10.0


def _initial() -> np.ndarray:
    """The chapter's scattered start, rng(7) * 3.0, placed at one altitude (z = -10 m)."""
    x = np.full((N, 3), -ALT_M)
    x[:, :2] = np.random.default_rng(7).standard_normal((N, 2)) * 3.0
    return x


def _pentagon() -> np.ndarray:
    """The chapter's target: unit-radius pentagon, slot i at angle 2 pi i / 5 (heading 0)."""
    return f.formation_slots("circle", N, 1.0, heading_rad=0.0, altitude_m=ALT_M)


def _run(adj: np.ndarray, steps: int = STEPS) -> tuple[np.ndarray, list[float]]:
    """Every robot applies consensus_velocity over its own neighbours; returns the history."""
    slots = _pentagon()
    delta = f.offsets(slots)
    x = _initial()
    nbs = [g.neighbours(adj, i) for i in range(N)]
    history = [f.disagreement_rms(x, adj, slots)]
    for _ in range(steps):
        u = np.array([f.consensus_velocity(x[i], x[nb], delta[i, nb], GAIN) for i, nb in enumerate(nbs)])
        x = x + DT * u
        history.append(f.disagreement_rms(x, adj, slots))
    return x, history


def test_output_39_6_2_ring_pentagon() -> None:
    ring = g.ring(N)
    x, hist = _run(ring)
    assert f"{hist[0]:.4f}" == "5.1376"
    assert f"{hist[-1]:.4f}" == "0.0000"
    shape_error = f.formation_error_rms(x, _pentagon(), aligned=True)
    assert shape_error < 1e-9
    assert shape_error < 1e-2  # "converged to formation: True"
    assert np.allclose(x[:, 2], -ALT_M)  # the third axis stays put: 2D embedded in 3D


def test_pentagon_slots_match_the_chapter_formation() -> None:
    ang = 2.0 * np.pi * np.arange(N) / N
    assert np.allclose(_pentagon()[:, :2], np.stack([np.cos(ang), np.sin(ang)], axis=1))


def test_exercise_39_6_2_lambda_2_values() -> None:
    ring, path = g.ring(N), g.path(N)
    second = g.from_edges(N, [(i, (i + s) % N) for i in range(N) for s in (1, 2)])
    assert g.algebraic_connectivity(ring) == pytest.approx(2 - 2 * math.cos(2 * math.pi / 5), abs=1e-12)
    assert f"{g.algebraic_connectivity(ring):.3f}" == "1.382"
    assert f"{g.algebraic_connectivity(path):.3f}" == "0.382"
    assert g.algebraic_connectivity(second) == pytest.approx(5.0, abs=1e-12)


def _late_rate(hist: list[float]) -> float:
    """Fitted exponential decay rate (1/s) of the disagreement where it is well above round-off."""
    h = np.asarray(hist)
    idx = np.flatnonzero((h < 1e-2) & (h > 1e-9))
    slope = np.polyfit(idx * DT, np.log(h[idx]), 1)[0]
    return -float(slope)


def test_exercise_39_6_2_larger_lambda_2_converges_faster_at_the_predicted_rate() -> None:
    graphs = {
        "path": g.path(N),
        "ring": g.ring(N),
        "ring+second": g.from_edges(N, [(i, (i + s) % N) for i in range(N) for s in (1, 2)]),
    }
    rates = {}
    steps_to_1e6 = {}
    for name, adj in graphs.items():
        _, hist = _run(adj, steps=1200)
        lam2 = g.algebraic_connectivity(adj)
        # Forward Euler shrinks the slowest mode by (1 - dt k lambda_2) per step.
        predicted = -math.log(1.0 - DT * GAIN * lam2) / DT
        rates[name] = _late_rate(hist)
        assert rates[name] == pytest.approx(predicted, rel=0.02)
        assert g.certify(adj, GAIN).rate_1_s == pytest.approx(GAIN * lam2)
        steps_to_1e6[name] = int(np.argmax(np.asarray(hist) < 1e-6 * hist[0]))
    assert rates["path"] < rates["ring"] < rates["ring+second"]
    assert steps_to_1e6["path"] > steps_to_1e6["ring"] > steps_to_1e6["ring+second"] > 0


def test_a_split_graph_settles_in_two_pieces_and_is_reported_split() -> None:
    split = g.from_edges(N, [(0, 1), (2, 3), (3, 4)])
    cert = g.certify(split, GAIN)
    assert not cert.connected and cert.lambda_2 == 0.0 and cert.components == ((0, 1), (2, 3, 4))
    x, hist = _run(split, steps=800)
    slots = _pentagon()
    assert hist[-1] < 1e-9  # every *edge* is satisfied ...
    assert f.formation_error_rms(x, slots) > 0.5  # ... yet the pentagon never forms
    for piece in cert.components:  # each piece formed its own part, where it started
        ids = list(piece)
        assert f.formation_error_rms(x[ids], slots[ids]) < 1e-9
        assert np.allclose(x[ids].mean(axis=0), _initial()[ids].mean(axis=0))
