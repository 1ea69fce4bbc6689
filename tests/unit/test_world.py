"""sitl_mock.world: one clock, ground truth, separation monitor, writers, world config."""

from __future__ import annotations

import csv
import itertools
import json
import logging
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.geo import GeoPoint, geodetic_to_ned
from sitl_mock.vehicle import Vehicle, VehicleParams
from sitl_mock.world import (
    CollisionEvent,
    SeparationMonitor,
    World,
    WorldConfigError,
    default_start_positions,
    load_world_config,
    make_world,
    parse_world_config,
)

P = VehicleParams()
ORIGIN = GeoPoint(47.397742, 8.545594, 488.0)


def hovering(pos_ned_m: tuple[float, float, float], seed: int = 0) -> Vehicle:
    v = Vehicle(P, pos_ned_m, seed=seed, ground_z_m=0.0)
    v.set_armed(True)
    return v


def head_on_world(lateral_offset_m: float, **kw) -> World:
    """1 and 2 fly head-on at 4 m/s, offset sideways; 3 hovers far away."""
    v1 = hovering((0.0, 0.0, -10.0))
    v2 = hovering((40.0, lateral_offset_m, -10.0))
    v3 = hovering((0.0, 100.0, -10.0))
    v1.command_velocity((4.0, 0.0, 0.0))
    v2.command_velocity((-4.0, 0.0, 0.0))
    return World({2: v2, 1: v1, 3: v3}, **kw)


# --------------------------------------------------------------------- clock
def test_one_clock_for_all_vehicles_and_truth_at_its_rate() -> None:
    w = head_on_world(3.0, physics_dt_s=0.005, truth_rate_hz=20.0)
    assert w.ids == (1, 2, 3)
    w.run_until(1.0)
    assert w.steps == 200 and w.time_s == pytest.approx(1.0)
    assert all(v.time_s == pytest.approx(1.0) for v in w.vehicles.values())
    t = w.truth.times_s
    assert len(t) == 21 and t[0] == 0.0
    np.testing.assert_allclose(np.diff(t), 0.05)
    np.testing.assert_array_equal(w.truth.pos_ned_m[-1, 0], w.vehicles[1].pos_ned_m)
    np.testing.assert_array_equal(w.truth.vel_ned_m_s[-1, 1], w.vehicles[2].vel_ned_m_s)
    assert w.truth.armed.all()


def test_world_rejects_bad_settings() -> None:
    v = hovering((0.0, 0.0, -5.0))
    late = hovering((5.0, 0.0, -5.0))
    late.step(0.005)
    with pytest.raises(ValueError, match="share one clock"):
        World({1: v, 2: late})
    with pytest.raises(ValueError, match="at least one"):
        World({})
    with pytest.raises(ValueError, match="physics_dt_s"):
        World({1: v}, physics_dt_s=0.0)
    with pytest.raises(ValueError, match="truth_rate_hz"):
        World({1: v}, truth_rate_hz=1000.0)


# ------------------------------------------------------------ separation
def test_separation_monitor_finds_the_min_pair_and_time() -> None:
    w = head_on_world(2.0)
    w.run_until(12.0)
    s = w.summary()
    assert s["min_separation_pair"] == [1, 2]
    assert s["min_separation_m"] == pytest.approx(2.0, abs=1e-6)  # the lateral offset, exactly
    # By symmetry they pass at north = 20 m: find when vehicle 1's truth crossed it.
    tr = w.truth
    k = int(np.argmax(tr.pos_ned_m[:, 0, 0] >= 20.0))
    n0, n1 = tr.pos_ned_m[k - 1, 0, 0], tr.pos_ned_m[k, 0, 0]
    t_cross = tr.times_s[k - 1] + (20.0 - n0) / (n1 - n0) * (tr.times_s[k] - tr.times_s[k - 1])
    assert s["min_separation_time_s"] == pytest.approx(t_cross, abs=0.01)
    assert s["collision_count"] == 0 and s["collisions"] == []
    assert s["closest_pairs"][0]["pair"] == [1, 2]


