"""Tests of the swarm-sim launcher: ports, process cleanup, summary computation, run plan,
display, mission driver, the observer over real Zenoh; and (marked `sitl`, tens of seconds)
whole runs: real sitl-mock with failing agents, external mode, Ctrl-C, and a complete mission
flown by stand-in agents over the real swarm bus.

Everything unmarked is fast (seconds): real sockets and child processes, synthetic truth.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from agent.sim import ports
from agent.sim.processes import Supervisor


# --- ports -------------------------------------------------------------------------------
def test_reserved_tcp_ports_are_distinct_and_held() -> None:
    with ports.reserve_tcp_ports(6) as res:
        assert len(set(res.tcp)) == 6
        for p in res.tcp:
            assert not ports.is_tcp_port_free(p)  # held: nobody else can bind it
    for p in res.tcp:
        assert ports.is_tcp_port_free(p)  # released


def test_udp_block_is_contiguous_free_and_skips_taken_ports() -> None:
    base, res = ports.reserve_udp_block(5)
    with res:
        assert res.udp == [base + i for i in range(1, 6)]
        assert all(not ports.is_udp_port_free(p) for p in res.udp)
        # While held, a second search must never return an overlapping block.
        base2, res2 = ports.reserve_udp_block(5)
        with res2:
            assert not set(res2.udp) & set(res.udp)
    assert all(ports.is_udp_port_free(p) for p in res.udp)


def test_udp_block_search_avoids_occupied_port() -> None:
    import random

    # Occupy the port the first candidate would use; the search must move on.
    rng_probe = random.Random(42)
    eph_low, _ = ports.ephemeral_range()
    base_probe, res = ports.reserve_udp_block(3, rng=rng_probe)
    res.release()
    blocker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        blocker.bind(("127.0.0.1", base_probe + 2))
    except OSError:
        pytest.skip("probe port got taken by someone else meanwhile")
    try:
        base, res = ports.reserve_udp_block(3, rng=random.Random(42))
        with res:
            assert base != base_probe
            assert base_probe + 2 not in res.udp
            assert all(p < eph_low or p > ports.ephemeral_range()[1] for p in res.udp)
    finally:
        blocker.close()


def test_udp_block_exhaustion_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    def always_taken(kind: int, port: int, host: str = "127.0.0.1") -> socket.socket:
        raise OSError(98, "Address already in use")

    monkeypatch.setattr(ports, "_bind", always_taken)
    with pytest.raises(ports.PortAllocationError, match="no block of 4"):
        ports.reserve_udp_block(4, attempts=5)


# --- processes ---------------------------------------------------------------------------
def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie still answers kill(0); treat it as dead.
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def _wait_dead(pid: int, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not _pid_alive(pid):
            return True
        time.sleep(0.05)
    return not _pid_alive(pid)


def test_stop_sigterm_then_sigkill_and_log_captured(tmp_path: Path) -> None:
    stubborn = textwrap.dedent(
        """
        import signal, sys, time
        signal.signal(signal.SIGTERM, lambda *a: print("ignoring TERM", flush=True))
        print("ready", flush=True)
        while True:
            time.sleep(0.1)
        """
    )
    polite = "import time\nprint('hello', flush=True)\ntime.sleep(60)\n"
    with Supervisor() as sup:
        a = sup.start("stubborn", [sys.executable, "-c", stubborn], log_path=tmp_path / "stubborn.log")
        b = sup.start("polite", [sys.executable, "-c", polite], log_path=tmp_path / "polite.log")
        deadline = time.monotonic() + 10
        while ("ready" not in a.log_tail() or "hello" not in b.log_tail()) and time.monotonic() < deadline:
            time.sleep(0.05)
        t0 = time.monotonic()
        rcs = sup.stop_many([a, b], timeout_s=0.5)
        elapsed = time.monotonic() - t0
    assert rcs["polite"] == -signal.SIGTERM
    assert rcs["stubborn"] == -signal.SIGKILL
    assert 0.4 < elapsed < 5.0
    assert "ignoring TERM" in (tmp_path / "stubborn.log").read_text()
    assert "hello" in (tmp_path / "polite.log").read_text()


def _may_use_realtime() -> bool:
    try:
        probe = subprocess.run(["chrt", "-r", "10", "true"], capture_output=True)
    except FileNotFoundError:
        return os.geteuid() == 0
    return probe.returncode == 0


def test_a_child_gets_its_scheduling_before_exec_so_all_its_threads_inherit_it(tmp_path: Path) -> None:
    """The mock's priority is set between fork and exec (setting it on the pid afterwards only
    reaches the main thread on Linux): here a child that starts a thread reports both."""
    code = textwrap.dedent(
        """
        import os, threading, time
        def report(tag):
            tid = threading.get_native_id()
            print(tag, os.sched_getscheduler(tid), os.getpriority(os.PRIO_PROCESS, tid), flush=True)
        report("main")
        t = threading.Thread(target=report, args=("thread",)); t.start(); t.join()
        time.sleep(30)
        """
    )
    with Supervisor() as sup:
        child = sup.start("prio", [sys.executable, "-c", code], log_path=tmp_path / "prio.log", rt_priority=10,
                          nice=-5)
        deadline = time.monotonic() + 10
        while "thread" not in child.log_tail() and time.monotonic() < deadline:
            time.sleep(0.05)
        lines = [ln.split() for ln in (tmp_path / "prio.log").read_text().splitlines() if ln.strip()]
        sup.stop_many([child], timeout_s=1.0)
    got = {ln[0]: (int(ln[1]), int(ln[2])) for ln in lines}
    assert set(got) == {"main", "thread"}
    if _may_use_realtime():
        assert got["main"][0] == got["thread"][0] == os.SCHED_RR
    elif os.geteuid() == 0:
        assert got["main"][1] == got["thread"][1] == -5
    else:  # neither is allowed: the child just runs at the default
        assert got["main"] == got["thread"]


def test_grandchildren_are_stopped_with_their_group(tmp_path: Path) -> None:
    pidfile = tmp_path / "grandchild.pid"
    code = textwrap.dedent(
        f"""
        import subprocess, sys, time
        p = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
        open({str(pidfile)!r}, "w").write(str(p.pid))
        time.sleep(60)
        """
    )
    with Supervisor() as sup:
        sup.start("parent", [sys.executable, "-c", code])
        deadline = time.monotonic() + 10
        while not (pidfile.exists() and pidfile.read_text()) and time.monotonic() < deadline:
            time.sleep(0.05)
        grandchild = int(pidfile.read_text())
        assert _pid_alive(grandchild)
    assert _wait_dead(grandchild, 5.0)


@pytest.mark.parametrize("ignore_term", [False, True])
def test_no_orphans_when_launcher_is_sigkilled(tmp_path: Path, ignore_term: bool) -> None:
    """A launcher killed by SIGKILL leaves nothing behind (PDEATHSIG + watchdog)."""
    pidfile = tmp_path / "children.json"
    child_code = (
        "import signal, time\n"
        + ("signal.signal(signal.SIGTERM, signal.SIG_IGN)\n" if ignore_term else "")
        + "time.sleep(120)\n"
    )
    launcher = textwrap.dedent(
        f"""
        import json, sys, time
        from agent.sim.processes import Supervisor
        sup = Supervisor(watchdog_grace_s=0.5)
        kids = [sup.start(f"c{{i}}", [sys.executable, "-c", {child_code!r}]) for i in range(3)]
        json.dump({{"kids": [k.pid for k in kids], "watchdog": sup.watchdog_pid}}, open({str(pidfile)!r}, "w"))
        time.sleep(120)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", launcher], cwd=Path(__file__).resolve().parents[2])
    try:
        deadline = time.monotonic() + 15
        while not pidfile.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.3)  # let the json land and the children start
        info = json.loads(pidfile.read_text())
        assert all(_pid_alive(p) for p in info["kids"])
        proc.kill()
        proc.wait()
        for p in info["kids"]:
            assert _wait_dead(p, 8.0), f"orphan {p} survived the launcher"
        assert _wait_dead(info["watchdog"], 8.0)
    finally:
        if proc.poll() is None:
            proc.kill()


