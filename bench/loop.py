"""Control-loop timing and CPU of real agent processes in formation flight; prints ONE JSON object.

    .venv/bin/python bench/loop.py            # 60 s of formation flight per case
    .venv/bin/python bench/loop.py --quick    # 10 s per case (smoke test)
    .venv/bin/python bench/loop.py --cases 1x200 --duration-s 30 --keep runs/bench
    .venv/bin/python bench/loop.py --cases 1x200,5x100,5x100@load2,20x50 --load 0

Cases (default): one agent at 100 Hz and at 200 Hz against one sitl-mock vehicle, and five
agents at 100 Hz against `sitl-mock --count 5`. Each case is a real `swarm-sim` run
(`agent.sim.launcher.run_sim`: real processes, MAVLink over loopback UDP, Zenoh over loopback
TCP) with the shipped config/swarm.yaml, `control.rate_hz` overridden, and a mission written
into a temp folder: take off, form, hold for the duration, land.

Case names: `DRONESxHZ` (e.g. `1x200`, `20x50`), optionally `@loadK` (e.g. `5x100@load2`) to
run that case with K CPU hogs instead of `--load`'s. At rate <= 50 Hz or with more than 10
drones the case's config also sets `control.publish_divisor: 1` (the shipped config publishes
every 2nd tick; at 50 Hz that would be 25 Hz, and at <= 20 Hz it would break the config's own
check against `neighbours.stale_after_s`), only where the shipped config has that key.

`--load K`: K CPU hogs (`python -c "while True: pass"`, normal priority, one process each,
started through agent.sim.processes.Supervisor: own process group, PDEATHSIG and watchdog)
run for the whole case and are stopped at its end, on an error or Ctrl-C too; `load_hogs`
records K. The agents run real time where the kernel allows it (`scheduling`), so hogs at
normal priority mostly show what happens to the time-shared parts (the launcher, and the
agents and mock under `--no-realtime`).

Two views of each agent's loop:
  * "in_flight": the agent's own figures over the ticks that computed a command (phase `fly`:
    forming and holding the formation), so ground time does not dilute them; a skipped slot
    counts in flight when the tick after it is in flight (loop_stats.json "in_flight").
  * "whole_run": the agent's loop_stats.json as written at exit (every tick of the process,
    ground time included; `deadline_miss_ratio` counts skipped ticks as misses).
Both also carry, when the agent writes them (null otherwise): `own_state_age_p50/p99/max_ms`
(age of the own telemetry when a tick used it), `overload_ticks` and `overload_holds` (ticks in
the degraded-overload mode, and those it made the drone hold) and
`self_reported_cpu_share_of_core` (the agent's own measure, beside the /proc one); `bus_rx` (the agent's top-level loop_stats.json object: messages/s and
bytes/s received from the Zenoh bus) is passed through per agent as written. Per case,
`worst_agent_in_flight` has the worst agent's value of each figure and `bus_rx_max` each
numeric top-level `bus_rx` key's maximum over the agents. The age of neighbour data when it
is used (p50/p99) is recorded in flight. From the swarm-sim summary: `min_separation_m`,
`estimate_error_p95_m` (the worst drone's p95 distance between its published position and the
truth) and `mock_realtime_factor`.

CPU from /proc ("cpu" per agent and per case; agent/sim/procstat.py): user+system CPU time
(/proc/<pid>/stat utime+stime, clock ticks of SC_CLK_TCK) of each agent process, of the
sitl-mock process, of this bench process (the launcher, with the sampler in it) and of the
hogs, as a share of one core (`cpu_share_of_core`: 0.21 = 21 % of one core) over the
in-flight window. The pids come from the launcher's `on_tick` hook (`TickContext.agents`,
`TickContext.mock`: the Popen'd interpreters themselves, no shell). The window is the
mission's hold step while every agent reports phase `fly`: the launcher's 5 Hz tick opens it
at the first tick where both hold and closes it at the first tick where either does not (the
land step), so it is the first continuous such stretch. The agents' CPU rate is steady while
holding (form and take-off are transients). A background thread samples every 0.5 s inside
the window, and once at each edge (woken by the tick, so the edges are within a few ms of the
tick's); the shares are over the first and last sample, `max_interval_share_of_core` the
busiest 0.5 s between. Per-thread figures (task/<tid>/stat, whose name field is the thread's
comm) come from the two edge samples: `threads_top` lists the busiest threads with `tid`,
`comm`, `main` (tid == pid: the event loop's thread), `sched` (policy and nice, e.g. "rr 10",
"other nice 10"), `started_s` (after the process started) and `cpu_share_of_core`. On CPython
3.11 Python thread names do not reach the kernel: the event loop, the `control_0` worker and
the `flightlog-N` writer all show as `python` (Zenoh's Rust threads keep theirs: `rx-0`,
`tx-0`, `net-0`, `app-0`, ...); `main`, `sched` (the writer runs at nice 10) and `started_s`
(the worker starts with the first computed tick) tell them apart. Threads that ended inside
the window are only in `threads_unaccounted_share_of_core` (which can also be a few ticks
below zero: the kernel rounds the process and each thread separately). Per case:
`agents_mean_share_of_core`, `agents_worst_share_of_core` (and its id), the mock's, the
launcher's, the hogs', the window and what the sampler itself cost.

The stage table (`stage_rows` per agent, `stage_table_mean_share_of_core` per case; issue 22):
the agent's own stage times (loop_stats.json in_flight.stage_costs, agent.runtime.stage_costs:
wall time per stage, over its whole flight) combined with the /proc thread shares (over the hold
step): loop (the event loop's CPU outside the agent's stages: asyncio, timers, waking for the
worker), hand_off (a worker thread's CPU outside the compute; 0 inline, as the agent ships), link, bus_main and
bus_zenoh_threads, plan, mpc, filter, step_glue, between_filter, between_glue, fallback, flight_log_row and
flight_log_writer, slow_tasks, total. Shares of one core.

Floors (issue 4): 200 Hz single agent <= 0.1 % misses over 60 s; five agents at 100 Hz <= 0.5 %
misses (worst agent); judged on the in-flight figures of the cases without hogs, and reported
as they are, met or not. Measured on a shared machine the numbers are pessimistic: see "env".
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import platform
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from agent.sim.launcher import SimOptions, SimError, run_sim  # noqa: E402
from agent.sim.procstat import CpuSampler, ProcSample, window_cpu, window_open  # noqa: E402
from agent.sim.runreport import json_clean  # noqa: E402

FLOOR_SINGLE_200_HZ = 0.001
FLOOR_FIVE_100_HZ = 0.005
CPU_SAMPLE_PERIOD_S = 0.5
HOG_ARGV = (sys.executable, "-c", "while True: pass")
#: loop_stats.json figures read in flight and over the whole run (null when the agent does not write them).
OWN_STATE_KEYS = ("own_state_age_p50_ms", "own_state_age_p99_ms", "own_state_age_max_ms", "overload_ticks",
                  "overload_holds")


def _env() -> dict[str, Any]:
    la = os.getloadavg()
    return {"load_avg_1_5_15": [round(x, 2) for x in la], "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


# ----------------------------------------------------------------------------- cases
@dataclass(frozen=True, slots=True)
class Case:
    drones: int
    rate_hz: float
    load_hogs: int

    @property
    def spec(self) -> str:
        return f"{self.drones}x{self.rate_hz:g}" + (f"@load{self.load_hogs}" if self.load_hogs else "")

    @property
    def key(self) -> str:
        s = "s" if self.drones > 1 else ""
        return f"{self.drones}_agent{s}_{self.rate_hz:g}hz" + (f"_load{self.load_hogs}" if self.load_hogs else "")


def parse_cases(text: str, default_load: int = 0) -> list[Case]:
    """`DRONESxHZ[@loadK],...`; `@loadK` overrides `default_load` (--load) for that case."""
    out = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        base, at, suffix = part.partition("@")
        k, x, hz = base.strip().lower().partition("x")
        try:
            drones, rate_hz = int(k), float(hz)
        except ValueError:
            raise ValueError(f"case {part!r}: expected DRONESxHZ[@loadK], e.g. 5x100 or 5x100@load2") from None
        if not x or drones < 1 or not (rate_hz > 0 and math.isfinite(rate_hz)):
            raise ValueError(f"case {part!r}: need DRONES >= 1 and HZ > 0")
        load = default_load
        if at:
            s = suffix.strip().lower()
            if not s.startswith("load") or not s[4:].isdigit():
                raise ValueError(f"case {part!r}: expected @loadK with K a whole number, e.g. @load2")
            load = int(s[4:])
        if load < 0:
            raise ValueError(f"case {part!r}: load must be >= 0")
        out.append(Case(drones, rate_hz, load))
    if not out:
        raise ValueError("no case given")
    return out


def case_keys(cases: Sequence[Case]) -> list[tuple[str, str]]:
    """(output key, --keep folder name) per case, with _2, _3 ... for a case given again (a rerun)."""
    seen: dict[str, int] = {}
    keys = []
    for c in cases:
        n = seen.get(c.key, 0) + 1
        seen[c.key] = n
        folder = f"{c.drones}x{c.rate_hz:g}hz" + (f"-load{c.load_hogs}" if c.load_hogs else "")
        keys.append((c.key, folder) if n == 1 else (f"{c.key}_{n}", f"{folder}_{n}"))
    return keys


def publish_divisor_override(drones: int, rate_hz: float) -> int | None:
    """1 at rate <= 50 Hz or with more than 10 drones (state + plan at the tick rate); else keep the config's."""
    return 1 if rate_hz <= 50 or drones > 10 else None


