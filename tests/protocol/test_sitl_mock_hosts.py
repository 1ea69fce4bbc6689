"""`sitl-mock --local-host/--remote-host` with `{id}`: an address per vehicle (a link per
flight controller, as the network lab wires them), here on loopback addresses 127.0.0.N."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.protocol

CMD = [sys.executable, "-m", "sitl_mock"]


def test_each_vehicle_binds_and_streams_on_its_own_host(tmp_path: Path) -> None:
    # vehicle N streams to 127.0.0.(10+N):(B+N); B from a free port of vehicle 1's sink
    sinks = {1: socket.socket(socket.AF_INET, socket.SOCK_DGRAM), 2: socket.socket(socket.AF_INET, socket.SOCK_DGRAM)}
    sinks[1].bind(("127.0.0.11", 0))
    base = sinks[1].getsockname()[1] - 1
    try:
        sinks[2].bind(("127.0.0.12", base + 2))
    except OSError:
        pytest.skip(f"127.0.0.12:{base + 2} is taken")
    for s in sinks.values():
        s.settimeout(10.0)
    ready = tmp_path / "ready.json"
    proc = subprocess.Popen(CMD + ["--count", "2", "--local-host", "127.0.0.{id}", "--local-port-base", "0",
                                   "--remote-host", "127.0.0.1{id}", "--remote-port-base", str(base),
                                   "--ready-file", str(ready)], stderr=subprocess.DEVNULL)
    try:
        end = time.monotonic() + 30
        while not ready.exists() and time.monotonic() < end:
            time.sleep(0.05)
        info = json.loads(ready.read_text())
        hosts = {v["id"]: (v["local_host"], v["remote_host"], v["remote_port"]) for v in info["vehicles"]}
        assert hosts == {1: ("127.0.0.1", "127.0.0.11", base + 1), 2: ("127.0.0.2", "127.0.0.12", base + 2)}
        for n in (1, 2):
            data, addr = sinks[n].recvfrom(4096)  # its heartbeat stream, from its own address
            assert addr[0] == f"127.0.0.{n}" and data[:1] in (b"\xfd", b"\xfe")
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=20)
        for s in sinks.values():
            s.close()


def test_a_host_template_with_another_field_is_refused() -> None:
    out = subprocess.run(CMD + ["--id", "1", "--local-host", "10.0.{n}.1"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "only {id} may be substituted" in out.stderr
