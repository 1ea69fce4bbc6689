"""`swarm-sim`: fly a SITL swarm with one command.

Starts K mock vehicles (`sitl-mock --count K`, one process) or uses K external autopilots
(`--fc-urls`), K agent processes with a generated run config (loopback Zenoh on free ports,
multicast scouting off), opens its own Zenoh peer session to watch every drone and to act
as the mission coordinator, shows live progress, and at the end writes a run folder with
`summary.json`, plots and every child's log. `run_sim(SimOptions(...)) -> Summary` is the
same thing as a function, for tests. Exit code 0 only if the mission completed, there was
no collision, the true separation never went below the safety distance, and every drone landed.

Shutdown order matters: the agents are stopped first (SIGTERM: their safe ending), then the
mock (SIGTERM: it writes its ground truth), then the report is computed from those files.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import shlex
import signal
import sys
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from agent.sim import ports as ports_mod
from agent.sim import runreport as rr
from agent.sim.display import DisplayFrame, DroneRow, LiveDisplay
from agent.sim.processes import Child, Supervisor
from agent.sim.procstat import ProcSample, cpu_share, read_process
from agent.sim.runplan import (  # re-exported: the launcher's public API
    DEFAULT_CONFIG,
    DEFAULT_MISSION,
    DEFAULT_ORIGIN,
    REPO_ROOT,
    RunPlan,
    SimError,
    SimOptions,
    prepare_run,
    start_positions_ne_m,
)

__all__ = [
    "DEFAULT_CONFIG", "DEFAULT_MISSION", "DEFAULT_ORIGIN", "RunPlan", "SimError", "SimOptions", "TickContext",
    "main", "parse_args", "prepare_run", "run_sim", "start_positions_ne_m", "truth_clock",
]

log = logging.getLogger("swarm-sim")

COORDINATOR_RATE_HZ = 5.0
#: The live display's CPU column: each agent's share of one core over about this long (/proc).
CPU_WINDOW_S = 1.0
CLK_TCK = os.sysconf("SC_CLK_TCK")


def parse_args(argv: Sequence[str] | None = None) -> SimOptions:
    p = argparse.ArgumentParser(
        prog="swarm-sim",
        description="Fly a SITL swarm with one command: K mock vehicles (or external autopilots) + K agents, "
        "a mission, live progress, and a run folder with summary.json and plots.",
        epilog="Exit status: 0 = mission completed, no collision, no true separation below the safety "
        "distance, every drone landed; 1 = the run failed "
        "(see the report and RUN/summary.json); 2 = bad arguments, config or mission. Ctrl-C once: land "
        "everybody and write the report; twice: stop now. Docs: docs/sim.md.",
    )
    p.add_argument("--drones", type=int, help="number of drones (default: the config's swarm.ids, 5)")
    p.add_argument("--mission", type=Path, help=f"mission file (default: {DEFAULT_MISSION.relative_to(REPO_ROOT)})")
    p.add_argument("--config", type=Path, help=f"base swarm config (default: {DEFAULT_CONFIG.relative_to(REPO_ROOT)})")
    p.add_argument("--headless", action="store_true", help="no live display (also off when stdout is not a TTY)")
    p.add_argument("--summary", type=Path, help="also write summary.json to this file")
    p.add_argument("--run-dir", type=Path, help="run folder (default: runs/<time>-<K>drones)")
    p.add_argument("--profile", choices=("px4", "ardupilot", "auto"), default=None,
                   help="autopilot profile: the mock's behaviour and the agents' --profile (default: px4; with "
                   "--fc-urls: auto, from each autopilot's heartbeat)")
    p.add_argument("--speedup", type=float, default=1.0, help="mock physics speed-up (default 1)")
    p.add_argument("--fc-urls", help="comma-separated MAVLink URLs of external autopilots (drone i uses the i-th); no mock")
    p.add_argument("--truth-urls",
                   help="with --fc-urls: comma-separated passive MAVLink sources of the autopilots' own positions, "
                        "the run's ground truth (never sent to), e.g. ArduCopter SITL monitor ports "
                        "tcp:127.0.0.1:5762,tcp:127.0.0.1:5772 or PX4's GCS port udpin:127.0.0.1:14550; "
                        "default: the agents' published reports")
    p.add_argument("--origin", help="shared frame origin LAT,LON,ALT (default: mock: a fixed home; external: first drone's home)")
    p.add_argument("--timeout-s", type=float, default=600.0, help="give up (land, stop, fail) after this long (default 600)")
    p.add_argument("--seed", type=int, default=0, help="mock random seed (default 0)")
    p.add_argument("--startup-delay-s", type=float, help="mock: seconds until the position estimate is ready")
    p.add_argument("--no-coordinator", action="store_true", help="do not coordinate; agents fly the config mission alone")
    p.add_argument("--no-realtime", action="store_true",
                   help="run the mock and the agents at normal priority (default: real-time scheduling where "
                        "allowed, as deployed: mock above agents above the rest)")
    p.add_argument("--ready-timeout-s", type=float, default=None,
                   help="start the mission without drones that are not ready after this long (default 60 s with "
                        "the mock; with --fc-urls the profile's start-up window, as the agents: ArduPilot 120 s, "
                        "PX4 60 s)")
    p.add_argument("--mock-args", default="", help="extra sitl-mock arguments, e.g. \"--fault-loss-down 0.2\"")
    p.add_argument("--agent-args", default="", help="extra arguments for every agent, e.g. \"--log-level debug\"")
    lab = p.add_argument_group("network lab (docs/sim.md, \"The network lab\"; needs root)")
    lab.add_argument("--net", choices=("loopback", "lab"), default="loopback",
                     help="loopback: every process here, loopback Zenoh (default); lab: every drone its own host "
                          "(network namespace) on a shared air, its FC on a clean link of its own")
    lab.add_argument("--net-zenoh", choices=("peer", "radio", "client", "client2"), default="peer",
                     help="the lab's Zenoh: peer (multicast scouting on the air, default), radio (peer mode as "
                          "config/zenoh/field-radio-wlan0.json5 ships it, states and health on the multicast "
                          "state group), client (one router on the ground host, mTLS as shipped), client2 "
                          "(two routers)")
    lab.add_argument("--net-scenario", type=Path, help="impairments over time (YAML, docs/sim.md)")
    lab.add_argument("--net-listen", default="",
                     help="comma-separated listen endpoints of the lab's peers, {addr} = the host's air address "
                          "(default tcp/{addr}:7447)")
    lab.add_argument("--net-cleanup", action="store_true",
                     help="remove the namespaces of lab runs whose process is gone, and exit")
    a = p.parse_args(argv)
    if a.net_cleanup:
        return SimOptions(net="cleanup")
    if a.net != "lab" and (a.net_scenario or a.net_listen or a.net_zenoh != "peer"):
        p.error("--net-zenoh, --net-scenario and --net-listen need --net lab")
    if a.net == "lab" and a.fc_urls:
        p.error("--net lab flies the mock: no --fc-urls")
    fc_urls = tuple(u.strip() for u in a.fc_urls.split(",") if u.strip()) if a.fc_urls else ()
    if a.fc_urls is not None and not fc_urls:
        p.error("--fc-urls: no URL given")
    origin = None
    if a.origin:
        try:
            parts = tuple(float(x) for x in a.origin.split(","))
        except ValueError:
            p.error(f"--origin: expected LAT,LON,ALT numbers, got {a.origin!r}")
        if len(parts) != 3 or not all(math.isfinite(x) for x in parts):
            p.error(f"--origin: expected LAT,LON,ALT, got {a.origin!r}")
        if not (-90 <= parts[0] <= 90 and -180 <= parts[1] <= 180):
            p.error(f"--origin: latitude/longitude out of range: {a.origin!r}")
        origin = parts  # type: ignore[assignment]
    if a.drones is not None and a.drones < 1:
        p.error("--drones must be >= 1")
    if fc_urls and a.drones is not None and a.drones != len(fc_urls):
        p.error(f"--drones {a.drones} but {len(fc_urls)} --fc-urls")
    if not (a.speedup > 0 and math.isfinite(a.speedup)):
        p.error("--speedup must be > 0")
    if not a.timeout_s > 0:
        p.error("--timeout-s must be > 0")
    if a.ready_timeout_s is not None and not a.ready_timeout_s > 0:
        p.error("--ready-timeout-s must be > 0")
    truth_urls = tuple(u.strip() for u in a.truth_urls.split(",") if u.strip()) if a.truth_urls else ()
    if truth_urls and not fc_urls:
        p.error("--truth-urls: only with --fc-urls (the mock records its own ground truth)")
    profile = a.profile or ("auto" if fc_urls else "px4")
    if profile == "auto" and not fc_urls:
        p.error("--profile auto needs --fc-urls (the mock must be told px4 or ardupilot)")
    if fc_urls and a.mock_args:
        p.error("--mock-args: no mock with --fc-urls")
    return SimOptions(
        drones=a.drones,
        mission=a.mission,
        config=a.config,
        headless=a.headless,
        summary=a.summary,
        run_dir=a.run_dir,
        profile=profile,
        speedup=a.speedup,
        fc_urls=fc_urls,
        truth_urls=truth_urls,
        origin=origin,
        timeout_s=a.timeout_s,
        seed=a.seed,
        startup_delay_s=a.startup_delay_s,
        coordinator=not a.no_coordinator,
        realtime=not a.no_realtime,
        ready_timeout_s=a.ready_timeout_s,
        mock_args=tuple(shlex.split(a.mock_args)),
        agent_args=tuple(shlex.split(a.agent_args)),
        net=a.net,
        net_zenoh=a.net_zenoh,
        net_scenario=a.net_scenario,
        net_listen=tuple(x.strip() for x in a.net_listen.split(",") if x.strip()),
    )


# ----------------------------------------------------------------------------- the run
def _python_entry(python: str, module: str, func: str = "main") -> list[str]:
    """Run a package's console-script entry point with this interpreter (no install needed)."""
    return [python, "-c", f"import sys; from {module} import {func}; sys.exit({func}())"]


