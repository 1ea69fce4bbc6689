"""The network lab's impairments, applied on time by a process of their own.

`python -m agent.sim.netlab_apply JOB.pickle` (started by the lab's ground station, real time
at SCHED_RR 15: the impairments are the world, like the mock at 20, above the agents at 10).
It creates every host's nft table and the air's, applies the scenario's `at: launch` events,
says `ready` on stdout, then keeps the scenario's clock (agent.sim.netlab_scenario.ScenarioClock):
the ground station tells it on stdin when the mission and each step began, and it fires every
action when due (polled every `POLL_S`), on every host at once. On `stop` it prints its report
(every action with when it was due and when it took effect, errors, counter snapshots) as one
JSON line and exits.

Why a process: in the ground station's own process, the thread applying a partition shared the
interpreter lock with the Zenoh callbacks of the coordinator; with real-time agents preempting
those, a cut that takes 15 ms on its own took 0.6 s and its heal 1.3 s (and 3.4 s / 5.1 s at
normal priority before that).

stdin, one JSON object a line: {"op": "mission", "t": T}, {"op": "step", "index": I, "kind": K,
"phase": P, "t": T}, {"op": "routers", "pids": {"1": PID}}, {"op": "snapshot", "label": L},
{"op": "stop"}. Times are CLOCK_MONOTONIC seconds, which every process on the machine shares.
"""

from __future__ import annotations

import concurrent.futures
import json
import os
import pickle
import select
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from typing import Any

from agent.sim import netlab
from agent.sim.netlab_rules import host_table, host_update, medium_rules, medium_table, tc_argv
from agent.sim.netlab_scenario import Due, HostNet, KillRouter, NetState, Scenario, ScenarioClock

APPLY_RT_PRIORITY = 15
POLL_S = 0.01


@dataclass(frozen=True)
class ApplyJob:
    layout: netlab.LabLayout
    scenario: Scenario
    t0: float  # the ground station's start (monotonic): every time in the report is since then


