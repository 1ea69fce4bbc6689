"""`agent report LOGDIR [LOGDIR...]`: one or many drones' MCAP flight logs -> plots and a text summary.

Why here and not in Foxglove: Foxglove is for looking at one flight interactively; this
is the after-flight check an operator (or CI) runs in one command: did any pair come too
close, did the formation converge, did the loop keep its deadline, how hard did the safety
filter have to work. It reads only what `agent.flightlog` wrote (files cut short by a crash
included) and needs no config.

Outputs in out_dir: trajectories.png (top-down, north up), separation.png (pairwise
distance over time from every drone's logged own state), formation_error.png,
loop_timing.png (tick-time histogram per drone), filter.png (|filtered - requested|
velocity over time), summary.txt (also printed) and summary.json.
"""

from __future__ import annotations

import itertools
import json
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from agent.flightlog import FlightLogData, list_flight_logs, read_flight_log

__all__ = ["run_report", "DroneSeries", "load_drones", "summarise"]

FILTER_CHANGED_M_S = 1e-3  # a filtered command further than this from the request counts as changed


@dataclass
class DroneSeries:
    """Everything the report needs of one drone, as numpy arrays on the log's time base (s)."""

    drone_id: int
    files: list[str] = field(default_factory=list)
    truncated_files: list[str] = field(default_factory=list)
    t_pos_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    pos_ned_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    t_ferr_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    formation_error_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    t_cmd_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cmd_requested: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    cmd_filtered: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    tick_time_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    period_s: float | None = None
    deadline_missed: int = 0
    timing_ticks: int = 0
    solve_time_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    solver_sources: dict[str, int] = field(default_factory=dict)
    neighbour_states: dict[str, int] = field(default_factory=dict)
    events: list[tuple[float, str, str]] = field(default_factory=list)
    metadata: dict[str, str] = field(default_factory=dict)
    #: The agent's record of its vehicle model (loop_stats.json beside the logs), if found.
    vehicle_response: dict[str, Any] | None = None


def _vec3(v: Any) -> list[float] | None:
    if isinstance(v, (list, tuple)) and len(v) == 3 and all(isinstance(x, (int, float)) for x in v):
        return [float(x) for x in v]
    return None


def load_drones(paths: Iterable[str | os.PathLike[str]]) -> tuple[dict[int, DroneSeries], list[str], int]:
    """Read every log under paths; group by drone id. Returns (drones, problems, t0_ns)."""
    logs: list[FlightLogData] = []
    problems: list[str] = []
    for p in paths:
        if not Path(p).exists():
            problems.append(f"{p}: does not exist")
            continue
        files = list_flight_logs(p)
        if not files:
            problems.append(f"{p}: no .mcap files")
        for f in files:
            try:
                logs.append(read_flight_log(f))
            except Exception as exc:  # noqa: BLE001 - a foreign or broken file: report it, go on
                problems.append(f"{f}: unreadable ({type(exc).__name__}: {exc})")
    stamps = [m.log_time_ns for d in logs for m in d.messages[:1]]
    t0_ns = min(stamps) if stamps else 0
    raw: dict[int, dict[str, list[Any]]] = {}
    drones: dict[int, DroneSeries] = {}
    for d in logs:
        did = d.drone_id
        if did is None:
            problems.append(f"{d.path}: no drone_id in metadata, skipped")
            continue
        s = drones.setdefault(did, DroneSeries(did))
        r = raw.setdefault(did, {k: [] for k in ("tp", "p", "tf", "f", "tc", "cr", "cf", "tt", "st", "timing")})
        s.files.append(d.path)
        s.metadata.update(d.metadata)
        if not d.complete:
            s.truncated_files.append(d.path)
        for m in d.messages:
            t = (m.log_time_ns - t0_ns) / 1e9
            x = m.data
            if m.topic == "/own_state":
                p = _vec3(x.get("pos_ned_m"))
                if p is not None:
                    r["tp"].append(t)
                    r["p"].append(p)
                fe = x.get("formation_error_m")
                if isinstance(fe, (int, float)):
                    r["tf"].append(t)
                    r["f"].append(float(fe))
            elif m.topic == "/command":
                req, fil = _vec3(x.get("requested_vel_ned_m_s")), _vec3(x.get("filtered_vel_ned_m_s"))
                if req is not None and fil is not None:
                    r["tc"].append(t)
                    r["cr"].append(req)
                    r["cf"].append(fil)
            elif m.topic == "/timing":
                r["timing"].append((x.get("tick"), x.get("deadline_misses_total"), x.get("deadline_missed") is True))
                tt = x.get("tick_time_s")
                if isinstance(tt, (int, float)):
                    r["tt"].append(float(tt))
                ps = x.get("period_s")
                if isinstance(ps, (int, float)) and ps > 0:
                    s.period_s = float(ps)
            elif m.topic == "/solver":
                src = str(x.get("source", "?"))
                s.solver_sources[src] = s.solver_sources.get(src, 0) + 1
                st = x.get("solve_time_s")
                if isinstance(st, (int, float)):
                    r["st"].append(float(st))
            elif m.topic == "/neighbours":
                for n in x.get("neighbours") or []:
                    if isinstance(n, dict):
                        key = str(n.get("state", "?"))
                        s.neighbour_states[key] = s.neighbour_states.get(key, 0) + 1
            elif m.topic == "/events":
                s.events.append((t, str(x.get("kind", "")), str(x.get("text", ""))))
    for did, s in drones.items():
        s.vehicle_response = _vehicle_response_record(s.files)
        r = raw[did]
        order = np.argsort(np.asarray(r["tp"], dtype=float), kind="stable")
        s.t_pos_s = np.asarray(r["tp"], dtype=float)[order]
        s.pos_ned_m = np.asarray(r["p"], dtype=float).reshape(-1, 3)[order]
        s.t_ferr_s = np.asarray(r["tf"], dtype=float)
        s.formation_error_m = np.asarray(r["f"], dtype=float)
        s.t_cmd_s = np.asarray(r["tc"], dtype=float)
        s.cmd_requested = np.asarray(r["cr"], dtype=float).reshape(-1, 3)
        s.cmd_filtered = np.asarray(r["cf"], dtype=float).reshape(-1, 3)
        s.tick_time_s = np.asarray(r["tt"], dtype=float)
        s.solve_time_s = np.asarray(r["st"], dtype=float)
        s.timing_ticks, s.deadline_missed = _tick_totals(r["timing"])
        s.events.sort()
    return dict(sorted(drones.items())), problems, t0_ns


