"""Ground truth from autopilot reports: resampling, interpolation, gaps, armed and landed state."""

from __future__ import annotations

import numpy as np

from agent.sim.autopilot_tap import MAX_GAP_S, truth_from_reports
from agent.sim.runreport import landed_flags


def test_reports_are_interpolated_onto_one_clock_since_the_run_start() -> None:
    samples = [(100.0, 1, 0.0, 0.0, -5.0), (100.2, 1, 2.0, 0.0, -5.0), (100.1, 2, 10.0, 0.0, -5.0)]
    t = truth_from_reports(samples, [], [1, 2], t0_s=99.0, period_s=0.05)
    assert t.times_s[0] == np.float64(1.0) and t.ids == (1, 2)
    k = int(np.argmin(np.abs(t.times_s - 1.1)))
    assert abs(t.pos_ned_m[k, 0, 0] - 1.0) < 1e-6  # halfway between drone 1's two reports
    assert np.isnan(t.pos_ned_m[0, 1, 0])  # drone 2 unknown before its first report


def test_a_silent_vehicle_is_unknown_not_frozen() -> None:
    samples = [(0.0, 1, 0.0, 0.0, -5.0), (0.1, 1, 0.1, 0.0, -5.0), (5.0, 1, 5.0, 0.0, -5.0)]
    t = truth_from_reports(samples, [], [1], t0_s=0.0, period_s=0.1)
    mid = (t.times_s > 0.1 + MAX_GAP_S) & (t.times_s < 4.9)
    assert mid.any() and np.isnan(t.pos_ned_m[mid, 0, 0]).all()


def test_landed_from_the_autopilots_own_verdict_despite_a_drifting_altitude() -> None:
    # PX4 SIH's altitude estimate drifted ~1 m over a flight: height alone says "not landed"
    times = np.arange(0.0, 20.01, 0.2)
    heights = np.interp(times, [0.0, 10.0, 20.0], [0.4, -5.0, -0.6])
    samples = [(float(t), 1, 0.0, 0.0, float(d)) for t, d in zip(times, heights)]
    armed = [(0.0, 1, True), (19.5, 1, False)]
    assert not landed_flags(truth_from_reports(samples, armed, [1], 0.0, 0.5))[1]
    on_ground = [(0.0, 1, True), (5.0, 1, False), (19.0, 1, True)]
    t = truth_from_reports(samples, armed, [1], 0.0, 0.5, on_ground)
    assert landed_flags(t)[1]
    still_armed = truth_from_reports(samples, [(0.0, 1, True)], [1], 0.0, 0.5, on_ground)
    assert not landed_flags(still_armed)[1]


def test_a_disarm_heard_after_the_last_position_still_counts() -> None:
    # Seen on real ArduCopter: the run ended right after the disarm heartbeats, before the next
    # position report; the vehicles were down and disarmed but judged "armed" at the grid's end.
    samples = [(t, 1, 0.0, 0.0, -0.02) for t in np.arange(0.0, 10.01, 0.25)]
    armed = [(0.0, 1, True), (10.13, 1, False)]  # off the 0.05 s grid, as real ones are
    t = truth_from_reports(samples, armed, [1], 0.0, 0.05)
    assert t.times_s[-1] >= 10.13 and not t.armed[-1, 0]
    assert np.isfinite(t.pos_ned_m[-1, 0]).all()  # the last position held over the short tail
    assert landed_flags(t)[1]
    late = truth_from_reports(samples, [(0.0, 1, True), (10.0 + 2 * MAX_GAP_S, 1, False)], [1], 0.0, 0.05)
    assert late.times_s[-1] < 10.0 + 0.05 and not landed_flags(late)[1]  # too late to vouch for