def _child_env() -> dict[str, str]:
    pp = os.environ.get("PYTHONPATH", "")
    return {
        "PYTHONPATH": str(REPO_ROOT) + (os.pathsep + pp if pp else ""),
        "PYTHONUNBUFFERED": "1",
        "MAVLINK20": "1",
    }


#: Scheduling of the children (`SimOptions.realtime`), round-robin real time where the kernel
#: allows it (root or CAP_SYS_NICE; its RT throttling keeps 5 % of the CPU for everyone else):
#: * the mock stands in for autopilot hardware, which has its own processor: it comes first, so
#:   a busy machine slows the agents, not the world (a starved mock was seen flying at 65 % of
#:   real time for a second, which breaks the FC lag model the safety filter relies on);
#: * the agents come next, as deployed (deploy/systemd/realtime.conf): a tick pre-empts the
#:   launcher and anything else on the machine, so five agents on two cores stand for five
#:   companion computers better than five time-shared processes do.
#: Without the permission: the mock at nice -5, the agents at the default.
MOCK_RT_PRIORITY = 20
AGENT_RT_PRIORITY = 10
MOCK_NICE = -5


def _report_priority(pid: int) -> str:
    try:
        if os.sched_getscheduler(pid) == os.SCHED_RR:
            return f"real-time (SCHED_RR {os.sched_getparam(pid).sched_priority})"
        return f"nice {os.getpriority(os.PRIO_PROCESS, pid)}"
    except OSError:
        return "unknown priority"