def _vehicle_response_record(files: Sequence[str]) -> dict[str, Any] | None:
    """The `vehicle_response` the agent wrote into loop_stats.json in its log folder, if any."""
    for f in files:
        stats = Path(f).parent / "loop_stats.json"
        try:
            record = json.loads(stats.read_text()).get("vehicle_response")
        except (OSError, ValueError, AttributeError):
            continue
        if isinstance(record, dict):
            return record
    return None


def _tick_totals(records: list[tuple[Any, Any, bool]]) -> tuple[int, int]:
    """(ticks, deadline misses) of the loop, from the /timing records in log order.

    The agent records only some ticks (`logging.mcap_every_ticks`, plus every eventful one), so
    each record carries the tick index and the process's running miss total: the loop's figures
    are spans of those, summed over agent restarts (an index that goes back). Records without
    them (older logs) are counted one by one.
    """
    ticks = misses = 0
    first: tuple[int, int] | None = None
    last: tuple[int, int] | None = None
    for tick, total, missed in records:
        if not (isinstance(tick, int) and isinstance(total, int)):
            ticks += 1
            misses += int(missed)
            continue
        if last is not None and tick < last[0]:  # a new agent process
            assert first is not None
            ticks += last[0] - first[0] + 1
            misses += last[1] - first[1]
            first = None
        if first is None:
            first = (tick, total - int(missed))
        last = (tick, total)
    if first is not None and last is not None:
        ticks += last[0] - first[0] + 1
        misses += last[1] - first[1]
    return ticks, misses


def pairwise_separation(drones: dict[int, DroneSeries], rate_hz: float = 20.0
                        ) -> tuple[np.ndarray, dict[tuple[int, int], np.ndarray]]:
    """Distance of every pair on a common time grid, each drone's position linearly interpolated.

    Only where both drones have data (no extrapolation). Returns (t_s, {(i, j): d_m or NaN}).
    """
    have = {k: s for k, s in drones.items() if len(s.t_pos_s) >= 2}
    if len(have) < 2:
        return np.zeros(0), {}
    t_start = min(s.t_pos_s[0] for s in have.values())
    t_end = max(s.t_pos_s[-1] for s in have.values())
    t = np.arange(t_start, t_end + 0.5 / rate_hz, 1.0 / rate_hz)
    interp = {}
    for k, s in have.items():
        p = np.stack([np.interp(t, s.t_pos_s, s.pos_ned_m[:, a]) for a in range(3)], axis=1)
        p[(t < s.t_pos_s[0]) | (t > s.t_pos_s[-1])] = np.nan
        interp[k] = p
    pairs = {(i, j): np.linalg.norm(interp[i] - interp[j], axis=1) for i, j in itertools.combinations(sorted(have), 2)}
    return t, pairs


