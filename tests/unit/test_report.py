"""`agent report` on logs this test writes: known geometry in, known numbers and real PNGs out."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import pytest

from agent.flightlog import FlightLog, list_flight_logs
from agent.report import load_drones, main, pairwise_separation, run_report

T0_NS = 1_750_000_000_000_000_000
DT = 0.02  # 50 Hz ticks
N = 500  # 10 s


def _pos(drone: int, t: float) -> list[float]:
    """Drones 1 and 2 fly head-on along north at 2 m/s each, offset 1 m east: closest 1.0 m at t=5 s.
    Drone 3 hovers 10 m east."""
    if drone == 1:
        return [-10.0 + 2.0 * t, 0.0, -5.0]
    if drone == 2:
        return [10.0 - 2.0 * t, 1.0, -5.0]
    return [0.0, 10.0, -5.0]


def _write_flight(root: Path, drone: int, miss_every: int = 0, truncate: bool = False) -> Path:
    d = root / f"drone{drone}"
    with FlightLog(d, drone, background=False, chunk_size=4096, metadata={"safety_distance_m": 1.5}) as log:
        for i in range(N):
            t = i * DT
            stamp = T0_NS + int(round(t * 1e9))
            req = [2.0, 0.0, 0.0]
            fil = [1.0, 0.5, 0.0] if 200 <= i < 300 else req  # filter active 2 s around the encounter
            missed = bool(miss_every) and i % miss_every == 0
            log.log_tick(stamp, {
                "own_state": {"drone_id": drone, "pos_ned_m": _pos(drone, t), "vel_ned_m_s": [0, 0, 0],
                              "formation_error_m": 2.0 * math.exp(-t)},
                "command": {"requested_vel_ned_m_s": req, "filtered_vel_ned_m_s": fil},
                "solver": {"status": "solved", "iterations": 10, "solve_time_s": 0.001,
                           "source": "mpc" if i % 50 else "consensus"},
                "timing": {"tick": i, "period_s": DT, "tick_time_s": 0.002 + (0.03 if missed else 0.0),
                           "deadline_missed": missed},
                "neighbours": {"neighbours": [{"id": 9, "age_s": 0.01, "state": "fresh", "used": True}]},
            })
        log.log_event(T0_NS, "mode", "offboard")
        path = Path(log.current_path)
    if truncate:  # what a kill -9 leaves: no summary, no footer, cut inside a record
        data = path.read_bytes()
        path.write_bytes(data[: int(len(data) * 0.6)])
    return d


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    root = tmp_path_factory.mktemp("logs")
    return [_write_flight(root, 1, miss_every=25), _write_flight(root, 2), _write_flight(root, 3, truncate=True)]


def test_report_numbers_and_files(logs, tmp_path, capsys):
    out = tmp_path / "report"
    assert run_report([str(p) for p in logs], out) == 0  # safety distance from the logs' metadata
    printed = capsys.readouterr().out
    for name in ("trajectories.png", "separation.png", "formation_error.png", "loop_timing.png", "filter.png"):
        png = (out / name).read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000, name
    summary = json.loads((out / "summary.json").read_text())
    sw = summary["swarm"]
    assert sw["min_separation_m"] == pytest.approx(1.0, abs=1e-6)
    assert sw["min_separation_pair"] == [1, 2]
    assert sw["min_separation_t_s"] == pytest.approx(5.0, abs=0.05)
    # |d(t)| = sqrt((20 - 4t)^2 + 1) < 1.5  <=>  |t - 5| < sqrt(1.25)/4
    assert sw["time_below_safety_distance_s"] == pytest.approx(2 * math.sqrt(1.25) / 4, abs=0.1)
    d1, d2, d3 = (summary["drones"][k] for k in ("1", "2", "3"))
    assert d1["ticks"] == N and d1["deadline_misses"] == N // 25
    assert d2["deadline_misses"] == 0
    assert d1["filter_changed_fraction"] == pytest.approx(100 / N)
    assert d1["filter_max_change_m_s"] == pytest.approx(math.hypot(1.0, 0.5), abs=1e-4)
    assert d1["solver_sources"] == {"consensus": N // 50, "mpc": N - N // 50}
    assert d1["tick_time_ms"]["max"] == pytest.approx(32.0)
    assert d1["final_formation_error_m"] == pytest.approx(2.0 * math.exp(-(N - 1) * DT), abs=1e-4)
    # the truncated (crashed) log is read up to its cut and flagged
    assert d3["truncated_files"] == 1 and 0 < d3["states"] < N
    text = (out / "summary.txt").read_text()
    assert text in printed
    assert "min separation: 1.000 m (drones 1 and 2" in text and "truncated" in text


def test_many_dirs_or_one_parent_dir_give_the_same_drones(logs):
    parent = logs[0].parent
    a, _, _ = load_drones([str(p) for p in logs])
    b, _, _ = load_drones([str(parent)])
    assert sorted(a) == sorted(b) == [1, 2, 3]
    assert len(a[1].t_pos_s) == len(b[1].t_pos_s) == N


def test_separation_is_not_extrapolated(logs):
    drones, _, _ = load_drones([str(logs[0]), str(logs[2])])  # drone 3's log is cut short
    t, pairs = pairwise_separation(drones)
    d = pairs[(1, 3)]
    t_end3 = drones[3].t_pos_s[-1]
    assert all(math.isnan(x) for x in d[t > t_end3 + 1e-9])
    assert not any(math.isnan(x) for x in d[t <= t_end3])


def test_nothing_readable_is_exit_2(tmp_path, capsys):
    assert run_report([str(tmp_path / "missing")], tmp_path / "out") == 2
    (tmp_path / "empty").mkdir()
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "x.mcap").write_bytes(b"not an mcap file at all")
    assert run_report([str(tmp_path / "empty"), str(tmp_path / "junk")], tmp_path / "out") == 2
    err = capsys.readouterr().err
    assert "does not exist" in err and "no .mcap files" in err and "unreadable" in err


def test_a_junk_file_beside_good_logs_is_listed_not_fatal(logs, tmp_path):
    d = tmp_path / "mixed"
    shutil.copytree(logs[1], d / "drone2")
    (d / "junk.mcap").write_bytes(b"garbage")
    assert main([str(d), "-o", str(tmp_path / "out")]) == 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert list(summary["drones"]) == ["2"] and any("junk.mcap" in p for p in summary["problems"])
    assert "min_separation_m" not in summary["swarm"]
    assert len(list_flight_logs(d)) == 2


def test_loop_totals_come_from_tick_spans_when_only_some_ticks_are_recorded() -> None:
    from agent.report import _tick_totals

    # ticks 0..99 of one process, one in five recorded plus the two that missed (7 and 42);
    # then a restarted process, ticks 0..9, every one recorded, no miss
    records = []
    total = 0
    for tick in range(100):
        missed = tick in (7, 42)
        total += int(missed)
        if tick % 5 == 0 or missed or tick == 99:
            records.append((tick, total, missed))
    records += [(tick, 0, False) for tick in range(10)]
    assert _tick_totals(records) == (110, 2)
    # an old log without the fields: counted record by record
    assert _tick_totals([(None, None, True), (None, None, False)]) == (2, 1)


def test_agent_report_takes_a_file_and_shows_the_vehicle_response(tmp_path, capsys):
    from agent.cli import main as agent_main

    d = _write_flight(tmp_path, 1)
    (d / "loop_stats.json").write_text(json.dumps({"vehicle_response": {
        "source": "identified", "fits_accepted": 7, "fits_seen": 9,
        "current": {"tau_xy_s": 0.46, "dead_time_xy_s": 0.29, "tau_z_s": 0.3, "dead_time_z_s": 0.2}}}))
    mcap = list_flight_logs(d)[0]
    assert agent_main(["report", str(mcap)]) == 0  # a file, not a folder: the report goes beside it
    out = capsys.readouterr().out
    assert "vehicle response (identified, 7/9 fits accepted): tau_xy 0.46 s, dead time 0.29 s" in out
    assert (mcap.parent / "report" / "summary.json").is_file()
