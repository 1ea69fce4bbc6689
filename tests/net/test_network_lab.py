"""The swarm over a real network: every drone its own host (network namespace) on a shared air.

First the lab itself (no flight): hosts see only their own interfaces, the FC links carry
nothing but the FC link, multicast scouting finds peers across the air, and the impairments do
what they say (loss, partition, dark, a rate cap), while the root namespace is never touched.

Then the CI subset of the issue's fault scenarios, each one 5-drone flight of the short mission
(config/netlab/short-move.yaml) at control.rate_hz 50, two labs at once, judged on the mock's
ground truth: no sample below the safety distance, no collision, the mission completes and every
drone lands: 20 % loss each way on every host; every host capped at 128 kbit/s; drones {1, 2}
cut from {3, 4, 5} for 15 s during the move (each drone sees lambda_2 = 0, the swarm rejoins),
these three as deployed on one shared radio (`--net-zenoh radio`);
client mode through two routers with mTLS, router 1 killed in flight. The rest of the
scenarios are in bench/network.py.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml

from agent.sim import netlab
from agent.sim.launcher import SimOptions, run_sim
from agent.sim.netlab_rules import host_table, host_update, tc_argv
from agent.sim.netlab_scenario import GROUND, HostNet

REPO = Path(__file__).resolve().parents[2]
MISSION = REPO / "config" / "netlab" / "short-move.yaml"

pytestmark = [pytest.mark.net]


# ----------------------------------------------------------------------------- the lab itself
def _py(ns: str, code: str, timeout_s: float = 20.0) -> str:
    cp = subprocess.run(netlab.ns_argv(ns, [sys.executable, "-c", code]), capture_output=True, text=True,
                        timeout=timeout_s)
    assert cp.returncode == 0, cp.stderr
    return cp.stdout


UDP_BLAST = """
import socket, sys, time
dst, n = sys.argv[1], int(sys.argv[2])
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
for i in range(n):
    try:
        s.sendto(b"x" * 100, (dst, 9999))
    except OSError:
        pass
    time.sleep(0.0005)
"""

UDP_SINK = """
import socket, sys
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind(("0.0.0.0", 9999)); s.settimeout(1.5)
n = 0
try:
    while True:
        s.recv(2000); n += 1
except socket.timeout:
    print(n)