def write_case_files(folder: Path, drones: int, rate_hz: float, hold_s: float) -> tuple[Path, Path]:
    """The shipped config with K ids and the rate overridden, and a take-off/form/hold/land mission."""
    cfg = yaml.safe_load((REPO / "config" / "swarm.yaml").read_text())
    cfg["swarm"]["ids"] = list(range(1, drones + 1))
    cfg["control"]["rate_hz"] = rate_hz
    divisor = publish_divisor_override(drones, rate_hz)
    if divisor is not None and "publish_divisor" in cfg["control"]:
        cfg["control"]["publish_divisor"] = divisor
    shape = "polygon" if drones >= 3 else "line"
    if drones < 3:
        cfg["formation"]["shape"] = "line"
        cfg["graph"] = {"kind": "complete"}
    mission = {
        "steps": [{"takeoff": {}}, {"form": {"shape": shape, "spacing_m": 4.0}},
                  {"hold": {"duration_s": float(hold_s)}}, {"land": {}}],
        "coordinated_start_timeout_s": 20.0,
        "step_timeout_s": 60.0,
        "on_signal": "land",
    }
    cfg["mission"] = mission  # the config's own mission must fit K drones too
    cfg_path = folder / "swarm.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg))
    mission_path = folder / "mission.yaml"
    mission_path.write_text(yaml.safe_dump(mission))
    return cfg_path, mission_path


