"""The pure parts of bench/loop.py and agent/sim/procstat.py: /proc stat parsing, CPU share over a
window (processes and threads), the in-flight window rule, case names with @loadK, the case
config, and the loop_stats.json fields. Fake /proc text only; no process is started."""

from __future__ import annotations

import importlib.util
import sys
import threading
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


loop = _load("bench_loop_under_test", ROOT / "bench" / "loop.py")
from agent.sim import procstat as proc  # noqa: E402

CLK = 100


def stat_line(pid: int, comm: str, utime: int, stime: int, *, threads: int = 1, start: int = 5000,
              state: str = "S", nice: int = 0, rt: int = 0, policy: int = 0) -> str:
    """A /proc/<pid>/stat line in the kernel's layout (52 fields), the fields we read set."""
    fields = [str(pid), f"({comm})", state, "1", str(pid), str(pid), "0", "-1", "4194560",
              "100", "0", "0", "0", str(utime), str(stime), "0", "0", str(20 + nice), str(nice), str(threads),
              "0", str(start)] + ["0"] * 17 + [str(rt), str(policy)] + ["0"] * 11
    assert len(fields) == 52
    return " ".join(fields) + "\n"


# ----------------------------------------------------------------------------- parse_stat
def test_parse_stat_reads_the_fields_by_position_after_the_name() -> None:
    s = proc.parse_stat(stat_line(4242, "python", 1234, 56, threads=17, start=98765, nice=10))
    assert (s.pid, s.comm, s.state, s.utime_ticks, s.stime_ticks, s.num_threads, s.starttime_ticks) == (
        4242, "python", "S", 1234, 56, 17, 98765)
    assert s.cpu_ticks == 1290
    assert (s.nice, s.policy, s.rt_priority) == (10, 0, 0)
    assert proc.sched_name(s) == "other nice 10"
    rr = proc.parse_stat(stat_line(9, "python", 0, 0, rt=10, policy=2))
    assert proc.sched_name(rr) == "rr 10"
    short = proc.parse_stat(" ".join(stat_line(9, "x", 1, 2).split()[:30]))  # an old kernel's shorter line
    assert short.policy is None and proc.sched_name(short) is None


def test_parse_stat_name_with_spaces_and_parentheses() -> None:
    # A thread may name itself anything: the name runs to the LAST ')'.
    s = proc.parse_stat(stat_line(7, "a) (b ) c", 10, 20, state="R"))
    assert s.comm == "a) (b ) c"
    assert (s.state, s.utime_ticks, s.stime_ticks) == ("R", 10, 20)


@pytest.mark.parametrize("text", ["", "garbage", "12 (x) S 1 2 3", "12 (x" + " 0" * 50,
                                  stat_line(1, "x", 1, 2).replace(" 1 2 0 0 20", " one 2 0 0 20")])
def test_parse_stat_rejects_what_is_not_a_stat_line(text: str) -> None:
    with pytest.raises(ValueError):
        proc.parse_stat(text)


# ----------------------------------------------------------------------------- shares
def test_cpu_share_is_ticks_over_wall_time_in_cores() -> None:
    assert proc.cpu_share(1000, 1150, 20.0, 30.0, CLK) == pytest.approx(0.15)  # 1.5 s of CPU in 10 s
    assert proc.cpu_share(0, 2000, 0.0, 10.0, CLK) == pytest.approx(2.0)  # two busy threads: two cores
    assert proc.cpu_share(5, 5, 1.0, 2.0, CLK) == 0.0
    assert proc.cpu_share(0, 10, 1.0, 1.0, CLK) is None  # empty interval
    assert proc.cpu_share(0, 10, 2.0, 1.0, CLK) is None  # reversed
    assert proc.cpu_share(10, 5, 1.0, 2.0, CLK) is None  # counter went back: not the same process


def _sample(t: float, utime: int, stime: int, threads: dict[int, tuple[str, int, int]] | None = None,
            start: int = 5000):
    st = proc.parse_stat(stat_line(100, "python", utime, stime, start=start))
    th = None
    if threads is not None:
        th = {tid: proc.parse_stat(stat_line(tid, comm, u, 0, start=ts, nice=10 if comm.startswith("flightlog") else 0))
              for tid, (comm, u, ts) in threads.items()}
    return proc.ProcSample(t, st, th)


