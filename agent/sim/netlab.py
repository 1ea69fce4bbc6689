"""The network lab's namespaces: every drone its own host on a shared "air", as in the field.

`swarm-sim --net lab` builds, per run, a set of Linux network namespaces (it needs root):

* `<tag>-air`: the air itself, a bridge `air0` (multicast snooping off, so multicast floods as
  on a radio) with one port per host;
* `<tag>-g`: the ground station, `eth0` on the air at 10.0.0.1/16 (10.0.0.2 too with two
  routers): the coordinator (the launcher's Zenoh side) and the Zenoh router(s) run here;
* `<tag>-dN`: drone N's companion computer, `eth0` on the air at 10.0.1.N/16 and `fc0`, a
  separate clean link to its flight controller (10.201.N.2/24), as a serial cable would be;
* `<tag>-r` (only when a scenario has `rogue:` events): a rogue host, `eth0` on the air at
  ROGUE_ADDR/16 and nothing else, no keys and no certificates (agent.sim.rogue runs there);
* `<tag>-fc`: the flight controllers (one `sitl-mock --count K`), one veth `fcN` per drone at
  10.201.N.1/24, forwarding off: no byte of the swarm bus can take the FC links.

The tag is `swl<pid of the creating process>` (+ `n<k>` for a further lab of the same process),
so two labs can run at once and a crashed run's leftovers can be found (`stale_tags`) and
removed (`swarm-sim --net-cleanup`). Every command names its namespace (`ip -n`, `ip netns
exec`): the root namespace's interfaces and routes are never touched. Addresses are fixed
because each lab's namespaces are private: nobody else can hold a port in them.
"""

from __future__ import annotations

import itertools
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from typing import Iterable, Sequence

PREFIX = "swl"
AIR_IF = "eth0"
FC_IF = "fc0"
BRIDGE = "air0"
AIR_PREFIX_LEN = 16
GROUND_ADDRS = ("10.0.0.1", "10.0.0.2")
#: The rogue host's address on the air (not in any drone's or the ground's range).
ROGUE_ADDR = "10.0.2.66"
#: The flight controllers' ports inside the lab (fixed: the namespaces are private).
MAV_REMOTE_PORT_BASE = 14540
MAV_LOCAL_PORT_BASE = 14580
ZENOH_PORT = 7447
MAX_DRONE_ID = 250
GROUND = "ground"

_TAG_RE = re.compile(rf"^({PREFIX}(\d+)(?:n\d+)?)-")
_counter = itertools.count(1)
_counter_lock = threading.Lock()


class LabError(RuntimeError):
    """The lab cannot be built here, or a command in it failed (the message says which)."""


@dataclass(frozen=True, slots=True)
class LabLayout:
    """Names and addresses of one lab (pure: nothing is created by this class)."""

    tag: str
    drone_ids: tuple[int, ...]
    #: Ground station addresses on the air: one, or two for two routers.
    ground_addr_count: int = 1
    #: A rogue host on the air too (`rogue_ns`, ROGUE_ADDR); it is none of `hosts`: the
    #: scenario's impairments leave it alone.
    rogue: bool = False

    @staticmethod
    def new(drone_ids: Sequence[int], ground_addr_count: int = 1, pid: int | None = None,
            rogue: bool = False) -> "LabLayout":
        ids = tuple(sorted(int(i) for i in drone_ids))
        if not ids or ids[0] < 1 or ids[-1] > MAX_DRONE_ID:
            raise LabError(f"the lab takes drone ids 1..{MAX_DRONE_ID}, got {list(ids)}")
        with _counter_lock:
            n = next(_counter)
        pid = os.getpid() if pid is None else pid
        tag = f"{PREFIX}{pid}" if n == 1 else f"{PREFIX}{pid}n{n}"
        return LabLayout(tag, ids, ground_addr_count, rogue)

    # --- names ---------------------------------------------------------------------------
    @property
    def air_ns(self) -> str:
        return f"{self.tag}-air"

    @property
    def ground_ns(self) -> str:
        return f"{self.tag}-g"

    @property
    def fc_ns(self) -> str:
        return f"{self.tag}-fc"

    @property
    def rogue_ns(self) -> str:
        return f"{self.tag}-r"

    def drone_ns(self, drone_id: int) -> str:
        return f"{self.tag}-d{drone_id}"

    def host_ns(self, host: int | str) -> str:
        return self.ground_ns if host == GROUND else self.drone_ns(int(host))

    @property
    def hosts(self) -> tuple[int | str, ...]:
        """Every host on the air: the ground station and the drones."""
        return (GROUND, *self.drone_ids)

    @property
    def namespaces(self) -> tuple[str, ...]:
        rogue = (self.rogue_ns,) if self.rogue else ()
        return (self.air_ns, self.ground_ns, *(self.drone_ns(i) for i in self.drone_ids), self.fc_ns, *rogue)

    # --- addresses -----------------------------------------------------------------------
    @property
    def ground_addrs(self) -> tuple[str, ...]:
        return GROUND_ADDRS[: self.ground_addr_count]

    def drone_addr(self, drone_id: int) -> str:
        return f"10.0.1.{drone_id}"

    def host_addrs(self, host: int | str) -> tuple[str, ...]:
        return self.ground_addrs if host == GROUND else (self.drone_addr(int(host)),)

    def fc_mock_addr(self, drone_id: int) -> str:
        return f"10.201.{drone_id}.1"

    def fc_drone_addr(self, drone_id: int) -> str:
        return f"10.201.{drone_id}.2"

    def fc_url(self, drone_id: int) -> str:
        """Drone N's agent listens where its vehicle streams (`udpin:`, as in SITL)."""
        return f"udpin:{self.fc_drone_addr(drone_id)}:{MAV_REMOTE_PORT_BASE + drone_id}"