# ----------------------------------------------------------------------------- loop_stats.json
def in_flight_figures(stats: dict[str, Any]) -> dict[str, Any]:
    """The agent's own count over its in-flight ticks (loop_stats.json "in_flight"): every tick
    that computed a command, and the slots skipped just before one."""
    fl = stats.get("in_flight") or {}
    if not fl.get("ticks"):
        return {"ticks": 0, "note": "no in-flight ticks in loop_stats.json"}
    return {
        "ticks": fl["ticks"],
        "deadline_misses": fl.get("deadline_misses"),
        "skipped_ticks": fl.get("skipped_ticks"),
        "deadline_miss_ratio": fl.get("deadline_miss_ratio"),
        "lateness_p50_ms": fl.get("lateness_p50_ms"), "lateness_p99_ms": fl.get("lateness_p99_ms"),
        "lateness_max_ms": fl.get("lateness_max_ms"),
        "compute_p50_ms": fl.get("tick_p50_ms"), "compute_p99_ms": fl.get("tick_p99_ms"),
        "compute_max_ms": fl.get("tick_max_ms"),
        "neighbour_age_p50_ms": fl.get("neighbour_age_p50_ms"), "neighbour_age_p99_ms": fl.get("neighbour_age_p99_ms"),
        **{k: fl.get(k) for k in OWN_STATE_KEYS},
        "self_reported_cpu_share_of_core": fl.get("cpu_share_of_core"),
        "holds": fl.get("holds"), "fallbacks": fl.get("fallbacks"),
    }


