"""agent.mcast_channel on real sockets, inside network namespaces this module makes and removes.

Layout (as in the 2026-12-25 zenoh-air study): netns `<tag>-air` holds bridge br0; netns
`<tag>-h1..h3` each have a veth `eth0` (10.0.0.i/24) whose peer is a br0 port. IPv6 is off in
every namespace, and no 224.0.0.0/4 route is added: the channel names its interface itself. Each
host runs one channel in its own process (tests/net/mcast_host.py, which refuses the root
namespace). Nothing is sent in the root namespace. Needs root, ip, nft, tc and nsenter; skipped
with the reason otherwise.
"""

from __future__ import annotations

import atexit
import json
import os
import re
import select
import shutil
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any, Iterator

import pytest

pytestmark = [pytest.mark.net]

HOST_SCRIPT = Path(__file__).with_name("mcast_host.py")
REPO = Path(__file__).resolve().parents[2]
ROOT_NETNS_INO = os.stat("/proc/self/ns/net").st_ino
PREFIX = "mct"  # namespaces <PREFIX><pid>-...: a leftover of a dead run is removed by the next one
N_HOSTS = 3
STATE_B = 120
#: One state datagram on the wire: payload + UDP 8 + IPv4 20 + Ethernet 14 bytes.
FRAME_B = STATE_B + 8 + 20 + 14


def _unavailable() -> str | None:
    if sys.platform != "linux":
        return "Linux only"
    if os.geteuid() != 0:
        return "needs root (it creates network namespaces)"
    for tool in ("ip", "nft", "tc", "nsenter"):
        if shutil.which(tool) is None:
            return f"needs {tool}"
    return None


def _run(*argv: str, check: bool = True, stdin: str | None = None) -> str:
    cp = subprocess.run(argv, input=stdin, capture_output=True, text=True, timeout=60)
    if check and cp.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)}: {cp.stderr.strip()}")
    return cp.stdout


def _namespaces() -> list[str]:
    return [line.split()[0] for line in _run("ip", "netns", "list").splitlines() if line.strip()]


def _remove(names: list[str]) -> None:
    for ns in names:
        for pid in _run("ip", "netns", "pids", ns, check=False).split():
            try:
                os.kill(int(pid), 9)
            except (ProcessLookupError, ValueError):
                pass
    for ns in names:
        _run("ip", "netns", "del", ns, check=False)


def _remove_stale() -> None:
    stale = []
    for ns in _namespaces():
        m = re.match(rf"^{PREFIX}(\d+)-", ns)
        if m and not Path(f"/proc/{m.group(1)}").exists():
            stale.append(ns)
    _remove(stale)


class Lab:
    """Three hosts on one bridge, each in its own namespace."""

    def __init__(self, tag: str) -> None:
        self.air = f"{tag}-air"
        self.hosts = [f"{tag}-h{i}" for i in range(1, N_HOSTS + 1)]
        self.made: list[str] = []

    def up(self) -> None:
        _run("ip", "netns", "add", self.air)
        self.made.append(self.air)
        self._no_ipv6(self.air)
        _run("ip", "-n", self.air, "link", "add", "br0", "type", "bridge", "mcast_snooping", "0")
        _run("ip", "-n", self.air, "link", "set", "br0", "up")
        for i, ns in enumerate(self.hosts, 1):
            _run("ip", "netns", "add", ns)
            self.made.append(ns)
            self._no_ipv6(ns)
            _run("ip", "-n", ns, "link", "set", "lo", "up")
            self.plug(i)

    def plug(self, i: int) -> None:
        """(Re)create host i's eth0 and its bridge port."""
        ns = self.hosts[i - 1]
        _run("ip", "-n", self.air, "link", "add", f"v{i}", "type", "veth", "peer", "name", "eth0", "netns", ns)
        _run("ip", "-n", self.air, "link", "set", f"v{i}", "master", "br0", "up")
        _run("ip", "-n", ns, "addr", "add", f"10.0.0.{i}/24", "dev", "eth0")
        _run("ip", "-n", ns, "link", "set", "eth0", "up")

    def _no_ipv6(self, ns: str) -> None:
        self.nsexec(ns, "sysctl", "-qw", "net.ipv6.conf.all.disable_ipv6=1", "net.ipv6.conf.default.disable_ipv6=1")

    def nsexec(self, ns: str, *argv: str, stdin: str | None = None, check: bool = True) -> str:
        return _run("nsenter", f"--net=/run/netns/{ns}", *argv, stdin=stdin, check=check)

    def down(self) -> None:
        _remove(list(reversed(self.made)))
        self.made.clear()


