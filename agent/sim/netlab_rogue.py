"""The network lab's rogue host, from the ground station: start each `rogue:` event's attack
(agent.sim.rogue, a process of its own inside the rogue namespace) when it is due, stop it, take
its report; sample every agent's CPU time from /proc; and the summary's figures a judge needs.

`rogue_section` (pure) puts side by side what the rogue sent (per destination and the reason a
receiver must give) and what the agents dropped (per reason and class), each agent's deadline
misses and CPU (over the attack windows and before the first), and the exit codes.
"""

from __future__ import annotations

import json
import signal
import threading
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

from agent.sim import netlab
from agent.sim import rogue_mutator as rm
from agent.sim.netlab_scenario import Due, Rogue, Scenario, ScenarioClock
from agent.sim.procstat import read_process

#: How long a stopped rogue gets to write its report (s).
ROGUE_STOP_S = 8.0
CPU_PERIOD_S = 0.5
#: A rogue still running this long after its attack should have ended is stopped (s).
BACKSTOP_S = 10.0


def rogue_argv(python: str, layout: netlab.LabLayout, action: Rogue, swarm: str, ids: Sequence[int],
               group: str, report: Path, duration_s: float | None) -> list[str]:
    """The rogue's command line, inside its namespace (pure)."""
    argv = [python, "-m", "agent.sim.rogue", "--mode", action.mode, "--swarm", swarm,
            "--ids", ",".join(map(str, ids)), "--listen-s", f"{action.listen_s:g}", "--rate-hz", f"{action.rate_hz:g}",
            "--seed", str(action.seed), "--address", netlab.ROGUE_ADDR, "--iface", netlab.AIR_IF, "--group", group,
            "--ahead-m", f"{action.ahead_m:g}", "--report", str(report)]
    if action.count is not None:
        argv += ["--count", str(action.count)]
    if duration_s is not None:
        argv += ["--duration-s", f"{duration_s:g}"]
    if action.targets:
        argv += ["--targets", ",".join(map(str, action.targets))]
    if action.ahead_of is not None:
        argv += ["--ahead-of", str(action.ahead_of)]
    return netlab.ns_argv(layout.rogue_ns, argv)


class CpuSeries:
    """Every agent's CPU time (/proc/<pid>/stat, user + system) about twice a second, so the
    share of a core over any window (an attack, the flight before it) can be read after the run."""

    def __init__(self, period_s: float = CPU_PERIOD_S) -> None:
        self.period_s = period_s
        self.series: dict[int, list[tuple[float, int]]] = {}
        self._pids: dict[int, int] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        import os

        self._hz = os.sysconf("SC_CLK_TCK")

    def start(self, pids: Mapping[int, int]) -> None:
        self._pids = dict(pids)
        self._thread = threading.Thread(target=self._loop, name="netlab-cpu", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.wait(self.period_s):
            self.sample()

    def sample(self) -> None:
        for i, pid in self._pids.items():
            s = read_process(pid)
            if s is not None:
                self.series.setdefault(i, []).append((s.mono_s, s.stat.cpu_ticks))

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)

    @property
    def ticks_per_s(self) -> int:
        return int(self._hz)

    def share(self, drone_id: int, t0: float, t1: float) -> float | None:
        return cpu_share_between(self.series.get(drone_id, []), t0, t1, self._hz)


def cpu_share_between(series: Sequence[tuple[float, int]], t0: float, t1: float, hz: float) -> float | None:
    """Share of one core over [t0, t1] from (monotonic s, cumulative ticks) samples: the first
    sample at or after t0 to the last at or before t1 (None with fewer than two, or < 1 s apart)."""
    pts = [p for p in series if t0 <= p[0] <= t1]
    if len(pts) < 2 or pts[-1][0] - pts[0][0] < 1.0:
        return None
    return (pts[-1][1] - pts[0][1]) / hz / (pts[-1][0] - pts[0][0])


