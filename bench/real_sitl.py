"""The agent against the real autopilots of the SITL kit: one 3-drone swarm per stack, the default
mission, in its own network namespace. Prints JSON per stack: time to ready, mission duration,
final formation RMS, minimum separation (the autopilots' own reports), deadline misses, each
agent's identified vehicle response, the commanded-velocity spread in the final hover, and the
mock-versus-real step response error (the mock's fitted profile against a recording of the real
binary, from bench/step_response.py).

    python bench/real_sitl.py                     # both stacks, kit from SWARM_SITL_KIT or ../shared/sitl
    python bench/real_sitl.py --stacks ardupilot --steps-ardupilot /tmp/steps/arducopter/samples.csv
    python bench/real_sitl.py --record-steps      # also record fresh step responses (~2.5 min a stack)

Exit status 2 without a kit or a network namespace.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import tempfile
import time
from dataclasses import replace
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "bench"), str(ROOT / "tests" / "real_autopilot")]

from realkit import Netns, _netns_prefix, kit_path, swarm_script  # noqa: E402

_TS = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3})")


def _stamp(line: str) -> float | None:
    m = _TS.match(line)
    return datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp() if m else None


def time_to_ready_s(log: Path, started_s: float) -> float | None:
    """From `started_s` (wall clock, the simulators' start) to the agent's 'flight controller ...
    is ready' (swarm-sim's own wait for drone 1's home comes first, so the agents' logs alone
    would say seconds)."""
    for line in log.read_text(errors="replace").splitlines():
        t = _stamp(line)
        if t is not None and "is ready (checks held" in line:
            return t - started_s
    return None


def hover_command_spread(agent_dir: Path, window_s: float = 3.0) -> dict[str, float] | None:
    """Std of the commanded velocity (NED, m/s) over the last `window_s` before the land command:
    the mission's final hold, from the agent's flight log."""
    from agent.flightlog import list_flight_logs, read_flight_log

    cmds, t_land = [], None
    for f in list_flight_logs(agent_dir):
        for m in read_flight_log(f).messages:
            if m.topic == "/command":
                v = m.data.get("filtered_vel_ned_m_s")
                if isinstance(v, list) and len(v) == 3:
                    cmds.append((m.log_time_ns * 1e-9, v))
            elif m.topic == "/events" and "coordinator command land" in str(m.data.get("text", "")):
                t_land = m.log_time_ns * 1e-9 if t_land is None else t_land
    if t_land is None or not cmds:
        return None
    sel = np.array([v for t, v in cmds if t_land - window_s <= t <= t_land])
    if sel.shape[0] < 5:
        return None
    sd = sel.std(axis=0)
    return {"north": float(sd[0]), "east": float(sd[1]), "down": float(sd[2]),
            "horizontal_rms": float(np.sqrt(sd[0] ** 2 + sd[1] ** 2))}


def response_error(stack: str, csv: Path) -> dict[str, Any]:
    """The mock (this profile's fitted parameters) against a real recording: worst relative error
    of the 10-90 % and 90 % rise times and the largest overshoot difference over the steps."""
    import fit_mock_response as fit

    from sitl_mock.params import tables_for
    from sitl_mock.vehicle import VehicleParams
    from agent.fc.profiles import profile_named

    params = replace(VehicleParams(), **tables_for(profile_named(stack)).velocity_response)
    out: dict[str, Any] = {"recording": str(csv)}
    # PX4 SIH's velocity estimate is noisy (+-0.1-0.2 m/s, single steps' 90 % times scatter from 3
    # to 18 s): compare the mean normalised response of its steps (it is linear); ArduCopter's is
    # clean but amplitude-dependent: compare step by step.
    mean_only = stack == "px4"
    for label, axes in (("horizontal", (0, 1)), ("vertical", (2,))):
        hold = 20.0 if stack == "px4" else 6.0
        steps = [st for st in fit.real_steps(csv, axes, hold) if st["hold_s"] >= hold - 0.5]
        if not steps:
            continue
        sims = fit.simulate(params, steps)
        pairs = []
        if mean_only:
            grid = np.arange(0.0, hold - 0.5, 0.02)
            r = np.mean([np.interp(grid, st["t_s"], (st["y"] - st["y0"]) / st["step"]) for st in steps], axis=0)
            m = np.mean([np.interp(grid, st["t_s"], (y - st["u0"]) / st["step"]) for st, y in zip(steps, sims)], axis=0)
            pairs.append((fit.figures(grid, r, 0.0, 1.0, hold - 0.5, fopdt=False),
                          fit.figures(grid, m, 0.0, 1.0, hold - 0.5, fopdt=False)))
        else:
            for st, y in zip(steps, sims):
                pairs.append((st["figures"], fit.figures(st["t_s"], y, st["u0"], st["step"], st["hold_s"], fopdt=False)))
        rise, over = [], []
        for real, mock in pairs:
            for k in ("rise_10_90_s", "rise_90_from_cmd_s", "rise_50_from_cmd_s"):
                if real[k] and mock[k]:
                    rise.append(abs(mock[k] - real[k]) / real[k])
            over.append(abs(mock["overshoot_pct"] - real["overshoot_pct"]))
        out[label] = {"steps": len(steps), "compared": "mean response" if mean_only else "each step",
                      "worst_rise_time_error_rel": max(rise) if rise else None,
                      "median_rise_time_error_rel": float(np.median(rise)) if rise else None,
                      "worst_overshoot_diff_pct": max(over) if over else None}
    return out


def fly(stack: str, kit: Path, netns: Netns, work: Path) -> dict[str, Any]:
    d = work / stack
    d.mkdir(parents=True)
    t0 = time.monotonic()
    started_wall = time.time()
    proc = netns.run(swarm_script(stack, kit, d / "sitl", d / "run", d / "summary.json"), 900.0, d / "run.log")
    wall = time.monotonic() - t0
    if not (d / "summary.json").is_file():
        return {"error": f"no summary (rc {proc.returncode})", "log_tail": (d / "run.log").read_text()[-2000:]}
    s = json.loads((d / "summary.json").read_text())
    agents = sorted((d / "run" / "agents").glob("agent-*"))
    ready = [time_to_ready_s(d / "run" / "logs" / f"{a.name}.log", started_wall) for a in agents]
    responses, spreads = {}, {}
    for a in agents:
        stats_path = a / "loop_stats.json"
        if stats_path.is_file():
            vr = json.loads(stats_path.read_text()).get("vehicle_response", {})
            responses[a.name] = {"current": vr.get("current"), "source": vr.get("source"),
                                 "probe_fits": vr.get("probe_fits")}
        spreads[a.name] = hover_command_spread(a)
    phases = s.get("phases") or []
    return {
        "ok": bool(s.get("ok", proc.returncode == 0)),
        "wall_s": round(wall, 1),
        "time_to_ready_s": {"max": max((r for r in ready if r is not None), default=None), "per_agent": ready},
        "mission_duration_s": (phases[-1]["end_s"] - phases[0]["start_s"]) if phases else None,
        "mission_completed": s.get("mission_completed"),
        "final_formation_error_m": s.get("final_formation_error_m"),
        "min_separation_m": s.get("min_separation_m"),
        "safety_distance_m": s.get("safety_distance_m"),
        "all_landed": s.get("all_landed"),
        "max_deadline_miss_ratio": s.get("max_deadline_miss_ratio"),
        "phases": [{"name": p["name"], "duration_s": round(p["end_s"] - p["start_s"], 1)} for p in phases],
        "vehicle_response": responses,
        "hover_command_spread_m_s": spreads,
        "failure_reasons": s.get("failure_reasons"),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stacks", default="ardupilot,px4")
    ap.add_argument("--kit", type=Path, default=None)
    ap.add_argument("--steps-ardupilot", type=Path, help="bench/step_response.py samples.csv of ArduCopter")
    ap.add_argument("--steps-px4", type=Path, help="bench/step_response.py samples.csv (20 s holds) of PX4")
    ap.add_argument("--record-steps", action="store_true", help="record fresh step responses first")
    ap.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    ap.add_argument("--no-fly", action="store_true", help="only the mock-versus-real response comparison")
    a = ap.parse_args(argv)
    kit = (a.kit or kit_path()).resolve()
    prefix = _netns_prefix()
    if not (kit / "arducopter").is_dir() and not (kit / "px4").is_dir():
        print(json.dumps({"error": f"no SITL kit at {kit}"}))
        return 2
    if prefix is None:
        print(json.dumps({"error": "no private network namespace (unshare -n / -rn refused)"}))
        return 2
    netns = Netns(tuple(prefix))
    work = Path(tempfile.mkdtemp(prefix="real-sitl-"))
    result: dict[str, Any] = {"kit": str(kit), "work_dir": str(work)}
    for stack in [s.strip() for s in a.stacks.split(",") if s.strip()]:
        entry = {} if a.no_fly else fly(stack, kit, netns, work)
        csv = getattr(a, f"steps_{stack}")
        if csv is None and a.record_steps:
            target = "arducopter" if stack == "ardupilot" else "px4"
            out = work / f"steps-{target}"
            hold = ["--hold-s", "20"] if stack == "px4" else []
            netns.run(f"exec {sys.executable} bench/step_response.py --target {target} --kit {kit} --out {out} "
                      + " ".join(hold), 900.0, work / f"steps-{target}.log")
            csv = out / "samples.csv" if (out / "samples.csv").is_file() else None
        if csv is not None:
            entry["mock_vs_real_response"] = response_error(stack, csv)
        result[stack] = entry
    text = json.dumps(result, indent=1, default=float)
    print(text)
    if a.out is not None:
        a.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
