"""MCAP flight log: channels and schemas, crash survival (kill -9 of a writer process), rotation, no secrets."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import NonSeekingReader, make_reader

from agent.flightlog import TICK_CHANNELS, FlightLog, list_flight_logs, read_flight_log

REPO = Path(__file__).resolve().parents[2]


@dataclass(frozen=True, slots=True)
class _Timing:
    tick: int
    tick_time_s: float
    deadline_missed: bool
    stage_times_s: dict


def tick_record(i: int, drone_id: int = 3) -> dict:
    """What the runtime hands over each tick (mixture of dicts, numpy and dataclasses on purpose)."""
    return {
        "own_state": {"drone_id": drone_id, "pos_ned_m": np.array([0.1 * i, 2.0, -5.0]),
                      "vel_ned_m_s": (1.0, 0.0, 0.0), "lat_deg": 47.0 + 1e-6 * i, "lon_deg": 8.0, "alt_m": 505.0,
                      "mode": "offboard", "armed": True, "formation_error_m": 1.0 / (1 + i)},
        "neighbours": {"neighbours": [{"id": 2, "age_s": 0.02, "state": "fresh", "used": True},
                                      {"id": 4, "age_s": 0.4, "state": "stale", "used": True}]},
        "command": {"requested_vel_ned_m_s": [2.0, 0.0, 0.0], "filtered_vel_ned_m_s": [1.5, 0.1, 0.0]},
        "safety": {"feasible": True, "min_barrier": 0.3, "active": [4]},
        "solver": {"status": "solved", "iterations": 25, "solve_time_s": 0.0012, "source": "mpc"},
        "timing": _Timing(i, 0.004, i % 10 == 0, {"snapshot": 1e-5, "mpc": 0.0012, "filter": 3e-4}),
    }


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_every_channel_has_a_schema_and_round_trips(tmp_path):
    with FlightLog(tmp_path, 3, background=False, metadata={"swarm": "demo"}) as log:
        for i in range(50):
            log.log_tick(1_700_000_000_000_000_000 + i * 10_000_000, tick_record(i))
        log.log_event(1_700_000_000_500_000_000, "mode", "hold -> offboard", old="hold", new="offboard")
    (path,) = list_flight_logs(tmp_path)
    # the mcap library's indexed reader reads a finished file
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        topics = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
        assert set(topics) == {t for t, _ in TICK_CHANNELS.values()} | {"/location", "/events"}
        for schema in topics.values():
            assert schema.encoding == "jsonschema" and json.loads(schema.data)["type"] == "object"
        assert topics["/location"].name == "foxglove.LocationFix"
        counts = {summary.channels[k].topic: v for k, v in summary.statistics.channel_message_counts.items()}
    assert counts["/own_state"] == 50 and counts["/location"] == 50 and counts["/events"] == 1
    data = read_flight_log(path)
    assert data.complete and data.error is None and data.drone_id == 3 and data.metadata["swarm"] == "demo"
    own = data.topic("/own_state")
    assert own[7].data["pos_ned_m"] == pytest.approx([0.7, 2.0, -5.0])
    assert data.topic("/timing")[10].data == {"tick": 10, "tick_time_s": 0.004, "deadline_missed": True,
                                              "stage_times_s": {"snapshot": 1e-5, "mpc": 0.0012, "filter": 3e-4}}
    fix = data.topic("/location")[1].data
    assert fix["latitude"] == pytest.approx(47.000001) and fix["timestamp"]["nsec"] == 10_000_000
    assert data.topic("/events")[0].data["data"] == {"old": "hold", "new": "offboard"}


def test_flushes_a_chunk_every_interval_with_an_injected_clock(tmp_path):
    clock = FakeClock()
    log = FlightLog(tmp_path, 1, background=False, chunk_size=10 * 1024 * 1024, clock=clock, fsync_interval_s=0)
    path = log.current_path
    assert path is not None
    for i in range(20):  # 0.2 s of ticks: below the flush interval, nothing but the header on disk
        clock.t = i * 0.01
        log.log_tick(i * 10_000_000, tick_record(i))
    assert read_flight_log(path).messages == ()
    clock.t = 1.0
    log.log_tick(20 * 10_000_000, tick_record(20))  # passes the 1 s mark: chunk closed and written
    partial = read_flight_log(path)
    assert not partial.complete
    assert len(partial.topic("/own_state")) == 21
    log.close()
    assert read_flight_log(path).complete


def test_nan_becomes_null_and_unknown_groups_are_not_logged(tmp_path):
    with FlightLog(tmp_path, 2, background=False) as log:
        rec = tick_record(0)
        rec["own_state"]["formation_error_m"] = float("nan")
        rec["signing_key"] = b"\x01" * 32  # must never reach the file
        log.log_tick(1, rec)
        log.log_event(2, "config", "loaded", fc={"signing_key_file": "/etc/k", "url": "udpin:0.0.0.0:14540"},
                      passphrase="hunter2")
        stats = log.stats()
    assert stats.unknown_groups == 1 and stats.ticks_logged == 1
    data = read_flight_log(stats.files[0])
    assert data.topic("/own_state")[0].data["formation_error_m"] is None
    ev = data.topic("/events")[0].data["data"]
    assert ev["passphrase"] == "<redacted>" and ev["fc"]["signing_key_file"] == "<redacted>"
    assert ev["fc"]["url"] == "udpin:0.0.0.0:14540"
    raw = Path(stats.files[0]).read_bytes()
    assert b"hunter2" not in raw


def test_unserialisable_record_is_dropped_not_raised(tmp_path):
    with FlightLog(tmp_path, 2, background=False) as log:
        log.log_tick(1, {"solver": {"status": object()}})
        log.log_tick(2, tick_record(1))
        s = log.stats()
    assert s.dropped == 1 and s.ticks_logged == 1 and "not JSON-serialisable" in (s.last_error or "")


def test_rotation_bounds_file_size_and_loses_nothing(tmp_path):
    max_bytes = 64 * 1024
    with FlightLog(tmp_path, 5, background=False, max_bytes=max_bytes, chunk_size=8 * 1024) as log:
        for i in range(3000):
            log.log_tick(i * 10_000_000, tick_record(i, 5))
        files = log.stats().files
    assert len(files) >= 3
    total = 0
    for k, f in enumerate(files):
        d = read_flight_log(f)
        assert d.complete and d.metadata["part"] == str(k + 1)
        total += len(d.topic("/own_state"))
        # bounded: a file may pass max_bytes by at most one chunk plus the summary
        assert os.path.getsize(f) < max_bytes + 8 * 1024 + 16 * 1024
    assert total == 3000


def test_background_writer_thread(tmp_path):
    log = FlightLog(tmp_path, 4)
    for i in range(500):
        log.log_tick(i * 10_000_000, tick_record(i, 4))
    log.flush()
    mid = read_flight_log(log.current_path)
    assert len(mid.topic("/own_state")) == 500 and not mid.complete
    log.close()
    assert log.stats().dropped == 0 and read_flight_log(log.current_path).complete


def test_bad_directory_is_a_clear_startup_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(OSError):
        FlightLog(blocker / "sub", 1)


CHILD = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, {repo!r})
    from tests.unit.test_flightlog import tick_record
    from agent.flightlog import FlightLog
    log = FlightLog({dir!r}, 7)
    print("PATH", log.current_path, flush=True)
    i = 0
    next_t = time.monotonic()
    while True:
        stamp = time.time_ns()
        log.log_tick(stamp, tick_record(i, 7))
        print("TICK", i, stamp, flush=True)
        i += 1
        next_t += 0.01
        time.sleep(max(0.0, next_t - time.monotonic()))
""")