def whole_run_figures(stats: dict[str, Any]) -> dict[str, Any]:
    keys = ("ticks", "deadline_misses", "skipped_ticks", "deadline_miss_ratio", "tick_p50_ms", "tick_p99_ms",
            "tick_max_ms", "lateness_p50_ms", "lateness_p99_ms", "lateness_max_ms", "neighbour_age_p50_ms",
            "neighbour_age_p99_ms", *OWN_STATE_KEYS, "holds", "fallbacks")
    out = {k: stats.get(k) for k in keys}
    out["self_reported_cpu_share_of_core"] = stats.get("cpu_share_of_core")
    out["compute_p50_ms"], out["compute_p99_ms"], out["compute_max_ms"] = (
        stats.get("tick_p50_ms"), stats.get("tick_p99_ms"), stats.get("tick_max_ms"))
    return out


def _number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def bus_rx_max(per_agent: Sequence[Any]) -> dict[str, Any] | None:
    """Each numeric top-level key of the agents' `bus_rx` objects: its maximum over the agents
    (with the agent that had it). None when no agent wrote a `bus_rx` object."""
    objs = [(i, b) for i, b in per_agent if isinstance(b, Mapping)]
    if not objs:
        return None
    out: dict[str, Any] = {}
    for key in sorted({k for _, b in objs for k, v in b.items() if _number(v)}):
        vals = [(b[key], i) for i, b in objs if _number(b.get(key))]
        v, i = max(vals)
        out[key] = {"max": v, "agent": i}
    return out


# ----------------------------------------------------------------------------- stage table
#: Threads of an agent process by kernel name (agent.threads names the worker and the writer;
#: Zenoh's Rust threads keep their own names); the main thread is the event loop.
WORKER_COMM = "control"
WRITER_PREFIX = "flightlog"
#: The agent's own stages on the event loop (agent.runtime.stage_costs); `compute` too when the
#: agent has no worker thread (the loop computes inline, as it ships), else it is the worker's.
MAIN_STAGES = ("plan", "fallback", "between", "send", "publish", "record", "link_rx", "health", "mission")


def _thread_shares(cpu: Mapping[str, Any] | None) -> dict[str, float] | None:
    """An agent's /proc thread shares grouped: main (event loop), worker, writer, zenoh (the rest)."""
    rows = (cpu or {}).get("threads_top")
    if not rows:
        return None
    out = {"main": 0.0, "worker": 0.0, "writer": 0.0, "zenoh": 0.0, "has_worker": 0.0}
    for r in rows:
        share = r.get("cpu_share_of_core") or 0.0
        if r.get("main"):
            out["main"] += share
        elif r.get("comm") == WORKER_COMM:
            out["worker"] += share
            out["has_worker"] = 1.0
        elif str(r.get("comm", "")).startswith(WRITER_PREFIX):
            out["writer"] += share
        else:
            out["zenoh"] += share
    out["zenoh"] += (cpu or {}).get("threads_other_share_of_core") or 0.0
    return out