# ----------------------------------------------------------------------------- commands (pure)
def _bridge_port(host: int | str) -> str:
    return "gnd" if host == GROUND else f"d{host}"


def setup_batches(layout: LabLayout) -> list[tuple[str | None, list[str]]]:
    """The `ip -batch` scripts that build the lab, in order: (namespace or None for `ip netns`
    itself, lines). Pure, so the topology can be read and tested without root."""
    out: list[tuple[str | None, list[str]]] = [(None, [f"netns add {ns}" for ns in layout.namespaces])]
    air = [
        "link set dev lo up",
        f"link add name {BRIDGE} type bridge mcast_snooping 0",
        f"link set dev {BRIDGE} up",
    ]
    for h in layout.hosts:
        port = _bridge_port(h)
        air += [
            f"link add name {port} type veth peer name {AIR_IF} netns {layout.host_ns(h)}",
            f"link set dev {port} master {BRIDGE}",
            f"link set dev {port} up",
        ]
    if layout.rogue:
        air += [
            f"link add name rogue type veth peer name {AIR_IF} netns {layout.rogue_ns}",
            f"link set dev rogue master {BRIDGE}",
            "link set dev rogue up",
        ]
    out.append((layout.air_ns, air))
    fc = ["link set dev lo up"]
    for i in layout.drone_ids:
        fc += [
            f"link add name fc{i} type veth peer name {FC_IF} netns {layout.drone_ns(i)}",
            f"addr add {layout.fc_mock_addr(i)}/24 dev fc{i}",
            f"link set dev fc{i} up",
        ]
    out.append((layout.fc_ns, fc))
    for h in layout.hosts:
        lines = ["link set dev lo up"]
        lines += [f"addr add {a}/{AIR_PREFIX_LEN} dev {AIR_IF}" for a in layout.host_addrs(h)]
        lines += [f"link set dev {AIR_IF} up", f"route add 224.0.0.0/4 dev {AIR_IF}"]
        if h != GROUND:
            lines += [f"addr add {layout.fc_drone_addr(int(h))}/24 dev {FC_IF}", f"link set dev {FC_IF} up"]
        out.append((layout.host_ns(h), lines))
    if layout.rogue:
        out.append((layout.rogue_ns, ["link set dev lo up", f"addr add {ROGUE_ADDR}/{AIR_PREFIX_LEN} dev {AIR_IF}",
                                      f"link set dev {AIR_IF} up", f"route add 224.0.0.0/4 dev {AIR_IF}"]))
    return out


def ns_argv(ns: str, argv: Sequence[str]) -> list[str]:
    """Run `argv` inside namespace `ns`. `ip netns exec` execs in place, so the pid the caller
    sees is the program's own (signals, /proc and scheduling reach it); it also mounts the
    namespace's own /sys for the program."""
    return ["ip", "netns", "exec", ns, *argv]


def net_argv(ns: str, argv: Sequence[str]) -> list[str]:
    """Run a network tool (nft, tc) in namespace `ns`: only the network namespace is entered, no
    mount namespace (`ip netns exec` remounts /sys, which took up to a second beside real-time
    agents; `nsenter --net` took milliseconds)."""
    return ["nsenter", f"--net=/run/netns/{ns}", *argv]


# ----------------------------------------------------------------------------- checks
_unavailable: str | None | bool = False  # False: not checked yet
_check_lock = threading.Lock()


def unavailable_reason() -> str | None:
    """Why the lab cannot run on this machine (None: it can). Checked once per process:
    root, `ip`, `nft` and `tc` on PATH, and a namespace with a veth and an nft table can be made."""
    global _unavailable
    with _check_lock:
        if _unavailable is False:
            _unavailable = _check()
        return _unavailable  # type: ignore[return-value]


def _check() -> str | None:
    if not sys.platform.startswith("linux"):
        return "the network lab needs Linux network namespaces"
    if os.geteuid() != 0:
        return "the network lab needs root (it creates network namespaces, veths, nftables rules and tc qdiscs)"
    for tool, pkg in (("ip", "iproute2"), ("nft", "nftables"), ("tc", "iproute2"), ("nsenter", "util-linux")):
        if shutil.which(tool) is None:
            return f"the network lab needs `{tool}` (Debian package {pkg}: apt-get install {pkg})"
    probe = f"{PREFIX}{os.getpid()}n0-probe"  # a lab name: --net-cleanup finds it if we die here
    try:
        _run(["ip", "netns", "add", probe])
        try:
            _run(["ip", "-n", probe, "link", "add", "name", "probe0", "type", "veth", "peer", "name", "probe1"])
            _run(ns_argv(probe, ["nft", "add", "table", "inet", "probe"]))
            _run(net_argv(probe, ["tc", "qdisc", "replace", "dev", "probe0", "root", "tbf", "rate", "128kbit",
                                  "burst", "4kb", "latency", "100ms"]))
        finally:
            subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    except LabError as e:
        return f"cannot build a network namespace with a veth, an nft table and a tbf qdisc here: {e}"
    return None