"""


def _blast(lab: netlab.Lab, src: int | str, dst: int | str, n: int = 1000) -> int:
    """Datagrams host `dst` received of `n` that `src` sent it."""
    lay = lab.layout
    sink = subprocess.Popen(netlab.ns_argv(lay.host_ns(dst), [sys.executable, "-c", UDP_SINK]),
                            stdout=subprocess.PIPE, text=True)
    time.sleep(0.4)
    subprocess.run(netlab.ns_argv(lay.host_ns(src), [sys.executable, "-c", UDP_BLAST, lay.host_addrs(dst)[0],
                                                     str(n)]), check=True, timeout=30)
    out, _ = sink.communicate(timeout=30)
    return int(out.strip() or 0)


_NOW: dict[tuple[str, object], HostNet] = {}


def _nft(lab: netlab.Lab, host: int | str, net: HostNet) -> None:
    lay = lab.layout
    have = _NOW.get((lay.tag, host), HostNet())
    for text in host_update(netlab.AIR_IF, have, net, {h: lay.host_addrs(h) for h in lay.hosts}):
        if text:
            netlab.run_in(lay.host_ns(host), ["nft", "-f", "-"], text)
    _NOW[(lay.tag, host)] = net


def test_the_lab_isolates_hosts_and_impairs_the_air_as_told() -> None:
    root_links = subprocess.run(["ip", "-br", "link"], capture_output=True, text=True).stdout
    root_routes = subprocess.run(["ip", "route"], capture_output=True, text=True).stdout
    lay = netlab.LabLayout.new([1, 2, 3])
    with netlab.Lab.create(lay) as lab:
        # each drone host: loopback, its radio, its FC cable; nothing else
        links = subprocess.run(["ip", "-n", lay.drone_ns(2), "-br", "link"], capture_output=True, text=True).stdout
        assert sorted(line.split()[0].split("@")[0] for line in links.splitlines()) == ["eth0", "fc0", "lo"]
        # the FC cable reaches the own vehicle's side only; the air does not reach the FC side
        reach = ("import socket,sys\nfor a in sys.argv[1:]:\n s=socket.socket(socket.AF_INET,socket.SOCK_DGRAM)\n"
                 " try: s.sendto(b'x',(a,9)); print(a,'ok')\n except OSError as e: print(a,e.errno)\n")
        out = subprocess.run(netlab.ns_argv(lay.drone_ns(2), [sys.executable, "-c", reach, lay.fc_mock_addr(2),
                                                                lay.fc_mock_addr(3)]),
                             capture_output=True, text=True, timeout=20).stdout
        assert f"{lay.fc_mock_addr(2)} ok" in out and f"{lay.fc_mock_addr(3)} 101" in out  # ENETUNREACH
        for ns in lay.namespaces:
            assert netlab.run_in(ns, ["sysctl", "-n", "net.ipv4.ip_forward"]).strip() == "0"
        for h in lay.hosts:
            netlab.run_in(lay.host_ns(h), ["nft", "-f", "-"], host_table(netlab.AIR_IF))
        assert _blast(lab, 1, 2) == 1000  # a clean air loses nothing
        _nft(lab, 1, HostNet(loss_out_pct=30.0))
        got = _blast(lab, 1, 2, 2000)
        assert 1200 < got < 1600, got  # 30 % lost (binomial: 1400 +- 5 sigma)
        _nft(lab, 1, HostNet(cut_from=frozenset({2})))
        _nft(lab, 2, HostNet(cut_from=frozenset({1})))
        assert _blast(lab, 1, 2, 300) == 0 and _blast(lab, 1, 3, 300) == 300  # cut from 2, not from 3
        _nft(lab, 1, HostNet())
        _nft(lab, 2, HostNet())
        assert _blast(lab, 1, 2, 300) == 300  # healed
        _nft(lab, 3, HostNet(dark=True))
        assert _blast(lab, 1, 3, 300) == 0 and _blast(lab, 3, GROUND, 300) == 0
        _nft(lab, 3, HostNet())
        assert _blast(lab, 3, 1, 300) == 300  # back
        # a 64 kbit/s cap: 2000 x 128 B (plus headers) cannot leave in the 1 s the sender takes
        subprocess.run(tc_argv(lay.drone_ns(1), netlab.AIR_IF, HostNet(rate_kbit_s=64.0, queue_ms=100.0)), check=True)
        assert _blast(lab, 1, 2, 2000) < 400
        subprocess.run(tc_argv(lay.drone_ns(1), netlab.AIR_IF, HostNet()), check=True)
        assert _blast(lab, 1, 2, 300) == 300
        # multicast scouting across the air finds a peer (zenoh, as the agents use it)
        peers = _zenoh_scouting_roundtrip(lay)
        assert peers >= 10, peers
    assert not any(ns.startswith(lay.tag + "-") for ns in netlab.list_namespaces())
    assert subprocess.run(["ip", "-br", "link"], capture_output=True, text=True).stdout == root_links
    assert subprocess.run(["ip", "route"], capture_output=True, text=True).stdout == root_routes


ZPEER = """
import json, sys, time, zenoh
addr, role = sys.argv[1], sys.argv[2]
c = zenoh.Config()
for k, v in [("mode", "peer"), ("listen/endpoints", [f"tcp/{addr}:7447"]), ("scouting/multicast/enabled", True),
             ("scouting/multicast/interface", "eth0"), ("connect/endpoints", [])]:
    c.insert_json5(k, json.dumps(v))
s = zenoh.open(c)
if role == "pub":
    p = s.declare_publisher("lab/probe")
    for i in range(80):
        p.put(b"x"); time.sleep(0.05)
else:
    got = []
    s.declare_subscriber("lab/probe", lambda smp: got.append(1))
    time.sleep(4.5)
    print(len(got))