def mock_argv(options: SimOptions, plan: RunPlan) -> list[str]:
    assert plan.world_path is not None and plan.mavlink_port_base is not None
    argv = _python_entry(options.python, "sitl_mock.cli") + [
        "--count", str(len(plan.ids)),
        "--profile", options.profile,
        "--speedup", f"{options.speedup:g}",
        "--world", str(plan.world_path),
        "--remote-port-base", str(plan.mavlink_port_base),
        "--local-port-base", "0",
        "--truth-out", str(plan.truth_prefix),
        "--seed", str(options.seed),
        "--ready-file", str(plan.ready_file),
    ]
    if options.startup_delay_s is not None:
        argv += ["--startup-delay-s", f"{options.startup_delay_s:g}"]
    return argv + list(options.mock_args)


def agent_argv(options: SimOptions, plan: RunPlan, drone_id: int) -> list[str]:
    program = list(options.agent_command) if options.agent_command else _python_entry(options.python, "agent.cli")
    return program + [
        "--id", str(drone_id),
        "--config", str(plan.config_path),
        "--profile", options.profile,
        "--log-dir", str(plan.agent_log_dir),
    ] + list(options.agent_args)


def _wait_ready_file(path: Path, mock: Child, timeout_s: float) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if mock.poll() is not None:
            raise SimError(f"sitl-mock exited (rc {mock.poll()}) before it was ready:\n{mock.log_tail()}")
        if path.exists():
            try:
                return json.loads(path.read_text())
            except ValueError:
                pass  # being written
        time.sleep(0.05)
    raise SimError(f"sitl-mock not ready after {timeout_s:g} s (no {path}):\n{mock.log_tail()}")


@dataclass(frozen=True, slots=True)
class TickContext:
    """What an `on_tick` hook sees: time since start, the mission phase, every drone's latest
    view (agent.sim.bus.DroneObs) and the child processes (`Child.pid`, `Child.send_signal`)."""

    elapsed_s: float
    phase: str
    step_index: int
    views: Mapping[int, Any]
    agents: Mapping[int, Child]
    mock: Child | None
    run_dir: Path


@dataclass
class _PhaseRecord:
    name: str
    step_index: int
    start_mono_s: float
    slots_ned_m: np.ndarray | None


