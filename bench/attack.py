"""A rogue host against a flying swarm (issue 23 items 1-3), judged on ground truth, as JSON.

Each run is one `swarm-sim --net lab` flight (3 drones by default, the demo mission, control.rate_hz
50, `--net-zenoh radio` as deployed on one shared radio, or `--zenoh peer`) with the rogue host of
the lab (agent.sim.rogue) listening during the takeoff and attacking from about the first formation
on (the demo mission flies about 55 s): a baseline without the rogue, then fuzz (100 000 payloads
at 4000/s asked; the report says what it reached), flood (10 000 msg/s on each of a live
neighbour's state key, cmd/reference, cmd/mission and the group), spoof (well-formed states
claiming drone 2's id, 2 m ahead of drone 1, 50/s for 20 s), replay (recorded authentic bytes at
500/s). Per run: min true separation, samples below the safety distance, mission completed, the
worst agent's in-flight deadline misses (and against the baseline), per-agent CPU from /proc over
the attack and before it, and against the baseline run over the same seconds of the mission
(`cpu_points_over_baseline_same_window`: the floor of issue 23 is 3 points of a core), drops by
reason and class, the rogue's sent counts and rate.

    sudo .venv/bin/python bench/attack.py --list
    sudo .venv/bin/python bench/attack.py --short --only baseline,fuzz      # a smoke: 10x smaller
    sudo .venv/bin/python bench/attack.py --out bench/results/attack-DATE-COMMIT.json

Writes bench/results/attack-<date>-<commit>.json by default (`--out` elsewhere, `--no-out` none).
Runs are one at a time; the machine's load average before and after is in each line.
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

DEMO = REPO / "config" / "missions" / "default.yaml"


@dataclass(frozen=True)
class Attack:
    name: str
    rogue: dict[str, Any] | None = None  # the scenario's rogue action; None: no rogue
    for_s: float = 40.0
    note: str = ""
    #: --short divides these by 10
    scale: tuple[str, ...] = ("count",)
    extra: dict[str, Any] = field(default_factory=dict)


ATTACKS: tuple[Attack, ...] = (
    Attack("baseline", None, note="no rogue (the reference for deadline misses and CPU)"),
    Attack("fuzz", {"mode": "fuzz", "listen_s": 6, "count": 100_000, "rate_hz": 4000, "seed": 23}, for_s=40,
           note="100 000 mutations of recorded payloads on every destination"),
    Attack("flood", {"mode": "flood", "listen_s": 6, "rate_hz": 10_000, "targets": [2]}, for_s=20, scale=(),
           note="10 000 msg/s on each of drone 2's state key, cmd/reference, cmd/mission and the group"),
    Attack("spoof", {"mode": "spoof", "listen_s": 6, "count": 1000, "rate_hz": 50, "targets": [2], "ahead_of": 1},
           for_s=25, note="states claiming drone 2 (seq jump / new boot), 2 m ahead of drone 1, 50/s"),
    Attack("replay", {"mode": "replay", "listen_s": 6, "count": 10_000, "rate_hz": 500}, for_s=25,
           note="recorded authentic bytes re-sent where they were heard"),
)


def _loadavg() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def _commit() -> str:
    try:
        return subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, timeout=10).stdout.strip() or "unknown"
    except OSError:
        return "unknown"


def scenario_for(attack: Attack, short: bool) -> dict[str, Any]:
    if attack.rogue is None:
        return {"name": attack.name, "events": []}
    rogue = dict(attack.rogue)
    if short:
        for k in attack.scale:
            if k in rogue:
                rogue[k] = max(1, int(rogue[k]) // 10)
    for_s = attack.for_s / 2 if short else attack.for_s
    # it listens during the takeoff and attacks from about the first formation on
    return {"name": attack.name, "events": [{"step": "takeoff", "for_s": for_s, "rogue": rogue}]}


def run_attack(attack: Attack, a: argparse.Namespace, work: Path) -> dict[str, Any]:
    from agent.sim.launcher import SimOptions, run_sim

    run_dir = work / attack.name
    run_dir.mkdir(parents=True, exist_ok=True)
    scen = run_dir / "scenario.yaml"
    scen.write_text(yaml.safe_dump(scenario_for(attack, a.short), sort_keys=False))
    cfg = yaml.safe_load(Path(a.config).read_text())
    cfg.setdefault("control", {})["rate_hz"] = a.rate_hz
    config = run_dir / "swarm.yaml"
    config.write_text(yaml.safe_dump(cfg, sort_keys=False))
    mission = yaml.safe_load(Path(a.mission).read_text())
    mission.setdefault("step_timeout_s", a.step_timeout_s)
    mission_path = run_dir / "mission.yaml"
    mission_path.write_text(yaml.safe_dump(mission, sort_keys=False))
    load_before = _loadavg()
    t = time.monotonic()
    s = run_sim(SimOptions(drones=a.drones, mission=mission_path, config=config.resolve(), headless=True,
                           run_dir=run_dir / "run", timeout_s=a.timeout_s, net="lab", net_zenoh=a.zenoh,
                           net_scenario=scen))
    wall = time.monotonic() - t
    n = s.network or {}
    ag = n.get("agents") or {}
    agents = ag.get("agents") or {}
    reports = ag.get("reports") or []
    rep = reports[0] if reports else {}
    attack_key = f"attack_{rep['event']}" if "event" in rep else None

    def per_agent(key: str) -> dict[str, Any]:
        return {i: x.get(key) for i, x in agents.items()}

    cpu = {i: {"attack": (x.get("cpu_share_of_core") or {}).get(attack_key) if attack_key else None,
               "before_attack": (x.get("cpu_share_of_core") or {}).get("before_attack"),
               "flight": (x.get("cpu_share_of_core") or {}).get("flight")} for i, x in agents.items()}
    windows = ag.get("attack_windows_s") or {}
    window = windows.get(str(rep["event"])) if "event" in rep else None
    misses = [x.get("in_flight_deadline_miss_ratio") for x in agents.values()
              if isinstance(x.get("in_flight_deadline_miss_ratio"), (int, float))]
    return json_clean({
        "attack": attack.name,
        "note": attack.note,
        "scenario": scenario_for(attack, a.short)["events"],
        "drones": s.drones,
        "zenoh": a.zenoh,
        "rate_hz": a.rate_hz,
        "ok": s.ok,
        "mission_completed": s.mission_completed,
        "all_landed": s.all_landed,
        "min_separation_m": s.min_separation_m,
        "min_separation_pair": s.min_separation_pair,
        "min_separation_time_s": s.min_separation_time_s,
        "safety_distance_m": s.safety_distance_m,
        "separation_violations": s.separation_violations,
        "collisions": s.collisions,
        "crashed": ag.get("crashed"),
        "agents_exited_early": list(s.agents_exited_early),
        "worst_in_flight_deadline_miss_ratio": max(misses) if misses else None,
        "in_flight_deadline_miss_ratio": per_agent("in_flight_deadline_miss_ratio"),
        "in_flight_deadline_misses": per_agent("in_flight_deadline_misses"),
        "cpu_share_of_core": cpu,
        "cpu_mean_attack": _mean([c["attack"] for c in cpu.values()]),
        "cpu_mean_before_attack": _mean([c["before_attack"] for c in cpu.values()]),
        "cpu_mean_flight": _mean([c["flight"] for c in cpu.values()]),
        "attack_window_s": window,
        "_cpu_series": ag.get("cpu_series"),
        "dropped_total": ag.get("dropped_total"),
        "dropped_total_by_class": ag.get("dropped_total_by_class"),
        "dropped_by_agent": per_agent("dropped"),
        "neighbour_lost_events": n.get("neighbour_lost_events"),
        "rogue": {k: rep.get(k) for k in ("action", "sent", "sent_total", "sent_by_kind", "achieved_rate_hz",
                                          "attack_s", "heard", "commands_tagged", "expected_classes",
                                          "send_errors", "seen_replies", "error")} if rep else None,
        "failure_reasons": list(s.failure_reasons),
        "notes": list(s.notes),
        "mock_realtime_factor": s.mock_realtime_factor,
        "wall_s": wall,
        "loadavg_before": load_before,
        "loadavg_after": _loadavg(),
        "run_dir": s.run_dir,
    })


def _cpu_against(base: dict[str, Any], r: dict[str, Any]) -> dict[str, Any]:
    """Each agent's CPU over the attack against the baseline's over the same seconds of the same
    mission (from its start): the attack starts in formation flight, where an agent works
    harder than over the whole flight, so the whole flight's mean is no baseline for it."""
    from agent.sim.netlab_rogue import cpu_share_between

    window, series = r.get("attack_window_s"), base.get("_cpu_series") or {}
    rows = (series.get("from_mission_start") or {}) if window else {}
    points: dict[str, float | None] = {}
    for i, c in (r.get("cpu_share_of_core") or {}).items():
        b = cpu_share_between([tuple(x) for x in rows.get(str(i), [])], window[0], window[1],
                              series.get("ticks_per_s", 100)) if window else None
        points[str(i)] = None if b is None or c.get("attack") is None else 100.0 * (c["attack"] - b)
    vals = [v for v in points.values() if v is not None]
    return {"cpu_points_over_baseline_same_window": points,
            "cpu_points_over_baseline_worst": max(vals) if vals else None}