def stage_rows(costs: Mapping[str, Any] | None, cpu: Mapping[str, Any] | None) -> dict[str, float] | None:
    """One agent's cost per stage as a share of one core: the agent's own stage times over its
    in-flight window (loop_stats.json in_flight.stage_costs) and the /proc thread shares over the
    bench's window, combined into these rows:

    loop (the event loop's own work: asyncio, timers, waking for the worker; the main thread's
    CPU minus its stages, the compute among them when there is no worker thread), hand_off
    (the worker thread's CPU minus the compute it ran; 0 without a worker thread), link
    (MAVLink reception, in the reader or polled by the plan, + the setpoint send), bus_main (snapshot + publish) and bus_zenoh_threads,
    plan (without its bus snapshot and the MAVLink reception it polls), mpc, filter, step_glue (the rest of the compute),
    between_filter and between_glue (the ticks between solves), fallback, flight_log_row (the tick's record)
    and flight_log_writer (its thread), slow_tasks (health, mission), total (/proc).
    """
    stages = (costs or {}).get("stages")
    if not stages:
        return None
    st = {k: v["share_of_core"] for k, v in stages.items()}
    threads = _thread_shares(cpu)
    rows: dict[str, float] = {
        "plan": st.get("plan", 0.0) - st.get("bus_snapshot", 0.0) - st.get("link_rx_polled", 0.0),
        "mpc": st.get("mpc", 0.0),
        "filter": st.get("filter", 0.0),
        "step_glue": st.get("compute", 0.0) - st.get("mpc", 0.0) - st.get("filter", 0.0),
        "between_filter": st.get("filter_between", 0.0),
        "between_glue": st.get("between", 0.0) - st.get("filter_between", 0.0),
        "fallback": st.get("fallback", 0.0),
        "link": st.get("link_rx", 0.0) + st.get("link_rx_polled", 0.0) + st.get("send", 0.0),
        "bus_main": st.get("bus_snapshot", 0.0) + st.get("publish", 0.0),
        "flight_log_row": st.get("record", 0.0),
        "slow_tasks": st.get("health", 0.0) + st.get("mission", 0.0),
    }
    if threads is not None:
        compute = st.get("compute", 0.0)
        on_main = sum(st.get(k, 0.0) for k in MAIN_STAGES) + (0.0 if threads["has_worker"] else compute)
        rows["loop"] = threads["main"] - on_main
        rows["hand_off"] = threads["worker"] - compute if threads["has_worker"] else 0.0
        rows["bus_zenoh_threads"] = threads["zenoh"]
        rows["flight_log_writer"] = threads["writer"]
    total = (cpu or {}).get("cpu_share_of_core")
    if total is not None:
        rows["total"] = total
    return {k: round(v, 4) for k, v in rows.items()}


def mean_rows(per_agent: Sequence[Mapping[str, float] | None]) -> dict[str, float] | None:
    """Each row's mean over the agents that have it."""
    have = [r for r in per_agent if r]
    if not have:
        return None
    keys = list(dict.fromkeys(k for r in have for k in r))
    return {k: round(sum(r.get(k, 0.0) for r in have) / len(have), 4) for k in keys}


# ----------------------------------------------------------------------------- CPU
def cpu_figures(samples: Mapping[str, Sequence[ProcSample]], ids: Sequence[int], clk_tck: int,
                hog_names: Sequence[str] = ()) -> tuple[dict[int, dict[str, Any]], dict[str, Any]]:
    """Per-agent CPU over the window and the case's summary (mean and worst agent, the mock,
    the launcher, the hogs), from the sampler's samples by process name (`agent-<id>`,
    `sitl-mock`, `launcher`, `hog-<n>`)."""
    per_agent = {i: window_cpu(samples.get(f"agent-{i}", ()), clk_tck, top_threads=32) for i in ids}
    shares = {i: a["cpu_share_of_core"] for i, a in per_agent.items() if a.get("cpu_share_of_core") is not None}
    mock = window_cpu(samples["sitl-mock"], clk_tck, top_threads=5) if samples.get("sitl-mock") else None
    launcher = window_cpu(samples["launcher"], clk_tck, top_threads=5) if samples.get("launcher") else None
    hogs = [window_cpu(samples.get(h, ()), clk_tck).get("cpu_share_of_core") for h in hog_names]
    worst_id = max(shares, key=lambda i: (shares[i], -i)) if shares else None
    case = {
        "agents_measured": len(shares),
        "agents_mean_share_of_core": round(sum(shares.values()) / len(shares), 4) if shares else None,
        "agents_worst_share_of_core": shares[worst_id] if worst_id is not None else None,
        "agents_worst_id": worst_id,
        "agents_total_share_of_core": round(sum(shares.values()), 4) if shares else None,
        "mock_cpu_share_of_core": mock.get("cpu_share_of_core") if mock else None,
        "mock": mock,
        "launcher_cpu_share_of_core": launcher.get("cpu_share_of_core") if launcher else None,
        "launcher": launcher,
        "hogs_cpu_share_of_core": hogs,
    }
    return per_agent, case


