"""The network lab's state as nftables and tc commands (pure: text and argv, nothing run).

What this kernel offers (no netem, prio, gact or police): nftables for loss (`numgen random`),
partitions and dark hosts (drops by address or interface), tc tbf for a host's egress cap.
The shared medium is an nft `limit` on the air bridge's prerouting hook: every frame any host
puts on the air passes it once (a multicast too, before it is flooded), over the rate it is
lost, as on a saturated channel.

Each host gets one table `inet swarmlab` with named counters, created once (`host_table`);
every change replaces the rules of its two chains in one nft transaction (`host_rules`), so
a host never runs half a change and the counters (what it offered, what each kind of drop
took) survive every change.
"""

from __future__ import annotations

from typing import Sequence

from agent.sim.netlab_scenario import Host, HostNet, Medium

TABLE = "swarmlab"
COUNTERS = ("tx", "rx", "dark_out", "dark_in", "cut_out", "cut_in", "loss_out", "loss_in")
#: Loss resolution: numgen over 0..LOSS_SCALE-1.
LOSS_SCALE = 1000


def host_table(iface: str) -> str:
    """The table a host starts with: counters, two empty chains (policy accept)."""
    counters = "\n".join(f"  counter {c} {{}}" for c in COUNTERS)
    return (
        f"table inet {TABLE} {{\n{counters}\n"
        "  chain out { type filter hook output priority 0; policy accept; }\n"
        "  chain in { type filter hook input priority 0; policy accept; }\n"
        "}\n"
        + host_rules(iface, HostNet(), {})
    )


def host_rules(iface: str, net: HostNet, addrs: dict[Host, Sequence[str]]) -> str:
    """One nft transaction that makes the host's chains say `net`. `addrs`: every host's
    air addresses (to cut a partition by address). Order: count what is offered, then drop
    (dark, then partition, then random loss), so each counter says what its rule took."""
    out = [f'oifname "{iface}" counter name tx']
    inn = [f'iifname "{iface}" counter name rx']
    if net.dark:
        out.append(f'oifname "{iface}" counter name dark_out drop')
        inn.append(f'iifname "{iface}" counter name dark_in drop')
    cut = sorted({a for h in net.cut_from for a in addrs.get(h, ())})
    if cut:
        s = "{ " + ", ".join(cut) + " }"
        out.append(f'oifname "{iface}" ip daddr {s} counter name cut_out drop')
        inn.append(f'iifname "{iface}" ip saddr {s} counter name cut_in drop')
    if net.loss_out_pct > 0:
        out.append(f'oifname "{iface}" numgen random mod {LOSS_SCALE} < {_threshold(net.loss_out_pct)} '
                   "counter name loss_out drop")
    if net.loss_in_pct > 0:
        inn.append(f'iifname "{iface}" numgen random mod {LOSS_SCALE} < {_threshold(net.loss_in_pct)} '
                   "counter name loss_in drop")
    lines = [f"flush chain inet {TABLE} out", f"flush chain inet {TABLE} in"]
    lines += [f"add rule inet {TABLE} out {r}" for r in out]
    lines += [f"add rule inet {TABLE} in {r}" for r in inn]
    return "\n".join(lines) + "\n"


def _threshold(pct: float) -> int:
    return max(0, min(LOSS_SCALE, int(round(pct / 100.0 * LOSS_SCALE))))


def tbf_burst_bytes(kbit_s: float) -> int:
    """Bucket size: two full frames (so any frame can pass), or 20 ms at the rate if more."""
    return max(3028, int(kbit_s * 1000.0 / 8.0 * 0.02))


def tc_argv(ns: str, iface: str, net: HostNet) -> list[str]:
    """The tc command that sets the host's egress cap (or removes it: the default qdisc)."""
    if net.rate_kbit_s is None:
        return ["tc", "-n", ns, "qdisc", "del", "dev", iface, "root"]
    return ["tc", "-n", ns, "qdisc", "replace", "dev", iface, "root", "tbf",
            "rate", f"{net.rate_kbit_s:g}kbit", "burst", str(tbf_burst_bytes(net.rate_kbit_s)),
            "latency", f"{net.queue_ms:g}ms"]


def medium_table() -> str:
    return (
        f"table bridge {TABLE} {{\n  counter medium_pass {{}}\n  counter medium_drop {{}}\n"
        "  chain pre { type filter hook prerouting priority 0; policy accept; }\n}\n"
        + medium_rules(None)
    )


def medium_rules(medium: Medium | None) -> str:
    lines = [f"flush chain bridge {TABLE} pre"]
    if medium is not None:
        rate_bytes = max(1, int(round(medium.kbit_s * 1000.0 / 8.0)))
        lines.append(f"add rule bridge {TABLE} pre limit rate over {rate_bytes} bytes/second burst "
                     f"{medium.burst_bytes} bytes counter name medium_drop drop")
    lines.append(f"add rule bridge {TABLE} pre counter name medium_pass")
    return "\n".join(lines) + "\n"
