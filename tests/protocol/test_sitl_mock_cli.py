"""The `sitl-mock` command line as a real process: --help, argument errors, the ready file,
ground truth on SIGUSR1 and at SIGTERM, clean exit, the default port convention."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mavclient import MavClient

pytestmark = pytest.mark.protocol

CMD = [sys.executable, "-m", "sitl_mock"]


def _wait_file(path: Path, timeout_s: float = 30.0) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if path.exists() and path.stat().st_size > 0:
            return
        time.sleep(0.05)
    raise TimeoutError(f"{path} not written")


def test_help_documents_every_option():
    out = subprocess.run(CMD + ["--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0
    for option in ("--id", "--count", "--profile", "--speedup", "--home", "--world", "--remote-port-base",
                   "--remote-host", "--local-port-base", "--truth-out", "--startup-delay-s", "--fault-link-drop",
                   "--fault-latency-ms", "--fault-loss-up", "--fault-loss-down", "--fault-gps-glitch",
                   "--fault-battery", "--seed", "--ready-file", "--signing-key-file", "--param", "--stream-rate"):
        assert option in out.stdout, option


@pytest.mark.parametrize("args, message", [
    (["--id", "0"], "--id must be 1..255"),
    ([], "give --id N"),
    (["--id", "1", "--home", "47,8"], "--home"),
    (["--id", "1", "--home", "47,8,3e6"], "origin.alt_m"),  # int32 mm altitudes could not carry it
    (["--id", "1", "--fault-gps-glitch", "1:5:0,0,-3e6"], "offset_ned_m"),
    (["--id", "1", "--param", "NOPE=1"], "no such parameter"),
    (["--id", "1", "--param", "COM_OF_LOSS_T=-5"], "outside"),
    (["--id", "1", "--fault-loss-up", "1.5"], "loss_up"),
    (["--id", "1", "--fault-link-drop", "x"], "--fault-link-drop"),
    (["--id", "1", "--world", "/nonexistent.yaml"], "cannot read"),
    (["--count", "3", "--fault-battery", "5@9"], "not running"),
])
def test_bad_arguments_exit_2_with_a_reason(args, message):
    out = subprocess.run(CMD + args, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert message in out.stderr


def test_ready_file_truth_on_sigusr1_and_sigterm(tmp_path: Path):
    ready = tmp_path / "ready.json"
    prefix = tmp_path / "truth" / "run"
    proc = subprocess.Popen(CMD + ["--count", "2", "--speedup", "4", "--startup-delay-s", "0.5",
                                   "--local-port-base", "0", "--remote-port-base", "0", "--ready-file", str(ready),
                                   "--truth-out", str(prefix)], stderr=subprocess.PIPE, text=True)
    try:
        _wait_file(ready)
        info = json.loads(ready.read_text())
        assert info["pid"] == proc.pid and [v["id"] for v in info["vehicles"]] == [1, 2]
        ports = {v["id"]: v["local_port"] for v in info["vehicles"]}
        c = MavClient(target=("127.0.0.1", ports[2]))
        c.heartbeat()
        assert c.heartbeat_from(2, 5.0).get_srcSystem() == 2
        c.close()
        os.kill(proc.pid, signal.SIGUSR1)
        _wait_file(Path(str(prefix) + ".summary.json"))
        time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err[-2000:]
    summary = json.loads(Path(str(prefix) + ".summary.json").read_text())
    assert summary["ids"] == [1, 2] and summary["collision_count"] == 0
    assert summary["min_separation_m"] == pytest.approx(3.0, abs=0.01)  # the default grid
    truth = np.load(str(prefix) + ".truth.npz")
    assert truth["pos_ned_m"].shape[1:] == (2, 3) and len(truth["times_s"]) > 10
    assert "stopped:" in err


def test_default_port_convention(tmp_path: Path):
    """Vehicle N binds 127.0.0.1:(L+N) and streams to 127.0.0.1:(B+N); here B and L are picked free."""
    listen = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listen.bind(("127.0.0.1", 0))
    listen.settimeout(20.0)
    remote_port = listen.getsockname()[1]
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    local_port = probe.getsockname()[1]
    probe.close()
    ready = tmp_path / "ready.json"
    proc = subprocess.Popen(CMD + ["--id", "3", "--remote-port-base", str(remote_port - 3),
                                   "--local-port-base", str(local_port - 3), "--ready-file", str(ready)],
                            stderr=subprocess.DEVNULL)
    try:
        data, addr = listen.recvfrom(4096)
        assert addr == ("127.0.0.1", local_port)  # sent from its own bound port
        assert data[0] == 0xFD and data[5] == 3  # MAVLink 2, system id 3
        _wait_file(ready)
        assert json.loads(ready.read_text())["vehicles"][0]["local_port"] == local_port
    finally:
        proc.terminate()
        proc.wait(20)
        listen.close()
    assert proc.returncode == 0


def test_world_file_places_vehicles_and_schedules_faults(tmp_path: Path):
    from mavclient import Mock

    from agent.geo import GeoPoint, geodetic_to_ned

    world = tmp_path / "world.yaml"
    world.write_text(
        "origin: {lat_deg: 47.0, lon_deg: 8.0, alt_m: 400.0}\n"
        "vehicles:\n"
        "  - {id: 4, north_m: 10.0, east_m: -5.0}\n"
        "  - id: 7\n"
        "    north_m: -20.0\n"
        "    east_m: 30.0\n"
        "    faults: [{kind: gps_glitch, at_s: 1.0, duration_s: 100.0, offset_ned_m: [0.0, 8.0, 0.0]}]\n"
    )
    origin = GeoPoint(47.0, 8.0, 400.0)
    with Mock("--world", str(world), "--speedup", "2", "--startup-delay-s", "0.2", "--remote-port-base", "0",
              "--local-port-base", "0", "--log-level", "WARNING") as mock:
        assert sorted(mock.bg.ports) == [4, 7]
        for vid, (n, e) in ((4, (10.0, -5.0)), (7, (-20.0, 38.0))):
            c = mock.client(vid)
            c.wait(lambda m: m.get_type() == "GLOBAL_POSITION_INT" and m.time_boot_ms > 1500, 10.0)
            gp = c.wait("GLOBAL_POSITION_INT", 2.0)
            ned = geodetic_to_ned(origin, GeoPoint(gp.lat * 1e-7, gp.lon * 1e-7, gp.alt / 1000.0))
            assert ned[0] == pytest.approx(n, abs=0.05) and ned[1] == pytest.approx(e, abs=0.05)  # 7: glitched
            c.close()
        truth = mock.call(lambda: mock.server.world.vehicles[7].pos_ned_m)
        assert truth[1] == pytest.approx(30.0, abs=0.01)  # the truth did not move