class RogueRunner:
    """The rogue's events: fired from the ground station's ticks (5 Hz is fine for an attack's
    start), each a process started through the run's supervisor."""

    def __init__(self, scenario: Scenario, layout: netlab.LabLayout, run_dir: Path, python: str, swarm: str,
                 ids: Sequence[int], group: str, env: Mapping[str, str] | None = None) -> None:
        self.clock = ScenarioClock(scenario)
        self.scenario = scenario
        self.layout = layout
        self.dir = run_dir / "rogue"
        self.python = python
        self.swarm = swarm
        self.ids = tuple(ids)
        self.group = group
        self.env = dict(env or {})
        self.children: dict[int, Any] = {}
        self.started: dict[int, float] = {}
        self.errors: list[str] = []

    def launch(self, sup: Any, now: float) -> None:
        """Start the rogues due at launch (`at: launch`), as the agents start."""
        for due in self.clock.launch(now):
            self._fire(sup, due)

    def poll(self, sup: Any, now: float) -> None:
        for due in self.clock.due(now):
            self._fire(sup, due)
        for i, c in self.children.items():  # a backstop: the rogue stops itself on --duration-s
            e = self.scenario.events[[x.index for x in self.scenario.events].index(i)]
            a = e.action
            assert isinstance(a, Rogue)
            if e.for_s is not None and c.poll() is None and now > self.started[i] + a.listen_s + e.for_s + \
                    BACKSTOP_S:
                c.send_signal(signal.SIGTERM)

    def _fire(self, sup: Any, due: Due) -> None:
        i = due.event.index
        if due.revert:  # the event's for_s is the attack's own length (--duration-s), after listening
            return
        action = due.event.action
        assert isinstance(action, Rogue)
        self.dir.mkdir(parents=True, exist_ok=True)
        argv = rogue_argv(self.python, self.layout, action, self.swarm, self.ids, self.group,
                          self.report_path(i), due.event.for_s)
        try:
            self.children[i] = sup.start(f"rogue-{i}", argv, log_path=self.dir / f"rogue-{i}.log",
                                          env=self.env)
            self.started[i] = time.monotonic()
        except Exception as e:  # noqa: BLE001 - reported in the summary
            self.errors.append(f"rogue event {i} ({due.event.describe()}): cannot start: {e}")

    def report_path(self, index: int) -> Path:
        return self.dir / f"rogue-{index}.json"

    def stop(self) -> None:
        for c in self.children.values():
            if c.poll() is None:
                c.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + ROGUE_STOP_S
        for c in self.children.values():
            while c.poll() is None and time.monotonic() < deadline:
                time.sleep(0.05)

    def reports(self) -> list[dict[str, Any]]:
        out = []
        for e in self.scenario.events:
            entry: dict[str, Any] = {"event": e.index, "action": e.describe()}
            if e.index not in self.children:
                entry["error"] = "never started (its trigger never came)"
            else:
                try:
                    entry.update(json.loads(self.report_path(e.index).read_text()))
                except (OSError, ValueError) as exc:
                    entry["error"] = f"no report: {exc}"
                entry["exit_code"] = self.children[e.index].poll()
            out.append(entry)
        return out


# ----------------------------------------------------------------------------- the summary (pure)
def rogue_section(reports: Sequence[Mapping[str, Any]], loop_stats: Mapping[int, Mapping[str, Any]],
                  exit_codes: Mapping[int, int | None], cpu: Mapping[int, Mapping[str, float | None]],
                  errors: Sequence[str] = ()) -> dict[str, Any]:
    """What the judge of an attack needs beside the ground truth: per agent its drops by reason
    and by class, deadline misses, CPU (over the attack windows and before), exit code; the
    rogue's reports; totals of drops per class against the shots the rogue sent per class."""
    agents: dict[str, Any] = {}
    totals: dict[str, int] = {}
    for i, raw in sorted(loop_stats.items()):
        dropped = {str(k): int(v) for k, v in dict(raw.get("bus_counters") or {}).items()}
        flight = raw.get("in_flight") if isinstance(raw.get("in_flight"), Mapping) else {}
        for k, v in dropped.items():
            totals[k] = totals.get(k, 0) + v
        agents[str(i)] = {
            "dropped": dropped,
            "dropped_by_class": rm.classify_drops(dropped),
            "deadline_misses": raw.get("deadline_misses"),
            "deadline_miss_ratio": raw.get("deadline_miss_ratio"),
            "in_flight_deadline_misses": flight.get("deadline_misses"),
            "in_flight_deadline_miss_ratio": flight.get("deadline_miss_ratio"),
            "in_flight_cpu_share_of_core": flight.get("cpu_share_of_core"),
            "cpu_share_of_core": dict(cpu.get(i) or {}),
            "exit_code": exit_codes.get(i),
        }
    shots: dict[str, int] = {}
    for r in reports:
        for dest, row in (r.get("expected_classes") or {}).items():
            for cls, n in row.items():
                shots[f"{dest}:{cls}"] = shots.get(f"{dest}:{cls}", 0) + int(n)
    return {
        "reports": list(reports),
        "errors": list(errors),
        "agents": agents,
        "dropped_total": totals,
        "dropped_total_by_class": rm.classify_drops(totals),
        "shots_by_dest_and_class": shots,
        "crashed": sorted(i for i, rc in exit_codes.items() if rc not in (0, None)),
    }