def _pct(x: np.ndarray, q: float) -> float | None:
    return float(np.percentile(x, q)) if len(x) else None


def summarise(drones: dict[int, DroneSeries], safety_distance_m: float | None = None) -> dict[str, Any]:
    """The numbers of the summary, as a JSON-able dict."""
    out: dict[str, Any] = {"drones": {}, "swarm": {}}
    for did, s in drones.items():
        dur = float(s.t_pos_s[-1] - s.t_pos_s[0]) if len(s.t_pos_s) >= 2 else 0.0
        changed = np.zeros(0)
        if len(s.t_cmd_s):
            changed = np.linalg.norm(s.cmd_filtered - s.cmd_requested, axis=1)
        out["drones"][str(did)] = {
            "files": len(s.files), "truncated_files": len(s.truncated_files),
            "duration_s": round(dur, 3), "states": int(len(s.t_pos_s)),
            "ticks": s.timing_ticks, "deadline_misses": s.deadline_missed,
            "deadline_miss_fraction": round(s.deadline_missed / s.timing_ticks, 5) if s.timing_ticks else None,
            "tick_time_ms": {"median": _ms(_pct(s.tick_time_s, 50)), "p99": _ms(_pct(s.tick_time_s, 99)),
                             "max": _ms(float(s.tick_time_s.max()) if len(s.tick_time_s) else None)},
            "solve_time_ms": {"median": _ms(_pct(s.solve_time_s, 50)), "p99": _ms(_pct(s.solve_time_s, 99))},
            "solver_sources": dict(sorted(s.solver_sources.items())),
            "filter_changed_fraction": round(float(np.mean(changed > FILTER_CHANGED_M_S)), 5) if len(changed) else None,
            "filter_max_change_m_s": round(float(changed.max()), 4) if len(changed) else None,
            "neighbour_states": dict(sorted(s.neighbour_states.items())),
            "final_formation_error_m": round(float(s.formation_error_m[-1]), 4) if len(s.formation_error_m) else None,
            "events": len(s.events),
            "vehicle_response_events": [text for _t, kind, text in s.events if kind == "response"],
            "vehicle_response": s.vehicle_response,
        }
    t, pairs = pairwise_separation(drones)
    if pairs:
        best_pair, best_d, best_t = None, np.inf, None
        for pair, d in pairs.items():
            if np.all(np.isnan(d)):
                continue
            k = int(np.nanargmin(d))
            if d[k] < best_d:
                best_pair, best_d, best_t = pair, float(d[k]), float(t[k])
        if best_pair is not None:
            out["swarm"]["min_separation_m"] = round(best_d, 4)
            out["swarm"]["min_separation_pair"] = list(best_pair)
            out["swarm"]["min_separation_t_s"] = round(best_t, 3)
        if safety_distance_m is not None:
            dt = float(t[1] - t[0]) if len(t) > 1 else 0.0
            below = np.zeros(len(t), dtype=bool)
            for d in pairs.values():
                below |= np.nan_to_num(d, nan=np.inf) < safety_distance_m
            out["swarm"]["safety_distance_m"] = safety_distance_m
            out["swarm"]["time_below_safety_distance_s"] = round(float(below.sum()) * dt, 3)
    return out


def _ms(x: float | None) -> float | None:
    return None if x is None else round(x * 1e3, 3)


