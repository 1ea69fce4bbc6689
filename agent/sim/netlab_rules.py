"""The network lab's state as nftables and tc commands (pure: text and argv, nothing run).

What this kernel offers (no netem, prio, gact or police): nftables for loss (`numgen random`),
partitions and dark hosts (drops by address or interface), tc tbf for a host's egress cap.
The shared medium is an nft `limit` on the air bridge's prerouting hook: every frame any host
puts on the air passes it once (a multicast too, before it is flooded), over the rate it is
lost, as on a saturated channel.

Each host gets one table `inet swarmlab`, created once (`host_table`): named counters, and
fixed rules that consult sets and maps: `dark` (the air interface, when the host is dark),
`cut` (addresses it is cut from), `loss_out`/`loss_in` (verdict maps over `numgen random mod
1000`: the interval 0..t-1 drops). A change only adds and deletes elements (`host_update`).
Why: replacing rules makes the kernel wait for the rules in use to be released, and beside a
machine full of real-time agents a commit took 0.7-1.0 s; deleting an element too (up to 1 s),
while adding one took 6 ms. So every change that must be on time is an addition: a cut adds its
addresses to `cut`, a heal adds them to `healed` (the drop rule skips those), going dark adds the
interface to `dark`, lighting up adds it to `lit`; the deletions that tidy up follow in a second
transaction, when nothing waits for them. The counters (what the host offered, what each kind
of drop took) are never reset.
"""

from __future__ import annotations

from typing import Sequence

from agent.sim.netlab_scenario import Host, HostNet, Medium

TABLE = "swarmlab"
COUNTERS = ("tx", "rx", "dark_out", "dark_in", "cut_out", "cut_in", "loss_out", "loss_in")
#: Loss resolution: numgen over 0..LOSS_SCALE-1.
LOSS_SCALE = 1000


def host_table(iface: str) -> str:
    """The table a host starts with: counters, empty sets and maps, the fixed rules. Order in
    each chain: count what is offered, then drop (dark, then partition, then random loss), so
    each counter says what its rule took."""
    counters = "\n".join(f"  counter {c} {{}}" for c in COUNTERS)
    return (
        f"table inet {TABLE} {{\n{counters}\n"
        "  set dark { type ifname; }\n  set lit { type ifname; }\n"
        "  set cut { type ipv4_addr; }\n  set healed { type ipv4_addr; }\n"
        f"  map loss_out {{ typeof numgen random mod {LOSS_SCALE} : verdict; flags interval; }}\n"
        f"  map loss_in {{ typeof numgen random mod {LOSS_SCALE} : verdict; flags interval; }}\n"
        "  chain lost_out { counter name loss_out drop; }\n"
        "  chain lost_in { counter name loss_in drop; }\n"
        "  chain out {\n    type filter hook output priority 0; policy accept;\n"
        f'    oifname "{iface}" counter name tx\n'
        "    oifname @dark oifname != @lit counter name dark_out drop\n"
        f'    oifname "{iface}" ip daddr @cut ip daddr != @healed counter name cut_out drop\n'
        f'    oifname "{iface}" numgen random mod {LOSS_SCALE} vmap @loss_out\n'
        "  }\n"
        "  chain in {\n    type filter hook input priority 0; policy accept;\n"
        f'    iifname "{iface}" counter name rx\n'
        "    iifname @dark iifname != @lit counter name dark_in drop\n"
        f'    iifname "{iface}" ip saddr @cut ip saddr != @healed counter name cut_in drop\n'
        f'    iifname "{iface}" numgen random mod {LOSS_SCALE} vmap @loss_in\n'
        "  }\n}\n"
    )


def host_update(iface: str, have: HostNet, want: HostNet, addrs: dict[Host, Sequence[str]]) -> tuple[str, str]:
    """Two nft transactions that take a host's sets and maps from `have` to `want`: what must
    be on time (only additions, except a change of loss rate), then the tidying deletions
    ("" where there is nothing to do). `addrs`: every host's air addresses (a cut is by address).
    `healed` and `lit` are empty before and after the pair."""
    urgent: list[str] = []
    tidy: list[str] = []
    if want.dark and not have.dark:
        urgent.append(f'add element inet {TABLE} dark {{ "{iface}" }}')
    elif have.dark and not want.dark:
        urgent.append(f'add element inet {TABLE} lit {{ "{iface}" }}')
        tidy += [f'delete element inet {TABLE} dark {{ "{iface}" }}', f'delete element inet {TABLE} lit {{ "{iface}" }}']

    def cut(net: HostNet) -> set[str]:
        return {a for h in net.cut_from for a in addrs.get(h, ())}

    gone, new = sorted(cut(have) - cut(want)), sorted(cut(want) - cut(have))
    if new:
        urgent.append(f"add element inet {TABLE} cut {{ {', '.join(new)} }}")
    if gone:
        g = ", ".join(gone)
        urgent.append(f"add element inet {TABLE} healed {{ {g} }}")
        tidy += [f"delete element inet {TABLE} cut {{ {g} }}", f"delete element inet {TABLE} healed {{ {g} }}"]
    for way, old_pct, new_pct in (("out", have.loss_out_pct, want.loss_out_pct),
                                  ("in", have.loss_in_pct, want.loss_in_pct)):
        t_old, t_new = _threshold(old_pct), _threshold(new_pct)
        if t_old == t_new:
            continue
        if t_old > 0:
            urgent.append(f"delete element inet {TABLE} loss_{way} {{ {_interval(t_old)} }}")
        if t_new > 0:
            urgent.append(f"add element inet {TABLE} loss_{way} {{ {_interval(t_new)} : jump lost_{way} }}")
    return "".join(x + "\n" for x in urgent), "".join(x + "\n" for x in tidy)


def _interval(threshold: int) -> str:
    return "0" if threshold == 1 else f"0-{threshold - 1}"


def _threshold(pct: float) -> int:
    return max(0, min(LOSS_SCALE, int(round(pct / 100.0 * LOSS_SCALE))))


def tbf_burst_bytes(kbit_s: float) -> int:
    """Bucket size: two full frames (so any frame can pass), or 20 ms at the rate if more."""
    return max(3028, int(kbit_s * 1000.0 / 8.0 * 0.02))


def tc_argv(ns: str, iface: str, net: HostNet) -> list[str]:
    """The tc command that sets the host's egress cap (or removes it: the default qdisc), run in
    namespace `ns` with `nsenter --net` (tc -n also remounts /sys: slow on a busy machine)."""
    enter = ["nsenter", f"--net=/run/netns/{ns}"]
    if net.rate_kbit_s is None:
        return [*enter, "tc", "qdisc", "del", "dev", iface, "root"]
    return [*enter, "tc", "qdisc", "replace", "dev", iface, "root", "tbf",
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
