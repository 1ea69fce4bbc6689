"""The summary's `network` section: what each host put on the air, what the lab did to the
network, and what the agents saw of it (pure: text and numbers in, figures out).

* Bytes on air per host: the interface counters of the host's air interface (`/proc/<pid>/net/dev`
  of a process in the host's namespace), sampled about once a second; the mean over the
  mission and the busiest 1 s window. `tx` is what left the host (after the sender-side drops
  and the rate cap); `offered` (the host's nft `tx` counter) is what its stack tried to send.
* Per message kind: what each drone's bus says it published (`bus_tx` in its loop_stats.json,
  when the agent reports it), and the payload the ground station received per drone and kind.
* Neighbour events from the agents' logs: a neighbour lost (a graph neighbour leaving the live
  set), a graph split (lambda_2 = 0), and the times they happened.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from datetime import datetime
from typing import Any, Iterable, Mapping, Sequence

import numpy as np


@dataclass(frozen=True, slots=True)
class IfaceCounters:
    rx_bytes: int
    rx_packets: int
    tx_bytes: int
    tx_packets: int


def parse_net_dev(text: str) -> dict[str, IfaceCounters]:
    """`/proc/net/dev` -> interface -> counters."""
    out: dict[str, IfaceCounters] = {}
    for line in text.splitlines()[2:]:
        if ":" not in line:
            continue
        name, _, rest = line.partition(":")
        f = rest.split()
        if len(f) < 16:
            continue
        out[name.strip()] = IfaceCounters(int(f[0]), int(f[1]), int(f[8]), int(f[9]))
    return out


def rate_figures(samples: Sequence[tuple[float, int]], t_from: float | None = None,
                 t_to: float | None = None, window_s: float = 1.0) -> dict[str, float | None]:
    """From (time s, cumulative bytes) samples: the mean rate over [t_from, t_to] and the
    highest rate over any window of about `window_s` between consecutive-ish samples (bytes/s
    and kbit/s)."""
    pts = sorted((t, b) for t, b in samples if (t_from is None or t >= t_from) and (t_to is None or t <= t_to))
    if len(pts) < 2 or pts[-1][0] <= pts[0][0]:
        return {"mean_bytes_per_s": None, "max_1s_bytes_per_s": None, "mean_kbit_s": None, "max_1s_kbit_s": None,
                "bytes": None, "seconds": None}
    t = np.array([p[0] for p in pts])
    b = np.array([p[1] for p in pts], dtype=float)
    mean = float((b[-1] - b[0]) / (t[-1] - t[0]))
    best = 0.0
    j = 0
    for i in range(len(t)):
        while j < len(t) and t[j] - t[i] < window_s * 0.9:
            j += 1
        if j >= len(t):
            break
        best = max(best, float((b[j] - b[i]) / (t[j] - t[i])))
    best = max(best, mean)
    return {"mean_bytes_per_s": mean, "max_1s_bytes_per_s": best, "mean_kbit_s": mean * 8 / 1000,
            "max_1s_kbit_s": best * 8 / 1000, "bytes": float(b[-1] - b[0]), "seconds": float(t[-1] - t[0])}


# ----------------------------------------------------------------------------- agents' logs
_LOG_TIME = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) ")
_SET = re.compile(r"neighbour set \[([\d, ]*)\] \(lost \[([\d, ]*)\]\): lambda_2 = ([-\d.naninf]+)")
_SPLIT = re.compile(r"GRAPH SPLIT: lost neighbours \[([\d, ]*)\], components (.*); lambda_2 = ([-\d.naninf]+)")


def _ids(text: str) -> set[int]:
    return {int(x) for x in text.replace(",", " ").split()}


def _wall(line: str) -> float | None:
    m = _LOG_TIME.match(line)
    if not m:
        return None
    try:
        return datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp()
    except ValueError:
        return None


def _lam(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None


def neighbour_events(lines: Iterable[str], wall_t0: float | None = None, until_s: float | None = None) -> dict[str, Any]:
    """One agent's neighbour changes from its log (its graph certificate's lines): every graph
    neighbour that went from live to lost (`lost`), every episode with lambda_2 = 0 (`lambda_2_zero`:
    the live graph split, or nobody left to be connected to) and when lambda_2 came back
    (`rejoined_s`), and how many of those episodes were a graph split the agent logged as one.
    Times are seconds since `wall_t0`, the run's start on the wall clock (the log's clock); lines
    after `until_s` (the flight's end: the shutdown, where every neighbour goes) are not read."""
    lost_now: set[int] = set()
    zero = False
    lost_events: list[dict[str, Any]] = []
    zeros: list[dict[str, Any]] = []
    rejoined: list[float | None] = []
    for line in lines:
        m = _SET.search(line)
        s = None if m else _SPLIT.search(line)
        if not m and not s:
            continue
        w = _wall(line)
        t = None if w is None or wall_t0 is None else round(w - wall_t0, 3)
        if until_s is not None and t is not None and t > until_s:
            break
        lost = _ids(m.group(2) if m else s.group(1))  # type: ignore[union-attr]
        lam = _lam(m.group(3) if m else s.group(3))  # type: ignore[union-attr]
        for j in sorted(lost - lost_now):
            lost_events.append({"t_s": t, "neighbour": j})
        lost_now = lost
        is_zero = s is not None or (lam is not None and lam <= 1e-9)
        if is_zero and not zero:
            zeros.append({"t_s": t, "lost": sorted(lost), "split": s is not None,
                          **({"components": s.group(2).strip()} if s else {})})
        if zero and not is_zero:
            rejoined.append(t)
        zero = is_zero
    return {"lost": lost_events, "lambda_2_zero": zeros, "rejoined_s": rejoined, "lambda_2_zero_at_end": zero}


# ----------------------------------------------------------------------------- ages and kinds
def age_figures(raw: Mapping[str, Any]) -> dict[str, float | None]:
    """Neighbour ages from one agent's loop_stats: as the agent judged them (its ticks' neighbour
    ages, in flight where it has them) and as they truly were on arrival (receiver now - sender
    stamp: every lab host shares the machine's CLOCK_MONOTONIC), from the bus's
    `bus_traffic.arrival_age_ms` (`judged`, `raw`) where the agent reports it."""
    src = raw.get("in_flight") if isinstance(raw.get("in_flight"), Mapping) else raw
    arrival = (raw.get("bus_traffic") or {}).get("arrival_age_ms") if isinstance(raw.get("bus_traffic"), Mapping) \
        else None
    arrival = arrival if isinstance(arrival, Mapping) else {}

    def num(x: Any) -> float | None:
        return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(float(x)) \
            else None

    def tick(key: str) -> float | None:
        v = num(src.get(key)) if isinstance(src, Mapping) else None
        return v if v is not None else num(raw.get(key))

    def arr(kind: str, q: str) -> float | None:
        row = arrival.get(kind)
        return num(row.get(q)) if isinstance(row, Mapping) else None

    return {
        "judged_p50_ms": tick("neighbour_age_p50_ms"),
        "judged_p99_ms": tick("neighbour_age_p99_ms"),
        "arrival_judged_p50_ms": arr("judged", "p50"),
        "arrival_judged_p99_ms": arr("judged", "p99"),
        "true_p50_ms": arr("raw", "p50"),
        "true_p99_ms": arr("raw", "p99"),
    }


def bus_tx_figures(raw: Mapping[str, Any]) -> dict[str, float] | None:
    """What the agent's bus says it published per message kind, in payload bytes/s (each put
    counted once, before Zenoh copies it to each subscriber and frames it): `bus_traffic.tx`
    ({kind: {messages, bytes}} over `window_s`); None when the agent does not report it."""
    bt = raw.get("bus_traffic")
    if not isinstance(bt, Mapping) or not isinstance(bt.get("tx"), Mapping):
        return None
    window = bt.get("window_s")
    if not isinstance(window, (int, float)) or not window > 0:
        return None
    out = {}
    for k, v in bt["tx"].items():
        b = v.get("bytes") if isinstance(v, Mapping) else None
        if isinstance(b, (int, float)) and math.isfinite(float(b)):
            out[str(k)] = float(b) / float(window)
    return out or None


def percentile(values: Sequence[float], q: float) -> float | None:
    v = [x for x in values if x is not None and math.isfinite(x)]
    return float(np.percentile(v, q)) if v else None