class _Run:
    """State of one run; `execute()` does it and always cleans up."""

    def __init__(self, options: SimOptions, plan: RunPlan) -> None:
        self.o = options
        self.plan = plan
        self.display = LiveDisplay(enabled=not options.headless)
        self.sup: Supervisor | None = None
        self.mock: Child | None = None
        self.tap: Any = None  # agent.sim.autopilot_tap.AutopilotTap with --truth-urls
        self.agents: dict[int, Child] = {}
        self._cpu_samples: dict[int, ProcSample] = {}
        self._cpu_shown: dict[int, float | None] = {}
        self.bus: Any = None
        self.phases: list[_PhaseRecord] = []
        self.reasons: list[str] = []
        self.mission_completed = False
        self.t0 = time.monotonic()
        self.wall_t0 = time.time()
        self.mock_ready_mono: float | None = None
        self.stop_requested = threading.Event()
        self.abort_requested = threading.Event()
        self.exited_agents: dict[int, int] = {}
        self.exited_early: tuple[int, ...] = ()
        self.scheduling: dict[str, str] = {}
        #: Caveats a subclass adds to the summary's notes (the network lab's).
        self.extra_notes: list[str] = []
        self._timeouts_noted = 0
        self._snapshot_requested: tuple[float, int] | None = None
        self._snapshot_wanted = False
        #: (launcher monotonic time, mock physics time) pairs, see `truth_clock`.
        self._anchors: list[tuple[float, float]] = []
        self._mock_stop_mono: float | None = None

    # --- signals ---------------------------------------------------------------------------
    def _on_signal(self, signum: int, _frame: Any) -> None:
        if self.stop_requested.is_set():
            self.abort_requested.set()  # second Ctrl-C: stop everything now
        self.stop_requested.set()

    # --- main ------------------------------------------------------------------------------
    def execute(self) -> rr.Summary:
        from agent.sim import bus as bus_mod  # zenoh: imported only when a run really starts

        old_handlers = {}
        if threading.current_thread() is threading.main_thread():
            for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
                old_handlers[s] = signal.signal(s, self._on_signal)
        try:
            self.sup = Supervisor()
            self._before_bus()
            self._open_bus(bus_mod)
            self.plan.reservation.release()
            if self.o.truth_urls:
                from agent.geo import GeoPoint
                from agent.sim.autopilot_tap import AutopilotTap

                assert self.plan.origin is not None
                self.tap = AutopilotTap(self.o.truth_urls, GeoPoint(*self.plan.origin), self.plan.ids)
                self.tap.start()
                for err in self.tap.errors:
                    self.reasons.append(f"ground truth: {err}")
            self._start_children()
            self._fly()
        except SimError as e:
            self.reasons.append(str(e))
            self.display.note(f"error: {e}")
        except Exception as e:  # a launcher bug: still stop everything and write what we know
            log.exception("swarm-sim failed")
            self.reasons.append(f"launcher error: {type(e).__name__}: {e}")
        finally:
            self._shutdown()
            for s, h in old_handlers.items():
                signal.signal(s, h)
        return self._report()

    # --- hooks (agent.sim.netlab_run.LabRun runs the same flight with every drone its own host) -----
    def _before_bus(self) -> None:
        """Called once the supervisor exists, before the launcher's Zenoh session opens."""

    def _open_bus(self, bus_mod: Any) -> None:
        self.plan.launcher_reservation.release()
        key, state_keys = self._command_key(), self._state_keys()
        try:  # the agents dial us (runplan: one connector per pair)
            self.bus = bus_mod.SwarmObserver(self.plan.swarm_name, self.plan.ids,
                                             listen=self.plan.launcher_endpoint, connect=[], command_key=key,
                                             state_keys=state_keys)
        except Exception as e:  # our port was taken in the instant after release: any port will
            # do if we dial every agent ourselves (theirs to us then never connects)
            self.display.note(f"cannot listen on {self.plan.launcher_endpoint} ({e}); using a kernel-chosen port")
            self.bus = bus_mod.SwarmObserver(self.plan.swarm_name, self.plan.ids, listen="tcp/127.0.0.1:0",
                                             connect=list(self.plan.agent_endpoints.values()), command_key=key,
                                             state_keys=state_keys)

    def _command_key(self) -> bytes | None:
        """The swarm's command key (swarm.command_key_file): the coordinator signs with it."""
        from agent.swarm_bus import load_command_key

        path = self.plan.command_key_file
        try:
            return None if path is None else load_command_key(path)
        except ValueError as e:
            raise SimError(str(e)) from None

    def _state_keys(self) -> dict[int, bytes] | None:
        """The drones' state keys (swarm.state_keys_dir): the ground station verifies with them."""
        from agent.swarm_bus import load_state_keys

        path = self.plan.state_keys_dir
        try:
            return None if path is None else load_state_keys(path, self.plan.ids)
        except ValueError as e:
            raise SimError(str(e)) from None

    def _agent_argv(self, drone_id: int) -> list[str]:
        return agent_argv(self.o, self.plan, drone_id)

    def _mock_argv(self) -> list[str]:
        return mock_argv(self.o, self.plan)

    def _on_launcher_tick(self, now: float, status: Any, views: Mapping[int, Any]) -> None:
        """Called on every launcher tick after the phase is recorded."""

    def _network_section(self, truth: rr.Truth | None) -> dict[str, Any]:
        """The summary's `network` section (empty on loopback)."""
        return {}

    def _start_children(self) -> None:
        assert self.sup is not None
        logs = self.plan.run_dir / "logs"
        env = _child_env()
        rt = self.o.realtime
        for i in self.plan.ids:
            self.agents[i] = self.sup.start(f"agent-{i}", self._agent_argv(i),
                                            log_path=logs / f"agent-{i}.log", env=env,
                                            rt_priority=AGENT_RT_PRIORITY if rt else None)
        if self.agents:
            self.scheduling["agents"] = _report_priority(next(iter(self.agents.values())).pid)
        if not self.o.external:
            self.mock = self.sup.start("sitl-mock", self._mock_argv(),
                                       log_path=logs / "sitl-mock.log", env=env,
                                       rt_priority=MOCK_RT_PRIORITY if rt else None, nice=MOCK_NICE)
            self.scheduling["sitl-mock"] = _report_priority(self.mock.pid)
            info = _wait_ready_file(self.plan.ready_file, self.mock, self.o.ready_wait_s)
            self.mock_ready_mono = time.monotonic()
            self.display.note(f"sitl-mock ready: {len(info.get('vehicles', []))} vehicles ({self.o.profile}), "
                              f"pid {info.get('pid')}, {self.scheduling['sitl-mock']}")
        sched = f" ({self.scheduling['agents']})" if "agents" in self.scheduling else ""
        self.display.note(f"{len(self.agents)} agents started{sched}; run folder {self.plan.run_dir}")

    def _check_children(self) -> None:
        if self.sup is not None:
            self.sup.exited()  # reap, and let the watchdog forget finished groups
        if self.mock is not None and self.mock.poll() is not None:
            raise SimError(f"sitl-mock exited unexpectedly (rc {self.mock.poll()}):\n{self.mock.log_tail()}")
        for i, c in self.agents.items():
            rc = c.poll()
            if rc is not None and i not in self.exited_agents:
                self.exited_agents[i] = rc
                self.display.note(f"agent {i} exited (rc {rc}); last log lines:\n{_indent(c.log_tail(600))}")

    def _fly(self) -> None:
        from agent.sim import mission_driver

        driver = mission_driver.make_driver(self.plan.config_path, self.plan.ids, enabled=self.o.coordinator)
        deadline = self.t0 + self.o.timeout_s
        period = 1.0 / COORDINATOR_RATE_HZ
        next_tick = time.monotonic()
        landing_since: float | None = None
        started = False  # the mission starts once every drone is ready (or after ready_timeout_s)
        while True:
            now = time.monotonic()
            if self.abort_requested.is_set():
                self.reasons.append("aborted by a second signal")
                return
            self._check_children()
            views = self.bus.snapshot(now)
            if not started:
                ready = ready_ids(views)
                if len(ready) == len(self.plan.ids) or now - self.t0 > self.o.ready_wait_s:
                    started = True
                    if len(ready) < len(self.plan.ids):
                        missing = sorted(set(self.plan.ids) - set(ready))
                        self.reasons.append(f"drones {missing} not ready after {self.o.ready_wait_s:g} s")
                        self.display.note(f"starting without drones {missing} (not ready)")
                    else:
                        self.display.note(f"all {len(ready)} drones ready: starting the mission")
            if started:
                status = driver.tick(now, views, self.bus)
            else:
                driver.announce(now, self.bus)
                status = mission_driver.DriverStatus(
                    f"waiting for drones ({len(ready_ids(views))}/{len(self.plan.ids)} ready)", -1,
                    len(driver.steps), None, False, None)
            self._record_phase(now, status)
            self._on_launcher_tick(now, status, views)
            self._poll_snapshot()
            if self.o.on_tick is not None:
                self.o.on_tick(TickContext(now - self.t0, status.phase, status.step_index, views,
                                           dict(self.agents), self.mock, self.plan.run_dir))
            self.display.update(self._frame(now, status, views))
            for msg in driver.timed_out[self._timeouts_noted:]:
                self.display.note(msg)
                self.reasons.append(msg)
            self._timeouts_noted = len(driver.timed_out)
            if status.finished:
                # Completed = reached the end with every step done, not merely timed out.
                self.mission_completed = not driver.timed_out
                self.display.note("mission complete: every drone landed" if self.mission_completed else
                                  "mission ended (every drone landed) but steps timed out")
                return
            if len(self.exited_agents) == len(self.agents):
                self.reasons.append("every agent exited before the mission completed")
                return
            if landing_since is None and (now >= deadline or self.stop_requested.is_set()):
                why = "timeout" if now >= deadline else "signal"
                self.reasons.append(f"stopped early ({why}): landing the swarm")
                self.display.note(f"{why}: commanding every drone to land")
                driver.command_land(now, self.bus)
                landing_since = now
            if landing_since is not None and (
                now - landing_since > self.o.landing_timeout_s or all(v.landed for v in views.values())
            ):
                return
            next_tick += period
            time.sleep(max(0.0, next_tick - time.monotonic()))
            if time.monotonic() - next_tick > period:  # fell behind (e.g. suspended): resync, no burst
                next_tick = time.monotonic()

    def _record_phase(self, now: float, status: Any) -> None:
        if status.step_index < 0:
            return
        if self.phases and self.phases[-1].step_index == status.step_index:
            return
        slots = status.slots_ned_m
        self.phases.append(_PhaseRecord(status.phase, status.step_index, now, slots))
        self.display.note(f"step {status.step_index + 1}/{status.step_count}: {status.phase}")
        self._request_snapshot(now)

    def _request_snapshot(self, now: float) -> None:
        """Ask the mock for a ground-truth snapshot (SIGUSR1). Its last sample ties the mock's
        physics clock to ours at this moment; taken at every phase change, so the phase
        timeline maps onto the truth even when the mock runs slower than wall time (it drops
        time rather than bursting when the machine is overloaded)."""
        if self.mock is None:
            return
        if self._snapshot_requested is not None:
            self._snapshot_wanted = True  # one at a time (same file); ask again once it lands
            return
        path = mock_truth_path(self.plan.truth_prefix)
        before = path.stat().st_mtime_ns if path.exists() else 0
        self.mock.send_signal(signal.SIGUSR1)
        self._snapshot_requested = (now, before)
        self._snapshot_wanted = False

    def _poll_snapshot(self) -> None:
        """Once a requested snapshot is on disk, keep (our time, its last truth time) as an anchor."""
        if self._snapshot_requested is None:
            return
        mono, before = self._snapshot_requested
        path = mock_truth_path(self.plan.truth_prefix)
        try:
            if not path.exists() or path.stat().st_mtime_ns <= before:
                return
            snap = rr.read_truth_npz(path)
        except (OSError, ValueError, KeyError):
            return  # not complete yet; next tick
        if snap.times_s.size:
            self._anchors.append((mono, float(snap.times_s[-1])))
        self._snapshot_requested = None
        if self._snapshot_wanted:
            self._request_snapshot(time.monotonic())

    def _cpu_share(self, drone_id: int) -> float | None:
        """The agent process's CPU over the last second or so, as a share of one core (/proc)."""
        child = self.agents.get(drone_id)
        sample = read_process(child.pid) if child is not None else None
        if sample is None:
            return None
        last = self._cpu_samples.get(drone_id)
        if last is None or sample.mono_s - last.mono_s >= CPU_WINDOW_S:
            if last is not None:
                self._cpu_shown[drone_id] = cpu_share(last.stat.cpu_ticks, sample.stat.cpu_ticks, last.mono_s,
                                                      sample.mono_s, CLK_TCK)
            self._cpu_samples[drone_id] = sample
        return self._cpu_shown.get(drone_id)

    def _frame(self, now: float, status: Any, views: Mapping[int, Any]) -> DisplayFrame:
        rows = []
        for i in self.plan.ids:
            v = views.get(i)
            if v is None:
                rows.append(DroneRow(i, "exited" if i in self.exited_agents else "no data", alive=i not in self.exited_agents))
                continue
            rows.append(DroneRow(
                i, v.state, tuple(float(x) for x in v.pos_ned_m),
                float(np.linalg.norm(v.vel_ned_m_s[:2])) if v.vel_ned_m_s is not None else None,
                now - v.rx_mono_s, v.miss_ratio, v.tick_p99_ms, alive=v.alive and i not in self.exited_agents,
                note=v.mode if v.mode != "none" else "", cpu_share=self._cpu_share(i),
            ))
        positions = [v.pos_ned_m for v in views.values() if v.alive]
        min_sep = None
        if len(positions) >= 2:
            p = np.array(positions)
            d = np.linalg.norm(p[:, None] - p[None], axis=2)
            min_sep = float(d[np.triu_indices(len(p), 1)].min())
        return DisplayFrame(now - self.t0, status.phase, status.step_index, status.step_count, tuple(rows),
                            status.formation_error_m, min_sep, self.plan.safety_distance_m, self.display.messages)

    # --- shutdown and report ---------------------------------------------------------------
    def _shutdown(self) -> None:
        if self.sup is None:
            return
        self.exited_early = tuple(sorted(self.exited_agents))  # before we stopped anybody
        agents = [c for c in self.agents.values()]
        if agents:
            rcs = self.sup.stop_many(agents, timeout_s=self.o.stop_timeout_s)
            for i, c in self.agents.items():
                self.exited_agents.setdefault(i, rcs.get(c.name, c.popen.returncode))
        if self.mock is not None:
            self._mock_stop_mono = time.monotonic()
            self.sup.stop(self.mock, timeout_s=self.o.stop_timeout_s)
        if self.bus is not None:
            self.bus.close()
        if self.tap is not None:
            self.tap.wait_disarmed(3.0 if self.mission_completed else 0.0)
            self.tap.stop()
        self.sup.stop_all(timeout_s=self.o.stop_timeout_s)
        self.display.close()

    def _reports(self) -> rr.Truth | None:
        """What the agents said about their own positions (recorded in every mode), stamped on the
        launcher's clock (with external autopilots: seconds since the run started)."""
        if self.bus is None:
            return None
        reports = self.bus.truth_from_reports()
        if self.o.external and reports.times_s.size:
            reports = replace(reports, times_s=reports.times_s - self.t0)
        if reports.times_s.size:
            rr.write_truth_npz(self.plan.run_dir / "reports.npz", reports)
        return reports

    def _truth(self) -> rr.Truth | None:
        if self.o.external:
            # The autopilots' own positions, read passively (--truth-urls); else the agents'
            # reports stand in (truth_source says which).
            truth = self.tap.truth(self.t0) if self.tap is not None else self._reports()
            if self.tap is not None and not truth.times_s.size:
                self.reasons.append(f"ground truth: no position report from {', '.join(self.o.truth_urls)}")
            if truth is not None and truth.times_s.size:
                rr.write_truth_npz(mock_truth_path(self.plan.truth_prefix), truth)
            return truth
        path = mock_truth_path(self.plan.truth_prefix)
        try:
            return rr.read_truth_npz(path)
        except (OSError, ValueError, KeyError) as e:
            self.reasons.append(f"cannot read the mock's ground truth {path}: {e}")
            return None

    def _phase_spans(self, truth: rr.Truth | None) -> list[rr.PhaseSpan]:
        """Our phase timeline on the truth clock."""
        to_truth = self._clock_map(truth)
        spans = []
        end_mono = time.monotonic()
        for n, ph in enumerate(self.phases):
            stop = self.phases[n + 1].start_mono_s if n + 1 < len(self.phases) else end_mono
            spans.append(rr.PhaseSpan(ph.name, to_truth(ph.start_mono_s), to_truth(stop), ph.slots_ned_m))
        return spans

    def _clock_map(self, truth: rr.Truth | None) -> Callable[[float], float]:
        if self.o.external:
            t0 = self.t0
            return lambda t: t - t0  # autopilot truth is stamped in seconds since the run started
        if truth is None or truth.times_s.size == 0:
            return lambda t: t
        if truth.monotonic_s is not None and truth.monotonic_s.shape == truth.times_s.shape:
            # The mock stamped every sample with the shared monotonic clock: exact.
            ok = np.isfinite(truth.monotonic_s)
            return truth_clock(list(zip(truth.monotonic_s[ok], truth.times_s[ok])), self.o.speedup)
        anchors = list(self._anchors)
        anchors.append((self.mock_ready_mono or self.t0, float(truth.times_s[0])))
        if self._mock_stop_mono is not None:
            anchors.append((self._mock_stop_mono, float(truth.times_s[-1])))
        return truth_clock(anchors, self.o.speedup)

    def _realtime(self, truth: rr.Truth | None) -> tuple[float | None, list[str]]:
        """How fast the mock's physics ran against wall time, and what that means for the report."""
        if self.o.external or truth is None or truth.times_s.size < 2 or self.mock_ready_mono is None \
                or self._mock_stop_mono is None:
            return None, []
        wall = self._mock_stop_mono - self.mock_ready_mono
        if wall <= 0:
            return None, []
        rtf = float(truth.times_s[-1] - truth.times_s[0]) / wall / self.o.speedup
        notes = []
        if rtf < 0.9:
            notes.append(f"the mock ran at {rtf:.0%} of real time (machine overloaded?): the agents, on wall "
                         "time, flew a slowed-down world")
            if truth.monotonic_s is None:
                notes.append("phase times and estimate errors are aligned to the truth through snapshots at "
                             "phase changes only: approximate")
        return rtf, notes

    def _report(self) -> rr.Summary:
        truth = self._truth()
        est: dict[int, dict[str, float]] = {}
        if not self.o.external or self.tap is not None:
            reports = self._reports()
            if truth is not None and reports is not None and reports.times_s.size and truth.times_s.size:
                own = rr.reports_at_own_times(self.bus.report_samples(), self.plan.ids)
                if self.o.external:
                    report_times = own.times_s - self.t0  # seconds since the run started
                else:
                    to_truth = self._clock_map(truth)
                    report_times = np.array([to_truth(t) for t in own.times_s])
                est = rr.estimate_errors(truth, own, report_times)
        spans = self._phase_spans(truth)
        rtf, notes = self._realtime(truth)
        stats, problems = rr.load_loop_stats(self.plan.agent_log_dir, self.plan.ids)
        for p in problems:
            log.warning("loop stats: %s", p)
        lam_cfg = _config_lambda_2(self.plan.config_path)
        network = self._network_section(truth)
        summary = rr.compute_summary(
            truth, spans, stats,
            drone_ids=self.plan.ids,
            safety_distance_m=self.plan.safety_distance_m,
            mission_completed=self.mission_completed,
            lambda_2_config=lam_cfg,
            agent_exit_codes=self.exited_agents,
            agents_exited_early=self.exited_early,
            failure_reasons=self.reasons,
            duration_s=time.monotonic() - self.t0,
            run_dir=str(self.plan.run_dir),
            estimate_errors_by_id=est,
            mock_realtime_factor=rtf,
            scheduling=self.scheduling,
            notes=notes + self.extra_notes,
            network=network,
        )
        out = self.plan.run_dir / "summary.json"
        text = json.dumps(summary.to_json_dict(), indent=2, allow_nan=False)
        out.write_text(text + "\n")
        if self.o.summary is not None:
            self.o.summary.parent.mkdir(parents=True, exist_ok=True)
            self.o.summary.write_text(text + "\n")
        try:
            if truth is not None and truth.times_s.size:
                rr.plot_run(self.plan.run_dir / "run.png", truth, spans, self.plan.safety_distance_m,
                            title=f"swarm-sim: {len(self.plan.ids)} drones ({truth.source})")
            if stats:
                health = self.bus.health_series(self.t0) if self.bus is not None else None
                rr.plot_loops(self.plan.run_dir / "loops.png", stats, self.plan.rate_hz, health)
        except Exception as e:  # a plotting failure must not lose the summary
            log.warning("plotting failed: %s", e)
        return summary