def _run(argv: Sequence[str], input_text: str | None = None, timeout_s: float = 30.0) -> str:
    try:
        cp = subprocess.run(list(argv), input=input_text, capture_output=True, text=True, timeout=timeout_s)
    except (OSError, subprocess.TimeoutExpired) as e:
        raise LabError(f"{' '.join(argv)}: {e}") from None
    if cp.returncode != 0:
        raise LabError(f"{' '.join(argv)} failed (rc {cp.returncode}): {(cp.stderr or cp.stdout).strip()}")
    return cp.stdout


def run_in(ns: str, argv: Sequence[str], input_text: str | None = None, timeout_s: float = 30.0) -> str:
    """Run a network tool inside namespace `ns` (`net_argv`) and return its stdout; LabError on failure."""
    return _run(net_argv(ns, argv), input_text, timeout_s)


# ----------------------------------------------------------------------------- build and remove
class Lab:
    """One built lab. `Lab.create(layout)` builds it; `remove()` (idempotent) removes every
    namespace it made, ending whatever still runs inside them first."""

    def __init__(self, layout: LabLayout) -> None:
        self.layout = layout
        self._removed = False

    @staticmethod
    def create(layout: LabLayout) -> "Lab":
        reason = unavailable_reason()
        if reason is not None:
            raise LabError(reason)
        existing = set(list_namespaces())
        clash = [ns for ns in layout.namespaces if ns in existing]
        if clash:
            raise LabError(f"namespaces {clash} already exist (a crashed run? swarm-sim --net-cleanup removes them)")
        lab = Lab(layout)
        try:
            for ns, lines in setup_batches(layout):
                argv = ["ip", "-batch", "-"] if ns is None else ["ip", "-n", ns, "-batch", "-"]
                _run(argv, "\n".join(lines) + "\n")
            for ns in layout.namespaces:
                # New namespaces start with forwarding off; say so explicitly: a host must never
                # carry the bus onto the FC links, nor the FC links onto the air.
                run_in(ns, ["sysctl", "-q", "-w", "net.ipv4.ip_forward=0"])
        except BaseException:
            lab.remove()
            raise
        return lab

    def remove(self) -> None:
        if self._removed:
            return
        self._removed = True
        remove_namespaces(self.layout.namespaces)

    def __enter__(self) -> "Lab":
        return self

    def __exit__(self, *exc: object) -> None:
        self.remove()


def list_namespaces() -> list[str]:
    try:
        out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.TimeoutExpired):
        return []
    return [line.split()[0] for line in out.splitlines() if line.strip()]


def _ns_pids(ns: str) -> list[int]:
    try:
        out = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.TimeoutExpired):
        return []
    return [int(x) for x in out.split() if x.isdigit()]


def remove_namespaces(names: Iterable[str], grace_s: float = 3.0) -> list[str]:
    """End every process still inside these namespaces (TERM, then KILL after `grace_s`), then
    delete them. Returns the names removed."""
    names = [n for n in names if n in set(list_namespaces())]
    pids = {p for n in names for p in _ns_pids(n) if p != os.getpid()}
    for p in pids:
        try:
            os.kill(p, signal.SIGTERM)
        except ProcessLookupError:
            pass
    deadline = time.monotonic() + grace_s
    while pids and time.monotonic() < deadline:
        pids = {p for p in pids if _alive(p)}
        time.sleep(0.05)
    for p in pids:
        try:
            os.kill(p, signal.SIGKILL)
        except ProcessLookupError:
            pass
    for n in names:
        subprocess.run(["ip", "netns", "del", n], capture_output=True)
    return names


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # a zombie is not alive
        with open(f"/proc/{pid}/stat", encoding="ascii") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def tag_of(ns: str) -> tuple[str, int] | None:
    """(`swl1234n2`, 1234) for a lab namespace name, None for any other name."""
    m = _TAG_RE.match(ns)
    return (m.group(1), int(m.group(2))) if m else None


def stale_namespaces(names: Iterable[str] | None = None) -> list[str]:
    """Lab namespaces whose creating process is gone (a crashed or killed run)."""
    out = []
    for ns in list_namespaces() if names is None else names:
        t = tag_of(ns)
        if t is not None and not _alive(t[1]):
            out.append(ns)
    return out


def cleanup_stale() -> list[str]:
    """Remove the leftovers of crashed labs (`swarm-sim --net-cleanup`). Labs whose process
    still lives are left alone, so a cleanup never breaks a run in progress."""
    return remove_namespaces(stale_namespaces())
