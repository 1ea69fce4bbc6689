"""Helpers for the multi-process fault tests: run the real launcher, find its children, read logs.

`SwarmRun` starts `faults_runner.py` (a thin shell over `agent.sim.launcher.run_sim`, so the
mock's extra arguments can be passed) as a subprocess, so the test thread stays free to inject
faults while the swarm flies: kill -9 one agent (found among the runner's own children, never
by a broad name), drop one drone's MAVLink link (`UdpLinkProxy`), or put garbage on Zenoh.
Everything a test asserts about safety comes from the mock's ground truth in the run folder.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import re
import selectors
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import yaml

from agent.sim import ports as ports_mod
from agent.sim import runreport as rr

REPO = Path(__file__).resolve().parents[2]
RUNNER = Path(__file__).with_name("faults_runner.py")

#: "2026-12-13 18:37:25,874 drone 3 INFO ..." -> local wall time of the line.
_LOG_TIME = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) ")


def log_line_time(line: str) -> float | None:
    """UNIX time of a log line written by `logging` with the default asctime (local time)."""
    m = _LOG_TIME.match(line)
    if m is None:
        return None
    return dt.datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp()


def write_config(tmp_path: Path, drones: int, mission_steps: list[dict[str, Any]], **mission: Any) -> tuple[Path, Path]:
    """The shipped config with `drones` ids, and a mission file; returns (config, mission)."""
    cfg = yaml.safe_load((REPO / "config" / "swarm.yaml").read_text())
    cfg["swarm"]["ids"] = list(range(1, drones + 1))
    cfg_path = tmp_path / "swarm.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg))
    mis = {"steps": mission_steps, "coordinated_start_timeout_s": 20.0, "on_signal": "land", **mission}
    mis_path = tmp_path / "mission.yaml"
    mis_path.write_text(yaml.safe_dump(mis))
    return cfg_path, mis_path


class SwarmRun:
    """One `run_sim` in a subprocess; the test watches its stdout, logs and children."""

    def __init__(self, tmp_path: Path, *, drones: int, config: Path, mission: Path,
                 mock_args: Sequence[str] = (), timeout_s: float = 240.0) -> None:
        self.run_dir = tmp_path / "run"
        self.drones = drones
        self.out_path = tmp_path / "runner.out"
        opts = {
            "drones": drones, "config": str(config), "mission": str(mission), "run_dir": str(self.run_dir),
            "timeout_s": timeout_s, "mock_args": list(mock_args), "landing_timeout_s": 40.0,
        }
        env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1", MAVLINK20="1")
        self._out = open(self.out_path, "wb")
        self.proc = subprocess.Popen([sys.executable, str(RUNNER), json.dumps(opts)], stdout=self._out,
                                     stderr=subprocess.STDOUT, env=env, cwd=str(REPO), start_new_session=True)
        self.t_start = time.time()

    # --- watching -----------------------------------------------------------------------
    def output(self) -> str:
        return self.out_path.read_text(errors="replace")

    def agent_log(self, drone_id: int) -> str:
        p = self.run_dir / "logs" / f"agent-{drone_id}.log"
        return p.read_text(errors="replace") if p.exists() else ""

    def mock_log(self) -> str:
        p = self.run_dir / "logs" / "sitl-mock.log"
        return p.read_text(errors="replace") if p.exists() else ""

    def wait_until(self, pred: Any, timeout_s: float, what: str) -> Any:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            got = pred()
            if got:
                return got
            if self.proc.poll() is not None:
                raise AssertionError(f"the launcher exited (rc {self.proc.returncode}) while waiting for {what}:\n"
                                     + self.output()[-3000:])
            time.sleep(0.1)
        raise AssertionError(f"timed out ({timeout_s:g} s) waiting for {what}:\n" + self.output()[-3000:])

    def wait_output(self, needle: str, timeout_s: float) -> None:
        self.wait_until(lambda: needle in self.output(), timeout_s, repr(needle))

    def wait_step(self, name: str, timeout_s: float) -> None:
        """Until the launcher announces a mission step of this name ("[swarm-sim] step 3/5: hold")."""
        pat = re.compile(r"^\[swarm-sim\] step \d+/\d+: " + re.escape(name) + r"$", re.M)
        self.wait_until(lambda: pat.search(self.output()), timeout_s, f"mission step {name!r}")

    def wait_all_flying(self, timeout_s: float) -> None:
        self.wait_until(lambda: all("phase takeoff -> fly" in self.agent_log(i) for i in range(1, self.drones + 1)),
                        timeout_s, "every agent in phase fly")

    def run_config(self) -> dict[str, Any]:
        path = self.run_dir / "swarm.yaml"
        self.wait_until(path.exists, 60.0, "the generated run config")
        return yaml.safe_load(path.read_text())

    def agent_pid(self, drone_id: int) -> int:
        """The pid of `agent --id N` among the runner's children (not a broad pgrep)."""
        found = []
        for entry in Path("/proc").iterdir():
            if not entry.name.isdigit():
                continue
            try:
                stat = (entry / "stat").read_text()
                ppid = int(stat.rsplit(")", 1)[1].split()[1])
                if ppid != self.proc.pid:
                    continue
                argv = (entry / "cmdline").read_bytes().split(b"\0")
            except (OSError, ValueError, IndexError):
                continue
            if any(b"agent.cli" in a for a in argv) and b"--id" in argv and \
                    argv[argv.index(b"--id") + 1] == str(drone_id).encode():
                found.append(int(entry.name))
        assert len(found) == 1, f"expected one agent --id {drone_id} child of {self.proc.pid}, found {found}"
        return found[0]

    # --- the end ------------------------------------------------------------------------
    def join(self, timeout_s: float) -> dict[str, Any]:
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.stop()
            raise AssertionError(f"the launcher did not finish within {timeout_s:g} s:\n" + self.output()[-3000:])
        finally:
            self._out.close()
        path = self.run_dir / "summary.json"
        assert path.exists(), f"no summary.json (rc {self.proc.returncode}):\n" + self.output()[-3000:]
        return json.loads(path.read_text())

    def stop(self) -> None:
        """Clean up a run that is still going: SIGTERM (the launcher lands and stops its children), then KILL."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5)
        if not self._out.closed:
            self._out.close()

    def truth(self) -> rr.Truth:
        return rr.read_truth_npz(self.run_dir / "truth" / "truth.truth.npz")


def pairwise_min_separation(truth: rr.Truth, ids: Sequence[int], t_from_s: float = -np.inf) -> float:
    """Smallest true 3-D distance between any two of `ids` at truth samples after t_from_s."""
    cols = [truth.ids.index(i) for i in ids]
    sel = truth.times_s >= t_from_s
    p = truth.pos_ned_m[sel][:, cols]
    best = np.inf
    for a in range(len(cols)):
        for b in range(a + 1, len(cols)):
            d = np.linalg.norm(p[:, a] - p[:, b], axis=1)
            d = d[np.isfinite(d)]
            if d.size:
                best = min(best, float(d.min()))
    return best


# ----------------------------------------------------------------------------- UDP link proxy
@dataclass
class _Leg:
    sock: socket.socket
    agent_addr: tuple[str, int] | None = None
    mock_addr: tuple[str, int] | None = None
    down: bool = False
    forwarded: int = 0
    dropped: int = 0


class UdpLinkProxy:
    """A MAVLink UDP relay between sitl-mock vehicle N and agent N, one socket per drone.

    The mock is told to stream to 127.0.0.1:(base+N) (`--remote-port-base base`), where this
    proxy listens; it forwards to the agent's udpin port and sends the agent's replies back to
    the vehicle's own socket. `set_down(N, True)` drops everything on drone N's link, both ways,
    while the other drones' links keep flowing: a link failure of ONE drone, at a moment the test
    chooses (sitl-mock's own --fault-link-drop hits every vehicle at a fixed simulation time).
    """

    def __init__(self, ids: Sequence[int]) -> None:
        self.base, res = ports_mod.reserve_udp_block(len(ids))
        res.release()
        self.legs: dict[int, _Leg] = {}
        self._sel = selectors.DefaultSelector()
        for i in ids:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", self.base + i))
            s.setblocking(False)
            self.legs[i] = _Leg(s)  # agent ports: set_agent_ports() once the launcher has chosen them
            self._sel.register(s, selectors.EVENT_READ, i)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="udp-proxy", daemon=True)
        self._thread.start()

    def set_agent_ports(self, agent_port_of: dict[int, int]) -> None:
        with self._lock:
            for i, port in agent_port_of.items():
                self.legs[i].agent_addr = ("127.0.0.1", port)

    def set_down(self, drone_id: int, down: bool) -> None:
        with self._lock:
            self.legs[drone_id].down = down

    def _run(self) -> None:
        while not self._stop.is_set():
            for key, _ in self._sel.select(timeout=0.1):
                leg = self.legs[key.data]
                while True:
                    try:
                        data, addr = leg.sock.recvfrom(65535)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:
                        break
                    with self._lock:
                        if leg.agent_addr is None:
                            dest = None
                        elif addr == leg.agent_addr:
                            dest = leg.mock_addr
                        else:
                            leg.mock_addr = addr
                            dest = leg.agent_addr
                        down = leg.down
                    if down or dest is None:
                        leg.dropped += 1
                        continue
                    try:
                        leg.sock.sendto(data, dest)
                        leg.forwarded += 1
                    except OSError:
                        leg.dropped += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        for leg in self.legs.values():
            leg.sock.close()
        self._sel.close()