def test_kill_minus_9_loses_at_most_about_a_second(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", CHILD.format(repo=str(REPO), dir=str(tmp_path))],
                            stdout=subprocess.PIPE, text=True, cwd=str(REPO))
    assert proc.stdout is not None
    path = proc.stdout.readline().split()[1]
    start = time.monotonic()
    last_tick, last_stamp = -1, 0
    while time.monotonic() - start < 3.3:
        parts = proc.stdout.readline().split()
        last_tick, last_stamp = int(parts[1]), int(parts[2])
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    assert last_tick > 50, "child too slow to be meaningful"

    data = read_flight_log(path)
    assert not data.complete
    own = data.topic("/own_state")
    assert own, "nothing readable after kill -9"
    lost_s = (last_stamp - own[-1].log_time_ns) / 1e9
    # flush every 1 s; allow scheduling slack on a loaded machine
    print(f"kill -9: lost {lost_s:.3f} s of ticks, {len(own)} ticks readable, stopped by {data.error}")
    assert lost_s <= 1.6, f"lost {lost_s:.2f} s of ticks"
    ticks = [m.data["own_state"] if "own_state" in m.data else m.data for m in own]
    assert [round(t["pos_ned_m"][0] / 0.1) for t in ticks] == list(range(len(ticks)))  # no gaps, no garbage

    # and the mcap library's own sequential reader reads the same prefix
    with open(path, "rb") as f:
        n = 0
        try:
            for _schema, channel, _msg in NonSeekingReader(f).iter_messages(log_time_order=False):
                n += channel.topic == "/own_state"
        except Exception:  # noqa: BLE001 - the truncated tail
            pass
    assert n == len(own)