#: Agent phases from which a drone can take off when told (or is already past that).
_READY_PHASES = frozenset({"wait_start", "arming", "takeoff", "fly", "hold"})


def ready_ids(views: Mapping[int, Any]) -> list[int]:
    """Drones that are alive and ready to start the mission (their agent waits for a start)."""
    return sorted(i for i, v in views.items() if v.alive and v.phase in _READY_PHASES)


def truth_clock(anchors: Sequence[tuple[float, float]], speedup: float = 1.0) -> Callable[[float], float]:
    """Map launcher monotonic time to the mock's physics time, piecewise-linearly through
    (monotonic, physics) anchors; outside them, extrapolate at the nominal `speedup`."""
    pts = sorted(anchors)
    if not pts:
        return lambda t: t
    monos = np.array([p[0] for p in pts], dtype=float)
    truths = np.maximum.accumulate(np.array([p[1] for p in pts], dtype=float))

    def to_truth(t: float) -> float:
        if t <= monos[0]:
            return float(truths[0] + speedup * (t - monos[0]))
        if t >= monos[-1]:
            return float(truths[-1] + speedup * (t - monos[-1]))
        return float(np.interp(t, monos, truths))

    return to_truth


def mock_truth_path(prefix: Path) -> Path:
    """Where sitl-mock writes its ground truth for --truth-out PREFIX (sitl_mock.world.World.write)."""
    return prefix.with_name(prefix.name + ".truth.npz")


