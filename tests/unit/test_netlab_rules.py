"""The network lab's pure parts: its topology commands, nft/tc rendering, and the figures of its report."""

from __future__ import annotations

import pytest

from agent.sim import netlab
from agent.sim import netlab_report as nr
from agent.sim.netlab_rules import host_table, host_update, medium_rules, tc_argv, tbf_burst_bytes
from agent.sim.netlab_scenario import GROUND, HostNet, Medium


def test_layout_names_addresses_and_tags():
    lay = netlab.LabLayout("swl42", (1, 2, 3), ground_addr_count=2)
    assert lay.namespaces == ("swl42-air", "swl42-g", "swl42-d1", "swl42-d2", "swl42-d3", "swl42-fc")
    assert lay.hosts == (GROUND, 1, 2, 3)
    assert lay.host_addrs(GROUND) == ("10.0.0.1", "10.0.0.2") and lay.host_addrs(3) == ("10.0.1.3",)
    assert lay.fc_url(3) == "udpin:10.201.3.2:14543"
    assert netlab.tag_of("swl42-d3") == ("swl42", 42) and netlab.tag_of("swl42n3-air") == ("swl42n3", 42)
    assert netlab.tag_of("air") is None and netlab.tag_of("swlx-d1") is None
    with pytest.raises(netlab.LabError):
        netlab.LabLayout.new([0, 1])
    a, b = netlab.LabLayout.new([1], pid=7), netlab.LabLayout.new([1], pid=7)
    assert a.tag != b.tag and {netlab.tag_of(a.air_ns)[1], netlab.tag_of(b.air_ns)[1]} == {7}


def test_setup_only_ever_names_the_labs_own_namespaces():
    lay = netlab.LabLayout("swl42", (1, 2))
    batches = netlab.setup_batches(lay)
    assert batches[0] == (None, [f"netns add {ns}" for ns in lay.namespaces])
    assert {ns for ns, _ in batches[1:]} == set(lay.namespaces)
    text = "\n".join(line for _, lines in batches for line in lines)
    # every veth peer is moved into a namespace of this lab; multicast routed on the air interface
    assert text.count("netns swl42-") == len(lay.hosts) + len(lay.drone_ids)
    assert "route add 224.0.0.0/4 dev eth0" in text and "mcast_snooping 0" in text
    assert netlab.ns_argv("swl42-d1", ["agent", "--id", "1"]) == ["ip", "netns", "exec", "swl42-d1", "agent",
                                                                   "--id", "1"]


def test_the_host_table_counts_first_then_drops_dark_partition_loss():
    text = host_table("eth0")
    out = text[text.index("chain out"):text.index("chain in")]
    assert [line.split("counter name ")[1].split()[0] for line in out.splitlines() if "counter name" in line] == [
        "tx", "dark_out", "cut_out"]
    assert "ip daddr @cut ip daddr != @healed" in out and "oifname @dark oifname != @lit" in out
    assert out.index("@cut") < out.index("vmap @loss_out") and "counter tx {}" in text
    assert "chain lost_out { counter name loss_out drop; }" in text


def test_what_must_be_on_time_only_adds_elements_and_the_tidying_follows():
    addrs = {GROUND: ("10.0.0.1", "10.0.0.2"), 1: ("10.0.1.1",), 2: ("10.0.1.2",)}
    clean = HostNet()
    bad = HostNet(20.0, 12.5, True, None, 100.0, frozenset({GROUND, 2}))
    on, tidy = host_update("eth0", clean, bad, addrs)
    assert on.splitlines() == ['add element inet swarmlab dark { "eth0" }',
                               "add element inet swarmlab cut { 10.0.0.1, 10.0.0.2, 10.0.1.2 }",
                               "add element inet swarmlab loss_out { 0-199 : jump lost_out }",
                               "add element inet swarmlab loss_in { 0-124 : jump lost_in }"]
    assert tidy == "" and host_update("eth0", bad, bad, addrs) == ("", "")
    heal = HostNet(20.0, 12.5, False, None, 100.0, frozenset({2}))
    urgent, tidy = host_update("eth0", bad, heal, addrs)
    assert urgent.splitlines() == ['add element inet swarmlab lit { "eth0" }',
                                   "add element inet swarmlab healed { 10.0.0.1, 10.0.0.2 }"]
    assert tidy.splitlines() == ['delete element inet swarmlab dark { "eth0" }',
                                 'delete element inet swarmlab lit { "eth0" }',
                                 "delete element inet swarmlab cut { 10.0.0.1, 10.0.0.2 }",
                                 "delete element inet swarmlab healed { 10.0.0.1, 10.0.0.2 }"]
    more, _ = host_update("eth0", heal, HostNet(40.0, 0.1, False, None, 100.0, frozenset({2})), addrs)
    assert more.splitlines() == ["delete element inet swarmlab loss_out { 0-199 }",
                                 "add element inet swarmlab loss_out { 0-399 : jump lost_out }",
                                 "delete element inet swarmlab loss_in { 0-124 }",
                                 "add element inet swarmlab loss_in { 0 : jump lost_in }"]
    assert not any(line.startswith(("flush", "add rule")) for line in (on + urgent + more).splitlines())