def test_log_step_snapshots_runtime_objects(tmp_path):
    """The runtime hands over its own objects; they are copied at once (later mutation is not logged)."""
    from types import SimpleNamespace

    from agent.geo import GeoPoint

    pos = np.array([1.0, 2.0, -3.0])
    own = SimpleNamespace(pos_ned_m=pos, vel_ned_m_s=np.zeros(3), yaw_rad=math.pi / 2, mode="OFFBOARD", armed=True)
    cert = SimpleNamespace(min_barrier=0.2, active=("neighbour:2",), correction_m_s=0.4, feasible=True,
                           braking=False, clearances_m=((2, 0.5),))
    out = SimpleNamespace(requested_vel_ned_m_s=np.array([1.0, 0, 0]), command_vel_ned_m_s=np.array([0.6, 0, 0]),
                          source="mpc", mpc_status="solved", mpc_iterations=12, mpc_over_budget=False,
                          mpc_s=0.002, filter_s=0.0003, certificate=cert)
    view = SimpleNamespace(phase=SimpleNamespace(value="fly"), mission_step=2, lambda_2=1.38)
    timing = SimpleNamespace(index=7, lateness_s=1e-4, compute_s=0.003, stages_s=(1e-5, 2e-3, 3e-4, 1e-4, 2e-4),
                             deadline_missed=False)
    with FlightLog(tmp_path, 2, background=False) as log:
        log.log_step(10, own, out, view, timing=timing, period_s=0.01, origin=GeoPoint(47.0, 8.0, 400.0),
                     neighbours=[{"id": 3, "age_s": 0.03, "state": "fresh", "used": True}])
        pos[0] = 99.0  # mutated after the call: must not show up
        path = log.current_path
    d = read_flight_log(path)
    st = d.topic("/own_state")[0].data
    assert st["pos_ned_m"] == [1.0, 2.0, -3.0] and st["yaw_deg"] == pytest.approx(90.0) and st["phase"] == "fly"
    assert d.topic("/command")[0].data["filtered_vel_ned_m_s"] == [0.6, 0.0, 0.0]
    assert d.topic("/safety")[0].data["clearances_m"] == [[2, 0.5]]
    assert d.topic("/timing")[0].data["stage_times_s"]["mpc"] == 2e-3
    assert d.topic("/neighbours")[0].data["lambda2"] == 1.38
    fix = d.topic("/location")[0].data
    assert fix["latitude"] == pytest.approx(47.0 + 1.0 / 111_200, abs=1e-6) and fix["altitude"] == pytest.approx(403.0, abs=0.01)