def test_window_cpu_process_and_threads_over_the_window() -> None:
    samples = [
        _sample(10.0, 1000, 200, {100: ("python", 900, 5000), 101: ("control_0", 250, 5001),
                                  102: ("flightlog-1", 40, 5002), 103: ("rx-0", 10, 5003)}),
        _sample(10.5, 1010, 201),
        _sample(11.0, 1030, 203),  # busiest half-second: 22 ticks in 0.5 s = 0.44
        _sample(20.0, 1180, 220, {100: ("python", 1000, 5000), 101: ("control_0", 300, 5001),
                                  103: ("rx-0", 12, 5003), 104: ("net-0", 30, 6000)}),
    ]
    out = proc.window_cpu(samples, CLK, top_threads=2)
    assert out["cpu_share_of_core"] == pytest.approx(0.2)  # (1400 - 1200) ticks / 100 / 10 s
    assert out["user_share_of_core"] == pytest.approx(0.18)
    assert out["system_share_of_core"] == pytest.approx(0.02)
    assert out["window_s"] == pytest.approx(10.0)
    assert out["samples"] == 4
    assert out["max_interval_share_of_core"] == pytest.approx(0.44)
    # Threads: MainThread 100 ticks, control_0 50, net-0 started in the window 30, rx-0 2;
    # flightlog-1 ended inside the window: not seen, its time is in "unaccounted".
    assert out["threads_top"] == [
        {"tid": 100, "comm": "python", "main": True, "sched": "other nice 0", "started_s": 0.0,
         "cpu_share_of_core": 0.1},
        {"tid": 101, "comm": "control_0", "main": False, "sched": "other nice 0", "started_s": 0.01,
         "cpu_share_of_core": 0.05},
    ]
    assert out["threads_other_share_of_core"] == pytest.approx(0.032)
    assert out["threads_seen"] == 4
    assert out["threads_unaccounted_share_of_core"] == pytest.approx(0.2 - 0.182)


def test_window_cpu_a_reused_tid_is_a_new_thread() -> None:
    samples = [_sample(0.0, 0, 0, {101: ("old", 500, 5001)}),
               _sample(10.0, 100, 0, {101: ("new", 30, 7000)})]
    out = proc.window_cpu(samples, CLK)
    assert [(t["tid"], t["comm"], t["cpu_share_of_core"], t["started_s"]) for t in out["threads_top"]] == [
        (101, "new", 0.03, 20.0)]


def test_window_cpu_stops_at_a_reused_pid() -> None:
    samples = [_sample(0.0, 100, 0), _sample(5.0, 150, 0), _sample(10.0, 3, 0, start=9999)]
    out = proc.window_cpu(samples, CLK)
    assert out["cpu_share_of_core"] == pytest.approx(0.1)  # over the first 5 s only
    assert out["samples"] == 2
    assert "reused" in out["note"]


def test_window_cpu_without_enough_samples() -> None:
    assert proc.window_cpu([], CLK)["cpu_share_of_core"] is None
    one = proc.window_cpu([_sample(0.0, 1, 1)], CLK)
    assert one["cpu_share_of_core"] is None and "fewer than two" in one["note"]
    assert "threads_top" not in one


# ----------------------------------------------------------------------------- the window rule
def test_window_is_the_hold_step_with_every_agent_flying() -> None:
    ids = [1, 2, 3]
    fly = {1: "fly", 2: "fly", 3: "fly"}
    assert proc.window_open("hold", fly, ids)
    assert not proc.window_open("form polygon", fly, ids)
    assert not proc.window_open("land", fly, ids)
    assert not proc.window_open("hold", {1: "fly", 2: "fly", 3: "landing"}, ids)
    assert not proc.window_open("hold", {1: "fly", 2: "fly"}, ids)  # drone 3 not heard (or not alive)
    assert not proc.window_open("hold", {}, [])