def _mean(xs: list[Any]) -> float | None:
    v = [float(x) for x in xs if isinstance(x, (int, float))]
    return sum(v) / len(v) if v else None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--list", action="store_true")
    p.add_argument("--only", default="", help="comma-separated attacks (default: all, baseline first)")
    p.add_argument("--short", action="store_true", help="counts / 10 and attacks half as long: a smoke")
    p.add_argument("--drones", type=int, default=3)
    p.add_argument("--mission", type=Path, default=DEMO)
    p.add_argument("--config", type=Path, default=REPO / "config" / "swarm.yaml")
    p.add_argument("--zenoh", choices=("radio", "peer"), default="radio")
    p.add_argument("--rate-hz", type=float, default=50.0)
    p.add_argument("--step-timeout-s", type=float, default=40.0,
                   help="the mission's step_timeout_s where it sets none (a locked-out swarm ends sooner)")
    p.add_argument("--timeout-s", type=float, default=420.0)
    p.add_argument("--work", type=Path, help="keep the run folders here (default: a temporary folder)")
    p.add_argument("--out", type=Path, help="default bench/results/attack-<date>-<commit>.json")
    p.add_argument("--no-out", action="store_true")
    a = p.parse_args(argv)
    if a.list:
        for x in ATTACKS:
            print(f"{x.name:10s} {x.note}")
        return 0
    by_name = {x.name: x for x in ATTACKS}
    names = [x.strip() for x in a.only.split(",") if x.strip()] or [x.name for x in ATTACKS]
    unknown = [x for x in names if x not in by_name]
    if unknown:
        p.error(f"unknown attacks {unknown}; --list shows them")
    work = a.work or Path(tempfile.mkdtemp(prefix="bench-attack-"))
    results = []
    for name in names:
        r = run_attack(by_name[name], a, work)
        results.append(r)
        print(json.dumps({k: v for k, v in r.items() if k != "_cpu_series"}), flush=True)
    base = next((r for r in results if r["attack"] == "baseline"), None)
    if base is not None:
        for r in results:
            b, x = base.get("worst_in_flight_deadline_miss_ratio"), r.get("worst_in_flight_deadline_miss_ratio")
            r["deadline_miss_points_over_baseline"] = None if b is None or x is None else 100.0 * (x - b)
            r.update(_cpu_against(base, r))
    for r in results:
        r.pop("_cpu_series", None)
    if not a.no_out:
        commit = _commit()
        out = a.out or REPO / "bench" / "results" / f"attack-{dt.date.today().isoformat()}-{commit}.json"
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({
            "bench": "bench/attack.py", "commit": commit, "date": dt.date.today().isoformat(),
            "argv": sys.argv[1:] if argv is None else argv, "short": a.short, "cpus": os.cpu_count(),
            "results": results}, indent=1) + "\n")
        print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
