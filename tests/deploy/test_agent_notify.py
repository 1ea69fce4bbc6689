"""The real agent process speaking sd_notify to a real NOTIFY_SOCKET, as systemd would see it.

Shown: READY=1 only once the flight-controller link (a real sitl-mock over UDP, started
later on purpose) and the Zenoh session are up; WATCHDOG=1 keeps arriving while the loop
runs; nothing arrives while the process is stalled (SIGSTOP: what a hung agent looks like
to systemd) and the pings resume after SIGCONT; STOPPING=1 on SIGTERM.
"""

from __future__ import annotations

import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from agent.zenoh_config import free_tcp_port

REPO = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.sitl


def _free_udp_base() -> int:
    """A base B with 127.0.0.1:(B+1) free for UDP right now."""
    for _ in range(200):
        base = random.randrange(20000, 60000)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind(("127.0.0.1", base + 1))
            except OSError:
                continue
        return base
    raise RuntimeError("no free UDP port found")


class NotifyServer:
    """A NOTIFY_SOCKET like systemd's: collects (monotonic time, {key: value}) datagrams."""

    def __init__(self, path: Path) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.2)
        self.messages: list[tuple[float, dict[str, str]]] = []
        self.lock = threading.Lock()
        self._stop = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop:
            try:
                data = self.sock.recv(4096)
            except (socket.timeout, OSError):
                continue
            fields = dict(line.split("=", 1) for line in data.decode().split("\n") if "=" in line)
            with self.lock:
                self.messages.append((time.monotonic(), fields))

    def having(self, key: str, since: float = 0.0) -> list[float]:
        with self.lock:
            return [t for t, f in self.messages if key in f and t >= since]

    def between(self, t0: float, t1: float) -> list[dict[str, str]]:
        with self.lock:
            return [f for t, f in self.messages if t0 <= t <= t1]

    def wait_for(self, key: str, since: float = 0.0, timeout_s: float = 60.0, count: int = 1) -> list[float]:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            got = self.having(key, since)
            if len(got) >= count:
                return got
            time.sleep(0.05)
        return self.having(key, since)

    def close(self) -> None:
        self._stop = True
        self.thread.join(timeout=2)
        self.sock.close()


def _config(tmp: Path, fc_base: int, zenoh_port: int) -> Path:
    cfg = tmp / "swarm.yaml"
    cfg.write_text(f"""
swarm: {{name: notify-test, ids: [1], origin: null}}
graph: {{kind: complete}}
formation: {{shape: line, spacing_m: 4.0, altitude_m: 2.0}}
zenoh: {{mode: peer, listen: ["tcp/127.0.0.1:{zenoh_port}"], multicast_scouting: false}}
fc: {{port_base: {fc_base}}}
mission:
  steps: [{{takeoff: {{}}}}, {{hold: {{duration_s: 120.0}}}}, {{land: {{}}}}]
  coordinated_start_timeout_s: 1.0
logging: {{dir: "{tmp / 'logs'}", mcap: true}}
""")
    return cfg


def test_ready_watchdog_stopping_over_a_real_notify_socket(tmp_path):
    fc_base, mock_base = _free_udp_base(), _free_udp_base()
    cfg = _config(tmp_path, fc_base, free_tcp_port())
    server = NotifyServer(tmp_path / "notify.sock")
    env = {**os.environ, "NOTIFY_SOCKET": str(tmp_path / "notify.sock"), "WATCHDOG_USEC": "2000000"}
    agent_log = open(tmp_path / "agent.log", "w")
    mock_log = open(tmp_path / "mock.log", "w")
    agent = subprocess.Popen([sys.executable, "-m", "agent.cli", "--id", "1", "--config", str(cfg)],
                             env=env, cwd=str(REPO), stdout=subprocess.DEVNULL, stderr=agent_log)
    mock = None
    try:
        # the agent is up and talking, but no autopilot yet: no READY
        assert server.wait_for("STATUS", timeout_s=120), "agent never spoke to NOTIFY_SOCKET"
        time.sleep(3.0)
        assert server.having("READY") == [], "READY=1 before the flight controller was up"
        assert agent.poll() is None
        mock_start = time.monotonic()
        mock = subprocess.Popen([sys.executable, "-m", "sitl_mock.cli", "--id", "1", "--remote-port-base", str(fc_base),
                                 "--local-port-base", str(mock_base)], cwd=str(REPO),
                                stdout=subprocess.DEVNULL, stderr=mock_log)
        ready = server.wait_for("READY", timeout_s=90)
        assert ready and ready[0] > mock_start, "no READY=1 after the autopilot came up"

        # watchdog pings keep coming while the loop runs (about one per second)
        t0 = time.monotonic()
        assert len(server.wait_for("WATCHDOG", since=t0, count=3, timeout_s=20)) >= 3

        # a stalled process sends nothing; after it resumes, the pings come back
        os.kill(agent.pid, signal.SIGSTOP)
        stopped_at = time.monotonic()
        time.sleep(3.0)
        resumed_at = time.monotonic()
        os.kill(agent.pid, signal.SIGCONT)
        assert server.between(stopped_at + 0.2, resumed_at) == []
        assert server.wait_for("WATCHDOG", since=resumed_at, timeout_s=20), "watchdog pings did not resume"

        # SIGTERM: STOPPING=1, then the agent lands and exits
        term_at = time.monotonic()
        agent.send_signal(signal.SIGTERM)
        assert server.wait_for("STOPPING", since=term_at, timeout_s=30), "no STOPPING=1 after SIGTERM"
        agent.wait(timeout=120)
    finally:
        for p in (agent, mock):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait(timeout=10)
        server.close()
        agent_log.close()
        mock_log.close()


