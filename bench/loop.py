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
  * "in_flight": from the agent's flight log (MCAP /timing + /own_state, one record per tick):
    only the ticks in phase `fly` (forming and holding the formation), so ground time does
    not dilute the figures. A gap in the tick index counts as a skipped tick, which is
    pessimistic (a record the logger dropped under load looks the same) and is capped by the
    agent's own skipped-tick total.
  * "whole_run": the agent's loop_stats.json as written at exit (every tick of the process,
    ground time included; `deadline_miss_ratio` counts skipped ticks as misses).
The age of neighbour data when it is used (p50/p99) is only recorded in flight, and only in
loop_stats.json. Floors (issue 4): 200 Hz single agent <= 0.1 % misses over 60 s; five agents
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

from agent.flightlog import list_flight_logs, read_flight_log  # noqa: E402
from agent.sim.launcher import SimOptions, SimError, run_sim  # noqa: E402

FLOOR_SINGLE_200_HZ = 0.001
FLOOR_FIVE_100_HZ = 0.005


def _env() -> dict[str, Any]:
    la = os.getloadavg()
    return {"load_avg_1_5_15": [round(x, 2) for x in la], "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def _pct(values: Sequence[float], q: float) -> float | None:
    return float(np.percentile(np.asarray(values), q)) if len(values) else None


def _ms(x: float | None) -> float | None:
    return None if x is None else round(x * 1e3, 4)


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


def in_flight_figures(agent_dir: Path, skipped_total: int) -> dict[str, Any]:
    """Ticks in phase `fly` from the agent's MCAP flight log(s)."""
    phase_at: dict[int, str] = {}
    timing: list[tuple[int, dict[str, Any]]] = []
    files = list_flight_logs(agent_dir)
    complete = True
    for f in files:
        data = read_flight_log(f)
        complete &= data.complete
        for m in data.messages:
            if m.topic == "/own_state":
                phase_at[m.log_time_ns] = str(m.data.get("phase"))
            elif m.topic == "/timing":
                timing.append((m.log_time_ns, m.data))
    fly = [(t, d) for t, d in timing if phase_at.get(t) == "fly"]
    if not fly:
        return {"ticks": 0, "note": f"no in-flight ticks in {len(files)} flight log(s)"}
    lateness = [float(d["lateness_s"]) for _, d in fly if d.get("lateness_s") is not None]
    compute = [float(d["tick_time_s"]) for _, d in fly if d.get("tick_time_s") is not None]
    misses = sum(1 for _, d in fly if d.get("deadline_missed"))
    idx = np.array([int(d["tick"]) for _, d in fly if d.get("tick") is not None])
    gaps = int(np.clip(np.diff(idx) - 1, 0, None).sum()) if idx.size > 1 else 0
    skipped = min(gaps, skipped_total)
    scheduled = len(fly) + skipped
    span_s = (fly[-1][0] - fly[0][0]) / 1e9
    return {
        "ticks": len(fly),
        "flight_s": round(span_s, 2),
        "deadline_misses": misses,
        "skipped_ticks": skipped,
        "deadline_miss_ratio": (misses + skipped) / scheduled if scheduled else None,
        "lateness_p50_ms": _ms(_pct(lateness, 50)), "lateness_p99_ms": _ms(_pct(lateness, 99)),
        "lateness_max_ms": _ms(max(lateness) if lateness else None),
        "compute_p50_ms": _ms(_pct(compute, 50)), "compute_p99_ms": _ms(_pct(compute, 99)),
        "compute_max_ms": _ms(max(compute) if compute else None),
        "flight_logs_complete": complete,
        "_lateness": lateness, "_compute": compute,
    }


def whole_run_figures(stats: dict[str, Any]) -> dict[str, Any]:
    keys = ("ticks", "deadline_misses", "skipped_ticks", "deadline_miss_ratio", "tick_p50_ms", "tick_p99_ms",
            "tick_max_ms", "lateness_p50_ms", "lateness_p99_ms", "lateness_max_ms", "neighbour_age_p50_ms",
            "neighbour_age_p99_ms", "holds", "fallbacks")
    out = {k: stats.get(k) for k in keys}
    out["compute_p50_ms"], out["compute_p99_ms"], out["compute_max_ms"] = (
        stats.get("tick_p50_ms"), stats.get("tick_p99_ms"), stats.get("tick_max_ms"))
    return out


def run_case(drones: int, rate_hz: float, hold_s: float, keep: Path | None) -> dict[str, Any]:
    name = f"{drones}x{rate_hz:g}hz"
    folder = Path(tempfile.mkdtemp(prefix=f"bench-loop-{name}-"))
    t0 = time.monotonic()
    env0 = _env()
    try:
        cfg_path, mission_path = write_case_files(folder, drones, rate_hz, hold_s)
        run_dir = folder / "run"
        with contextlib.redirect_stdout(sys.stderr):  # the launcher's progress notes; stdout is the JSON
            summary = run_sim(SimOptions(drones=drones, config=cfg_path, mission=mission_path, headless=True,
                                         run_dir=run_dir, timeout_s=hold_s + 300.0))
        agents: dict[str, Any] = {}
        pooled_late: list[float] = []
        pooled_comp: list[float] = []
        for i in range(1, drones + 1):
            adir = run_dir / "agents" / f"agent-{i}"
            stats_path = adir / "loop_stats.json"
            if not stats_path.exists():
                agents[str(i)] = {"error": "no loop_stats.json"}
                continue
            stats = json.loads(stats_path.read_text())
            fl = in_flight_figures(adir, int(stats.get("skipped_ticks", 0)))
            pooled_late += fl.pop("_lateness", [])
            pooled_comp += fl.pop("_compute", [])
            # (no neighbours: LoopStats reports 0.0 for an empty buffer; say "none" instead)
            has_nb = drones > 1
            fl["neighbour_age_p50_ms"] = stats.get("neighbour_age_p50_ms") if has_nb else None
            fl["neighbour_age_p99_ms"] = stats.get("neighbour_age_p99_ms") if has_nb else None
            agents[str(i)] = {"in_flight": fl, "whole_run": whole_run_figures(stats)}
        ratios = [a["in_flight"].get("deadline_miss_ratio") for a in agents.values() if "in_flight" in a]
        ratios = [r for r in ratios if r is not None]
        result = {
            "drones": drones,
            "rate_hz": rate_hz,
            "hold_s": hold_s,
            "wall_s": round(time.monotonic() - t0, 1),
            "mission_ok": summary.ok,
            "min_separation_m": summary.min_separation_m,
            "worst_in_flight_miss_ratio": max(ratios) if len(ratios) == drones else None,
            "pooled_in_flight": {
                "lateness_p50_ms": _ms(_pct(pooled_late, 50)), "lateness_p99_ms": _ms(_pct(pooled_late, 99)),
                "lateness_max_ms": _ms(max(pooled_late) if pooled_late else None),
                "compute_p50_ms": _ms(_pct(pooled_comp, 50)), "compute_p99_ms": _ms(_pct(pooled_comp, 99)),
                "compute_max_ms": _ms(max(pooled_comp) if pooled_comp else None),
            },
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
    a = p.parse_args(argv)
    hold_s = 10.0 if a.quick else a.duration_s
    env = {"nproc": os.cpu_count(), "python": platform.python_version(), "machine": platform.machine(),
           "start": _env()}
    cases: dict[str, Any] = {}
    for drones, hz in parse_cases(a.cases):
        cases[f"{drones}_agent{'s' if drones > 1 else ''}_{hz:g}hz"] = run_case(drones, hz, hold_s, a.keep)
    env["end"] = _env()

    floors: dict[str, Any] = {}
    single = next((c for c in cases.values() if c.get("drones") == 1 and c.get("rate_hz") == 200), None)
    if single is not None:
        r = single.get("worst_in_flight_miss_ratio")
        floors["single_agent_200hz_miss_ratio_le_0.001"] = {
            "measured": r, "met": None if r is None else bool(r <= FLOOR_SINGLE_200_HZ),
            "flight_s": (single.get("agents", {}).get("1", {}).get("in_flight", {}) or {}).get("flight_s"),
            "judged_over_60_s": hold_s >= 60.0}
    five = next((c for c in cases.values() if c.get("drones") == 5 and c.get("rate_hz") == 100), None)
    if five is not None:
        r = five.get("worst_in_flight_miss_ratio")
        floors["five_agents_100hz_worst_miss_ratio_le_0.005"] = {
            "measured": r, "met": None if r is None else bool(r <= FLOOR_FIVE_100_HZ)}
    out = {"bench": "loop", "hold_s": hold_s, "env": env, "cases": cases, "floors": floors,
           "note": "in_flight = ticks in phase fly from the flight logs (index gaps counted as skipped ticks); "
                   "whole_run = loop_stats.json over the agent's life; shared 2-core machine: pessimistic"}
    print(json.dumps(_clean(out), indent=2, allow_nan=False, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