def format_summary(summary: dict[str, Any], problems: Sequence[str]) -> str:
    lines = ["swarm-agent flight report", ""]
    sw = summary["swarm"]
    if "min_separation_m" in sw:
        i, j = sw["min_separation_pair"]
        lines.append(f"min separation: {sw['min_separation_m']:.3f} m (drones {i} and {j}, t={sw['min_separation_t_s']:.2f} s)")
    else:
        lines.append("min separation: n/a (fewer than two drones with positions)")
    if "time_below_safety_distance_s" in sw:
        lines.append(f"time below safety distance {sw['safety_distance_m']} m: {sw['time_below_safety_distance_s']:.2f} s")
    for did, d in summary["drones"].items():
        lines.append("")
        trunc = f", {d['truncated_files']} truncated (crash?)" if d["truncated_files"] else ""
        lines.append(f"drone {did}: {d['files']} file(s){trunc}; {d['duration_s']:.1f} s, {d['ticks']} ticks")
        miss = d["deadline_miss_fraction"]
        lines.append(f"  deadline misses: {d['deadline_misses']}" + (f" ({100 * miss:.2f} %)" if miss is not None else ""))
        tt = d["tick_time_ms"]
        if tt["median"] is not None:
            lines.append(f"  tick time ms: median {tt['median']:.3f}  p99 {tt['p99']:.3f}  max {tt['max']:.3f}")
        st = d["solve_time_ms"]
        if st["median"] is not None:
            lines.append(f"  solve time ms: median {st['median']:.3f}  p99 {st['p99']:.3f}")
        if d["solver_sources"]:
            lines.append("  command source: " + ", ".join(f"{k} {v}" for k, v in d["solver_sources"].items()))
        if d["filter_changed_fraction"] is not None:
            lines.append(f"  safety filter changed {100 * d['filter_changed_fraction']:.1f} % of commands "
                         f"(max change {d['filter_max_change_m_s']:.3f} m/s)")
        if d["neighbour_states"]:
            lines.append("  neighbour samples: " + ", ".join(f"{k} {v}" for k, v in d["neighbour_states"].items()))
        if d["final_formation_error_m"] is not None:
            lines.append(f"  final formation error: {d['final_formation_error_m']:.3f} m")
        vr = d.get("vehicle_response")
        if vr:
            cur = vr.get("current", {})
            lines.append(f"  vehicle response ({vr.get('source')}, {vr.get('fits_accepted', 0)}/{vr.get('fits_seen', 0)} "
                         f"fits accepted): tau_xy {cur.get('tau_xy_s', float('nan')):.2f} s, dead time "
                         f"{cur.get('dead_time_xy_s', float('nan')):.2f} s, tau_z {cur.get('tau_z_s', float('nan')):.2f} s")
        for text in d.get("vehicle_response_events", []):
            lines.append(f"  vehicle response: {text}")
    if problems:
        lines.append("")
        lines.append("problems:")
        lines.extend(f"  {p}" for p in problems)
    return "\n".join(lines) + "\n"