def test_collision_is_detected_counted_and_reported_loudly(caplog: pytest.LogCaptureFixture) -> None:
    seen: list[CollisionEvent] = []
    w = head_on_world(0.2, collision_radius_m=0.5, on_collision=seen.append)
    with caplog.at_level(logging.ERROR, logger="sitl_mock.world"):
        w.run_until(12.0)
    assert len(seen) == 1 and seen[0].pair == (1, 2)
    assert any("COLLISION" in r.message and r.levelno == logging.ERROR for r in caplog.records)
    s = w.summary()
    assert s["collision_count"] == 1
    ev = s["collisions"][0]
    assert ev["pair"] == [1, 2] and ev["end_s"] is not None and ev["start_s"] < ev["min_time_s"] < ev["end_s"]
    assert ev["min_separation_m"] == pytest.approx(0.2, abs=1e-6)
    # Relative speed 8 m/s: inside 0.5 m for 2 * sqrt(0.5^2 - 0.2^2) / 8 s.
    assert ev["end_s"] - ev["start_s"] == pytest.approx(2 * math.sqrt(0.25 - 0.04) / 8.0, abs=0.011)


def test_a_failing_collision_callback_does_not_stop_the_world() -> None:
    def boom(ev: CollisionEvent) -> None:
        raise RuntimeError("observer bug")

    w = head_on_world(0.2, on_collision=boom)
    w.run_until(12.0)
    assert w.summary()["collision_count"] == 1 and w.time_s == pytest.approx(12.0)


def test_fast_crossing_between_samples_is_not_missed() -> None:
    """Closest point of approach inside an interval: coarse updates still see the near miss."""
    mon = SeparationMonitor([7, 9], collision_radius_m=0.5)
    mon.update(0.0, np.array([[-10.0, 0.1, 0.0], [10.0, -0.1, 0.0]]))
    mon.update(1.0, np.array([[10.0, 0.1, 0.0], [-10.0, -0.1, 0.0]]))
    assert mon.min_separation_m == pytest.approx(0.2)
    assert mon.min_time_s == pytest.approx(0.5)
    assert mon.min_pair == (7, 9)
    assert mon.collision_count == 1


