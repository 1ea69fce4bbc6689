"""`swarm-sim --net lab`: the same flight as on loopback, with every drone its own host.

The launcher process (root namespace) builds the lab (agent.sim.netlab), then runs the flight
itself as a child *inside the ground host's namespace* (`ip netns exec <tag>-g`), so the
coordinator and the Zenoh routers sit on the air like a ground station; the agents and the
mock are started from there with `ip netns exec` into their own namespaces (it execs in place:
pids, signals, real-time scheduling, /proc and the run folder work as on loopback). The child
is a fresh process because a Zenoh runtime, once started, keeps its threads in the namespace
it started in. When the child is done (or dies), the parent removes every namespace.

The child (`LabRun`, a `launcher._Run`) adds to the flight: the scenario's impairments applied
by a real-time process of their own (agent.sim.netlab_apply, told when the mission and each step
began; it records when each action really applied), the air interfaces' byte counters sampled
every second (`AirSampler`), the payload the ground hears per drone and message kind, and at the
end the summary's `network` section (agent.sim.netlab_report).
"""

from __future__ import annotations

import json
import logging
import os
import pickle
import select
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import yaml

from agent.sim import netlab
from agent.sim import netlab_report as nr
from agent.sim import runreport as rr
from agent.sim.launcher import _child_env, _Run, mock_argv
from agent.sim import netlab_rogue
from agent.sim.netlab_apply import APPLY_RT_PRIORITY, ApplyJob
from agent.sim.netlab_rogue import CpuSeries, RogueRunner
from agent.sim.netlab_scenario import GROUND, Scenario, ScenarioError, parse_scenario
from agent.sim.netlab_zenoh import MODES
from agent.sim.processes import Child, _make_preexec
from agent.sim.runplan import RunPlan, SimError, SimOptions, prepare_run

log = logging.getLogger("swarm-sim.lab")

SAMPLE_PERIOD_S = 1.0
ROUTER_READY_TIMEOUT_S = 30.0
def load_scenario(path: Path | None, drone_ids: tuple[int, ...]) -> Scenario:
    """Read and validate a scenario file; SimError naming the file and field."""
    if path is None:
        return Scenario()
    try:
        raw = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    except OSError as e:
        raise SimError(f"{path}: cannot read the scenario: {e.strerror}") from None
    except yaml.YAMLError as e:
        raise SimError(f"{path}: not valid YAML: {e}") from None
    try:
        return parse_scenario(raw, drone_ids, str(path))
    except ScenarioError as e:
        raise SimError(str(e)) from None


# ----------------------------------------------------------------------------- the parent
@dataclass(frozen=True)
class LabJob:
    options: SimOptions
    plan: RunPlan
    scenario: Scenario
    result_path: Path


def _drone_count(options: SimOptions) -> int:
    from agent.config import ConfigError, load_config
    from agent.sim.runplan import DEFAULT_CONFIG

    if options.drones:
        return options.drones
    try:
        return len(load_config((options.config or DEFAULT_CONFIG).resolve()).swarm.ids)
    except ConfigError as e:
        raise SimError(str(e)) from None


def run_lab(options: SimOptions) -> rr.Summary:
    """Build the lab, fly in it, remove it. SimError for what is wrong before anything flies."""
    if options.external:
        raise SimError("--net lab flies the mock: no --fc-urls")
    if options.on_tick is not None:
        raise SimError("--net lab: on_tick hooks cannot run on the ground host; describe faults in a scenario")
    if options.net_zenoh not in MODES:
        raise SimError(f"--net-zenoh {options.net_zenoh!r}: one of {', '.join(MODES)}")
    reason = netlab.unavailable_reason()
    if reason is not None:
        raise SimError(f"--net lab: {reason}")
    routers = {"peer": 0, "radio": 0, "client": 1, "client2": 2}[options.net_zenoh]
    ids = tuple(range(1, _drone_count(options) + 1))
    scenario = load_scenario(options.net_scenario, ids)
    try:
        layout = netlab.LabLayout.new(ids, ground_addr_count=max(1, routers), rogue=scenario.needs_rogue)
    except netlab.LabError as e:
        raise SimError(str(e)) from None
    plan = prepare_run(options, lab_layout=layout)
    if plan.ids != ids:
        scenario = load_scenario(options.net_scenario, plan.ids)
    if scenario.needs_routers > routers:
        raise SimError(f"{scenario.source}: kill_router {scenario.needs_routers} needs --net-zenoh "
                       f"{'client' if scenario.needs_routers == 1 else 'client2'} (this run: {options.net_zenoh})")
    try:
        lab = netlab.Lab.create(layout)
    except netlab.LabError as e:
        raise SimError(f"--net lab: {e}") from None
    result = plan.run_dir / "lab-summary.pickle"
    job_path = plan.run_dir / "lab-job.pickle"
    try:
        job_path.write_bytes(pickle.dumps(LabJob(options, plan, scenario, result)))
        return _run_ground_station(options, plan, layout, job_path, result)
    finally:
        lab.remove()
        for p in (job_path, result):
            p.unlink(missing_ok=True)