# --- summary computation on synthetic truth ------------------------------------------------
import math

import numpy as np

from agent.control.formation import formation_slots
from agent.sim import runreport as rr


def _synthetic_flight(
    ids: tuple[int, ...] = (1, 2, 3, 4, 5),
    *,
    dt_s: float = 0.1,
    jitter_m: float = 0.0,
    land: bool = True,
    squeeze_pair_to_m: float | None = None,
    permute: bool = False,
    seed: int = 0,
) -> tuple[rr.Truth, list[rr.PhaseSpan]]:
    """Ground start on a 1.5x pentagon -> pentagon at 5 m, 12 m north of the origin -> land.

    Every drone moves along (1-a)*1.5*s_i + a*(s_i + c): pairwise distances stay >= the 4 m side.

    Phases on the truth clock: takeoff [0,5), form [5,20), land [20,30].
    """
    rng = np.random.default_rng(seed)
    k = len(ids)
    t = np.arange(0.0, 30.0 + 1e-9, dt_s)
    slots = formation_slots("polygon", k, spacing_m=4.0, altitude_m=5.0)
    start = 1.5 * slots
    start[:, 2] = 0.0
    placed = slots + np.array([12.0, 0.0, 0.0])
    if permute:
        placed = placed[np.roll(np.arange(k), 1)]  # drone i sits in slot i-1: a valid relabelling
    pos = np.empty((t.size, k, 3))
    for n, tn in enumerate(t):
        if tn < 5.0:
            a = tn / 5.0
            pos[n] = (1 - a) * start + a * np.vstack([start[:, :2].T, -5.0 * np.ones(k)]).T
        elif tn < 20.0:
            a = min(1.0, (tn - 5.0) / 10.0)
            hover = np.vstack([start[:, :2].T, -5.0 * np.ones(k)]).T
            pos[n] = (1 - a) * hover + a * placed
        else:
            a = min(1.0, (tn - 20.0) / 8.0) if land else 0.0
            ground = placed.copy()
            ground[:, 2] = 0.0
            pos[n] = (1 - a) * placed + a * ground
    if jitter_m:
        pos += rng.normal(0.0, jitter_m, pos.shape)
    if squeeze_pair_to_m is not None:
        n_mid = int(12.0 / dt_s)
        mid = 0.5 * (pos[n_mid, 0] + pos[n_mid, 1])
        d = pos[n_mid, 0] - pos[n_mid, 1]
        d = d / np.linalg.norm(d) * squeeze_pair_to_m / 2.0
        pos[n_mid, 0], pos[n_mid, 1] = mid + d, mid - d
    phases = [
        rr.PhaseSpan("takeoff", 0.0, 5.0),
        rr.PhaseSpan("form", 5.0, 20.0, slots),
        rr.PhaseSpan("land", 20.0, 30.0),
    ]
    return rr.Truth(t, ids, pos, collision_radius_m=0.5), phases


def _stats(i: int, ratio: float = 0.001, p99: float = 3.0, lam: float | None = 1.38) -> rr.AgentLoopStats:
    return rr.parse_loop_stats(
        {"drone_id": i, "ticks": 1000, "deadline_misses": int(ratio * 1000), "deadline_miss_ratio": ratio,
         "tick_p50_ms": 1.0, "tick_p99_ms": p99, "skipped_ticks": 0, "fallbacks": {"mpc": 990, "hold": 10},
         "lambda_2": lam}
    )


def _summary(truth: rr.Truth, phases: list[rr.PhaseSpan], **kw: object) -> rr.Summary:
    stats = {i: _stats(i, ratio=0.001 * i, p99=2.0 + i) for i in truth.ids}
    args: dict = dict(drone_ids=truth.ids, safety_distance_m=1.5, mission_completed=True, lambda_2_config=1.38)
    args.update(kw)
    return rr.compute_summary(truth, phases, stats, **args)


def test_summary_of_a_clean_flight() -> None:
    truth, phases = _synthetic_flight()
    s = _summary(truth, phases)
    assert s.ok
    assert s.drones == 5 and s.collisions == 0 and s.all_landed
    assert s.final_formation_error_m is not None and s.final_formation_error_m < 1e-9
    assert s.final_formation_shape == "form"
    # The pentagon side (4 m) is the closest any pair ever gets.
    assert s.min_separation_m == pytest.approx(4.0, abs=1e-6)
    assert s.separation_violations == 0
    assert s.max_deadline_miss_ratio == pytest.approx(0.005)
    assert s.max_tick_p99_ms == pytest.approx(7.0)
    assert s.lambda_2 == pytest.approx(1.38)
    d = s.to_json_dict()
    json.dumps(d, allow_nan=False)
    for key in ("drones", "min_separation_m", "safety_distance_m", "collisions", "final_formation_error_m",
                "all_landed", "max_deadline_miss_ratio", "max_tick_p99_ms", "lambda_2"):
        assert key in d


def test_summary_reports_the_worst_agents_load_and_its_overload_caution() -> None:
    truth, phases = _synthetic_flight()
    stats = {i: _stats(i) for i in truth.ids}
    raw = dict(stats[3].raw, in_flight={"deadline_miss_ratio": 0.02, "own_state_age_p99_ms": 140.0,
                                        "neighbour_age_p99_ms": 60.0, "cpu_share_of_core": 0.41,
                                        "overload_ticks": 25, "overload_holds": 3})
    stats[3] = rr.parse_loop_stats(raw)
    stats[1] = rr.parse_loop_stats(dict(stats[1].raw, in_flight={"deadline_miss_ratio": 0.001,
                                                                 "own_state_age_p99_ms": 20.0,
                                                                 "cpu_share_of_core": 0.2}))
    s = rr.compute_summary(truth, phases, stats, drone_ids=truth.ids, safety_distance_m=1.5,
                           mission_completed=True)
    ov = s.overload
    assert ov["max_in_flight_own_state_age_p99_ms"] == 140.0 and ov["max_in_flight_own_state_age_p99_ms_drone"] == 3
    assert ov["max_in_flight_cpu_share_of_core"] == 0.41 and ov["overloaded_drones"] == [3]
    assert ov["overload_ticks"] == 25 and ov["overload_holds"] == 3
    text = rr.format_report(s)
    assert "own state p99 140 ms (drone 3)" in text and "held 3 ticks (drones 3)" in text
    json.dumps(s.to_json_dict(), allow_nan=False)