# ----------------------------------------------------------------------------- I/O shell on fake /proc
def _write_proc(root: Path, pid: int, utime: int, threads: dict[int, tuple[str, int]]) -> None:
    d = root / str(pid)
    (d / "task").mkdir(parents=True, exist_ok=True)
    (d / "stat").write_text(stat_line(pid, "python", utime, 0, threads=len(threads)))
    for tid, (comm, u) in threads.items():
        (d / "task" / str(tid)).mkdir(exist_ok=True)
        (d / "task" / str(tid) / "stat").write_text(stat_line(tid, comm, u, 0))


def test_read_process_from_a_fake_proc_tree(tmp_path: Path) -> None:
    _write_proc(tmp_path, 300, 77, {300: ("python", 60), 301: ("control_0", 17)})
    (tmp_path / "300" / "task" / "302").mkdir()  # a thread that ended between listdir and read
    s = proc.read_process(300, threads=True, proc_root=tmp_path, clock=lambda: 12.5)
    assert s is not None and s.mono_s == 12.5 and s.stat.cpu_ticks == 77
    assert {tid: st.comm for tid, st in s.threads.items()} == {300: "python", 301: "control_0"}
    assert proc.read_process(300, proc_root=tmp_path).threads is None
    assert proc.read_process(999, proc_root=tmp_path) is None  # gone


def _until(cond, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.005)


def test_sampler_samples_at_the_window_edges_with_threads(tmp_path: Path) -> None:
    _write_proc(tmp_path, 400, 100, {400: ("python", 80), 401: ("control_0", 20)})
    now = [100.0]
    sampler = proc.CpuSampler(period_s=60.0, proc_root=tmp_path, clock=lambda: now[0]).start()
    try:
        sampler.set_targets({"agent-1": (400, True)})
        time.sleep(0.05)
        assert sampler.samples == {}  # nothing before the window opens
        sampler.set_window(True)
        _until(lambda: len(sampler.samples.get("agent-1", [])) == 1)
        now[0] = 110.0
        _write_proc(tmp_path, 400, 150, {400: ("python", 110), 401: ("control_0", 40)})
        sampler.set_window(False)
        _until(lambda: sampler.window["closed"])
        sampler.set_window(True)  # the window does not reopen
        time.sleep(0.05)
    finally:
        sampler.stop()
    got = sampler.samples["agent-1"]
    assert [s.mono_s for s in got] == [100.0, 110.0]
    assert all(s.threads is not None for s in got)
    out = proc.window_cpu(got, CLK)
    assert out["cpu_share_of_core"] == pytest.approx(0.05)
    assert [t["comm"] for t in out["threads_top"]] == ["python", "control_0"]
    assert not any(t.name == "bench-cpu-sampler" for t in threading.enumerate())


# ----------------------------------------------------------------------------- cases
def test_parse_cases_with_load_overrides() -> None:
    C = loop.Case
    assert loop.parse_cases("1x200,5x100,5x100@load2,20x50") == [C(1, 200.0, 0), C(5, 100.0, 0), C(5, 100.0, 2),
                                                                 C(20, 50.0, 0)]
    assert loop.parse_cases(" 1x100 , 5x100@load0 ", default_load=3) == [C(1, 100.0, 3), C(5, 100.0, 0)]
    assert loop.parse_cases("2x12.5") == [C(2, 12.5, 0)]
    assert [c.spec for c in loop.parse_cases("5x100@load2,20x50")] == ["5x100@load2", "20x50"]


@pytest.mark.parametrize("text", ["", "5y100", "x100", "0x100", "5x0", "5x-1", "5xnan", "5x100@lod2",
                                  "5x100@load", "5x100@load-1", "5x100@loadtwo"])
def test_parse_cases_rejects_bad_names(text: str) -> None:
    with pytest.raises(ValueError):
        loop.parse_cases(text)


def test_case_keys_name_the_load_and_number_reruns() -> None:
    cases = loop.parse_cases("1x200,5x100@load2,5x100@load2,20x50")
    assert loop.case_keys(cases) == [("1_agent_200hz", "1x200hz"), ("5_agents_100hz_load2", "5x100hz-load2"),
                                     ("5_agents_100hz_load2_2", "5x100hz-load2_2"), ("20_agents_50hz", "20x50hz")]