def _config_lambda_2(config_path: Path) -> float | None:
    """lambda_2 of the configured graph (the agents' own builder), None if not computable."""
    try:
        from agent.config import load_config
        from agent.control.graph import algebraic_connectivity
        from agent.runtime.app import build_adjacency

        return float(algebraic_connectivity(build_adjacency(load_config(config_path))))
    except Exception as e:  # informative only
        log.debug("lambda_2 from config failed: %s", e)
        return None


def _indent(text: str) -> str:
    return "\n".join("    " + line for line in text.splitlines()[-6:])


def run_sim(options: SimOptions) -> rr.Summary:
    """Fly one run and return its summary (also written to the run folder). Raises SimError
    for problems found before anything starts (bad config, bad mission, no ports)."""
    if options.net == "lab":
        from agent.sim.netlab_run import run_lab

        return run_lab(options)
    if options.net != "loopback":
        raise SimError(f"--net {options.net!r}: loopback or lab")
    plan = prepare_run(options)
    return _Run(options, plan).execute()


def main(argv: Sequence[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    options = parse_args(argv)
    if options.net == "cleanup":
        from agent.sim import netlab

        removed = netlab.cleanup_stale()
        print(f"swarm-sim: removed {len(removed)} namespaces of finished lab runs"
              + (": " + " ".join(removed) if removed else ""))
        return 0
    try:
        summary = run_sim(options)
    except SimError as e:
        print(f"swarm-sim: {e}", file=sys.stderr)
        return 2
    except ports_mod.PortAllocationError as e:
        print(f"swarm-sim: {e}", file=sys.stderr)
        return 2
    print(rr.format_report(summary))
    return 0 if summary.ok else 1


if __name__ == "__main__":
    sys.exit(main())