def test_formation_error_is_translation_aligned_rms_and_measured_before_landing() -> None:
    truth, phases = _synthetic_flight(jitter_m=0.05, seed=3)
    best, by_id, name = rr.final_formation_errors(truth, phases)
    # Isotropic 5 cm noise per axis: the aligned 3D RMS is about 0.05*sqrt(3*(K-1)/K).
    assert best is not None and 0.02 < best < 0.12
    assert by_id is not None and by_id >= best - 1e-12
    # The landing descent (all drones move together) would not change a translation-aligned error,
    # but measuring the *landing* phase would use no slots at all: the window must end at 20 s.
    assert name == "form"


def test_formation_error_is_assignment_invariant_but_id_order_error_is_not() -> None:
    truth, phases = _synthetic_flight(permute=True)
    s = _summary(truth, phases)
    assert s.final_formation_error_m is not None and s.final_formation_error_m < 1e-9
    assert s.final_formation_error_id_slots_m is not None and s.final_formation_error_id_slots_m > 1.0


def test_wrong_shape_gives_a_large_formation_error() -> None:
    truth, phases = _synthetic_flight()
    line = formation_slots("line", 5, spacing_m=4.0, altitude_m=5.0)
    phases[1] = rr.PhaseSpan("form", 5.0, 20.0, line)
    best, _, _ = rr.final_formation_errors(truth, phases)
    assert best is not None and best > 1.0


def test_close_pass_and_collision_are_counted_from_truth() -> None:
    truth, phases = _synthetic_flight(squeeze_pair_to_m=1.0)
    s = _summary(truth, phases)
    assert s.min_separation_m == pytest.approx(1.0, abs=1e-6)
    assert s.min_separation_pair == (1, 2)
    # Below the safety distance without touching: no collision, but the run fails all the same.
    assert s.separation_violations == 1 and s.collisions == 0 and not s.ok
    assert any("below the safety distance 1.5 m" in r and "drones 1-2" in r for r in s.failure_reasons)
    assert "FAILED" in rr.format_report(s)
    truth, phases = _synthetic_flight(squeeze_pair_to_m=0.2)
    s = _summary(truth, phases)
    assert s.collisions == 1 and not s.ok
    assert any("collision" in r for r in s.failure_reasons)


def test_recorder_min_separation_wins_when_finer_than_samples() -> None:
    truth, phases = _synthetic_flight()
    finer = rr.Truth(truth.times_s, truth.ids, truth.pos_ned_m, min_separation_m=0.9,
                     min_separation_pair=(2, 3), min_separation_time_s=7.25, collisions=0)
    s = _summary(finer, phases)
    assert s.min_separation_m == pytest.approx(0.9) and s.min_separation_pair == (2, 3)
    # The samples never went below 1.5 m, the recorder did: that is a dip and fails the run.
    assert s.separation_violations == 1 and not s.ok


def test_not_landed_and_incomplete_mission_fail() -> None:
    truth, phases = _synthetic_flight(land=False)
    s = _summary(truth, phases)
    assert not s.all_landed and not s.ok
    assert s.landed == {i: False for i in truth.ids}
    truth, phases = _synthetic_flight()
    s = _summary(truth, phases, mission_completed=False)
    assert not s.ok and "mission not completed" in s.failure_reasons
    armed = np.ones(truth.pos_ned_m.shape[:2], dtype=bool)  # on the ground but still armed
    s = _summary(rr.Truth(truth.times_s, truth.ids, truth.pos_ned_m, armed=armed), phases)
    assert not s.all_landed


def test_no_truth_means_unknown_collisions_not_zero() -> None:
    s = rr.compute_summary(None, [], {}, drone_ids=(1, 2), safety_distance_m=1.5, mission_completed=True)
    assert s.collisions == -1 and not s.ok and s.min_separation_m is None
    assert s.agents_missing_stats == (1, 2)
    json.dumps(s.to_json_dict(), allow_nan=False)


def test_loop_stats_files_are_read_and_bad_ones_reported(tmp_path: Path) -> None:
    (tmp_path / "agent-1").mkdir()
    (tmp_path / "agent-1" / "loop_stats.json").write_text(json.dumps(_stats(1).raw))
    (tmp_path / "agent-2").mkdir()
    (tmp_path / "agent-2" / "loop_stats.json").write_text("{not json")
    stats, problems = rr.load_loop_stats(tmp_path, [1, 2, 3])
    assert set(stats) == {1} and stats[1].fallbacks == {"mpc": 990, "hold": 10}
    assert len(problems) == 2 and any("agent-2" in p for p in problems) and any("agent-3" in p for p in problems)


def test_truth_from_reports_resamples_and_forgets_silent_vehicles() -> None:
    samples = [(0.05 * n, 1, float(n), 0.0, -5.0) for n in range(100)]  # 5 s of drone 1
    samples += [(0.05 * n, 2, 0.0, 4.0, -5.0) for n in range(20)]  # drone 2 stops at 1 s
    truth = rr.truth_from_samples(samples, [1, 2], source="autopilot-reports", period_s=0.1)
    assert truth.pos_ned_m.shape == (truth.times_s.size, 2, 3)
    assert np.isfinite(truth.pos_ned_m[:, 0, 0]).all()
    assert math.isnan(truth.pos_ned_m[-1, 1, 0])  # silent for > 1 s: unknown, not frozen
    assert truth.pos_ned_m[10, 0, 0] == pytest.approx(20.0)