class NetApplier:
    """Applies due actions to the hosts' sets and maps (agent.sim.netlab_rules) and tc, every
    host at once, the urgent additions first and the tidying deletions after; records when each
    action was due and when it took effect."""

    def __init__(self, layout: netlab.LabLayout, t0: float, clock: ScenarioClock) -> None:
        self.layout = layout
        self.t0 = t0
        self.clock = clock
        self.state = NetState()
        self._host_now: dict[Any, HostNet] = {}
        self._medium_now: Any = None
        self.applied: list[dict[str, Any]] = []
        self.errors: list[str] = []
        self.router_pids: dict[int, int] = {}
        self.counter_snapshots: dict[str, dict[str, Any]] = {}
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=len(layout.hosts) + 1,
                                                           thread_name_prefix="netlab-apply")
        self._addrs = {h: layout.host_addrs(h) for h in layout.hosts}

    def setup(self) -> None:
        """Every host's table (counters, empty sets, fixed rules) and the air's medium table."""
        jobs = [(self.layout.host_ns(h), host_table(netlab.AIR_IF)) for h in self.layout.hosts]
        jobs.append((self.layout.air_ns, medium_table()))
        for f in [self._pool.submit(netlab.run_in, ns, ["nft", "-f", "-"], text) for ns, text in jobs]:
            f.result()

    def apply_due(self, now_s: float) -> None:
        for due in self.clock.due(now_s):
            self.apply(due)

    def apply(self, due: Due) -> None:
        start = time.monotonic()
        end: float | None = None  # when the change took effect (before the tidying deletions)
        err = None
        a = due.event.action
        if isinstance(a, KillRouter):
            pid = self.router_pids.get(a.router)
            try:
                if pid is None:
                    raise ProcessLookupError
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                err = f"router {a.router} is not running"
        else:
            new = self.state.apply(due)
            futures = []
            for h in self.layout.hosts:
                want, have = new.host(h), self._host_now.get(h, HostNet())
                if want != have:
                    futures.append(self._pool.submit(self._set_host, h, want, have))
            med = new.medium()
            if med != self._medium_now:
                futures.append(self._pool.submit(netlab.run_in, self.layout.air_ns, ["nft", "-f", "-"],
                                                 medium_rules(med)))
            errs, tidy = [], []
            for f in futures:
                try:
                    r = f.result()
                    if r:
                        tidy.append(r)
                except netlab.LabError as e:
                    errs.append(str(e))
            end = time.monotonic()
            # the deletions nobody waits for, before the next change (this loop is sequential)
            for f in [self._pool.submit(netlab.run_in, ns, ["nft", "-f", "-"], text) for ns, text in tidy]:
                try:
                    f.result()
                except netlab.LabError as e:
                    errs.append(str(e))
            self.state = new
            self._host_now = {h: new.host(h) for h in self.layout.hosts}
            self._medium_now = med
            err = "; ".join(errs) or None
        end = end or time.monotonic()
        entry: dict[str, Any] = {
            "event": due.event.index,
            "action": due.event.describe(),
            "revert": due.revert,
            "planned_s": round(due.planned_s - self.t0, 3),
            "applied_s": round(end - self.t0, 3),
            "took_ms": round((end - start) * 1000.0, 1),
        }
        if self.clock.mission_start_s is not None:
            entry["mission_planned_s"] = round(due.planned_s - self.clock.mission_start_s, 3)
            entry["mission_applied_s"] = round(end - self.clock.mission_start_s, 3)
        if err:
            entry["error"] = err
            self.errors.append(f"event {due.event.index} ({due.event.describe()}): {err}")
        self.applied.append(entry)
        print(f"netlab-apply: {'undo ' if due.revert else ''}{due.event.describe()} at {end - self.t0:.3f} s "
              f"(due {due.planned_s - self.t0:.3f} s){': ' + err if err else ''}", file=sys.stderr, flush=True)

    def _set_host(self, host: Any, want: HostNet, have: HostNet) -> tuple[str, str] | None:
        ns = self.layout.host_ns(host)
        urgent, tidy = host_update(netlab.AIR_IF, have, want, self._addrs)
        if urgent:
            netlab.run_in(ns, ["nft", "-f", "-"], urgent)
        if (want.rate_kbit_s, want.queue_ms) != (have.rate_kbit_s, have.queue_ms):
            argv = tc_argv(ns, netlab.AIR_IF, want)
            cp = subprocess.run(argv, capture_output=True, text=True, timeout=30)
            if cp.returncode != 0 and want.rate_kbit_s is not None:
                raise netlab.LabError(f"{' '.join(argv)}: {cp.stderr.strip()}")
        return (ns, tidy) if tidy else None

    def read_counters(self) -> dict[str, Any]:
        """Every host's nft counters (packets, bytes) and the medium's."""
        def one(ns: str, family: str) -> dict[str, dict[str, int]]:
            out = netlab.run_in(ns, ["nft", "-j", "list", "counters", "table", family, "swarmlab"])
            got = {}
            for item in json.loads(out).get("nftables", []):
                c = item.get("counter")
                if c:
                    got[c["name"]] = {"packets": int(c["packets"]), "bytes": int(c["bytes"])}
            return got

        jobs = {str(h): self._pool.submit(one, self.layout.host_ns(h), "inet") for h in self.layout.hosts}
        jobs["air"] = self._pool.submit(one, self.layout.air_ns, "bridge")
        res = {}
        for k, f in jobs.items():
            try:
                res[k] = f.result()
            except (netlab.LabError, ValueError) as e:
                res[k] = {"error": str(e)}
        return res

    def snapshot(self, label: str) -> None:
        self.counter_snapshots[label] = {"t_s": time.monotonic() - self.t0, **self.read_counters()}

    def report(self) -> dict[str, Any]:
        return {"applied": self.applied, "errors": self.errors, "counter_snapshots": self.counter_snapshots,
                "pending": [e.index for e in self.clock.pending()]}

    def handle(self, msg: dict[str, Any]) -> bool:
        """One command from the ground station; False on `stop`."""
        op = msg.get("op")
        if op == "mission":
            self.clock.mission_started(float(msg["t"]))
        elif op == "step":
            self.clock.step_started(int(msg["index"]), str(msg["kind"]), str(msg["phase"]), float(msg["t"]))
        elif op == "routers":
            self.router_pids = {int(k): int(v) for k, v in msg["pids"].items()}
        elif op == "snapshot":
            self.snapshot(str(msg["label"]))
        elif op == "stop":
            return False
        else:
            self.errors.append(f"unknown command {msg!r}")
        return True

    def close(self) -> None:
        self._pool.shutdown(wait=True)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    job: ApplyJob = pickle.loads(open(args[0], "rb").read())
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the ground station says when to stop
    applier = NetApplier(job.layout, job.t0, ScenarioClock(job.scenario))
    try:
        applier.setup()
        for due in applier.clock.launch(time.monotonic()):
            applier.apply(due)
    except netlab.LabError as e:
        print(json.dumps({"error": f"cannot set up the lab's rules: {e}"}), flush=True)
        return 1
    print(json.dumps({"ready": True}), flush=True)
    fd = sys.stdin.fileno()
    buf = b""
    running = True
    while running:
        readable, _, _ = select.select([fd], [], [], POLL_S)
        applier.apply_due(time.monotonic())
        if not readable:
            continue
        chunk = os.read(fd, 65536)
        if not chunk:
            break  # the ground station is gone
        buf += chunk
        while running and b"\n" in buf:
            line, buf = buf.split(b"\n", 1)
            try:
                running = applier.handle(json.loads(line))
            except (ValueError, KeyError, TypeError) as e:
                applier.errors.append(f"bad command {line[:200]!r}: {e}")
            applier.apply_due(time.monotonic())
    print(json.dumps(applier.report()), flush=True)
    applier.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
