"""Control-loop timing of real agent processes in formation flight; prints ONE JSON object.

    .venv/bin/python bench/loop.py            # 60 s of formation flight per case
    .venv/bin/python bench/loop.py --quick    # 10 s per case (smoke test)
    .venv/bin/python bench/loop.py --cases 1x200 --duration-s 30 --keep runs/bench

Cases (default): one agent at 100 Hz and at 200 Hz against one sitl-mock vehicle, and five
agents at 100 Hz against `sitl-mock --count 5`. Each case is a real `swarm-sim` run
(`agent.sim.launcher.run_sim`: real processes, MAVLink over loopback UDP, Zenoh over loopback
TCP) with the shipped config/swarm.yaml, `control.rate_hz` overridden, and a mission written
into a temp folder: take off, form, hold for the duration, land.

Two views of each agent's loop:
  * "in_flight": the agent's own figures over the ticks that computed a command (phase `fly`:
    forming and holding the formation), so ground time does not dilute them; a skipped slot
    counts in flight when the tick after it is in flight (loop_stats.json "in_flight").
  * "whole_run": the agent's loop_stats.json as written at exit (every tick of the process,
    ground time included; `deadline_miss_ratio` counts skipped ticks as misses).
The age of neighbour data when it is used (p50/p99) is recorded in flight. Floors (issue 4): 200 Hz single agent <= 0.1 % misses over 60 s; five agents
at 100 Hz <= 0.5 % misses (worst agent); judged on the in-flight figures, and reported as they
are, met or not. Measured on a shared machine the numbers are pessimistic: see "env".
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from agent.sim.launcher import SimOptions, SimError, run_sim  # noqa: E402

FLOOR_SINGLE_200_HZ = 0.001
FLOOR_FIVE_100_HZ = 0.005


def _env() -> dict[str, Any]:
    la = os.getloadavg()
    return {"load_avg_1_5_15": [round(x, 2) for x in la], "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def write_case_files(folder: Path, drones: int, rate_hz: float, hold_s: float) -> tuple[Path, Path]:
    """The shipped config with K ids and the rate overridden, and a take-off/form/hold/land mission."""
    cfg = yaml.safe_load((REPO / "config" / "swarm.yaml").read_text())
    cfg["swarm"]["ids"] = list(range(1, drones + 1))
    cfg["control"]["rate_hz"] = rate_hz
    shape = "polygon" if drones >= 3 else "line"
    if drones < 3:
        cfg["formation"]["shape"] = "line"
        cfg["graph"] = {"kind": "complete"}
    mission = {
        "steps": [{"takeoff": {}}, {"form": {"shape": shape, "spacing_m": 4.0}},
                  {"hold": {"duration_s": float(hold_s)}}, {"land": {}}],
        "coordinated_start_timeout_s": 20.0,
        "step_timeout_s": 60.0,
        "on_signal": "land",
    }
    cfg["mission"] = mission  # the config's own mission must fit K drones too
    cfg_path = folder / "swarm.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg))
    mission_path = folder / "mission.yaml"
    mission_path.write_text(yaml.safe_dump(mission))
    return cfg_path, mission_path


def in_flight_figures(stats: dict[str, Any]) -> dict[str, Any]:
    """The agent's own count over its in-flight ticks (loop_stats.json "in_flight"): every tick
    that computed a command, and the slots skipped just before one."""
    fl = stats.get("in_flight") or {}
    if not fl.get("ticks"):
        return {"ticks": 0, "note": "no in-flight ticks in loop_stats.json"}
    return {
        "ticks": fl["ticks"],
        "deadline_misses": fl.get("deadline_misses"),
        "skipped_ticks": fl.get("skipped_ticks"),
        "deadline_miss_ratio": fl.get("deadline_miss_ratio"),
        "lateness_p50_ms": fl.get("lateness_p50_ms"), "lateness_p99_ms": fl.get("lateness_p99_ms"),
        "lateness_max_ms": fl.get("lateness_max_ms"),
        "compute_p50_ms": fl.get("tick_p50_ms"), "compute_p99_ms": fl.get("tick_p99_ms"),
        "compute_max_ms": fl.get("tick_max_ms"),
        "neighbour_age_p50_ms": fl.get("neighbour_age_p50_ms"), "neighbour_age_p99_ms": fl.get("neighbour_age_p99_ms"),
        "holds": fl.get("holds"), "fallbacks": fl.get("fallbacks"),
    }


def whole_run_figures(stats: dict[str, Any]) -> dict[str, Any]:
    keys = ("ticks", "deadline_misses", "skipped_ticks", "deadline_miss_ratio", "tick_p50_ms", "tick_p99_ms",
            "tick_max_ms", "lateness_p50_ms", "lateness_p99_ms", "lateness_max_ms", "neighbour_age_p50_ms",
            "neighbour_age_p99_ms", "holds", "fallbacks")
    out = {k: stats.get(k) for k in keys}
    out["compute_p50_ms"], out["compute_p99_ms"], out["compute_max_ms"] = (
        stats.get("tick_p50_ms"), stats.get("tick_p99_ms"), stats.get("tick_max_ms"))
    return out


def run_case(drones: int, rate_hz: float, hold_s: float, keep: Path | None, realtime: bool = True) -> dict[str, Any]:
    name = f"{drones}x{rate_hz:g}hz"
    folder = Path(tempfile.mkdtemp(prefix=f"bench-loop-{name}-"))
    t0 = time.monotonic()
    env0 = _env()
    try:
        cfg_path, mission_path = write_case_files(folder, drones, rate_hz, hold_s)
        run_dir = folder / "run"
        with contextlib.redirect_stdout(sys.stderr):  # the launcher's progress notes; stdout is the JSON
            summary = run_sim(SimOptions(drones=drones, config=cfg_path, mission=mission_path, headless=True,
                                         run_dir=run_dir, timeout_s=hold_s + 300.0, realtime=realtime))
        agents: dict[str, Any] = {}
        for i in range(1, drones + 1):
            stats_path = run_dir / "agents" / f"agent-{i}" / "loop_stats.json"
            if not stats_path.exists():
                agents[str(i)] = {"error": "no loop_stats.json"}
                continue
            stats = json.loads(stats_path.read_text())
            fl = in_flight_figures(stats)
            if drones == 1:  # no neighbours: LoopStats reports 0.0 for an empty buffer; say "none"
                fl["neighbour_age_p50_ms"] = fl["neighbour_age_p99_ms"] = None
            agents[str(i)] = {"in_flight": fl, "whole_run": whole_run_figures(stats),
                              "late_computes": stats.get("late_computes")}
        flights = [a["in_flight"] for a in agents.values() if a.get("in_flight", {}).get("ticks")]
        ratios = [f["deadline_miss_ratio"] for f in flights if f.get("deadline_miss_ratio") is not None]

        def worst(key: str) -> float | None:
            vals = [f[key] for f in flights if f.get(key) is not None]
            return max(vals) if vals else None

        result = {
            "drones": drones,
            "rate_hz": rate_hz,
            "hold_s": hold_s,
            "wall_s": round(time.monotonic() - t0, 1),
            "mission_ok": summary.ok,
            "scheduling": dict(summary.scheduling),
            "min_separation_m": summary.min_separation_m,
            "worst_in_flight_miss_ratio": max(ratios) if len(ratios) == drones else None,
            "worst_agent_in_flight": {key: worst(key) for key in (
                "lateness_p50_ms", "lateness_p99_ms", "lateness_max_ms", "compute_p50_ms", "compute_p99_ms",
                "compute_max_ms", "neighbour_age_p99_ms")},
            "agents": agents,
            "env_start": env0,
            "env_end": _env(),
        }
        if not summary.ok:
            result["failure_reasons"] = list(summary.failure_reasons)
        return result
    except SimError as e:
        return {"drones": drones, "rate_hz": rate_hz, "error": str(e)}
    finally:
        if keep is not None:
            dest = keep / name
            shutil.rmtree(dest, ignore_errors=True)
            shutil.copytree(folder, dest)
        shutil.rmtree(folder, ignore_errors=True)


def _clean(x: Any) -> Any:
    """NaN/inf -> None (JSON has no NaN); numpy scalars -> Python numbers."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def parse_cases(text: str) -> list[tuple[int, float]]:
    out = []
    for part in text.split(","):
        k, _, hz = part.strip().partition("x")
        out.append((int(k), float(hz)))
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--duration-s", type=float, default=60.0, help="formation hold per case (default 60)")
    p.add_argument("--quick", action="store_true", help="10 s per case (smoke test)")
    p.add_argument("--cases", default="1x100,1x200,5x100", help="DRONESxHZ,... (default 1x100,1x200,5x100)")
    p.add_argument("--keep", type=Path, help="copy every case's run folder here")
    p.add_argument("--no-realtime", action="store_true",
                   help="mock and agents at normal priority (default: swarm-sim's real-time scheduling where allowed)")
    a = p.parse_args(argv)
    hold_s = 10.0 if a.quick else a.duration_s
    env = {"nproc": os.cpu_count(), "python": platform.python_version(), "machine": platform.machine(),
           "start": _env()}
    cases: dict[str, Any] = {}
    for drones, hz in parse_cases(a.cases):
        cases[f"{drones}_agent{'s' if drones > 1 else ''}_{hz:g}hz"] = run_case(drones, hz, hold_s, a.keep, realtime=not a.no_realtime)
    env["end"] = _env()

    floors: dict[str, Any] = {}
    single = next((c for c in cases.values() if c.get("drones") == 1 and c.get("rate_hz") == 200), None)
    if single is not None:
        r = single.get("worst_in_flight_miss_ratio")
        floors["single_agent_200hz_miss_ratio_le_0.001"] = {
            "measured": r, "met": None if r is None else bool(r <= FLOOR_SINGLE_200_HZ),
            "in_flight_ticks": (single.get("agents", {}).get("1", {}).get("in_flight", {}) or {}).get("ticks"),
            "judged_over_60_s": hold_s >= 60.0}
    five = next((c for c in cases.values() if c.get("drones") == 5 and c.get("rate_hz") == 100), None)
    if five is not None:
        r = five.get("worst_in_flight_miss_ratio")
        floors["five_agents_100hz_worst_miss_ratio_le_0.005"] = {
            "measured": r, "met": None if r is None else bool(r <= FLOOR_FIVE_100_HZ)}
    out = {"bench": "loop", "hold_s": hold_s, "realtime_requested": not a.no_realtime, "env": env, "cases": cases, "floors": floors,
           "note": "in_flight = the agents' own count over the ticks that computed a command (loop_stats.json "
                   "in_flight); whole_run = every tick of the agent's life; shared 2-core machine: pessimistic"}
    print(json.dumps(_clean(out), indent=2, allow_nan=False, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