class _CaseTick:
    """The launcher's on_tick hook for one case: hands the pids to the sampler and opens and
    closes its window (see the module docstring)."""

    def __init__(self, sampler: CpuSampler, ids: Sequence[int]) -> None:
        self.sampler = sampler
        self.ids = list(ids)
        self.opened_elapsed_s: float | None = None
        self.closed_elapsed_s: float | None = None
        self.closed_by_phase: str | None = None

    def __call__(self, ctx: Any) -> None:
        targets = {f"agent-{i}": (c.pid, True) for i, c in ctx.agents.items()}
        if ctx.mock is not None:
            targets["sitl-mock"] = (ctx.mock.pid, True)
        self.sampler.set_targets(targets)
        is_open = window_open(ctx.phase, {i: v.phase for i, v in ctx.views.items() if v.alive}, self.ids)
        if is_open and self.opened_elapsed_s is None:
            self.opened_elapsed_s = ctx.elapsed_s
        elif not is_open and self.opened_elapsed_s is not None and self.closed_elapsed_s is None:
            self.closed_elapsed_s = ctx.elapsed_s
            self.closed_by_phase = ctx.phase
        self.sampler.set_window(is_open)


def start_hogs(k: int) -> Any:
    """K CPU hogs at normal priority, each its own process (a Supervisor: process groups,
    PDEATHSIG and a watchdog, so they die with this process however it ends). None for K = 0."""
    if k <= 0:
        return None
    from agent.sim.processes import Supervisor

    sup = Supervisor()
    try:
        for n in range(1, k + 1):
            sup.start(f"hog-{n}", HOG_ARGV, nice=0)
    except BaseException:
        sup.stop_all(timeout_s=2.0)
        raise
    return sup