@settings(max_examples=30, deadline=None)
@given(st.integers(2, 12), st.integers(0, 2**31 - 1))
def test_monitor_minimum_matches_brute_force(k: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    ids = list(rng.choice(200, size=k, replace=False) + 1)
    mon = SeparationMonitor(ids, collision_radius_m=0.0)
    samples = rng.uniform(-20, 20, size=(5, k, 3))
    for t, pos in enumerate(samples):
        mon.update(float(t), pos)
    best = min(
        (np.linalg.norm(samples[t, a] - samples[t, b]), (ids[a], ids[b])) for t in range(5) for a, b in itertools.combinations(range(k), 2)
    )
    assert mon.min_separation_m <= best[0] + 1e-9  # CPA can only find closer points than the samples
    # ... and never closer than the true minimum over the linear segments (dense check):
    s = np.linspace(0.0, 1.0, 401)[:, None, None]
    iu, ju = np.triu_indices(k, 1)
    dense = min(
        float(np.linalg.norm(seg[:, iu] - seg[:, ju], axis=-1).min())
        for seg in (samples[t] + s * (samples[t + 1] - samples[t]) for t in range(4))
    )
    assert dense - 0.1 <= mon.min_separation_m <= dense + 1e-9


def test_single_vehicle_world_has_no_separation() -> None:
    w = World({1: hovering((0.0, 0.0, -5.0))})
    w.run_until(0.5)
    s = w.summary()
    assert s["min_separation_m"] is None and s["min_separation_pair"] is None and s["collision_count"] == 0


# ------------------------------------------------------------------ grid
@settings(max_examples=60, deadline=None)
@given(st.sets(st.integers(1, 255), min_size=1, max_size=120), st.floats(0.5, 10.0))
def test_default_grid_never_overlaps(ids: set[int], spacing_m: float) -> None:
    pos = default_start_positions(ids, spacing_m)
    assert set(pos) == ids
    arr = np.array([pos[i] for i in sorted(ids)])
    if len(ids) > 1:
        d = np.linalg.norm(arr[:, None, :] - arr[None, :, :], axis=-1)
        assert d[np.triu_indices(len(ids), 1)].min() >= spacing_m - 1e-9
    assert np.all(arr[:, 2] == 0.0)
    # Compact: a square-ish grid, not a line.
    side = math.ceil(math.sqrt(len(ids)))
    assert np.ptp(arr[:, 0]) <= (side - 1) * spacing_m + 1e-9 and np.ptp(arr[:, 1]) <= (side - 1) * spacing_m + 1e-9


def test_default_grid_rejects_bad_spacing_and_duplicates() -> None:
    with pytest.raises(ValueError, match="spacing_m"):
        default_start_positions([1, 2], 0.0)
    with pytest.raises(ValueError, match="duplicate"):
        default_start_positions([1, 1])


# --------------------------------------------------------------- writers
def test_writers_produce_readable_files(tmp_path: Path) -> None:
    w = head_on_world(2.0, origin=ORIGIN)
    w.run_until(2.0)
    paths = w.write(tmp_path / "sub" / "run")
    summary = json.loads(paths["summary"].read_text())
    assert summary["min_separation_pair"] == [1, 2] and summary["ids"] == [1, 2, 3]
    assert summary["duration_s"] == pytest.approx(2.0)
    with paths["csv"].open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(w.truth) * 3
    last = [r for r in rows if r["id"] == "1"][-1]
    assert float(last["north_m"]) == pytest.approx(w.vehicles[1].pos_ned_m[0], abs=1e-4)
    # The geodetic columns convert back to the same NED.
    back = geodetic_to_ned(ORIGIN, GeoPoint(float(last["lat_deg"]), float(last["lon_deg"]), float(last["alt_m"])))
    np.testing.assert_allclose(back, w.vehicles[1].pos_ned_m, atol=2e-3)
    with np.load(paths["npz"], allow_pickle=False) as z:
        assert z["pos_ned_m"].shape == (len(w.truth), 3, 3)
        meta = json.loads(str(z["meta"]))
    assert meta["ids"] == [1, 2, 3] and meta["collisions"] == 0
    assert not list(tmp_path.glob("sub/*.tmp"))  # atomic: no temporaries left


def test_truth_npz_is_what_the_run_report_reads(tmp_path: Path) -> None:
    from agent.sim.runreport import read_truth_npz

    w = head_on_world(0.2)
    w.run_until(6.0)
    truth = read_truth_npz(w.write(tmp_path / "r", csv=False)["npz"])
    assert truth.ids == (1, 2, 3)
    assert truth.collisions == 1 and truth.min_separation_pair == (1, 2)
    np.testing.assert_array_equal(truth.pos_ned_m, w.truth.pos_ned_m)


# ---------------------------------------------------------------- config
GOOD = """
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
collision_radius_m: 0.4
vehicles:
  - {id: 1, north_m: 0.0, east_m: 0.0}
  - id: 2
    north_m: 0.0
    east_m: 4.0
    yaw_deg: 90
    faults:
      - {kind: gps_glitch, at_s: 0.5, duration_s: 1.0, offset_ned_m: [3.0, 0.0, 0.0]}
      - {kind: battery_fast_drain, at_s: 0.0, drain_factor: 50}
"""


def test_world_config_loads_and_make_world_applies_it(tmp_path: Path) -> None:
    path = tmp_path / "world.yaml"
    path.write_text(GOOD)
    cfg = load_world_config(path)
    assert cfg.origin == ORIGIN and cfg.collision_radius_m == 0.4
    assert [v.id for v in cfg.vehicles] == [1, 2]
    assert cfg.vehicles[1].yaw_rad == pytest.approx(math.pi / 2)
    w = make_world(cfg, seed=5)
    assert w.collision_radius_m == 0.4 and w.origin == ORIGIN
    np.testing.assert_array_equal(w.vehicles[2].pos_ned_m, (0.0, 4.0, 0.0))
    w.run_until(0.4)
    assert not w.vehicles[2].gps_glitch_active
    w.run_until(1.0)
    assert w.vehicles[2].gps_glitch_active and not w.vehicles[1].gps_glitch_active
    assert w.vehicles[2].battery_remaining < w.vehicles[1].battery_remaining


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("vehicles: []\n", r"origin: required key missing"),
        (GOOD.replace("alt_m: 488.0", "alt_m: 488.0, height: 3"), r"origin\.height: unknown key"),
        (GOOD.replace("north_m: 0.0, east_m: 0.0}", "north_m: 0.0, east_m: 0.0, colour: red}"), r"vehicles\[0\]\.colour: unknown key"),
        (GOOD.replace("{id: 1, north_m: 0.0, east_m: 0.0}", "{id: 1, north_m: 0.0}"), r"vehicles\[0\]\.east_m: required"),
        (GOOD.replace("{id: 1,", "{id: 2,"), r"vehicles\[1\]\.id: duplicate"),
        (GOOD.replace("{id: 1,", "{id: 0,"), r"vehicles\[0\]\.id: must be an integer"),
        (GOOD.replace("east_m: 4.0", "east_m: 0.5"), r"vehicles\[1\]: starts 0.50 m from vehicle 1"),
        (GOOD.replace("north_m: 0.0, east_m: 0.0}", "north_m: .nan, east_m: 0.0}"), r"vehicles\[0\]\.north_m: must be a finite"),
        (GOOD.replace("kind: gps_glitch", "kind: meteor"), r"faults\[0\]\.kind: must be one of"),
        (GOOD.replace("offset_ned_m: [3.0, 0.0, 0.0]", "offset_ned_m: [3.0]"), r"faults\[0\]\.offset_ned_m"),
        (GOOD.replace("lat_deg: 47.397742", "lat_deg: 147.0"), r"origin\.lat_deg: must be in"),
        # 3000 km up: GLOBAL_POSITION_INT.alt (int32 mm) could not carry it, nothing would be sent.
        (GOOD.replace("alt_m: 488.0", "alt_m: 3.0e+6"), r"origin\.alt_m: must be in"),
        (GOOD.replace("north_m: 0.0, east_m: 0.0}", "north_m: 0.0, east_m: 0.0, down_m: -3.0e+6}"),
         r"vehicles\[0\]\.down_m: must be within"),
        (GOOD.replace("offset_ned_m: [3.0, 0.0, 0.0]", "offset_ned_m: [3.0, 0.0, -3.0e+6]"),
         r"vehicles\[1\]\.faults\[0\]\.offset_ned_m: must be within"),
        ("origin: [1, 2]\nvehicles: []\n", r"origin: must be a mapping"),
    ],
)
def test_world_config_errors_name_the_key(tmp_path: Path, text: str, match: str) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(WorldConfigError, match=match) as err:
        load_world_config(path)
    assert str(path) in str(err.value)


