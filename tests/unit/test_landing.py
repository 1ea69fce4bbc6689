"""Moving off another drone's landing spot before landing straight down."""

from __future__ import annotations

import math

from hypothesis import given
from hypothesis import strategies as st

from agent.control.landing import landing_spot_velocity


def test_a_drone_over_another_moves_off_its_landing_spot_and_the_pair_splits() -> None:
    below = (2, (0.0, 0.0, -5.0))
    up = landing_spot_velocity((0.2, 0.0, -8.0), [below], 1, 2.0, 0.5)
    assert up is not None and up[0] > 0 and abs(up[1]) < 1e-9 and up[2] == 0.0  # away, horizontally
    assert math.isclose(math.hypot(*up), 0.5)
    a = landing_spot_velocity((0.0, 0.0, -8.0), [(2, (0.0, 0.0, -5.0))], 1, 2.0, 0.5)
    b = landing_spot_velocity((0.0, 0.0, -5.0), [(1, (0.0, 0.0, -8.0))], 2, 2.0, 0.5)
    assert a is not None and b is not None and a[1] * b[1] < 0  # exactly stacked: split by id
    assert landing_spot_velocity((3.0, 0.0, -8.0), [below], 1, 2.0, 0.5) is None  # clear


@given(st.lists(st.tuples(st.floats(-3, 3), st.floats(-3, 3)), min_size=1, max_size=6))
def test_landing_spot_velocity_is_horizontal_and_bounded(points: list[tuple[float, float]]) -> None:
    nbs = [(i + 2, (x, y, -5.0)) for i, (x, y) in enumerate(points)]
    v = landing_spot_velocity((0.0, 0.0, -6.0), nbs, 1, 2.0, 0.5)
    close = any(math.hypot(x, y) < 2.0 for x, y in points)
    assert (v is not None) == close
    if v is not None:
        assert v[2] == 0.0 and math.isclose(math.hypot(v[0], v[1]), 0.5)