# ----------------------------------------------------------------------------- one case
def run_case(drones: int, rate_hz: float, hold_s: float, keep: Path | None, realtime: bool = True,
             load_hogs: int = 0, keep_name: str | None = None) -> dict[str, Any]:
    case = Case(drones, rate_hz, load_hogs)
    name = keep_name or f"{drones}x{rate_hz:g}hz" + (f"-load{load_hogs}" if load_hogs else "")
    folder = Path(tempfile.mkdtemp(prefix=f"bench-loop-{name}-"))
    t0 = time.monotonic()
    env0 = _env()
    clk_tck = os.sysconf("SC_CLK_TCK")
    sampler = CpuSampler(CPU_SAMPLE_PERIOD_S)
    hogs = None
    try:
        cfg_path, mission_path = write_case_files(folder, drones, rate_hz, hold_s)
        publish_divisor = (yaml.safe_load(cfg_path.read_text()).get("control") or {}).get("publish_divisor")
        hogs = start_hogs(load_hogs)
        hog_names = [c.name for c in hogs.children] if hogs is not None else []
        sampler.set_targets({"launcher": (os.getpid(), True),
                             **({c.name: (c.pid, False) for c in hogs.children} if hogs is not None else {})})
        sampler.start()
        tick = _CaseTick(sampler, range(1, drones + 1))
        run_dir = folder / "run"
        with contextlib.redirect_stdout(sys.stderr):  # the launcher's progress notes; stdout is the JSON
            summary = run_sim(SimOptions(drones=drones, config=cfg_path, mission=mission_path, headless=True,
                                         run_dir=run_dir, timeout_s=hold_s + 300.0, realtime=realtime,
                                         on_tick=tick))
        sampler.stop()
        window = sampler.window
        cpu_agents, cpu_case = cpu_figures(sampler.samples, list(range(1, drones + 1)), clk_tck, hog_names)
        cpu_case["window"] = {
            "kind": "mission hold step with every agent in phase fly",
            "opened_s": None if tick.opened_elapsed_s is None else round(tick.opened_elapsed_s, 2),
            "closed_s": None if tick.closed_elapsed_s is None else round(tick.closed_elapsed_s, 2),
            "closed_by_mission_phase": tick.closed_by_phase,
            "closed": window["closed"],
            "sample_period_s": CPU_SAMPLE_PERIOD_S,
            "clk_tck": clk_tck,
            "sampler_passes": len(sampler.sample_wall_s),
            "sampler_pass_mean_ms": (round(1e3 * sum(sampler.sample_wall_s) / len(sampler.sample_wall_s), 3)
                                     if sampler.sample_wall_s else None),
            "sampler_cpu_s": round(sampler.sampler_cpu_s, 4),
        }
        if tick.opened_elapsed_s is None:
            cpu_case["note"] = "the window never opened (no hold step with every agent in fly): no CPU figures"
        elif not window["closed"]:
            cpu_case["note"] = "the window never closed (the run ended in the hold step): figures up to the last sample"

        agents: dict[str, Any] = {}
        for i in range(1, drones + 1):
            stats_path = run_dir / "agents" / f"agent-{i}" / "loop_stats.json"
            if not stats_path.exists():
                agents[str(i)] = {"error": "no loop_stats.json", "cpu": cpu_agents.get(i)}
                continue
            stats = json.loads(stats_path.read_text())
            fl = in_flight_figures(stats)
            if drones == 1:  # no neighbours: LoopStats reports 0.0 for an empty buffer; say "none"
                fl["neighbour_age_p50_ms"] = fl["neighbour_age_p99_ms"] = None
            costs = (stats.get("in_flight") or {}).get("stage_costs")
            agents[str(i)] = {"in_flight": fl, "whole_run": whole_run_figures(stats),
                              "late_computes": stats.get("late_computes"), "bus_rx": stats.get("bus_rx"),
                              "stage_costs": costs, "stage_rows": stage_rows(costs, cpu_agents.get(i)),
                              "cpu": cpu_agents.get(i)}
        flights = [a["in_flight"] for a in agents.values() if a.get("in_flight", {}).get("ticks")]
        ratios = [f["deadline_miss_ratio"] for f in flights if f.get("deadline_miss_ratio") is not None]

        def worst(key: str) -> float | None:
            vals = [f[key] for f in flights if f.get(key) is not None]
            return max(vals) if vals else None

        result = {
            "case": case.spec,
            "drones": drones,
            "rate_hz": rate_hz,
            "load_hogs": load_hogs,
            "publish_divisor": publish_divisor,
            "hold_s": hold_s,
            "wall_s": round(time.monotonic() - t0, 1),
            "mission_ok": summary.ok,
            "scheduling": dict(summary.scheduling),
            "min_separation_m": summary.min_separation_m,
            "estimate_error_p95_m": summary.estimate_error_p95_m,
            "mock_realtime_factor": summary.mock_realtime_factor,
            "worst_in_flight_miss_ratio": max(ratios) if len(ratios) == drones else None,
            "worst_agent_in_flight": {key: worst(key) for key in (
                "lateness_p50_ms", "lateness_p99_ms", "lateness_max_ms", "compute_p50_ms", "compute_p99_ms",
                "compute_max_ms", "neighbour_age_p99_ms", *OWN_STATE_KEYS)},
            "bus_rx_max": bus_rx_max([(int(i), a.get("bus_rx")) for i, a in agents.items()]),
            "stage_table_mean_share_of_core": mean_rows([a.get("stage_rows") for a in agents.values()]),
            "cpu": cpu_case,
            "agents": agents,
            "env_start": env0,
            "env_end": _env(),
        }
        if not summary.ok:
            result["failure_reasons"] = list(summary.failure_reasons)
        return result
    except SimError as e:
        return {"case": case.spec, "drones": drones, "rate_hz": rate_hz, "load_hogs": load_hogs, "error": str(e)}
    finally:
        sampler.stop()  # idempotent
        if hogs is not None:
            hogs.stop_all(timeout_s=2.0)
        if keep is not None:
            dest = keep / name
            shutil.rmtree(dest, ignore_errors=True)
            shutil.copytree(folder, dest)
        shutil.rmtree(folder, ignore_errors=True)