def test_world_config_unreadable_or_not_yaml(tmp_path: Path) -> None:
    with pytest.raises(WorldConfigError, match="cannot read"):
        load_world_config(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("origin: {lat_deg: [\n")
    with pytest.raises(WorldConfigError, match="not valid YAML"):
        load_world_config(bad)
    with pytest.raises(WorldConfigError, match="must be a mapping"):
        parse_world_config([1, 2, 3])


def test_csv_is_the_same_whatever_the_chunk_size() -> None:
    import io

    w = head_on_world(2.0, origin=ORIGIN)
    w.run_until(1.0)
    whole, chunked = io.StringIO(), io.StringIO()
    w._write_truth_csv(whole)
    w._write_truth_csv(chunked, chunk_samples=4)
    assert whole.getvalue() == chunked.getvalue()
    assert whole.getvalue().count("\n") == 1 + len(w.truth) * 3


def test_grid_world_config_builds_a_runnable_world() -> None:
    from sitl_mock.world import grid_world_config

    cfg = grid_world_config(range(1, 10), ORIGIN, spacing_m=4.0, collision_radius_m=0.3)
    assert [v.id for v in cfg.vehicles] == list(range(1, 10)) and cfg.collision_radius_m == 0.3
    w = make_world(cfg)
    w.run_until(0.1)
    assert w.summary()["min_separation_m"] == pytest.approx(4.0)