class Host:
    """One channel in its own process inside a lab namespace, driven over JSON lines."""

    def __init__(self, lab: Lab, i: int, host_id: int, *extra: str) -> None:
        self.ns, self.host_id = lab.hosts[i - 1], host_id
        argv = ["nsenter", f"--net=/run/netns/{self.ns}", sys.executable, str(HOST_SCRIPT), "--host-id", str(host_id),
                "--root-netns-ino", str(ROOT_NETNS_INO), *extra]
        self.proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=REPO)
        first = self._reply(60.0)
        assert first == {"ready": True}, first

    def _reply(self, timeout_s: float) -> dict[str, Any]:
        assert self.proc.stdout is not None
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout_s)
        assert ready, f"{self.ns} (host {self.host_id}) did not answer within {timeout_s} s"
        line = self.proc.stdout.readline()
        assert line, f"{self.ns} (host {self.host_id}) exited with {self.proc.wait()}"
        return json.loads(line)

    def rpc(self, op: str, timeout_s: float = 60.0, **kw: Any) -> dict[str, Any]:
        assert self.proc.stdin is not None
        self.proc.stdin.write(json.dumps({"op": op, **kw}) + "\n")
        self.proc.stdin.flush()
        return self._reply(timeout_s)

    def send(self, n: int, size: int = STATE_B, rate_hz: float = 0.0) -> dict[str, Any]:
        return self.rpc("send", n=n, size=size, rate_hz=rate_hz)

    def errors(self) -> Counter[str]:
        return Counter(self.rpc("counters")["send_errors"])

    def collect(self, n: int, timeout_s: float = 10.0) -> Counter[tuple[int, int]]:
        """What arrived, once n datagrams have (or the timeout passed), and a little longer, so a
        duplicate would be seen too."""
        got: Counter[tuple[int, int]] = Counter()
        deadline = time.monotonic() + timeout_s
        while sum(got.values()) < n and time.monotonic() < deadline:
            got.update(tuple(x) for x in self.rpc("received")["received"])
            time.sleep(0.05)
        time.sleep(0.3)
        got.update(tuple(x) for x in self.rpc("received")["received"])
        return got

    def quit(self) -> dict[str, Any]:
        try:
            return self.rpc("quit", timeout_s=20.0)
        finally:
            try:
                self.proc.wait(10.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()


def _seqs(host_id: int, reply: dict[str, Any]) -> Counter[tuple[int, int]]:
    first, last = reply["seqs"]
    return Counter((host_id, s) for s in range(first, last + 1))


@pytest.fixture(scope="module")
def lab() -> Iterator[Lab]:
    reason = _unavailable()
    if reason is not None:
        pytest.skip(reason)
    _remove_stale()
    lab = Lab(f"{PREFIX}{os.getpid()}")
    atexit.register(lab.down)  # also on an interrupted run; the next run removes what a kill left
    try:
        lab.up()
        for ns in lab.hosts:
            assert lab.nsexec(ns, "stat", "-L", "-c", "%i", "/proc/self/ns/net").strip() != str(ROOT_NETNS_INO)
        yield lab
    finally:
        lab.down()


@pytest.fixture(scope="module")
def hosts(lab: Lab) -> Iterator[list[Host]]:
    started: list[Host] = []
    try:
        for i in range(1, N_HOSTS + 1):
            started.append(Host(lab, i, host_id=i))
        yield started
        for h in started:
            assert h.quit() == {"closed": True, "thread_alive": False}  # close() joined the receiver
    finally:
        for h in started:
            if h.proc.poll() is None:
                h.proc.kill()


@pytest.fixture(autouse=True)
def _nothing_pending(request: pytest.FixtureRequest) -> None:
    if "hosts" in request.fixturenames:
        for h in request.getfixturevalue("hosts"):
            h.rpc("received")


def _others_got(hosts: list[Host], sender: Host, sent: Counter[tuple[int, int]]) -> None:
    for h in hosts:
        if h is not sender:
            assert h.collect(sum(sent.values())) == sent, f"host {h.host_id} from host {sender.host_id}"


# ----------------------------------------------------------------------------- delivery


def test_each_datagram_reaches_every_other_host_exactly_once_and_never_its_sender(hosts: list[Host]) -> None:
    sent = {h.host_id: _seqs(h.host_id, h.send(100)) for h in hosts}
    assert all(sum(s.values()) == 100 for s in sent.values())
    for h in hosts:
        expected = sum((sent[j] for j in sent if j != h.host_id), Counter())
        assert h.collect(200) == expected, f"host {h.host_id}"  # each once; nothing of its own


def test_loopback_reaches_every_local_member_the_sender_too_and_off_none(lab: Lab, hosts: list[Host]) -> None:
    """A monitor beside the agent on host 1 (SO_REUSEADDR: both get every datagram from elsewhere).
    IP_MULTICAST_LOOP belongs to the sending socket: off (the agent), no local socket hears it; on
    (the monitor), every local member hears it, the sender included."""
    agent, h2, h3 = hosts
    monitor = Host(lab, 1, 11, "--loop")
    try:
        from_h2 = _seqs(2, h2.send(5))
        for h in (agent, monitor, h3):
            assert h.collect(5) == from_h2, f"host {h.host_id}"
        from_agent = _seqs(1, agent.send(5))
        assert h2.collect(5) == from_agent and h3.collect(5) == from_agent
        assert monitor.collect(0) == Counter() and agent.collect(0) == Counter()
        from_monitor = _seqs(11, monitor.send(5))
        for h in (agent, monitor, h2, h3):
            assert h.collect(5) == from_monitor, f"host {h.host_id}"
    finally:
        assert monitor.quit()["closed"]


# ----------------------------------------------------------------------------- send errors it survives


def test_an_nft_drop_in_output_is_eperm_and_sending_resumes_when_it_goes(lab: Lab, hosts: list[Host]) -> None:
    h1 = hosts[0]
    ns = lab.hosts[0]
    lab.nsexec(ns, "nft", "-f", "-", stdin='table inet dark {\n  chain out { type filter hook output priority 0; '
               'policy accept; oifname "eth0" drop; }\n}\n')
    try:
        before = h1.errors()
        r = h1.send(10)
        assert (r["ok"], r["failed"]) == (0, 10)
        assert h1.errors() - before == Counter({"EPERM": 10})
    finally:
        lab.nsexec(ns, "nft", "delete", "table", "inet", "dark")
    r = h1.send(10)
    assert r["ok"] == 10
    _others_got(hosts, h1, _seqs(1, r))


def test_the_link_down_fails_sends_and_both_directions_work_again_when_it_is_up(lab: Lab, hosts: list[Host]) -> None:
    h1, h2 = hosts[0], hosts[1]
    ns = lab.hosts[0]
    lab.nsexec(ns, "ip", "link", "set", "eth0", "down")
    try:
        before = h1.errors()
        r = h1.send(10)
        assert (r["ok"], r["failed"]) == (0, 10)
        new = h1.errors() - before
        assert sum(new.values()) == 10 and set(new) <= {"ENETUNREACH", "ENETDOWN"}, new
    finally:
        lab.nsexec(ns, "ip", "link", "set", "eth0", "up")
    r = h1.send(10)
    assert r["ok"] == 10, r
    _others_got(hosts, h1, _seqs(1, r))
    from_h2 = _seqs(2, h2.send(10))
    assert h1.collect(10) == from_h2  # the membership outlived the link going down


def test_a_recreated_interface_is_joined_again(lab: Lab, hosts: list[Host]) -> None:
    """ENODEV while eth0 is gone; once a new eth0 (a new index) is up, send() joins it again."""
    h1, h2 = hosts[0], hosts[1]
    lab.nsexec(lab.hosts[0], "ip", "link", "del", "eth0")
    try:
        before = h1.errors()
        assert h1.send(5)["failed"] == 5
        assert h1.errors() - before == Counter({"ENODEV": 5})
    finally:
        lab.plug(1)
    deadline = time.monotonic() + 20.0
    probe = h1.send(1)
    while probe["ok"] == 0 and time.monotonic() < deadline:
        time.sleep(0.2)  # the rejoin is tried at most once per REJOIN_PERIOD_S
        probe = h1.send(1)
    assert h1.rpc("counters")["rejoins"] == 1
    r = h1.send(10)
    assert r["ok"] == 10
    _others_got(hosts, h1, _seqs(1, probe) + _seqs(1, r))
    from_h2 = _seqs(2, h2.send(10))
    assert h1.collect(10) == from_h2


def test_a_full_qdisc_is_enobufs_and_sending_resumes(lab: Lab, hosts: list[Host]) -> None:
    h1 = hosts[0]
    ns = lab.hosts[0]
    lab.nsexec(ns, "tc", "qdisc", "replace", "dev", "eth0", "root", "tbf", "rate", "128kbit", "burst", "4kb",
               "limit", "3000")
    try:
        before = h1.errors()
        r = h1.send(200, size=1000)
        new = h1.errors() - before
        assert r["failed"] > 100 and new == Counter({"ENOBUFS": r["failed"]}), (r, new)
    finally:
        lab.nsexec(ns, "tc", "qdisc", "del", "dev", "eth0", "root")
    for h in hosts[1:]:
        h.collect(r["ok"])
    r = h1.send(10)
    assert r["ok"] == 10
    _others_got(hosts, h1, _seqs(1, r))


def test_over_the_mtu_is_emsgsize_and_the_error_queue_does_not_starve_receiving(lab: Lab, hosts: list[Host]) -> None:
    """IP_RECVERR queues each local EMSGSIZE on the socket, charged to its receive buffer: the
    channel drains it, or 2000 of them would leave no room for the datagrams it is there for."""
    h2 = hosts[1]
    big = Host(lab, 1, 21, "--max-datagram", "9000")
    try:
        r = big.send(2000, size=2000)
        assert r["failed"] == 2000
        assert big.errors() == Counter({"EMSGSIZE": 2000})
        from_h2 = _seqs(2, h2.send(100))
        assert big.collect(100) == from_h2
    finally:
        assert big.quit()["closed"]
    hosts[0].rpc("received")


# ----------------------------------------------------------------------------- what goes on the air


def test_egress_is_one_frame_per_send_whatever_the_receivers(hosts: list[Host]) -> None:
    """25 Hz x 120 B for 10 s from host 1, heard by 2 hosts: eth0 sends 250 frames of
    120 + 8 (UDP) + 20 (IPv4) + 14 (Ethernet) bytes, 4050 B/s, not one per receiver."""
    h1 = hosts[0]
    tx0, t0 = h1.rpc("tx"), time.monotonic()
    r = h1.send(250, rate_hz=25.0)
    tx1, t1 = h1.rpc("tx"), time.monotonic()
    assert r["ok"] == 250
    d_bytes, d_frames = tx1["tx_bytes"] - tx0["tx_bytes"], tx1["tx_packets"] - tx0["tx_packets"]
    rate_b_s = d_bytes / r["elapsed_s"] * (249 / 250)  # 250 sends span 249 periods
    print(f"\negress: {d_frames} frames, {d_bytes} B in {t1 - t0:.2f} s ({r['elapsed_s']:.2f} s sending): "
          f"{d_bytes / 250:.1f} B per send, {rate_b_s:.0f} B/s = {rate_b_s * 8 / 1000:.2f} kbit/s "
          f"(expected {FRAME_B} B, {25 * FRAME_B} B/s = {25 * FRAME_B * 8 / 1000:.2f} kbit/s)")
    assert 250 <= d_frames <= 253  # + an IGMP report at most
    assert abs(d_bytes - 250 * FRAME_B) <= 0.02 * 250 * FRAME_B
    assert abs(rate_b_s - 25 * FRAME_B) <= 0.05 * 25 * FRAME_B
    _others_got(hosts, h1, _seqs(1, r))