def test_truth_npz_round_trip_and_plots(tmp_path: Path) -> None:
    truth, phases = _synthetic_flight(jitter_m=0.02)
    rr.write_truth_npz(tmp_path / "truth.npz", truth)
    back = rr.read_truth_npz(tmp_path / "truth.npz")
    assert back.ids == truth.ids and np.allclose(back.pos_ned_m, truth.pos_ned_m)
    assert back.collision_radius_m == 0.5
    rr.plot_run(tmp_path / "run.png", back, phases, 1.5)
    health = {i: np.array([[t, 0.001 * t, 2.0 + i, 2.0, 1.38] for t in range(10)], dtype=float) for i in truth.ids}
    rr.plot_loops(tmp_path / "loops.png", {i: _stats(i) for i in truth.ids}, rate_hz=100, health=health)
    for name in ("run.png", "loops.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    s = _summary(truth, phases)
    assert "OK" in rr.format_report(s)


# --- launcher: options, run plan, display, mission driver, observer ----------------------
from agent.sim import launcher as L
from agent.sim.display import DisplayFrame, DroneRow, LiveDisplay, render


def test_parse_args_defaults_and_errors(capsys: pytest.CaptureFixture[str]) -> None:
    o = L.parse_args([])
    assert o.drones is None and o.profile == "px4" and not o.headless and o.fc_urls == ()
    o = L.parse_args(["--drones", "3", "--headless", "--fc-urls", "udpin:0.0.0.0:14541, tcp:127.0.0.1:5760,x:1",
                      "--drones", "3", "--origin", "47.1,8.2,400", "--profile", "ardupilot"])
    assert o.fc_urls == ("udpin:0.0.0.0:14541", "tcp:127.0.0.1:5760", "x:1") and o.origin == (47.1, 8.2, 400.0)
    assert L.parse_args(["--fc-urls", "a,b,c"]).profile == "auto"
    o = L.parse_args(["--mock-args", "--fault-loss-down 0.2 --gps-noise", "--agent-args", "--log-level debug"])
    assert o.mock_args == ("--fault-loss-down", "0.2", "--gps-noise") and o.agent_args == ("--log-level", "debug")
    for bad in (["--origin", "1,2"], ["--origin", "a,b,c"], ["--drones", "0"], ["--speedup", "0"],
                ["--drones", "2", "--fc-urls", "a,b,c"], ["--profile", "inav"],
                ["--fc-urls", "a,b", "--mock-args", "--gps-noise"], ["--ready-timeout-s", "0"], ["--profile", "auto"]):
        with pytest.raises(SystemExit) as e:
            L.parse_args(bad)
        assert e.value.code == 2


def _plan(tmp_path: Path, **kw: object) -> L.RunPlan:
    plan = L.prepare_run(L.SimOptions(run_dir=tmp_path / "run", **kw))  # type: ignore[arg-type]
    plan.reservation.release()
    plan.launcher_reservation.release()
    return plan


def test_run_plan_generates_a_valid_loopback_config(tmp_path: Path) -> None:
    from agent.config import load_config

    plan = _plan(tmp_path, drones=4)
    cfg = load_config(plan.config_path)
    assert cfg.swarm.ids == (1, 2, 3, 4) == plan.ids
    listen = {i: cfg.resolved[i].zenoh.listen for i in plan.ids}
    assert all(len(v) == 1 and v[0].startswith("tcp/127.0.0.1:") for v in listen.values())
    assert len({v[0] for v in listen.values()}) == 4 and plan.launcher_endpoint not in {v[0] for v in listen.values()}
    for i in plan.ids:
        z = cfg.resolved[i].zenoh
        assert not z.multicast_scouting and z.gossip_scouting and z.port_base is None
        assert set(z.connect) == {listen[j][0] for j in plan.ids if j < i} | {plan.launcher_endpoint}
        assert cfg.resolved[i].fc.url == f"udpin:127.0.0.1:{plan.mavlink_port_base + i}"
    assert cfg.logging.dir == str(plan.agent_log_dir)
    # The mission file's steps, not the base config's.
    assert [type(s).__name__ for s in cfg.mission.steps][-1] == "LandStep"
    # The mock's world: one start per id, well apart, readable by sitl_mock.
    from sitl_mock.world import load_world_config

    world = load_world_config(plan.world_path)
    assert sorted(v.id for v in world.vehicles) == [1, 2, 3, 4]
    starts = np.array([[v.north_m, v.east_m] for v in world.vehicles])
    d = np.linalg.norm(starts[:, None] - starts[None], axis=2)[np.triu_indices(4, 1)]
    assert d.min() >= 2 * cfg.safety.safety_distance_m
    # The child command lines carry what the contracts say.
    mock = L.mock_argv(L.SimOptions(), plan)
    assert mock[mock.index("--remote-port-base") + 1] == str(plan.mavlink_port_base)
    assert mock[mock.index("--local-port-base") + 1] == "0"
    agent = L.agent_argv(L.SimOptions(), plan, 3)
    assert agent[agent.index("--id") + 1] == "3" and agent[agent.index("--config") + 1] == str(plan.config_path)


def test_run_plan_external_autopilots(tmp_path: Path) -> None:
    from agent.config import load_config

    urls = ("udpin:127.0.0.1:14541", "tcp:127.0.0.1:5760", "serial:/dev/ttyUSB0:921600")
    plan = _plan(tmp_path, fc_urls=urls, profile="ardupilot", origin=(47.1, 8.2, 400.0))
    cfg = load_config(plan.config_path)
    assert plan.world_path is None and plan.mavlink_port_base is None and plan.ids == (1, 2, 3)
    assert [cfg.resolved[i].fc.url for i in (1, 2, 3)] == list(urls)
    assert cfg.swarm.origin is not None and (cfg.swarm.origin.lat_deg, cfg.swarm.origin.alt_m) == (47.1, 400.0)
    assert cfg.resolved[1].fc.profile == "ardupilot"


def test_bad_config_or_mission_is_a_clear_error_naming_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("control:\n  rate_hz: 500\n")
    with pytest.raises(L.SimError, match=r"bad\.yaml: control\.rate_hz"):
        L.prepare_run(L.SimOptions(config=bad, run_dir=tmp_path / "r1"))
    mission = tmp_path / "m.yaml"
    mission.write_text("steps:\n  - takeoff: {}\n  - form: {shape: polygon, spacing_m: 1.0}\n  - land: {}\n")
    with pytest.raises(L.SimError, match=r"m\.yaml: .*steps\[1\]"):
        L.prepare_run(L.SimOptions(mission=mission, run_dir=tmp_path / "r2"))
    # 2 drones cannot fly the default ring/pentagon: said against the config, with a hint.
    with pytest.raises(L.SimError, match=r"swarm\.yaml: graph\.kind: a ring.*--drones 2"):
        L.prepare_run(L.SimOptions(drones=2, run_dir=tmp_path / "r3"))


def test_main_returns_2_on_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert L.main(["--config", str(tmp_path / "nope.yaml"), "--run-dir", str(tmp_path / "r")]) == 2
    assert "nope.yaml" in capsys.readouterr().err


@pytest.mark.parametrize("k", [1, 2, 5])
def test_start_positions_are_plain_floats_for_yaml(k: int) -> None:
    import yaml

    slots = formation_slots("line", k, 4.0, 0.0, 5.0) if k > 1 else None
    for pos in (L.start_positions_ne_m(range(1, k + 1), 3.0, np.array([1.0, 2.0])),
                L.start_positions_ne_m(range(1, k + 1), 3.0, np.array([1.0, 2.0]), slots)):
        assert all(type(x) is float for ne in pos.values() for x in ne)
        yaml.safe_dump({"v": [list(ne) for ne in pos.values()]})


def test_start_positions_are_spaced_and_centred() -> None:
    pos = L.start_positions_ne_m(range(1, 8), 3.0, (10.0, -4.0))
    p = np.array(list(pos.values()))
    assert len(pos) == 7
    assert np.linalg.norm(p[:, None] - p[None], axis=2)[np.triu_indices(7, 1)].min() == pytest.approx(3.0)
    assert abs(p[:, 0].mean() - 10.0) < 3.0 and abs(p[:, 1].mean() + 4.0) < 3.0


@pytest.mark.parametrize("shape,spacing", [("polygon", 4.0), ("line", 2.0), ("wedge", 3.0), ("grid", 4.0)])
def test_start_positions_on_the_formation_rays_never_cross(shape: str, spacing: float) -> None:
    k = 5
    slots = formation_slots(shape, k, spacing, 0.3, 5.0, center_ne_m=(2.0, 1.0))
    pos = L.start_positions_ne_m(range(1, k + 1), 3.0, (2.0, 1.0), slots)
    start = np.array([pos[i] for i in range(1, k + 1)])
    # Straight paths start -> slot: every pairwise distance along the way stays >= the slot distance
    for a in np.linspace(0.0, 1.0, 21):
        p = (1 - a) * start + a * slots[:, :2]
        d = np.linalg.norm(p[:, None] - p[None], axis=2)[np.triu_indices(k, 1)]
        d_slots = np.linalg.norm(slots[:, None, :2] - slots[None, :, :2], axis=2)[np.triu_indices(k, 1)]
        assert np.all(d >= d_slots - 1e-9)
    d0 = np.linalg.norm(start[:, None] - start[None], axis=2)[np.triu_indices(k, 1)]
    assert d0.min() >= 3.0 - 1e-5  # positions are rounded to the micrometre


def test_display_render_and_headless_notes() -> None:
    import io

    frame = DisplayFrame(12.3, "form polygon", 1, 6, (
        DroneRow(1, "fly", (1.0, 2.0, -5.0), 0.5, 0.01, 0.001, 2.5, cpu_share=0.27),
        DroneRow(2, "no data"),
        DroneRow(3, "fly", (0.0, 0.0, -5.0), alive=False),
    ), formation_error_m=0.42, min_separation_m=1.2, safety_distance_m=1.5, messages=("step 2/6",))
    lines = render(frame)
    text = "\n".join(lines)
    assert "form polygon" in text and "step 2/6" in text and "0.42" in text and "1.20 m" in text
    assert any(line.split()[:2] == ["3", "lost"] for line in lines[3:])
    assert any(line.split()[:2] == ["1", "fly"] and "5.0" in line for line in lines[3:])
    assert "cpu%" in lines[2] and lines[3].split()[-1] == "27"  # the agent's CPU, % of one core
    out = io.StringIO()  # not a TTY: no redraw, notes as plain lines
    d = LiveDisplay(enabled=True, stream=out)
    assert not d.enabled
    d.update(frame, force=True)
    d.note("hello")
    assert out.getvalue() == "[swarm-sim] hello\n"


class _FakeBus:
    def __init__(self) -> None:
        self.sent: list = []

    def publish(self, msg: object) -> None:
        self.sent.append(msg)


def _obs(i: int, pos: tuple[float, float, float], airborne: bool, landed: bool) -> object:
    from agent.sim.bus import DroneObs

    return DroneObs(i, np.array(pos), np.zeros(3), "fly" if airborne else "landed", airborne, landed,
                    airborne, 0.0, True)


def test_mission_driver_commands_takeoff_then_references_then_land() -> None:
    from agent import wire
    from agent.config import load_config, load_mission, with_mission
    from agent.sim.mission_driver import MissionDriver

    cfg = load_config(L.DEFAULT_CONFIG)
    cfg = with_mission(cfg, load_mission(REPO / "config/missions/short.yaml", cfg))
    ids = cfg.swarm.ids
    bus = _FakeBus()
    drv = MissionDriver(cfg, ids)
    ground = {i: _obs(i, (0.0, 3.0 * i, 0.0), False, True) for i in ids}
    st = drv.tick(0.0, ground, bus)
    assert st.phase == "takeoff" and st.step_index == 0 and st.slots_ned_m is None
    cmds = [m for m in bus.sent if isinstance(m, wire.MissionCmdMsg)]
    assert [c.cmd for c in cmds] == ["takeoff"]
    drv.tick(0.2, ground, bus)  # not re-sent within resend_s
    assert len([m for m in bus.sent if isinstance(m, wire.MissionCmdMsg)]) == 1
    slots_seen = None
    for n in range(1, 200):  # fly: every drone exactly on its slot, until the land step
        t = 0.2 * n
        if slots_seen is None:
            views = {i: _obs(i, (0.0, 3.0 * i, -5.0), True, False) for i in ids}
        else:
            views = {i: _obs(i, tuple(slots_seen[k]), True, False) for k, i in enumerate(ids)}
        st = drv.tick(t, views, bus)
        if st.slots_ned_m is not None:
            slots_seen = st.slots_ned_m
        if st.phase == "land":
            break
    assert st.phase == "land", st
    assert [c.cmd for c in bus.sent if isinstance(c, wire.MissionCmdMsg)][-1] == "land"
    refs = [m for m in bus.sent if isinstance(m, wire.ReferenceMsg)]
    assert {r.shape for r in refs} >= {"polygon", "line"}
    assert all(wire.decode(None, wire.encode(r), {0}) is not None for r in refs)  # valid on the wire
    st = drv.tick(100.0, {i: _obs(i, (0.0, 3.0 * i, 0.0), False, True) for i in ids}, bus)
    assert st.finished


def test_shadow_driver_publishes_nothing_but_an_abort() -> None:
    from agent import wire
    from agent.config import load_config
    from agent.sim.mission_driver import MissionDriver

    cfg = load_config(L.DEFAULT_CONFIG)
    bus = _FakeBus()
    drv = MissionDriver(cfg, cfg.swarm.ids, enabled=False)
    drv.tick(0.0, {i: _obs(i, (0.0, 3.0 * i, 0.0), False, True) for i in cfg.swarm.ids}, bus)
    assert bus.sent == []
    drv.command_land(1.0, bus)
    assert [m.cmd for m in bus.sent if isinstance(m, wire.MissionCmdMsg)] == ["land"]


REPO = Path(__file__).resolve().parents[2]


def test_observer_over_real_zenoh_drops_garbage_and_tracks_liveliness() -> None:
    import zenoh

    from agent import wire
    from agent.sim.bus import SwarmObserver, zenoh_config

    with ports.reserve_tcp_ports(2) as r:
        a, b = r.tcp
    obs = SwarmObserver("t", (1, 2), listen=f"tcp/127.0.0.1:{a}", connect=[f"tcp/127.0.0.1:{b}"])
    peer = zenoh.open(zenoh_config([f"tcp/127.0.0.1:{b}"], [f"tcp/127.0.0.1:{a}"]))
    try:
        token = peer.liveliness().declare_token("t/agent/2/alive".replace("t/", "swarm/t/", 1))
        got: list = []
        peer.declare_subscriber("swarm/t/cmd/**", lambda s: got.append(s.payload.to_bytes()))
        pub = peer.declare_publisher("swarm/t/agent/2/state")
        deadline = time.monotonic() + 10
        seq = 0
        while 2 not in obs.snapshot(time.monotonic()) and time.monotonic() < deadline:
            seq += 1
            pub.put(wire.encode(wire.StateMsg(2, seq, 0.0, (1.0, 2.0, -5.0), (0.0, 0.0, 0.0), 0.05,
                                              phase=wire.WirePhase.FLY, boot_id=9)))
            time.sleep(0.05)
        view = obs.snapshot(time.monotonic())[2]
        assert view.airborne and view.alive and tuple(view.pos_ned_m) == (1.0, 2.0, -5.0)
        pub.put(b"\x00garbage")
        pub.put(wire.encode(wire.StateMsg(2, 1, 0.0, (9.0, 9.0, -5.0), (0.0, 0.0, 0.0), 0.05, boot_id=9)))  # replay
        peer.put("swarm/t/agent/7/state", wire.encode(wire.StateMsg(7, 1, 0.0, (0, 0, 0), (0, 0, 0), 0.05)))
        time.sleep(0.5)
        c = obs.counters()
        assert c.get("bad_magic") == 1 and c.get("replayed") == 1 and c.get("unknown_id") == 1
        assert tuple(obs.snapshot(time.monotonic())[2].pos_ned_m) == (1.0, 2.0, -5.0)  # the replay changed nothing
        obs.publish(wire.MissionCmdMsg(0, 1, 0.0, "land"))
        deadline = time.monotonic() + 5
        while not got and time.monotonic() < deadline:
            time.sleep(0.05)
        assert wire.decode(None, got[0], {0}).cmd == "land"
        token.undeclare()
        deadline = time.monotonic() + 5
        while obs.snapshot(time.monotonic())[2].alive and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not obs.snapshot(time.monotonic())[2].alive
        assert len(obs.truth_from_reports().ids) == 2
    finally:
        obs.close()
        peer.close()


def test_truth_clock_follows_a_mock_that_runs_slow() -> None:
    # The mock ran at half speed between t=110 and t=150 of our clock.
    f = L.truth_clock([(100.0, 0.0), (110.0, 10.0), (150.0, 30.0)], speedup=1.0)
    assert f(100.0) == 0.0 and f(105.0) == pytest.approx(5.0)
    assert f(130.0) == pytest.approx(20.0)
    assert f(160.0) == pytest.approx(40.0)  # beyond the last anchor: nominal rate
    assert f(90.0) == pytest.approx(-10.0)
    assert L.truth_clock([], 2.0)(7.0) == 7.0


def test_estimate_error_compares_reports_with_truth_on_the_truth_clock() -> None:
    truth, _ = _synthetic_flight()
    offset = np.array([0.0, 0.5, 0.0])  # drone 3 believes it is 0.5 m east of where it is
    rep_pos = truth.pos_ned_m.copy()
    rep_pos[:, 2, :] += offset
    # Reports stamped on another clock: truth time = report time - 1000.
    reports = rr.Truth(truth.times_s + 1000.0, truth.ids, rep_pos, source="autopilot-reports")
    est = rr.estimate_errors(truth, reports, reports.times_s - 1000.0)
    assert est[3]["p95_m"] == pytest.approx(0.5, abs=1e-6)
    assert est[1]["max_m"] == pytest.approx(0.0, abs=1e-6)
    s = _summary(truth, [], estimate_errors_by_id=est)
    assert s.estimate_error_p95_m == pytest.approx(0.5, abs=1e-6)


def test_estimate_error_uses_each_report_at_the_time_it_describes() -> None:
    from agent.sim.bus import report_time

    # A drone flying north at 2 m/s knows exactly where it is; its reports arrive 0.3 s late.
    t = np.arange(0.0, 10.0, 0.02)
    truth = rr.Truth(t, (1,), np.stack([2.0 * t, 0 * t, 0 * t - 5.0], axis=1)[:, None, :], source="sitl-mock")
    stamps = t[::5]
    arrivals = stamps + 0.3
    samples = [(report_time(s, a), 1, 2.0 * s, 0.0, -5.0) for s, a in zip(stamps, arrivals)]
    own = rr.reports_at_own_times(samples, (1,))
    assert rr.estimate_errors(truth, own, own.times_s)[1]["p95_m"] == pytest.approx(0.0, abs=1e-9)
    # stamped on arrival (what the report did before), the 0.3 s delay reads as 0.6 m of error
    late = rr.reports_at_own_times([(a, 1, n, e, d) for a, (_, _, n, e, d) in zip(arrivals, samples)], (1,))
    assert rr.estimate_errors(truth, late, late.times_s)[1]["p50_m"] == pytest.approx(0.6, abs=1e-6)
    assert report_time(1000.0, 5.0) == 5.0  # a stamp from another clock: arrival time instead
    two = rr.reports_at_own_times([(1.0, 1, 0.0, 0.0, -5.0), (1.5, 2, 1.0, 0.0, -5.0)], (1, 2))
    assert two.times_s.tolist() == [1.0, 1.5] and np.isnan(two.pos_ned_m[0, 1, 0]) and np.isnan(two.pos_ned_m[1, 0, 0])


def test_driver_announces_itself_before_the_start_and_ready_gate() -> None:
    from agent import wire
    from agent.config import load_config
    from agent.sim.bus import DroneObs
    from agent.sim.mission_driver import MissionDriver

    cfg = load_config(L.DEFAULT_CONFIG)
    bus = _FakeBus()
    drv = MissionDriver(cfg, cfg.swarm.ids)
    drv.announce(0.0, bus)
    drv.announce(0.5, bus)
    assert len(bus.sent) == 1 and isinstance(bus.sent[0], wire.ReferenceMsg)
    assert bus.sent[0].shape == cfg.formation.shape
    views = {i: DroneObs(i, np.zeros(3), None, ph, False, True, False, 0.0, alive)
             for i, ph, alive in ((1, "wait_start", True), (2, "wait_ready", True), (3, "wait_start", False),
                                  (4, "fly", True))}
    assert L.ready_ids(views) == [1, 4]


def test_live_display_redraws_in_place_on_a_tty() -> None:
    import io

    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    out = Tty()
    d = LiveDisplay(enabled=True, stream=out)
    frame = DisplayFrame(1.0, "takeoff", 0, 6, (DroneRow(1, "takeoff", (0.0, 0.0, -1.0)),))
    d.update(frame, force=True)
    first = out.getvalue()
    assert "\x1b[F" not in first and first.count("\n") == len(render(frame))
    d.note("step 2/6: form polygon")  # live: kept on screen, not printed as a line
    d.update(DisplayFrame(2.0, "form polygon", 1, 6, frame.drones, messages=d.messages), force=True)
    second = out.getvalue()[len(first):]
    assert second.startswith(f"\x1b[{len(render(frame))}F")  # back up over the previous frame
    assert "form polygon" in second and "[swarm-sim]" not in second
    import re

    narrow = Tty()
    monkey_width = 40
    import shutil as _sh

    orig = _sh.get_terminal_size
    _sh.get_terminal_size = lambda fallback=(0, 0): os.terminal_size((monkey_width, 24))  # type: ignore[assignment]
    try:
        nd = LiveDisplay(enabled=True, stream=narrow)
        nd.update(DisplayFrame(2.0, "form polygon", 1, 6, frame.drones, 1.0, 0.5, 1.5), force=True)
    finally:
        _sh.get_terminal_size = orig  # type: ignore[assignment]
    for line in narrow.getvalue().split("\n"):
        assert len(re.sub(r"\x1b\[[0-9;]*[A-Za-z]", "", line)) < monkey_width
    headless = Tty()
    h = LiveDisplay(enabled=False, stream=headless)
    h.update(frame, force=True)
    assert headless.getvalue() == ""


@pytest.mark.sitl
def test_run_sim_whole_pipeline_when_every_agent_fails(tmp_path: Path) -> None:
    """Real sitl-mock, real agent processes that refuse a bad argument: the launcher notices,
    stops the mock (which writes its truth), and still writes the run folder and summary."""
    seen: list[L.TickContext] = []
    summary = L.run_sim(L.SimOptions(drones=3, config=_three_drone_config(tmp_path), headless=True,
                                     run_dir=tmp_path / "run", timeout_s=60.0, agent_args=("--no-such-option",),
                                     summary=tmp_path / "copy" / "summary.json", on_tick=seen.append))
    assert not summary.ok and not summary.mission_completed
    assert "every agent exited before the mission completed" in summary.failure_reasons
    assert summary.agents_exited_early == (1, 2, 3)
    assert set(summary.agent_exit_codes) == {1, 2, 3} and all(c not in (0, None) for c in summary.agent_exit_codes.values())
    assert summary.truth_source == "sitl-mock" and summary.collisions == 0 and summary.all_landed
    run = tmp_path / "run"
    for name in ("summary.json", "swarm.yaml", "world.yaml", "run.png", "logs/sitl-mock.log", "logs/agent-1.log",
                 "truth/truth.truth.npz"):
        assert (run / name).exists(), name
    assert json.loads((tmp_path / "copy" / "summary.json").read_text())["drones"] == 3
    assert seen and seen[0].mock is not None and set(seen[0].agents) == {1, 2, 3}
    assert all(not c.running for c in seen[0].agents.values()) and not seen[0].mock.running


def _three_drone_config(tmp_path: Path) -> Path:
    import yaml

    cfg = yaml.safe_load((REPO / "config" / "swarm.yaml").read_text())
    cfg["swarm"]["ids"] = [1, 2, 3]
    path = tmp_path / "three.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def test_truth_monotonic_stamps_round_trip(tmp_path: Path) -> None:
    truth, _ = _synthetic_flight()
    stamped = rr.Truth(truth.times_s, truth.ids, truth.pos_ned_m, monotonic_s=truth.times_s * 2.0 + 500.0)
    rr.write_truth_npz(tmp_path / "t.npz", stamped)
    back = rr.read_truth_npz(tmp_path / "t.npz")
    assert back.monotonic_s is not None and np.allclose(back.monotonic_s, stamped.monotonic_s)
    f = L.truth_clock(list(zip(back.monotonic_s, back.times_s)))
    assert f(520.0) == pytest.approx(10.0)  # mock at half speed: 20 s of our clock = 10 s of physics


@pytest.mark.sitl
def test_run_sim_external_mode_starts_no_mock_and_has_no_truth_without_reports(tmp_path: Path) -> None:
    seen: list[L.TickContext] = []
    summary = L.run_sim(L.SimOptions(fc_urls=("udpin:127.0.0.1:1", "udpin:127.0.0.1:2", "udpin:127.0.0.1:3"),
                                     origin=(47.1, 8.2, 400.0),
                                     config=_three_drone_config(tmp_path), headless=True, run_dir=tmp_path / "run",
                                     timeout_s=60.0, agent_args=("--no-such-option",), on_tick=seen.append))
    assert seen and seen[0].mock is None
    assert summary.truth_source == "none" and summary.collisions == -1 and not summary.ok
    assert "no ground truth recorded" in summary.failure_reasons
    assert not (tmp_path / "run" / "world.yaml").exists()


@pytest.mark.sitl
def test_ctrl_c_lands_stops_every_child_and_still_reports(tmp_path: Path) -> None:
    """Agents waiting for unreachable autopilots stay up; one SIGINT to swarm-sim ends the run
    cleanly: report written, exit status 1, no child left behind."""
    with ports.reserve_tcp_ports(1) as r:  # nothing will ever answer on these UDP ports
        port = r.tcp[0]
    urls = ",".join(f"udpin:127.0.0.1:{port + i}" for i in (0, 1, 2) if port + i < 65536)
    run = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "agent.sim.launcher", "--fc-urls", urls, "--origin", "47.1,8.2,400",
         "--config", str(_three_drone_config(tmp_path)),
         "--headless", "--run-dir", str(run), "--timeout-s", "120"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
    )
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and len(list((run / "logs").glob("agent-*.log"))) < 3:
            time.sleep(0.1)
        time.sleep(3.0)  # the agents are up and retrying their FC links
        pids = _pids_with_arg(str(run / "swarm.yaml"))
        assert len(pids) == 3, "agents not running"
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
    text = out.decode()
    assert proc.returncode == 1, text
    summary = json.loads((run / "summary.json").read_text())
    assert "stopped early (signal): landing the swarm" in summary["failure_reasons"], summary["failure_reasons"]
    assert "FAILED" in text
    for pid in pids:
        assert _wait_dead(pid, 10.0), f"agent {pid} outlived swarm-sim"