def test_tc_and_medium_commands():
    assert tc_argv("ns", "eth0", HostNet(rate_kbit_s=128.0, queue_ms=100.0)) == [
        "nsenter", "--net=/run/netns/ns", "tc", "qdisc", "replace", "dev", "eth0", "root", "tbf", "rate", "128kbit",
        "burst", "3028", "latency", "100ms"]
    assert tc_argv("ns", "eth0", HostNet())[-4:] == ["del", "dev", "eth0", "root"]
    assert tbf_burst_bytes(10_000) == 25_000
    assert "limit rate over 125000 bytes/second burst 3000 bytes" in medium_rules(Medium(1000.0))
    assert "drop" not in medium_rules(None)


NET_DEV = """Inter-|   Receive                                                |  Transmit
 face |bytes    packets errs drop fifo frame compressed multicast|bytes    packets errs drop fifo colls carrier compressed
    lo:    1000      10    0    0    0     0          0         0     1000      10    0    0    0     0       0          0
  eth0: 5000000    4000    0    0    0     0          0        12  7000000    5000    0    0    0     0       0          0
"""


def test_net_dev_and_rate_windows():
    c = nr.parse_net_dev(NET_DEV)
    assert c["eth0"] == nr.IfaceCounters(5_000_000, 4000, 7_000_000, 5000) and "lo" in c
    # 1000 B/s for 10 s, with a 5000 B burst in the second between 4 and 5 s
    samples = [(float(t), 1000 * t + (5000 if t >= 5 else 0)) for t in range(0, 11)]
    f = nr.rate_figures(samples, 0.0, 10.0)
    assert f["mean_bytes_per_s"] == pytest.approx(1500.0) and f["max_1s_bytes_per_s"] == pytest.approx(6000.0)
    assert f["mean_kbit_s"] == pytest.approx(12.0)
    window = nr.rate_figures(samples, 6.0, 10.0)
    assert window["mean_bytes_per_s"] == pytest.approx(1000.0) and window["seconds"] == 4.0
    assert nr.rate_figures(samples[:1])["mean_bytes_per_s"] is None


LOG = """2026-12-25 03:39:34,817 drone 1 INFO agent.runtime.app: neighbour set [1, 2, 5] (lost []): lambda_2 = 1.382
2026-12-25 03:39:36,920 drone 1 WARNING agent.swarm_bus: drone 2 liveliness token gone: marked lost
2026-12-25 03:39:36,927 drone 1 INFO agent.runtime.app: neighbour set [1, 5] (lost [2]): lambda_2 = 0.382
2026-12-25 03:39:37,000 drone 1 ERROR agent.runtime.app: GRAPH SPLIT: lost neighbours [2, 5], components ((1,), (3, 4)); lambda_2 = 0.000: formation is not certified
2026-12-25 03:39:40,500 drone 1 WARNING agent.runtime.app: neighbour set [1, 2, 5] (lost []): lambda_2 = 1.382
2026-12-25 03:39:41,000 drone 1 INFO agent.runtime.app: neighbour set [1] (lost [2, 5]): lambda_2 = 0.000
"""


def test_neighbour_events_from_an_agents_log():
    from datetime import datetime

    t0 = datetime(2026, 12, 25, 3, 39, 30).timestamp()
    ev = nr.neighbour_events(LOG.splitlines(), t0)
    assert [(e["t_s"], e["neighbour"]) for e in ev["lost"]] == [(6.927, 2), (7.0, 5), (11.0, 2), (11.0, 5)]
    zeros = ev["lambda_2_zero"]
    assert [(z["t_s"], z["split"]) for z in zeros] == [(7.0, True), (11.0, False)]
    assert zeros[0]["components"] == "((1,), (3, 4))"
    assert ev["rejoined_s"] == [10.5] and ev["lambda_2_zero_at_end"] is True
    # what happens after the flight (the shutdown: every neighbour goes) is not a flight event
    upto = nr.neighbour_events(LOG.splitlines(), t0, until_s=10.9)
    assert len(upto["lost"]) == 2 and upto["lambda_2_zero_at_end"] is False


def test_age_and_bus_figures_from_loop_stats_take_what_is_there():
    raw = {"neighbour_age_p99_ms": 50.0,
           "in_flight": {"neighbour_age_p50_ms": 10.0, "neighbour_age_p99_ms": 40.0},
           "bus_traffic": {"window_s": 10.0, "tx": {"state": {"messages": 500, "bytes": 60000},
                                                    "health": {"messages": 10, "bytes": 1280}},
                           "arrival_age_ms": {"judged": {"n": 9, "p50": 8.0, "p99": 30.0},
                                              "raw": {"n": 9, "p50": 7.5, "p99": 29.0}}}}
    assert nr.age_figures(raw) == {"judged_p50_ms": 10.0, "judged_p99_ms": 40.0, "arrival_judged_p50_ms": 8.0,
                                   "arrival_judged_p99_ms": 30.0, "true_p50_ms": 7.5, "true_p99_ms": 29.0}
    assert nr.bus_tx_figures(raw) == {"state": 6000.0, "health": 128.0}
    assert nr.bus_tx_figures({"ticks": 3}) is None
    assert nr.age_figures({"neighbour_age_p99_ms": 50.0})["judged_p99_ms"] == 50.0
    assert nr.age_figures({})["true_p99_ms"] is None