def test_case_config_publishes_every_tick_at_50_hz_and_for_big_swarms(tmp_path: Path) -> None:
    import yaml

    from agent.config import load_config

    shipped = yaml.safe_load((ROOT / "config" / "swarm.yaml").read_text())["control"]["publish_divisor"]
    for (drones, hz), divisor in {(1, 100.0): shipped, (5, 100.0): shipped, (5, 50.0): 1, (20, 50.0): 1,
                                  (12, 100.0): 1}.items():
        folder = tmp_path / f"{drones}x{hz:g}"
        folder.mkdir()
        cfg_path, mission_path = loop.write_case_files(folder, drones, hz, 10.0)
        cfg = yaml.safe_load(cfg_path.read_text())
        assert cfg["control"]["publish_divisor"] == divisor, (drones, hz)
        assert cfg["control"]["rate_hz"] == hz and cfg["swarm"]["ids"] == list(range(1, drones + 1))
        loaded = load_config(cfg_path)  # the agents' own validation accepts it
        assert loaded.control.publish_divisor == divisor


# ----------------------------------------------------------------------------- loop_stats.json fields
def test_new_loop_stats_fields_are_read_when_present_and_null_otherwise() -> None:
    old = {"ticks": 10, "in_flight": {"ticks": 5, "deadline_miss_ratio": 0.0}}
    fl = loop.in_flight_figures(old)
    assert all(fl[k] is None for k in loop.OWN_STATE_KEYS)
    assert all(loop.whole_run_figures(old)[k] is None for k in loop.OWN_STATE_KEYS)
    assert fl["self_reported_cpu_share_of_core"] is None
    new = {"ticks": 10, "own_state_age_p99_ms": 30.0, "overload_ticks": 4, "cpu_share_of_core": 0.3,
           "in_flight": {"ticks": 5, "own_state_age_p50_ms": 8.0, "own_state_age_p99_ms": 21.0,
                         "own_state_age_max_ms": 40.0, "overload_ticks": 2, "overload_holds": 1,
                         "cpu_share_of_core": 0.25}}
    fl = loop.in_flight_figures(new)
    assert [fl[k] for k in loop.OWN_STATE_KEYS] == [8.0, 21.0, 40.0, 2, 1]
    assert fl["self_reported_cpu_share_of_core"] == 0.25
    assert loop.whole_run_figures(new)["self_reported_cpu_share_of_core"] == 0.3
    assert loop.whole_run_figures(new)["own_state_age_p99_ms"] == 30.0
    assert loop.whole_run_figures(new)["overload_ticks"] == 4


def test_bus_rx_max_takes_each_numeric_key_over_the_agents() -> None:
    assert loop.bus_rx_max([(1, None), (2, None)]) is None
    got = loop.bus_rx_max([(1, {"msgs_per_s": 200.0, "bytes_per_s": 9e4, "by_topic": {"x": 1}}),
                           (2, {"msgs_per_s": 250.0, "bytes_per_s": 8e4}), (3, None)])
    assert got == {"bytes_per_s": {"max": 9e4, "agent": 1}, "msgs_per_s": {"max": 250.0, "agent": 2}}


def test_cpu_figures_mean_and_worst_agent() -> None:
    def series(ticks_per_10s: int) -> list:
        return [_sample(0.0, 0, 0), _sample(10.0, ticks_per_10s, 0)]

    samples = {"agent-1": series(200), "agent-2": series(300), "agent-3": series(100),
               "sitl-mock": series(50), "launcher": series(20), "hog-1": series(900)}
    per_agent, case = loop.cpu_figures(samples, [1, 2, 3, 4], CLK, ["hog-1", "hog-2"])
    assert per_agent[2]["cpu_share_of_core"] == pytest.approx(0.3)
    assert per_agent[4]["cpu_share_of_core"] is None  # never sampled
    assert case["agents_measured"] == 3
    assert case["agents_mean_share_of_core"] == pytest.approx(0.2)
    assert (case["agents_worst_share_of_core"], case["agents_worst_id"]) == (pytest.approx(0.3), 2)
    assert case["agents_total_share_of_core"] == pytest.approx(0.6)
    assert case["mock_cpu_share_of_core"] == pytest.approx(0.05)
    assert case["launcher_cpu_share_of_core"] == pytest.approx(0.02)
    assert case["hogs_cpu_share_of_core"] == [pytest.approx(0.9), None]
