"""The swarm over a real network: the network lab's scenarios, judged on ground truth.

Each scenario is one `swarm-sim --net lab` flight (every drone its own network namespace on a
shared air, its FC on a clean link, the coordinator on a ground host; needs root) with a
scenario of impairments (agent.sim.netlab_scenario). Per scenario it prints one JSON line:
true min separation and collisions, neighbour age p50/p99 (as the agents judged it, and as it
truly was where the agents report that), bytes on air per drone (per host, and per message
kind), neighbour-lost and lambda_2 = 0 events, mission done and its duration, and the machine's
load. `--out FILE` writes them all with the commit and date.

    python bench/network.py --list
    python bench/network.py --only clean,loss20,rate128 --drones 5
    python bench/network.py --zenoh radio --rate-hz 50 --only clean,loss20,ten_50hz
    python bench/network.py --baseline --out bench/results/network-baseline-DATE-COMMIT.json

The machine is shared and slow: 5 agents at 100 Hz use most of both cores. Scenarios run one at
a time; the load average before and after each is in its line.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from agent.sim.runreport import json_clean  # noqa: E402

SHORT = REPO / "config" / "netlab" / "short-move.yaml"
DEMO = REPO / "config" / "missions" / "default.yaml"  # the config's own mission


@dataclass(frozen=True)
class Case:
    name: str
    events: tuple[dict[str, Any], ...] = ()
    zenoh: str = "peer"
    drones: int | None = None  # None: --drones
    rate_hz: float | None = None
    mission: Path | None = None  # None: --mission
    note: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


ALL = "all"


def _loss(pct: float) -> dict[str, Any]:
    return {"at": "launch", "loss": {"hosts": ALL, "pct": pct}}


def _rate(kbit: float) -> dict[str, Any]:
    return {"at": "launch", "rate": {"hosts": ALL, "kbit_s": kbit}}


CASES: tuple[Case, ...] = (
    Case("clean", note="no impairment"),
    Case("loss10", (_loss(10),), note="10 % loss each way on every host"),
    Case("loss20", (_loss(20),), note="20 % each way (about 36 % end to end)"),
    Case("loss40", (_loss(40),), note="40 % each way"),
    Case("rate256", (_rate(256),), note="every host's radio capped at 256 kbit/s"),
    Case("rate128", (_rate(128),), note="every host at 128 kbit/s"),
    Case("rate64", (_rate(64),), note="every host at 64 kbit/s (below the need of the peer mode's TCP mesh)"),
    Case("rate24", (_rate(24),), note="every host at 24 kbit/s, below the need of the radio mode's 25 Hz states"),
    Case("partition_at25", ({"at_s": 25, "for_s": 15, "partition": [[1, 2], [3, 4, 5]]},),
         note="{1,2} | {3,4,5} for 15 s from 25 s after the mission starts (the user's)"),
    Case("partition_2_3_move", ({"step": "move", "after_s": 2, "for_s": 15, "partition": [[1, 2], [3, 4, 5]]},),
         note="{1,2} | {3,4,5} for 15 s, 2 s into the move"),
    Case("partition_2_3_form", ({"step": "form", "nth": 2, "for_s": 15, "partition": [[1, 2], [3, 4, 5]]},),
         note="{1,2} | {3,4,5} for 15 s from the start of the formation change"),
    Case("partition_1_4_move", ({"step": "move", "after_s": 2, "for_s": 15, "partition": [[1], [2, 3, 4, 5]]},),
         note="{1} | {2,3,4,5} for 15 s, 2 s into the move"),
    Case("dark3_move", ({"step": "move", "after_s": 2, "for_s": 10, "dark": {"hosts": [3]}},),
         note="drone 3's radio silent for 10 s during the move (its agent alive), then back"),
    Case("medium1m", ({"at": "launch", "medium": {"kbit_s": 1000}},), note="the shared medium capped at 1 Mbit/s"),
    Case("client", zenoh="client", note="client mode through one router (mTLS), router alive"),
    Case("client_router_dies", ({"at_s": 25, "kill_router": 1},), zenoh="client",
         note="client mode, the router killed 25 s after the mission starts"),
    Case("two_routers_one_dies", ({"at_s": 25, "kill_router": 1},), zenoh="client2",
         note="two routers, router 1 killed 25 s after the mission starts"),
    Case("ten_50hz", drones=10, rate_hz=50, note="10 drones at control.rate_hz 50, no impairment"),
    Case("ten_50hz_rate128", (_rate(128),), drones=10, rate_hz=50, note="10 drones at 50 Hz, every host 128 kbit/s"),
)
#: The "before" measurements the issue asks for, on the code as it was.
BASELINE = ("clean", "loss20", "rate128", "partition_at25", "client_router_dies")


def _loadavg() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def _commit() -> str:
    try:
        return subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, timeout=10).stdout.strip()
    except OSError:
        return "unknown"


def run_case(case: Case, args: argparse.Namespace, work: Path) -> dict[str, Any]:
    from agent.sim.launcher import SimOptions, run_sim

    run_dir = work / case.name
    run_dir.mkdir(parents=True, exist_ok=True)
    scen = run_dir.parent / f"{case.name}.scenario.yaml"
    scen.write_text(yaml.safe_dump({"name": case.name, "events": list(case.events)}, sort_keys=False))
    config = args.config
    rate_hz = case.rate_hz or args.rate_hz
    zenoh = args.zenoh if (args.zenoh and case.zenoh == "peer") else case.zenoh
    if rate_hz is not None:
        cfg = yaml.safe_load(Path(config).read_text())
        cfg.setdefault("control", {})["rate_hz"] = rate_hz
        config = run_dir.parent / f"{case.name}.swarm.yaml"
        config.write_text(yaml.safe_dump(cfg, sort_keys=False))
    load_before = _loadavg()
    t = time.monotonic()
    summary = run_sim(SimOptions(
        drones=case.drones or args.drones, mission=case.mission or args.mission, config=Path(config).resolve(),
        headless=True, run_dir=run_dir / "run", timeout_s=args.timeout_s, coordinator=not args.no_coordinator,
        net="lab", net_zenoh=zenoh, net_scenario=scen,
    ))
    wall = time.monotonic() - t
    n = summary.network or {}
    per_drone = {i: (n.get("air") or {}).get(str(i), {}) for i in range(1, summary.drones + 1)}
    kinds = n.get("bus_tx_bytes_per_s_by_kind") or None
    return json_clean({
        "scenario": case.name,
        "note": case.note,
        "drones": summary.drones,
        "zenoh": zenoh,
        "rate_hz": rate_hz,
        "coordinator": not args.no_coordinator,
        "events": (n.get("scenario") or {}).get("events"),
        "ok": summary.ok,
        "mission_completed": summary.mission_completed,
        "mission_duration_s": n.get("mission_duration_s"),
        "min_separation_m": summary.min_separation_m,
        "min_separation_pair": summary.min_separation_pair,
        "min_separation_time_s": summary.min_separation_time_s,
        "separation_violations": summary.separation_violations,
        "collisions": summary.collisions,
        "all_landed": summary.all_landed,
        "neighbour_age_p50_ms": n.get("neighbour_age_p50_ms"),
        "neighbour_age_p99_ms": n.get("neighbour_age_p99_ms"),
        "tx_kbit_s_per_drone": n.get("tx_kbit_s_per_drone"),
        "tx_kbit_s_ground": ((n.get("air") or {}).get("ground") or {}).get("tx", {}).get("mean_kbit_s"),
        "tx_kbit_s_by_drone": {str(i): {"mean": a.get("tx", {}).get("mean_kbit_s"),
                                        "max_1s": a.get("tx", {}).get("max_1s_kbit_s"),
                                        "offered": a.get("offered_kbit_s")} for i, a in per_drone.items()},
        "air_total_tx_kbit_s": n.get("air_total_tx_kbit_s"),
        "bus_tx_bytes_per_s_by_kind": kinds,
        "ground_rx_payload_bytes_per_s_by_kind": n.get("ground_rx_payload_bytes_per_s_by_kind"),
        "neighbour_lost_events": n.get("neighbour_lost_events"),
        "lambda_2_zero_events": n.get("lambda_2_zero_events"),
        "graph_split_events": n.get("graph_split_events"),
        "silence_events": n.get("silence_events"),
        "radio_degraded_events": n.get("radio_degraded_events"),
        "applied": n.get("applied"),
        "max_deadline_miss_ratio": summary.max_deadline_miss_ratio,
        "mock_realtime_factor": summary.mock_realtime_factor,
        "failure_reasons": list(summary.failure_reasons),
        "notes": list(summary.notes),
        "wall_s": wall,
        "loadavg_before": load_before,
        "loadavg_after": _loadavg(),
        "run_dir": summary.run_dir,
    })


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--list", action="store_true", help="list the scenarios and exit")
    p.add_argument("--only", default="", help="comma-separated scenario names (default: all)")
    p.add_argument("--baseline", action="store_true", help=f"the baseline set: {', '.join(BASELINE)}")
    p.add_argument("--drones", type=int, default=5)
    p.add_argument("--mission", type=Path, default=DEMO, help="mission file (default: the config's own mission)")
    p.add_argument("--short", action="store_true", help=f"fly {SHORT.relative_to(REPO)} instead")
    p.add_argument("--config", type=Path, default=REPO / "config" / "swarm.yaml")
    p.add_argument("--zenoh", choices=("peer", "radio"), default=None,
                   help="the peer-mode scenarios' Zenoh (swarm-sim --net-zenoh; default peer); the client "
                        "scenarios keep theirs")
    p.add_argument("--rate-hz", type=float, default=None,
                   help="control.rate_hz of the scenarios that do not set their own (default: the config's)")
    p.add_argument("--no-coordinator", action="store_true", help="the agents fly the config mission alone")
    p.add_argument("--timeout-s", type=float, default=420.0)
    p.add_argument("--work", type=Path, help="keep the run folders here (default: a temporary folder)")
    p.add_argument("--out", type=Path, help="also write every result (with commit, date, machine) to this file")
    a = p.parse_args(argv)
    if a.list:
        for c in CASES:
            print(f"{c.name:24s} {c.zenoh:8s} {c.note}")
        return 0
    if a.short:
        a.mission = SHORT
    names = [x.strip() for x in a.only.split(",") if x.strip()] or (list(BASELINE) if a.baseline else
                                                                   [c.name for c in CASES])
    by_name = {c.name: c for c in CASES}
    unknown = [x for x in names if x not in by_name]
    if unknown:
        p.error(f"unknown scenarios {unknown}; --list shows them")
    work = a.work or Path(tempfile.mkdtemp(prefix="bench-network-"))
    results = []
    for name in names:
        r = run_case(by_name[name], a, work)
        results.append(r)
        print(json.dumps(r), flush=True)
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps({
            "bench": "bench/network.py", "commit": _commit(), "date": dt.date.today().isoformat(),
            "argv": sys.argv[1:], "mission": str(a.mission.relative_to(REPO) if a.mission.is_relative_to(REPO)
                                                  else a.mission),
            "cpus": os.cpu_count(), "results": results,
        }, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
