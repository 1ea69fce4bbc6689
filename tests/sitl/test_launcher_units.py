"""Unit tests of the swarm-sim launcher's pieces: ports, process cleanup, summary computation.

Fast (seconds), no agents, no mock: real sockets and real child processes, synthetic truth.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from agent.sim import ports
from agent.sim.processes import Supervisor


# --- ports -------------------------------------------------------------------------------
def test_reserved_tcp_ports_are_distinct_and_held() -> None:
    with ports.reserve_tcp_ports(6) as res:
        assert len(set(res.tcp)) == 6
        for p in res.tcp:
            assert not ports.is_tcp_port_free(p)  # held: nobody else can bind it
    for p in res.tcp:
        assert ports.is_tcp_port_free(p)  # released


def test_udp_block_is_contiguous_free_and_skips_taken_ports() -> None:
    base, res = ports.reserve_udp_block(5)
    with res:
        assert res.udp == [base + i for i in range(1, 6)]
        assert all(not ports.is_udp_port_free(p) for p in res.udp)
        # While held, a second search must never return an overlapping block.
        base2, res2 = ports.reserve_udp_block(5)
        with res2:
            assert not set(res2.udp) & set(res.udp)
    assert all(ports.is_udp_port_free(p) for p in res.udp)


def test_udp_block_search_avoids_occupied_port() -> None:
    import random

    # Occupy the port the first candidate would use; the search must move on.
    rng_probe = random.Random(42)
    eph_low, _ = ports.ephemeral_range()
    base_probe, res = ports.reserve_udp_block(3, rng=rng_probe)
    res.release()
    blocker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        blocker.bind(("127.0.0.1", base_probe + 2))
    except OSError:
        pytest.skip("probe port got taken by someone else meanwhile")
    try:
        base, res = ports.reserve_udp_block(3, rng=random.Random(42))
        with res:
            assert base != base_probe
            assert base_probe + 2 not in res.udp
            assert all(p < eph_low or p > ports.ephemeral_range()[1] for p in res.udp)
    finally:
        blocker.close()


def test_udp_block_exhaustion_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    def always_taken(kind: int, port: int, host: str = "127.0.0.1") -> socket.socket:
        raise OSError(98, "Address already in use")

    monkeypatch.setattr(ports, "_bind", always_taken)
    with pytest.raises(ports.PortAllocationError, match="no block of 4"):
        ports.reserve_udp_block(4, attempts=5)


# --- processes ---------------------------------------------------------------------------
def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie still answers kill(0); treat it as dead.
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def _wait_dead(pid: int, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not _pid_alive(pid):
            return True
        time.sleep(0.05)
    return not _pid_alive(pid)


def test_stop_sigterm_then_sigkill_and_log_captured(tmp_path: Path) -> None:
    stubborn = textwrap.dedent(
        """
        import signal, sys, time
        signal.signal(signal.SIGTERM, lambda *a: print("ignoring TERM", flush=True))
        print("ready", flush=True)
        while True:
            time.sleep(0.1)
        """
    )
    polite = "import time\nprint('hello', flush=True)\ntime.sleep(60)\n"
    with Supervisor() as sup:
        a = sup.start("stubborn", [sys.executable, "-c", stubborn], log_path=tmp_path / "stubborn.log")
        b = sup.start("polite", [sys.executable, "-c", polite], log_path=tmp_path / "polite.log")
        deadline = time.monotonic() + 10
        while "ready" not in a.log_tail() and time.monotonic() < deadline:
            time.sleep(0.05)
        t0 = time.monotonic()
        rcs = sup.stop_many([a, b], timeout_s=0.5)
        elapsed = time.monotonic() - t0
    assert rcs["polite"] == -signal.SIGTERM
    assert rcs["stubborn"] == -signal.SIGKILL
    assert 0.4 < elapsed < 5.0
    assert "ignoring TERM" in (tmp_path / "stubborn.log").read_text()
    assert "hello" in (tmp_path / "polite.log").read_text()


def test_grandchildren_are_stopped_with_their_group(tmp_path: Path) -> None:
    pidfile = tmp_path / "grandchild.pid"
    code = textwrap.dedent(
        f"""
        import subprocess, sys, time
        p = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
        open({str(pidfile)!r}, "w").write(str(p.pid))
        time.sleep(60)
        """
    )
    with Supervisor() as sup:
        sup.start("parent", [sys.executable, "-c", code])
        deadline = time.monotonic() + 10
        while not (pidfile.exists() and pidfile.read_text()) and time.monotonic() < deadline:
            time.sleep(0.05)
        grandchild = int(pidfile.read_text())
        assert _pid_alive(grandchild)
    assert _wait_dead(grandchild, 5.0)


@pytest.mark.parametrize("ignore_term", [False, True])
def test_no_orphans_when_launcher_is_sigkilled(tmp_path: Path, ignore_term: bool) -> None:
    """A launcher killed by SIGKILL leaves nothing behind (PDEATHSIG + watchdog)."""
    pidfile = tmp_path / "children.json"
    child_code = (
        "import signal, time\n"
        + ("signal.signal(signal.SIGTERM, signal.SIG_IGN)\n" if ignore_term else "")
        + "time.sleep(120)\n"
    )
    launcher = textwrap.dedent(
        f"""
        import json, sys, time
        from agent.sim.processes import Supervisor
        sup = Supervisor(watchdog_grace_s=0.5)
        kids = [sup.start(f"c{{i}}", [sys.executable, "-c", {child_code!r}]) for i in range(3)]
        json.dump({{"kids": [k.pid for k in kids], "watchdog": sup.watchdog_pid}}, open({str(pidfile)!r}, "w"))
        time.sleep(120)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", launcher], cwd=Path(__file__).resolve().parents[2])
    try:
        deadline = time.monotonic() + 15
        while not pidfile.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.3)  # let the json land and the children start
        info = json.loads(pidfile.read_text())
        assert all(_pid_alive(p) for p in info["kids"])
        proc.kill()
        proc.wait()
        for p in info["kids"]:
            assert _wait_dead(p, 8.0), f"orphan {p} survived the launcher"
        assert _wait_dead(info["watchdog"], 8.0)
    finally:
        if proc.poll() is None:
            proc.kill()