def _run_ground_station(options: SimOptions, plan: RunPlan, layout: netlab.LabLayout, job_path: Path,
                        result: Path) -> rr.Summary:
    argv = netlab.ns_argv(layout.ground_ns, [
        options.python, "-c", "import sys; from agent.sim.netlab_run import child_main; "
        "sys.exit(child_main(sys.argv[1]))", str(job_path)])
    env = {**os.environ, **_child_env()}
    # Its own session: a terminal's Ctrl-C reaches us only, and we pass on exactly one signal
    # per signal received (the flight lands on the first, stops at once on the second).
    child = subprocess.Popen(argv, env=env, start_new_session=True, stdin=subprocess.DEVNULL,
                             preexec_fn=_make_preexec(os.getpid(), int(signal.SIGTERM)))
    old: dict[int, Any] = {}

    def forward(signum: int, _frame: Any) -> None:
        if child.poll() is None:
            child.send_signal(signum)

    if threading.current_thread() is threading.main_thread():
        for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            old[s] = signal.signal(s, forward)
    try:
        rc = child.wait()
    except BaseException:  # e.g. a test's timeout: land if it can, then make sure it is gone
        for _ in range(2):
            if child.poll() is None:
                child.send_signal(signal.SIGTERM)
                time.sleep(0.2)
        try:
            child.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(child.pid, signal.SIGKILL)
            child.wait()
        raise
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    if result.exists():
        return pickle.loads(result.read_bytes())
    return rr.compute_summary(None, [], {}, drone_ids=plan.ids, safety_distance_m=plan.safety_distance_m,
                              mission_completed=False, failure_reasons=[
                                  f"the lab's ground station exited (rc {rc}) without a summary; see its output"],
                              run_dir=str(plan.run_dir))


# ----------------------------------------------------------------------------- the ground station
def child_main(job_path: str) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    job: LabJob = pickle.loads(Path(job_path).read_bytes())
    summary = LabRun(job.options, job.plan, job.scenario).execute()
    tmp = job.result_path.with_suffix(".tmp")
    tmp.write_bytes(pickle.dumps(summary))
    os.replace(tmp, job.result_path)
    return 0


class ApplierProcess:
    """The ground station's handle on agent.sim.netlab_apply (see there): start it (it builds
    the rules and applies the launch events before it says ready), tell it what the mission does,
    stop it and take its report."""

    def __init__(self, job: ApplyJob, run_dir: Path, python: str) -> None:
        self.job = job
        self.run_dir = run_dir
        self.python = python
        self.proc: subprocess.Popen[bytes] | None = None
        self.report: dict[str, Any] = {"applied": [], "errors": [], "counter_snapshots": {}, "pending": []}
        self._lock = threading.Lock()
        self._buf = b""

    def start(self, timeout_s: float = 60.0) -> None:
        path = self.run_dir / "lab-apply.pickle"
        path.write_bytes(pickle.dumps(self.job))
        log_path = self.run_dir / "logs" / "netlab-apply.log"
        log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(log_path, "ab") as log_file:
            self.proc = subprocess.Popen(
                [self.python, "-m", "agent.sim.netlab_apply", str(path)], stdin=subprocess.PIPE,
                stdout=subprocess.PIPE, stderr=log_file, env={**os.environ, **_child_env()}, start_new_session=True,
                preexec_fn=_make_preexec(os.getpid(), int(signal.SIGTERM), APPLY_RT_PRIORITY))
        msg = self._read(timeout_s)
        if not msg or not msg.get("ready"):
            self.stop()
            raise SimError(f"the lab's impairment process did not start: {msg or 'no answer'} (see {log_path})")

    def _read(self, timeout_s: float) -> dict[str, Any] | None:
        assert self.proc is not None and self.proc.stdout is not None
        fd = self.proc.stdout.fileno()
        deadline = time.monotonic() + timeout_s
        while b"\n" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([fd], [], [], left)[0]:
                return None
            chunk = os.read(fd, 1 << 20)
            if not chunk:
                return None
            self._buf += chunk
        line, self._buf = self._buf.split(b"\n", 1)
        try:
            return json.loads(line)
        except ValueError:
            return {"error": line[:200].decode("utf-8", "replace")}

    def send(self, **msg: Any) -> None:
        with self._lock:
            if self.proc is None or self.proc.stdin is None or self.proc.poll() is not None:
                self.report["errors"].append(f"the impairment process is gone; not sent: {msg}")
                return
            try:
                self.proc.stdin.write((json.dumps(msg) + "\n").encode())
                self.proc.stdin.flush()
            except OSError as e:
                self.report["errors"].append(f"the impairment process is gone ({e}); not sent: {msg}")

    def stop(self, timeout_s: float = 60.0) -> dict[str, Any]:
        if self.proc is None:
            return self.report
        self.send(op="stop")
        # read even if it has exited: a real-time applier prints its report and exits before this
        # process gets to look (the pipe keeps the line; end of file returns None)
        got = self._read(timeout_s)
        if isinstance(got, dict) and "applied" in got:
            self.report = got
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        if self.proc.stdin is not None:
            self.proc.stdin.close()
        if self.proc.returncode not in (0, None) and not got:
            self.report["errors"].append(f"the impairment process exited with rc {self.proc.returncode}")
        self.proc = None
        return self.report