def _live_view_sees_drone_1_flying(agent_zenoh_port: int) -> None:
    """`swarmctl view`'s bridge against the flying agent: a Foxglove WebSocket client gets its state."""
    import asyncio

    from fxws_client import collect

    from agent.config import ZenohSection
    from agent.liveview import LiveView
    from agent.zenoh_config import build_zenoh_config

    zcfg = build_zenoh_config(ZenohSection(mode="peer", listen=("tcp/127.0.0.1:0",),
                                           connect=(f"tcp/127.0.0.1:{agent_zenoh_port}",), multicast_scouting=False))
    with LiveView("notify-test", [1], zcfg, port=0, rate_hz=20.0) as view:
        end = time.monotonic() + 60
        while view.source.received == 0 and time.monotonic() < end:  # Zenoh link up (slow under load)
            time.sleep(0.1)
        assert view.source.received > 0, f"live view heard nothing from the agent; drops {dict(view.source.drops)}"
        _, got = asyncio.run(collect(view.port, {"/drone1/state", "/drone1/health"}, seconds=3.0))
    states = [m for m in got["/drone1/state"] if m["alive"]]
    assert len(states) >= 10 and states[-1]["phase"] == "fly" and states[-1]["armed"], got["/drone1/state"][-1:]
    assert states[-1]["pos_ned_m"][2] < -0.5  # airborne (NED: negative down)
    assert got["/drone1/health"], "no 1 Hz health in 3 s"


def test_kill_minus_9_mid_flight_leaves_a_readable_log_and_a_report(tmp_path):
    """The agent's own flight log after a kill -9 in flight: readable to about the last second; `agent report` plots it."""
    from agent.flightlog import list_flight_logs, read_flight_log
    from agent.report import run_report

    fc_base, mock_base, zenoh_port = _free_udp_base(), _free_udp_base(), free_tcp_port()
    cfg = _config(tmp_path, fc_base, zenoh_port)
    server = NotifyServer(tmp_path / "notify.sock")
    env = {**os.environ, "NOTIFY_SOCKET": str(tmp_path / "notify.sock")}
    logs = [open(tmp_path / "mock.log", "w"), open(tmp_path / "agent.log", "w")]
    mock = subprocess.Popen([sys.executable, "-m", "sitl_mock.cli", "--id", "1", "--remote-port-base", str(fc_base),
                             "--local-port-base", str(mock_base)], cwd=str(REPO), stdout=subprocess.DEVNULL, stderr=logs[0])
    agent = subprocess.Popen([sys.executable, "-m", "agent.cli", "--id", "1", "--config", str(cfg)],
                             env=env, cwd=str(REPO), stdout=subprocess.DEVNULL, stderr=logs[1])
    try:
        assert server.wait_for("READY", timeout_s=120), "agent never became ready"
        def airborne() -> bool:
            return any(f.get("STATUS", "").startswith("drone 1: fly")
                       for f in server.between(0, time.monotonic()))

        end = time.monotonic() + 90
        while time.monotonic() < end and not airborne():
            time.sleep(0.2)
        assert airborne() and agent.poll() is None, "the agent never reached the fly phase"
        _live_view_sees_drone_1_flying(zenoh_port)  # some seconds in the air, watched in Foxglove
        killed_ns = time.time_ns()
        os.kill(agent.pid, signal.SIGKILL)
        agent.wait(timeout=10)
    finally:
        for p in (agent, mock):
            if p.poll() is None:
                p.kill()
                p.wait(timeout=10)
        server.close()
        for f in logs:
            f.close()
    (path,) = list_flight_logs(tmp_path / "logs")
    data = read_flight_log(path)
    assert not data.complete
    own = data.topic("/own_state")
    assert len(own) > 100
    lost_s = (killed_ns - own[-1].log_time_ns) / 1e9
    print(f"agent kill -9: {lost_s:.2f} s of flight log lost, {len(own)} states readable")
    assert lost_s <= 2.0, f"lost {lost_s:.2f} s of flight log"  # 1 s flush + scheduling slack under load
    assert {"/command", "/timing", "/events"} <= {m.topic for m in data.messages}
    assert run_report([str(tmp_path / "logs")], tmp_path / "report") == 0
    for name in ("trajectories.png", "loop_timing.png", "filter.png", "summary.txt"):
        assert (tmp_path / "report" / name).stat().st_size > 0
    assert "truncated" in (tmp_path / "report" / "summary.txt").read_text()
