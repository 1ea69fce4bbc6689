"""The traffic battery of issue 10 (dense swaps, crossings, goal shuffles), printing ONE JSON object.

Each scenario flies N real `Agent` tick paths (plan -> MPC on OSQP -> CBF filter -> send ->
publish) on the mock's multirotor model in virtual time (agent.sim.virtual: 50 Hz telemetry, the
wire format over a 5 ms bus, health at 1 Hz, the coordinator's reference at 10 Hz), formation
coupling off, each drone to its own goal; scenarios and scoring are in agent.sim.traffic (its
docstring defines every figure). Deterministic: the same code gives the same JSON (seeded
shuffles; OSQP's wall-clock time limit lifted, so only its iteration cap ends a solve early).

Usage: ``python bench/traffic.py [--scenario NAME_GLOB[,GLOB...]] [--quick] [--jobs 2] [--out FILE]
[--list] [--deadline-factor F] [--perturb K [--jitter-m M]] [--note TEXT]``. Scenarios run in
parallel processes (`--jobs`, default 2), the longest first. ``--quick``: the pytest subset's four
scenarios. ``--perturb K`` also flies K copies of each scenario with every start moved by up to
``--jitter-m`` (0.1 m; ``agent.sim.traffic.perturbed``), named ``<name>~p<k>``, and adds
``summary.pass_rates``: per scenario, the share of its K + 1 runs that passed and their mean arrived
share. The battery is chaotic, so a change is better judged on these than on one run each.

Per scenario: ``min_separation_m`` (true, over every pair, every control tick),
``samples_below_safety`` (ticks with some pair below `safety.safety_distance_m`),
``arrived_share`` / ``arrived_at_s`` (within 0.3 m of the goal, and staying, by the deadline
``deadline_s`` = 20 s + 2 x longest straight trip / cruise speed, cruise = max_speed_xy for held
goals, the line speed for line goals), ``path_ratio`` (path flown to first arrival over the
straight line; median, max), ``jam_episodes`` (start, end, duration, how it ended),
``last_arrival_s``, ``sources`` (agent output sources), ``not_arrived`` (where the drones that did
not arrive ended, and their nearest neighbours), ``wall_s`` / ``cpu_s``. ``summary``: passed /
total, pass = every drone that is not lost within 0.3 m of its goal by T and zero samples below the
safety distance, and one line per scenario.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy: tiny matrices, threads only add jitter

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from agent.sim import traffic  # noqa: E402
from agent.sim.runreport import json_clean  # noqa: E402

QUICK = ("headon_pair_held", "circle_4_held", "cross_2x3_held", "shuffle_8_s0_held")


def _env() -> dict[str, Any]:
    la = os.getloadavg()
    return {"load_avg_1_5_15": [round(x, 2) for x in la], "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def _git_rev() -> dict[str, Any] | None:
    root = Path(traffic.REPO)
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    if rev.returncode != 0:
        return None
    return {"commit": rev.stdout.strip(), "modified": [line[3:] for line in dirty.stdout.splitlines()]}


def _run_one(args: tuple[str, int, float, float]) -> dict[str, Any]:
    base, copy, jitter_m, factor = args
    sc = next(s for s in traffic.battery() if s.name == base)
    name = sc.name
    try:
        if copy:
            sc = traffic.perturbed(sc, copy, jitter_m)
            name = sc.name
        return traffic.run(sc, deadline_factor=factor)
    except Exception as exc:  # noqa: BLE001 - one broken scenario must not lose the others
        return {"name": name, "error": f"{type(exc).__name__}: {exc}", "pass": False}


def _cost(sc: traffic.Scenario) -> float:
    """Rough CPU cost for ordering (agent ticks ~ drones x deadline)."""
    cfg = traffic.scenario_config(sc)
    return sc.n * traffic.deadline_s(sc, cfg)


def table_line(r: dict[str, Any]) -> dict[str, Any]:
    if "error" in r:
        return {"name": r["name"], "error": r["error"], "pass": False}
    return {"name": r["name"], "drones": r["drones"], "arrived_share": r["arrived_share"],
            "min_separation_m": r["min_separation_m"], "samples_below_safety": r["samples_below_safety"],
            "jam_episodes": r["jam_episode_count"], "jams_unresolved": r["jams_unresolved"],
            "path_ratio_median": r["path_ratio"]["median"], "path_ratio_max": r["path_ratio"]["max"],
            "last_arrival_s": r["last_arrival_s"], "deadline_s": r["deadline_s"], "pass": r["pass"]}


def _pass_rates(names: dict[str, list[str]], results: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per scenario, over the original and its perturbed copies: the share that passed, the mean arrived share."""
    out = {}
    for base, runs in names.items():
        rs = [results[n] for n in runs]
        shares = [r["arrived_share"] for r in rs if "arrived_share" in r]
        out[base] = {"runs": len(rs), "pass_rate": round(sum(1 for r in rs if r.get("pass")) / len(rs), 3),
                     "arrived_share_mean": round(sum(shares) / len(shares), 3) if shares else None}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=None, help="name glob(s), comma-separated (default: all)")
    ap.add_argument("--quick", action="store_true", help=f"only {', '.join(QUICK)}")
    ap.add_argument("--jobs", type=int, default=2, help="parallel processes (default 2)")
    ap.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    ap.add_argument("--list", action="store_true", help="list the scenario names and exit")
    ap.add_argument("--deadline-factor", type=float, default=1.0,
                    help="fly to this many times the deadline T (pass is still judged at T; default 1)")
    ap.add_argument("--perturb", type=int, default=0,
                    help="also fly this many perturbed copies of each scenario (default 0)")
    ap.add_argument("--jitter-m", type=float, default=traffic.PERTURB_JITTER_M,
                    help=f"how far a perturbed copy moves each start (default {traffic.PERTURB_JITTER_M} m)")
    ap.add_argument("--note", default="", help="free text recorded in the JSON")
    a = ap.parse_args(argv)
    scenarios = traffic.battery()
    if a.quick:
        scenarios = [s for s in scenarios if s.name in QUICK]
    scenarios = traffic.select(scenarios, a.scenario)
    if a.list:
        for s in scenarios:
            print(s.name)
        return 0
    if not scenarios:
        ap.error(f"no scenario matches {a.scenario!r} (see --list)")
    if a.jobs < 1:
        ap.error("--jobs must be >= 1")
    if a.deadline_factor < 1.0:
        ap.error("--deadline-factor must be >= 1")
    if a.perturb < 0:
        ap.error("--perturb must be >= 0")
    if not (a.jitter_m > 0.0 and a.jitter_m < traffic.MIN_SPACING_M / 4):
        ap.error(f"--jitter-m must be in (0, {traffic.MIN_SPACING_M / 4}) m")
    order = sorted(scenarios, key=_cost, reverse=True)
    env = {"nproc": os.cpu_count(), "python": platform.python_version(), "machine": platform.machine(),
           "jobs": a.jobs, "start": _env(), "code": _git_rev()}
    wall0 = time.perf_counter()
    results: dict[str, dict[str, Any]] = {}
    copies = range(a.perturb + 1)
    work = [(s.name, k, a.jitter_m, a.deadline_factor) for s in order for k in copies]
    if a.jobs == 1 or len(work) == 1:
        done = map(_run_one, work)
        pool = None
    else:
        pool = multiprocessing.get_context("fork").Pool(min(a.jobs, len(work)), maxtasksperchild=1)
        done = pool.imap_unordered(_run_one, work)
    try:
        for r in done:
            results[r["name"]] = r
            line = table_line(r)
            print(f"[{time.perf_counter() - wall0:7.1f} s] {json.dumps(line)}", file=sys.stderr, flush=True)
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    wall = time.perf_counter() - wall0
    env["end"] = _env()
    names = {s.name: [s.name] + [f"{s.name}~p{k}" for k in copies if k] for s in scenarios}
    ordered = {n: results[n] for s in scenarios for n in names[s.name]}
    lines = [table_line(r) for r in ordered.values()]
    passed = sum(1 for r in ordered.values() if r.get("pass"))
    cfg0 = traffic.scenario_config(scenarios[0])
    out = {
        "bench": "traffic", "date": time.strftime("%Y-%m-%d"), "note": a.note, "env": env,
        "wall_s": round(wall, 1), "cpu_s_sum": round(sum(r.get("cpu_s", 0.0) for r in ordered.values()), 1),
        "deadline_factor": a.deadline_factor,
        "setup": {
            "config": "config/swarm.yaml as shipped, except: swarm.ids 1..N; graph.kind path (unused); formation "
                      "shape points = the starts; mission [takeoff]; logging.mcap off",
            "control_rate_hz": float(cfg0.control.rate_hz),
            "control_rate_note": "every scenario at the shipped control.rate_hz (no lower rate used)",
            "coupling": "off: every agent's graph_neighbours emptied after construction (agent.sim.virtual."
                        "decouple_formation), so no formation offsets and every drone heard is an avoidance-only "
                        "neighbour (formation_neighbour=False); the config cannot express it (an edgeless graph "
                        "is refused by the loader)",
            "goals": "a coordinator ReferenceMsg, shape points (one NED offset per drone), through the wire and "
                     "Coordination.update at 10 Hz; held: once at t=0; line: republished every 0.1 s with each "
                     "slot moved toward its goal at the line speed (a held point stepping forward; the reference "
                     "has one centre velocity, so per-slot motion cannot be expressed)",
            "solver": "OSQP's wall-clock time limit lifted (virtual time: deterministic); control.mpc_max_iter "
                      f"{cfg0.control.mpc_max_iter} kept",
            "physics": "sitl_mock.vehicle.Vehicle (default params) at 200 Hz; telemetry 50 Hz; bus delay 5 ms; "
                       "state published at rate_hz / publish_divisor",
            "lost_drone": "its agent stops ticking; its vehicle is sent zero velocity at that moment; its liveliness "
                          "token goes zenoh.lease_s later (hung) or at once (crashed); it is excluded from arrival",
            "cruise_speed": "held goals: control.max_speed_xy_m_s; line goals: the line speed",
            "arrive_m": traffic.ARRIVE_M,
            "jam": f"farther than {traffic.JAM_AWAY_M} m from the goal and the distance to it not {traffic.JAM_PROGRESS_M} m "
                   f"smaller than {traffic.JAM_WINDOW_S} s before, the goal still all that window; sampled every "
                   f"{traffic.SAMPLE_PERIOD_S} s; an episode starts at the first such sample (the stall began "
                   f"{traffic.JAM_WINDOW_S} s earlier), episodes less than {traffic.JAM_MERGE_S} s apart merge",
            "early_stop": f"a run stops once every judged drone has been within {traffic.ARRIVE_M} m of its goal and "
                          f"slower than {traffic.SETTLE_SPEED_M_S} m/s for {traffic.SETTLE_S} s",
        },
        "summary": {"passed": passed, "total": len(ordered), "failed": [n for n, r in ordered.items() if not r.get("pass")],
                    "table": lines, **({"pass_rates": _pass_rates(names, ordered)} if a.perturb else {})},
        "perturb": {"copies": a.perturb, "jitter_m": a.jitter_m} if a.perturb else None,
        "scenarios": ordered,
    }
    text = json.dumps(json_clean(out), indent=2, allow_nan=False, default=str)
    if a.out is not None:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