class AirSampler:
    """Every host's air-interface counters about once a second, from /proc/<pid>/net/dev of a
    process inside its namespace (the agent; for the ground host, this process)."""

    def __init__(self, t0: float, period_s: float = SAMPLE_PERIOD_S) -> None:
        self.t0 = t0
        self.period_s = period_s
        self.pids: dict[Any, int | None] = {}
        self.series: dict[Any, list[tuple[float, int, int, int, int]]] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self, pids: Mapping[Any, int | None]) -> None:
        self.pids = dict(pids)
        self.sample()
        self._thread = threading.Thread(target=self._loop, name="netlab-sampler", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        next_t = time.monotonic() + self.period_s
        while not self._stop.wait(max(0.0, next_t - time.monotonic())):
            self.sample()
            next_t += self.period_s
            if time.monotonic() - next_t > self.period_s:
                next_t = time.monotonic() + self.period_s

    def sample(self) -> None:
        for host, pid in self.pids.items():
            path = "/proc/self/net/dev" if pid is None else f"/proc/{pid}/net/dev"
            try:
                with open(path, encoding="ascii") as f:
                    text = f.read()
                t = time.monotonic() - self.t0
            except OSError:
                continue  # that agent is gone
            c = nr.parse_net_dev(text).get(netlab.AIR_IF)
            if c is not None:
                self.series.setdefault(host, []).append((t, c.tx_bytes, c.rx_bytes, c.tx_packets, c.rx_packets))

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None


class LabRun(_Run):
    """One flight in the lab, run on the ground host (see the module docstring)."""

    def __init__(self, options: SimOptions, plan: RunPlan, scenario: Scenario) -> None:
        super().__init__(options, plan)
        self.layout: netlab.LabLayout = plan.lab_layout
        self.lz = plan.lab_zenoh
        self.scenario = scenario
        net_events, rogue_events = scenario.split_rogue()
        self.applier = ApplierProcess(ApplyJob(self.layout, net_events, self.t0), plan.run_dir, options.python)
        self.rogue: RogueRunner | None = None
        if rogue_events.events:
            sm = self.lz.coordinator.get("state_multicast")
            group = "" if sm is None else f"{sm.get('group', '224.0.0.225')}:{sm.get('port', 7449)}"
            self.rogue = RogueRunner(rogue_events, self.layout, plan.run_dir, options.python, plan.swarm_name,
                                     plan.ids, group, _child_env())
        self.cpu = CpuSeries()
        self.sampler = AirSampler(self.t0)
        self.routers: dict[int, Child] = {}
        self.mission_start: float | None = None
        self.fly_end: float | None = None
        self._phases_seen = 0
        self._kind_lock = threading.Lock()
        self._kind_bytes: Counter[tuple[int, str]] = Counter()
        self._kind_msgs: Counter[tuple[int, str]] = Counter()
        self._kind_marks: dict[str, tuple[float, Counter[tuple[int, str]], Counter[tuple[int, str]]]] = {}
        self._kind_sub: Any = None

    # --- hooks -------------------------------------------------------------------------------
    def _before_bus(self) -> None:
        assert self.sup is not None
        self.applier.start()  # every host's rules, and the launch events applied
        logs = self.plan.run_dir / "logs"
        for r, path in sorted(self.lz.routers.items()):
            ready = self.plan.run_dir / f"router{r}.ready.json"
            ready.unlink(missing_ok=True)
            argv = [self.o.python, "-m", "agent.sim.netlab_router", str(path), "--ready-file", str(ready)]
            self.routers[r] = self.sup.start(f"router-{r}", argv, log_path=logs / f"router-{r}.log", env=_child_env())
            deadline = time.monotonic() + ROUTER_READY_TIMEOUT_S
            while not ready.exists():
                if self.routers[r].poll() is not None or time.monotonic() > deadline:
                    raise SimError(f"zenoh router {r} did not start:\n{self.routers[r].log_tail()}")
                time.sleep(0.05)
        self.applier.send(op="routers", pids={str(r): c.pid for r, c in self.routers.items()})
        if self.routers:
            self.display.note(f"{len(self.routers)} zenoh router(s) up on the ground host "
                              f"({', '.join(self.layout.ground_addrs[: len(self.routers)])}, mTLS)")

    def _open_bus(self, bus_mod: Any) -> None:
        from agent.config import StateMulticastSection, ZenohSection

        kw = {k: tuple(v) if isinstance(v, list) else v for k, v in self.lz.coordinator.items()}
        if "config_file" in kw:
            kw["config_file"] = str(kw["config_file"])
        if "state_multicast" in kw:  # the ground station listens to the drones' state group
            kw["state_multicast"] = StateMulticastSection(**kw["state_multicast"])
        section = ZenohSection(**kw)
        self.bus = bus_mod.SwarmObserver(self.plan.swarm_name, self.plan.ids, listen="", connect=[],
                                         zenoh_section=section, command_key=self._command_key(),
                                         state_keys=self._state_keys())
        self._kind_sub = self.bus.session.declare_subscriber(f"swarm/{self.plan.swarm_name}/agent/*/*",
                                                             self._count_kind)

    def _count_kind(self, sample: Any) -> None:
        parts = str(sample.key_expr).split("/")
        try:
            drone, kind = int(parts[3]), parts[4]
        except (IndexError, ValueError):
            return
        n = len(sample.payload.to_bytes())
        with self._kind_lock:
            self._kind_bytes[(drone, kind)] += n
            self._kind_msgs[(drone, kind)] += 1

    def _mark_kinds(self, label: str) -> None:
        with self._kind_lock:
            self._kind_marks[label] = (time.monotonic(), Counter(self._kind_bytes), Counter(self._kind_msgs))

    def _agent_argv(self, drone_id: int) -> list[str]:
        return netlab.ns_argv(self.layout.drone_ns(drone_id), super()._agent_argv(drone_id))

    def _mock_argv(self) -> list[str]:
        argv = mock_argv(self.o, self.plan)
        # the mock's vehicle N: on its own link to drone N (10.201.N.1 <-> .2), fixed ports
        i = argv.index("--local-port-base")
        argv[i + 1] = str(netlab.MAV_LOCAL_PORT_BASE)
        argv += ["--local-host", "10.201.{id}.1", "--remote-host", "10.201.{id}.2"]
        return netlab.ns_argv(self.layout.fc_ns, argv)

    def _start_children(self) -> None:
        super()._start_children()
        pids: dict[Any, int | None] = {GROUND: None}
        pids.update({i: c.pid for i, c in self.agents.items()})
        self.sampler.start(pids)
        self.cpu.start({i: c.pid for i, c in self.agents.items()})
        if self.rogue is not None:
            assert self.sup is not None
            self.rogue.launch(self.sup, time.monotonic())

    def _on_launcher_tick(self, now: float, status: Any, views: Mapping[int, Any]) -> None:
        while self._phases_seen < len(self.phases):
            ph = self.phases[self._phases_seen]
            self._phases_seen += 1
            if self.mission_start is None:
                self.mission_start = ph.start_mono_s
                if self.rogue is not None:
                    self.rogue.clock.mission_started(ph.start_mono_s)
                self.applier.send(op="mission", t=ph.start_mono_s)
                self.applier.send(op="snapshot", label="mission_start")
                self._mark_kinds("mission_start")
                self.display.note("network lab: mission clock started" +
                                  (f"; scenario {self.scenario.name or self.scenario.source}"
                                   if self.scenario.events else ""))
            self.applier.send(op="step", index=ph.step_index, kind=ph.name.split()[0], phase=ph.name,
                              t=ph.start_mono_s)
            if self.rogue is not None:
                self.rogue.clock.step_started(ph.step_index, ph.name.split()[0], ph.name, ph.start_mono_s)
        if self.rogue is not None and self.sup is not None:
            self.rogue.poll(self.sup, now)

    def _shutdown(self) -> None:
        self.fly_end = time.monotonic()
        if self.rogue is not None:
            self.rogue.stop()  # its report first: the agents' shutdown is no part of an attack
        self.cpu.sample()
        self.cpu.stop()
        self._mark_kinds("end")
        self.sampler.sample()
        self.sampler.stop()
        self.applier.send(op="snapshot", label="end")
        self.applier.stop()
        super()._shutdown()

    # --- the network section -------------------------------------------------------------------
    def _network_section(self, truth: rr.Truth | None) -> dict[str, Any]:
        t0 = self.t0
        ms = None if self.mission_start is None else self.mission_start - t0
        me = None if self.fly_end is None else self.fly_end - t0
        air: dict[str, Any] = {}
        rep = self.applier.report
        snaps = rep.get("counter_snapshots") or {}
        for h in self.layout.hosts:
            s = self.sampler.series.get(h, [])
            entry: dict[str, Any] = {
                "address": ",".join(self.layout.host_addrs(h)),
                "tx": nr.rate_figures([(t, tx) for t, tx, *_ in s], ms, me),
                "rx": nr.rate_figures([(t, rx) for t, _, rx, *_ in s], ms, me),
            }
            c0 = (snaps.get("mission_start") or {}).get(str(h)) or {}
            c1 = (snaps.get("end") or {}).get(str(h)) or {}
            if c1 and "error" not in c1:
                secs = None if "mission_start" not in snaps else snaps["end"]["t_s"] - snaps["mission_start"]["t_s"]
                off = c1.get("tx", {}).get("bytes", 0) - c0.get("tx", {}).get("bytes", 0)
                entry["offered_bytes_per_s"] = off / secs if secs else None
                entry["offered_kbit_s"] = off * 8 / 1000 / secs if secs else None
                entry["dropped_packets"] = {k: v["packets"] for k, v in c1.items()
                                            if k not in ("tx", "rx") and v["packets"]}
            air[str(h)] = entry
        drones = [air[str(i)]["tx"]["mean_kbit_s"] for i in self.layout.drone_ids
                  if air[str(i)]["tx"]["mean_kbit_s"] is not None]
        stats, _ = rr.load_loop_stats(self.plan.agent_log_dir, self.plan.ids)
        ages = {i: nr.age_figures(s.raw) for i, s in stats.items()}
        bus_tx = {i: v for i, s in stats.items() if (v := nr.bus_tx_figures(s.raw)) is not None}
        silence = {i: dict(s.raw.get("silence_events") or {}) for i, s in stats.items()
                   if isinstance(s.raw.get("silence_events"), Mapping)}
        radio = {i: dict(s.raw.get("radio_events") or {}) for i, s in stats.items()
                 if isinstance(s.raw.get("radio_events"), Mapping)}
        events = {}
        for i in self.plan.ids:
            path = self.plan.run_dir / "logs" / f"agent-{i}.log"
            try:
                with open(path, encoding="utf-8", errors="replace") as f:
                    events[i] = nr.neighbour_events(f, self.wall_t0, me)
            except OSError:
                continue
        kinds: dict[str, dict[str, float]] = {}
        m0, m1 = self._kind_marks.get("mission_start"), self._kind_marks.get("end")
        if m0 and m1 and m1[0] > m0[0]:
            dt = m1[0] - m0[0]
            for (d, k), b in (m1[1] - m0[1]).items():
                kinds.setdefault(str(d), {})[k] = b / dt
        medium = (snaps.get("end") or {}).get("air") or {}
        for i in rep.get("pending") or []:
            e = self.scenario.events[i]
            self.extra_notes.append(f"network event {e.index} ({e.describe()}) never fired: its step never came")
        for err in rep.get("errors") or []:
            self.reasons.append(f"network lab: {err}")

        def worst(key: str) -> float | None:
            vals = [a[key] for a in ages.values() if a.get(key) is not None]
            return max(vals) if vals else None

        section = rr.json_clean({
            "lab": {"tag": self.layout.tag, "zenoh": self.o.net_zenoh, "hosts": {str(h): self.layout.host_addrs(h)
                                                                                 for h in self.layout.hosts},
                    "air_interface": netlab.AIR_IF, "routers": sorted(self.routers)},
            "scenario": {"name": self.scenario.name, "source": self.scenario.source,
                         "events": [e.describe() + (f" for {e.for_s:g} s" if e.for_s else "")
                                    for e in self.scenario.events]},
            "applied": rep.get("applied") or [],
            "mission_start_s": ms,
            "mission_end_s": me,
            "mission_duration_s": None if ms is None or me is None else me - ms,
            "air": air,
            "tx_kbit_s_per_drone": {"mean": sum(drones) / len(drones) if drones else None,
                                    "max": max(drones) if drones else None},
            "air_total_tx_kbit_s": sum(a["tx"]["mean_kbit_s"] or 0.0 for a in air.values()),
            "medium": {k: v for k, v in medium.items()},
            "bus_tx_bytes_per_s_by_kind": {str(i): v for i, v in bus_tx.items()} or None,
            "ground_rx_payload_bytes_per_s_by_kind": kinds,
            "neighbour_lost_events": sum(len(e["lost"]) for e in events.values()),
            "lambda_2_zero_events": sum(len(e["lambda_2_zero"]) for e in events.values()),
            "graph_split_events": sum(sum(1 for z in e["lambda_2_zero"] if z["split"]) for e in events.values()),
            "neighbour_events": {str(i): e for i, e in events.items()},
            "silence_events": {str(i): v for i, v in silence.items()},
            "radio_degraded_events": {str(i): v.get("degraded", 0) for i, v in radio.items()},
            "neighbour_age_ms": {str(i): a for i, a in ages.items()},
            # on arrival, as the receiver judged it (its clock-offset estimate) and as it truly was
            # (the lab's hosts share one clock); at use: the newest state's age when a tick took it
            "neighbour_age_p99_ms": {"judged": worst("arrival_judged_p99_ms"), "true": worst("true_p99_ms"),
                                     "at_use": worst("judged_p99_ms")},
            "neighbour_age_p50_ms": {"judged": worst("arrival_judged_p50_ms"), "true": worst("true_p50_ms"),
                                     "at_use": worst("judged_p50_ms")},
        })
        section["agents"] = rr.json_clean(self._agents_section(stats))
        if self.rogue is not None:
            section["lab"]["rogue"] = {"namespace": self.layout.rogue_ns, "address": netlab.ROGUE_ADDR}
        return section

    def _agents_section(self, stats: Mapping[int, rr.AgentLoopStats]) -> dict[str, Any]:
        """Per agent: drops by reason and class, deadline misses, CPU from /proc over the flight,
        before the first attack and over each attack; the rogue's reports beside them."""
        reports = self.rogue.reports() if self.rogue is not None else []
        attacks = [(r["event"], r["attack_start_s"], r["attack_end_s"]) for r in reports
                   if isinstance(r.get("attack_start_s"), float) and isinstance(r.get("attack_end_s"), float)]
        start = self.mission_start if self.mission_start is not None else self.t0
        end = self.fly_end if self.fly_end is not None else time.monotonic()
        first = min((a[1] for a in attacks), default=end)
        cpu = {}
        for i in self.plan.ids:
            row: dict[str, float | None] = {"flight": self.cpu.share(i, start, end),
                                            "before_attack": self.cpu.share(i, start, first) if attacks else None}
            for ev, a0, a1 in attacks:
                row[f"attack_{ev}"] = self.cpu.share(i, a0, a1)
            cpu[i] = row
        out = netlab_rogue.rogue_section(reports, {i: s.raw for i, s in stats.items()}, self.exited_agents, cpu,
                                         self.rogue.errors if self.rogue is not None else ())
        # the same windows from the mission's start, and the samples behind them: a run without the
        # rogue then gives each agent's CPU over the same part of the same mission (bench/attack.py)
        out["attack_windows_s"] = {str(ev): [a0 - start, a1 - start] for ev, a0, a1 in attacks}
        out["cpu_series"] = {"ticks_per_s": self.cpu.ticks_per_s, "from_mission_start": {
            str(i): [[round(t - start, 3), ticks] for t, ticks in self.cpu.series.get(i, [])] for i in self.plan.ids}}
        if self.rogue is None:
            out.pop("reports")
        for err in out["errors"]:
            self.reasons.append(f"network lab: {err}")
        return out


__all__ = ["AirSampler", "ApplierProcess", "LabRun", "child_main", "load_scenario", "run_lab"]


if __name__ == "__main__":  # pragma: no cover
    sys.exit(child_main(sys.argv[1]))