def _interrupted(result: Mapping[str, Any]) -> bool:
    """The launcher turned a Ctrl-C into a landing ("stopped early (signal)"): run no further case."""
    return any("(signal)" in str(r) or "second signal" in str(r) for r in result.get("failure_reasons", ()))


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--duration-s", type=float, default=60.0, help="formation hold per case (default 60)")
    p.add_argument("--quick", action="store_true", help="10 s per case (smoke test)")
    p.add_argument("--cases", default="1x100,1x200,5x100",
                   help="DRONESxHZ[@loadK],... e.g. 1x200,5x100,5x100@load2,20x50 (default 1x100,1x200,5x100); "
                        "@loadK overrides --load for that case")
    p.add_argument("--load", type=int, default=0, help="CPU hogs (busy processes at normal priority) during "
                   "every case without its own @loadK (default 0)")
    p.add_argument("--keep", type=Path, help="copy every case's run folder here")
    p.add_argument("--no-realtime", action="store_true",
                   help="mock and agents at normal priority (default: swarm-sim's real-time scheduling where allowed)")
    a = p.parse_args(argv)
    if a.load < 0:
        p.error("--load must be >= 0")
    try:
        case_list = parse_cases(a.cases, a.load)
    except ValueError as e:
        p.error(f"--cases: {e}")
    hold_s = 10.0 if a.quick else a.duration_s
    env = {"nproc": os.cpu_count(), "python": platform.python_version(), "machine": platform.machine(),
           "start": _env()}
    cases: dict[str, Any] = {}
    interrupted = False
    for (key, folder), c in zip(case_keys(case_list), case_list):
        if interrupted:
            cases[key] = {"case": c.spec, "skipped": "interrupted"}
            continue
        cases[key] = run_case(c.drones, c.rate_hz, hold_s, a.keep, realtime=not a.no_realtime,
                              load_hogs=c.load_hogs, keep_name=folder)
        interrupted = _interrupted(cases[key])
    env["end"] = _env()

    floors: dict[str, Any] = {}
    unloaded = [c for c in cases.values() if c.get("load_hogs") == 0]
    single = next((c for c in unloaded if c.get("drones") == 1 and c.get("rate_hz") == 200), None)
    if single is not None:
        r = single.get("worst_in_flight_miss_ratio")
        floors["single_agent_200hz_miss_ratio_le_0.001"] = {
            "measured": r, "met": None if r is None else bool(r <= FLOOR_SINGLE_200_HZ),
            "in_flight_ticks": (single.get("agents", {}).get("1", {}).get("in_flight", {}) or {}).get("ticks"),
            "judged_over_60_s": hold_s >= 60.0}
    five = next((c for c in unloaded if c.get("drones") == 5 and c.get("rate_hz") == 100), None)
    if five is not None:
        r = five.get("worst_in_flight_miss_ratio")
        floors["five_agents_100hz_worst_miss_ratio_le_0.005"] = {
            "measured": r, "met": None if r is None else bool(r <= FLOOR_FIVE_100_HZ)}
    out = {"bench": "loop", "hold_s": hold_s, "realtime_requested": not a.no_realtime, "load_default": a.load,
           "env": env, "cases": cases, "floors": floors, "interrupted": interrupted,
           "note": "in_flight = the agents' own count over the ticks that computed a command (loop_stats.json "
                   "in_flight); whole_run = every tick of the agent's life; cpu = /proc utime+stime over the hold "
                   "step with every agent in fly, as a share of one core; shared 2-core machine: pessimistic"}
    print(json.dumps(json_clean(out), indent=2, allow_nan=False, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