s.close()
"""


def _zenoh_scouting_roundtrip(lay: netlab.LabLayout) -> int:
    sub = subprocess.Popen(netlab.ns_argv(lay.drone_ns(1), [sys.executable, "-c", ZPEER, lay.drone_addr(1), "sub"]),
                           stdout=subprocess.PIPE, text=True)
    pub = subprocess.Popen(netlab.ns_argv(lay.drone_ns(3), [sys.executable, "-c", ZPEER, lay.drone_addr(3), "pub"]))
    try:
        out, _ = sub.communicate(timeout=60)
    finally:
        pub.wait(timeout=60)
    return int(out.strip() or 0)


def test_cleanup_removes_a_dead_runs_namespaces_and_leaves_live_ones() -> None:
    dead = subprocess.Popen(["sleep", "0"])
    dead.wait()
    lay_dead = netlab.LabLayout.new([1], pid=dead.pid)
    lay_live = netlab.LabLayout.new([1])
    for lay in (lay_dead, lay_live):
        subprocess.run(["ip", "netns", "add", lay.air_ns], check=True)
    try:
        removed = netlab.cleanup_stale()
        assert lay_dead.air_ns in removed and lay_live.air_ns not in removed
        assert lay_live.air_ns in netlab.list_namespaces()
    finally:
        netlab.remove_namespaces([lay_dead.air_ns, lay_live.air_ns])


def test_a_bad_scenario_is_named_before_anything_starts(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("events: [{at_s: 5, loss: {hosts: all, pct: 150}}]\n")
    before = set(netlab.list_namespaces())
    proc = subprocess.Popen([sys.executable, "-m", "agent.sim.launcher", "--net", "lab", "--drones", "3",
                             "--net-scenario", str(bad), "--headless", "--run-dir", str(tmp_path / "run")],
                            stderr=subprocess.PIPE, text=True, cwd=REPO)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 2, err
    assert f"{bad}: events[0].loss.pct: must be <= 100 (got 150)" in err
    made = [ns for ns in set(netlab.list_namespaces()) - before if (netlab.tag_of(ns) or ("", 0))[1] == proc.pid]
    assert made == []


# ----------------------------------------------------------------------------- flights
#: The CI flights run two labs at once (each a 5-drone swarm, its mock, its ground host) to keep
#: `make test` under 15 minutes on 2 cores, at control.rate_hz 50: the issue's operating point
#: for a radio (its floors are set at 50 Hz) and half the CPU of the shipped 100 Hz.
RATE_HZ = 50.0
#: The peer-mode flights use the radio deployment (`--net-zenoh radio`: the shipped
#: config/zenoh/field-radio-wlan0.json5, states and health on the multicast state group).
FLIGHTS = {
    "loss20": ([{"at": "launch", "loss": {"hosts": "all", "pct": 20}}], "radio"),
    "rate128": ([{"at": "launch", "rate": {"hosts": "all", "kbit_s": 128}}], "radio"),
    "partition": ([{"step": "move", "after_s": 2, "for_s": 15, "partition": [[1, 2], [3, 4, 5]]}], "radio"),
    "routers": ([{"at_s": 12, "kill_router": 1}], "client2"),
}


def _fly_together(tmp: Path, names: tuple[str, ...]) -> dict[str, object]:
    """Fly these scenarios at once, one lab each; name -> Summary (or the exception it raised)."""
    cfg = yaml.safe_load((REPO / "config" / "swarm.yaml").read_text())
    cfg["control"]["rate_hz"] = RATE_HZ
    config = tmp / "swarm.yaml"
    config.write_text(yaml.safe_dump(cfg))
    out: dict[str, object] = {}

    def fly(name: str) -> None:
        events, zenoh = FLIGHTS[name]
        scen = tmp / f"{name}.yaml"
        scen.write_text(yaml.safe_dump({"name": name, "events": events}))
        try:
            out[name] = run_sim(SimOptions(drones=5, mission=MISSION, config=config, headless=True,
                                           run_dir=tmp / name, timeout_s=300.0, net="lab", net_zenoh=zenoh,
                                           net_scenario=scen))
        except Exception as e:  # reported by the test that asks for this flight
            out[name] = e

    threads = [threading.Thread(target=fly, args=(n,), name=f"lab-{n}") for n in names]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return out


@pytest.fixture(scope="module")
def loss_and_cap(tmp_path_factory):
    return _fly_together(tmp_path_factory.mktemp("lab-a"), ("loss20", "rate128"))


@pytest.fixture(scope="module")
def partition_and_routers(tmp_path_factory):
    return _fly_together(tmp_path_factory.mktemp("lab-b"), ("partition", "routers"))


def _flight(flights: dict[str, object], name: str):
    s = flights[name]
    if isinstance(s, Exception):
        raise s
    n = s.network
    print(json.dumps({k: n.get(k) for k in ("mission_duration_s", "tx_kbit_s_per_drone", "neighbour_lost_events",
                                            "lambda_2_zero_events", "neighbour_age_p99_ms", "applied")}))
    print("min separation", s.min_separation_m, s.min_separation_pair, "run", s.run_dir)
    return s


def _assert_safe_and_done(summary) -> None:
    assert summary.collisions == 0, summary.failure_reasons
    assert summary.separation_violations == 0, (summary.min_separation_m, summary.min_separation_pair,
                                                summary.min_separation_time_s)
    assert summary.min_separation_m is not None and summary.min_separation_m >= summary.safety_distance_m
    assert summary.mission_completed, summary.failure_reasons
    assert summary.all_landed, summary.landed
    assert not any(r.startswith("network lab:") for r in summary.failure_reasons), summary.failure_reasons


@pytest.mark.timeout(600)
def test_twenty_percent_loss_each_way_on_every_host_is_safe_and_completes(loss_and_cap) -> None:
    s = _flight(loss_and_cap, "loss20")
    # within the radio's budget: states on the group, Zenoh's mesh at a 3 s lease (floor: 96 at 10 drones)
    assert s.network["tx_kbit_s_per_drone"]["mean"] < 64.0, s.network["tx_kbit_s_per_drone"]
    # the lab did lose what it was told on every host, both ways
    for h, a in s.network["air"].items():
        drops = a["dropped_packets"]
        assert drops.get("loss_out", 0) > 0 and drops.get("loss_in", 0) > 0, (h, drops)
    _assert_safe_and_done(s)


@pytest.mark.timeout(600)
def test_every_host_capped_at_128_kbit_s_is_safe_and_completes(loss_and_cap) -> None:
    s = _flight(loss_and_cap, "rate128")
    for h, a in s.network["air"].items():  # the cap held: no second carried more than 128 kbit/s + a bucket
        assert a["tx"]["max_1s_kbit_s"] <= 128 * 1.05 + 3028 * 8 / 1000, (h, a["tx"])
    _assert_safe_and_done(s)


@pytest.mark.timeout(600)
def test_a_partition_during_the_move_is_safe_each_side_knows_and_the_swarm_rejoins(partition_and_routers) -> None:
    s = _flight(partition_and_routers, "partition")
    applied = [a for a in s.network["applied"] if not a.get("error")]
    assert [a["revert"] for a in applied] == [False, True]
    # on time (the applier is a real-time thread and only adds set elements); measured with a load
    # average of 96 from other work on the machine: the cut 0.02 s late, the heal 2.1 s
    assert applied[0]["applied_s"] - applied[0]["planned_s"] < 1.0, applied
    assert applied[1]["applied_s"] - applied[1]["planned_s"] < 2.5, applied
    cut, heal = applied[0]["applied_s"], applied[1]["applied_s"]
    assert s.network["air"]["1"]["dropped_packets"].get("cut_in", 0) > 0
    _assert_safe_and_done(s)
    # every drone on each side saw the split (lambda_2 = 0, from the heard reports) during the cut ...
    ev = s.network["neighbour_events"]
    for i in range(1, 6):
        splits = [z for z in ev[str(i)]["lambda_2_zero"] if z["t_s"] is not None and z["split"]
                  and cut - 0.5 <= z["t_s"] <= heal + 1.0]
        assert splits, (i, ev[str(i)])
    # ... and after the heal every drone had its neighbours back (lambda_2 > 0 to the end)
    assert not any(e["lambda_2_zero_at_end"] for e in ev.values())


@pytest.mark.timeout(600)
def test_client_mode_through_two_routers_keeps_flying_when_one_dies(partition_and_routers) -> None:
    s = _flight(partition_and_routers, "routers")
    killed = [a for a in s.network["applied"] if a["action"] == "kill router 1"]
    assert killed and not killed[0].get("error")
    assert s.network["lab"]["routers"] == [1, 2]
    # the routers really carried the swarm: the ground host relayed every drone's messages
    assert s.network["air"]["ground"]["tx"]["mean_kbit_s"] > max(
        s.network["air"][str(i)]["tx"]["mean_kbit_s"] for i in range(1, 6))
    _assert_safe_and_done(s)