def _pids_with_arg(arg: str) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                argv = (d / "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if arg.encode() in argv and _pid_alive(int(d.name)):
                out.append(int(d.name))
    return out


# A stand-in agent (the boundary this test isolates is the launcher <-> swarm bus protocol):
# real Zenoh session from the generated run config, real wire messages, kinematic "flight"
# that obeys the coordinator's takeoff / reference / land. No MAVLink, so the run uses
# external mode (truth from reports).
_FAKE_AGENT = r'''
import argparse, json, math, signal, sys, time
from pathlib import Path
import numpy as np
from agent import wire
from agent.config import load_config
from agent.runtime.coordination import reference_from_msg
from agent.runtime.mission import initial_reference
from agent.runtime.reference import FormationGeometry
from agent.sim.launcher import start_positions_ne_m
from agent.control.formation import formation_slots
from agent.zenoh_config import build_zenoh_config
import zenoh

ap = argparse.ArgumentParser()
ap.add_argument("--id", type=int); ap.add_argument("--config"); ap.add_argument("--profile"); ap.add_argument("--log-dir")
a = ap.parse_args()
cfg = load_config(a.config); d = cfg.resolved[a.id]; ids = cfg.swarm.ids; f = cfg.formation
s = zenoh.open(build_zenoh_config(d.zenoh))
token = s.liveliness().declare_token(f"swarm/{cfg.swarm.name}/agent/{a.id}/alive")
pub = s.declare_publisher(f"swarm/{cfg.swarm.name}/agent/{a.id}/state")
latest = {"ref": None, "cmd": None}
def on_cmd(sample):
    try:
        m = wire.decode(None, sample.payload.to_bytes(), {0})
    except wire.WireError:
        return
    latest["ref" if isinstance(m, wire.ReferenceMsg) else "cmd"] = m
sub = s.declare_subscriber(f"swarm/{cfg.swarm.name}/cmd/**", on_cmd)
slots0 = formation_slots(f.shape, len(ids), f.spacing_m, math.radians(f.heading_deg), f.altitude_m)
start = start_positions_ne_m(ids, 3.0, f.centre_ned_m, slots0)[a.id]
pos = np.array([start[0], start[1], 0.0]); vel = np.zeros(3)
geo = FormationGeometry(tuple(ids)); ref = initial_reference(f); ref_version = None
phase = wire.WirePhase.WAIT_READY; t0 = time.monotonic(); stop = False; seq = 0; ticks = 0
signal.signal(signal.SIGTERM, lambda *x: globals().__setitem__("stop", True))
dt = 0.05
while not stop:
    now = time.monotonic()
    if phase == wire.WirePhase.WAIT_READY and now - t0 > 0.5:
        phase = wire.WirePhase.WAIT_START
    r, c = latest["ref"], latest["cmd"]
    if r is not None and r.ref_version != ref_version:
        ref, ref_version = reference_from_msg(r, ref, now, 2.0, len(ids)), r.ref_version
    cmd = c.cmd if c is not None else None
    target = pos.copy()
    if phase == wire.WirePhase.WAIT_START and cmd == "takeoff":
        phase = wire.WirePhase.TAKEOFF
    if phase == wire.WirePhase.TAKEOFF:
        target = np.array([pos[0], pos[1], -ref.altitude_m])
        if abs(pos[2] + ref.altitude_m) < 0.05:
            phase = wire.WirePhase.FLY
    if phase == wire.WirePhase.FLY:
        target = geo.slot_trajectory(ref, a.id, now - dt, dt, 1)[0]
        if cmd == "land":
            phase = wire.WirePhase.LANDING
    if phase == wire.WirePhase.LANDING:
        target = np.array([pos[0], pos[1], 0.0])
        if pos[2] > -0.02:
            phase = wire.WirePhase.LANDED
    v = 2.0 * (target - pos)
    n = np.linalg.norm(v)
    vel = v if n <= 3.0 else v / n * 3.0
    pos = pos + vel * dt
    armed = phase in (wire.WirePhase.TAKEOFF, wire.WirePhase.FLY, wire.WirePhase.LANDING)
    flags = (wire.StateFlag.ARMED if armed else 0) | (0 if armed else wire.StateFlag.LANDED)
    seq += 1; ticks += 1
    pub.put(wire.encode(wire.StateMsg(a.id, seq, time.time(), tuple(pos), tuple(vel), 0.05, phase=int(phase),
                                      mode=int(wire.ControlMode.MPC), flags=int(flags), boot_id=7)))
    time.sleep(dt)
out = Path(a.log_dir) / f"agent-{a.id}"; out.mkdir(parents=True, exist_ok=True)
(out / "loop_stats.json").write_text(json.dumps({"drone_id": a.id, "ticks": ticks, "deadline_misses": 0,
    "deadline_miss_ratio": 0.0, "tick_p50_ms": 0.1, "tick_p99_ms": 0.2, "skipped_ticks": 0,
    "fallbacks": {"mpc": ticks}, "lambda_2": 1.0}))
s.close()
'''


@pytest.mark.sitl
def test_run_sim_flies_a_mission_to_the_end_with_stand_in_agents(tmp_path: Path) -> None:
    """The whole coordinator loop: ready gate, takeoff command, references for each step, land,
    'finished' only when every drone is down and disarmed, exit criterion, summary from reports."""
    fake = tmp_path / "fake_agent.py"
    fake.write_text(_FAKE_AGENT)
    steps = tmp_path / "mission.yaml"
    steps.write_text("steps:\n  - takeoff: {}\n  - form: {shape: polygon, spacing_m: 4.0}\n"
                     "  - move: {north_m: 6.0, east_m: 0.0, speed_m_s: 3.0}\n"
                     "  - form: {shape: line, spacing_m: 3.0, heading_deg: 180.0}\n  - land: {}\nstep_timeout_s: 30.0\n")
    # (heading 180: the stand-ins have no collision avoidance, and this line change is uncrossed)
    phases_seen: list[str] = []
    summary = L.run_sim(L.SimOptions(
        fc_urls=("udpin:127.0.0.1:1", "udpin:127.0.0.1:2", "udpin:127.0.0.1:3"), origin=(47.1, 8.2, 400.0),
        config=_three_drone_config(tmp_path), mission=steps, headless=True, run_dir=tmp_path / "run",
        timeout_s=120.0, agent_command=(sys.executable, str(fake)),
        on_tick=lambda ctx: phases_seen.append(ctx.phase) if not phases_seen or phases_seen[-1] != ctx.phase else None,
    ))
    assert summary.ok, summary.failure_reasons
    assert summary.mission_completed and summary.all_landed and summary.collisions == 0
    assert [p for p in phases_seen if not p.startswith("waiting")] == \
        ["takeoff", "form polygon", "move", "form line", "land"]
    assert [p["name"] for p in summary.phases] == ["takeoff", "form polygon", "move", "form line", "land"]
    assert summary.truth_source == "autopilot-reports"
    assert summary.final_formation_shape == "form line"
    assert summary.final_formation_error_m is not None and summary.final_formation_error_m < 0.3
    assert summary.min_separation_m is not None and summary.min_separation_m > 1.0  # stand-ins: no avoidance
    assert summary.max_tick_p99_ms == pytest.approx(0.2)
    assert all(code == 0 for code in summary.agent_exit_codes.values()), summary.agent_exit_codes
    # how the children ran is on record (real time where allowed, as deployed)
    assert set(summary.scheduling) == {"agents"} and summary.scheduling["agents"].startswith(("real-time", "nice"))
    assert summary.agents_exited_early == ()
    assert (tmp_path / "run" / "run.png").exists() and (tmp_path / "run" / "loops.png").exists()


@pytest.mark.sitl
def test_external_default_origin_is_the_first_drones_home(tmp_path: Path) -> None:
    """With --fc-urls and no --origin, the launcher reads drone 1's home over MAVLink (a real
    sitl-mock vehicle here) and releases the link for the agent; no autopilot: a clear error."""
    from agent.sim import runplan

    base, res = ports.reserve_udp_block(1)
    res.release()
    with Supervisor() as sup:
        sup.start("mock", [sys.executable, "-m", "sitl_mock", "--id", "1", "--home", "46.5,7.25,612.5",
                           "--remote-port-base", str(base), "--local-port-base", "0", "--startup-delay-s", "0.5"],
                  log_path=tmp_path / "mock.log")
        lat, lon, alt = runplan.probe_home(f"udpin:127.0.0.1:{base + 1}", timeout_s=60.0)
        assert (lat, lon) == pytest.approx((46.5, 7.25), abs=1e-6) and alt == pytest.approx(612.5, abs=0.01)
        assert ports.is_udp_port_free(base + 1)  # released for the agent
    with pytest.raises(L.SimError, match="--origin"):
        runplan.probe_home(f"udpin:127.0.0.1:{base + 1}", timeout_s=1.0)


def test_driver_reports_steps_that_only_ended_by_timeout() -> None:
    from agent.config import load_config, load_mission, with_mission
    from agent.sim.mission_driver import MissionDriver

    cfg = load_config(L.DEFAULT_CONFIG)
    cfg = with_mission(cfg, load_mission(REPO / "config/missions/short.yaml", cfg))  # step_timeout_s: 30
    ids = cfg.swarm.ids
    drv = MissionDriver(cfg, ids)
    bus = _FakeBus()
    ground = {i: _obs(i, (0.0, 3.0 * i, 0.0), False, True) for i in ids}
    drv.tick(0.0, ground, bus)
    lined_up = {i: _obs(i, (0.0, 3.0 * i, -5.0), True, False) for i in ids}  # airborne, never a pentagon
    t = 0.0
    while drv.tick(t, lined_up, bus).phase != "form line" and t < 100:
        t += 0.2
    assert drv.timed_out == [] or "takeoff" not in drv.timed_out[0]
    assert any("form polygon" in m and "timed out" in m for m in drv.timed_out), drv.timed_out


def test_observer_can_listen_on_a_kernel_chosen_port() -> None:
    from agent.sim.bus import SwarmObserver

    obs = SwarmObserver("t", (1,), listen="tcp/127.0.0.1:0", connect=[])
    obs.close()