def _plots(drones: dict[int, DroneSeries], out: Path, safety_distance_m: float | None) -> list[str]:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    written: list[str] = []

    def save(fig: Any, name: str) -> None:
        fig.tight_layout()
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        written.append(name)

    fig, ax = plt.subplots(figsize=(7, 7))
    for did, s in drones.items():
        if len(s.pos_ned_m):
            ax.plot(s.pos_ned_m[:, 1], s.pos_ned_m[:, 0], label=f"drone {did}")
            ax.plot(s.pos_ned_m[0, 1], s.pos_ned_m[0, 0], "o", color=ax.lines[-1].get_color())
            ax.plot(s.pos_ned_m[-1, 1], s.pos_ned_m[-1, 0], "x", color=ax.lines[-2].get_color())
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title("trajectories, top-down (o start, x end)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    if drones:
        ax.legend(loc="best", fontsize="small")
    save(fig, "trajectories.png")

    t, pairs = pairwise_separation(drones)
    fig, ax = plt.subplots(figsize=(9, 4.5))
    if pairs:
        stack = np.stack(list(pairs.values()))
        if len(pairs) <= 10:
            for (i, j), d in pairs.items():
                ax.plot(t, d, lw=0.8, label=f"{i}-{j}")
        with np.errstate(all="ignore"):
            all_nan = np.all(np.isnan(stack), axis=0)
            mins = np.where(all_nan, np.nan, np.nanmin(np.where(np.isnan(stack), np.inf, stack), axis=0))
        ax.plot(t, mins, "k", lw=1.6, label="min over pairs")
        if safety_distance_m is not None:
            ax.axhline(safety_distance_m, color="r", ls="--", label=f"safety {safety_distance_m} m")
        ax.legend(loc="best", fontsize="x-small", ncol=2)
    else:
        ax.text(0.5, 0.5, "needs two or more drones", ha="center", transform=ax.transAxes)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("separation (m)")
    ax.set_title("pairwise separation")
    ax.grid(True, alpha=0.3)
    save(fig, "separation.png")

    fig, ax = plt.subplots(figsize=(9, 4.5))
    for did, s in drones.items():
        if len(s.formation_error_m):
            ax.plot(s.t_ferr_s, s.formation_error_m, lw=0.9, label=f"drone {did}")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("formation error (m)")
    ax.set_title("formation error (as each agent logged it)")
    ax.grid(True, alpha=0.3)
    if any(len(s.formation_error_m) for s in drones.values()):
        ax.legend(loc="best", fontsize="small")
    save(fig, "formation_error.png")

    fig, ax = plt.subplots(figsize=(9, 4.5))
    all_tt = [s.tick_time_s * 1e3 for s in drones.values() if len(s.tick_time_s)]
    if all_tt:
        hi = max(float(np.max(x)) for x in all_tt)
        bins = np.linspace(0.0, hi * 1.05 + 1e-9, 60)
        for did, s in drones.items():
            if len(s.tick_time_s):
                ax.hist(s.tick_time_s * 1e3, bins=bins, histtype="step", label=f"drone {did}")
        periods = {s.period_s for s in drones.values() if s.period_s}
        for p in periods:
            ax.axvline(p * 1e3, color="r", ls="--", label=f"period {p * 1e3:.1f} ms")
        ax.set_yscale("log")
        ax.legend(loc="best", fontsize="small")
    ax.set_xlabel("tick time (ms)")
    ax.set_ylabel("ticks")
    ax.set_title("loop timing")
    save(fig, "loop_timing.png")

    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for did, s in drones.items():
        if len(s.t_cmd_s):
            ax1.plot(s.t_cmd_s, np.linalg.norm(s.cmd_filtered - s.cmd_requested, axis=1), lw=0.8, label=f"drone {did}")
            ax2.plot(s.t_cmd_s, np.linalg.norm(s.cmd_requested, axis=1), lw=0.6, ls=":", color=ax1.lines[-1].get_color())
            ax2.plot(s.t_cmd_s, np.linalg.norm(s.cmd_filtered, axis=1), lw=0.9, color=ax1.lines[-1].get_color(),
                     label=f"drone {did}")
    ax1.set_ylabel("|filtered - requested| (m/s)")
    ax1.set_title("what the safety filter changed")
    ax2.set_ylabel("speed (m/s)")
    ax2.set_title("requested (dotted) and filtered (solid) speed", fontsize="medium")
    ax2.set_xlabel("time (s)")
    for a in (ax1, ax2):
        a.grid(True, alpha=0.3)
    if any(len(s.t_cmd_s) for s in drones.values()):
        ax1.legend(loc="best", fontsize="small")
    save(fig, "filter.png")
    return written


def run_report(paths: Sequence[str | os.PathLike[str]], out_dir: str | os.PathLike[str],
               safety_distance_m: float | None = None) -> int:
    """Read the logs, write plots + summary.txt + summary.json into out_dir, print the summary.

    safety_distance_m: the separation limit to draw and count; None takes the largest one
    recorded in the logs' metadata (key "safety_distance_m"), if any.
    Exit code: 0 when at least one drone's log was read (problems with other files are
    listed in the summary), 2 when nothing usable was found.
    """
    drones, problems, _t0 = load_drones(paths)
    if safety_distance_m is None:  # the agents record theirs in the log metadata (FlightLog(metadata=...))
        logged = []
        for s in drones.values():
            try:
                logged.append(float(s.metadata["safety_distance_m"]))
            except (KeyError, ValueError):
                pass
        safety_distance_m = max(logged) if logged else None
    if not drones:
        for p in problems or ["no logs given"]:
            print(f"agent report: {p}", file=sys.stderr)
        print("agent report: no readable flight logs", file=sys.stderr)
        return 2
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarise(drones, safety_distance_m)
    summary["problems"] = list(problems)
    summary["plots"] = _plots(drones, out, safety_distance_m)
    text = format_summary(summary, problems)
    (out / "summary.txt").write_text(text)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    sys.stdout.write(text)
    sys.stdout.write(f"\nplots and summary written to {out}\n")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Stand-alone entry (`python -m agent.report`); the agent CLI wires `agent report` to run_report."""
    import argparse

    ap = argparse.ArgumentParser(prog="agent report", description=__doc__.splitlines()[0])
    ap.add_argument("logdirs", nargs="+", help="log directories or .mcap files (one or many drones)")
    ap.add_argument("-o", "--out", default="report", help="output directory (default: ./report)")
    ap.add_argument("--safety-distance-m", type=float, default=None, help="draw and count this separation limit")
    a = ap.parse_args(argv)
    return run_report(a.logdirs, a.out, a.safety_distance_m)


if __name__ == "__main__":
    raise SystemExit(main())
