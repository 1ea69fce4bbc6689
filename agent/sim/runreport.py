"""End-of-run report: ground truth + every agent's loop figures -> summary.json and plots.

Safety and formation quality are judged from ground truth (the mock's true positions, or,
with external autopilots, the autopilots' own position reports as relayed by the agents),
never from what an agent believes about itself. The computations (`compute_summary`,
`formation_error_series`, `separation_series`) are pure numpy; reading files and drawing
PNGs are separate functions.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from agent.control.formation import assign_slots, formation_error_rms

#: A vehicle counts as landed when it is within this height of where it started (m).
LANDED_HEIGHT_M = 0.3


@dataclass(frozen=True, slots=True)
class Truth:
    """Positions of every vehicle over the run, in the swarm's shared NED frame (metres).

    `times_s` is the truth clock (the mock's physics time, or the launcher's monotonic
    clock for autopilot reports); `pos_ned_m[t, k]` is vehicle `ids[k]` at `times_s[t]`
    (NaN where unknown). `min_separation_m` etc. are the recorder's own figures when it has
    them (the mock checks every physics step, finer than the saved samples).
    """

    times_s: NDArray[np.float64]
    ids: tuple[int, ...]
    pos_ned_m: NDArray[np.float64]
    armed: NDArray[np.bool_] | None = None
    source: str = "sitl-mock"
    min_separation_m: float | None = None
    min_separation_pair: tuple[int, int] | None = None
    min_separation_time_s: float | None = None
    collisions: int | None = None
    collision_radius_m: float | None = None
    #: CLOCK_MONOTONIC (shared by every process on the machine) at each sample, if recorded:
    #: ties the truth clock to the launcher's exactly, however much the mock lags.
    monotonic_s: NDArray[np.float64] | None = None
    #: The autopilot's own landed verdict (EXTENDED_SYS_STATE on the ground), per sample and
    #: vehicle: 1 on the ground, 0 not, -1 not reported. External autopilots only, whose
    #: estimated altitude drifts (PX4 SIH: 1 m over a flight), so height alone cannot say landed.
    on_ground: NDArray[np.int8] | None = None


@dataclass(frozen=True, slots=True)
class PhaseSpan:
    """One mission phase on the truth clock; `slots_ned_m` (K, 3, id order) when it is a formation."""

    name: str
    start_s: float
    end_s: float
    slots_ned_m: NDArray[np.float64] | None = None


@dataclass(frozen=True, slots=True)
class AgentLoopStats:
    drone_id: int
    ticks: int
    deadline_misses: int
    deadline_miss_ratio: float
    tick_p50_ms: float
    tick_p99_ms: float
    skipped_ticks: int
    fallbacks: Mapping[str, int]
    lambda_2: float | None
    raw: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class Summary:
    """What `summary.json` holds. `ok` is the launcher's exit criterion."""

    drones: int
    min_separation_m: float | None
    safety_distance_m: float
    collisions: int
    final_formation_error_m: float | None
    all_landed: bool
    max_deadline_miss_ratio: float | None
    max_tick_p99_ms: float | None
    lambda_2: float | None
    mission_completed: bool
    truth_source: str
    lambda_2_config: float | None = None
    final_formation_error_id_slots_m: float | None = None
    final_formation_shape: str | None = None
    min_separation_pair: tuple[int, int] | None = None
    min_separation_time_s: float | None = None
    separation_violations: int = 0
    landed: Mapping[int, bool] = field(default_factory=dict)
    agents_reported: tuple[int, ...] = ()
    agents_missing_stats: tuple[int, ...] = ()
    agent_exit_codes: Mapping[int, int | None] = field(default_factory=dict)
    #: Agents whose process ended before the launcher stopped them (crash, kill): the mission
    #: may still complete with the others; their vehicles are judged by the truth like any.
    agents_exited_early: tuple[int, ...] = ()
    phases: tuple[Mapping[str, Any], ...] = ()
    failure_reasons: tuple[str, ...] = ()
    duration_s: float | None = None
    run_dir: str | None = None
    #: Worst drone's p95 distance between its published position and the truth (mock runs only).
    estimate_error_p95_m: float | None = None
    estimate_errors: Mapping[int, Mapping[str, float]] = field(default_factory=dict)
    #: Mock physics seconds per wall second over the run (1.0 = kept real time).
    mock_realtime_factor: float | None = None
    #: How the children were scheduled, e.g. {"sitl-mock": "real-time (SCHED_RR 20)", "agents": "nice 0"}.
    scheduling: Mapping[str, str] = field(default_factory=dict)
    #: Caveats that do not fail the run (e.g. an approximate clock alignment).
    notes: tuple[str, ...] = ()
    #: How close the agents ran to their limits in flight (`overload_figures`).
    overload: Mapping[str, Any] = field(default_factory=dict)
    #: The network lab's figures (`swarm-sim --net lab`: agent.sim.netlab_run); empty on loopback.
    network: Mapping[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """A dip below the safety distance fails the run like a collision: for a safety
        product, the distance the filter guarantees is the pass mark, not the crash radius."""
        return (self.mission_completed and self.collisions == 0 and self.separation_violations == 0
                and self.all_landed)

    def to_json_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["landed"] = {str(k): v for k, v in self.landed.items()}
        d["agent_exit_codes"] = {str(k): v for k, v in self.agent_exit_codes.items()}
        d["estimate_errors"] = {str(k): dict(v) for k, v in self.estimate_errors.items()}
        d["scheduling"] = dict(self.scheduling)
        d["overload"] = dict(self.overload)
        d["network"] = dict(self.network)
        d["ok"] = self.ok
        return json_clean(d)


def json_clean(x: Any) -> Any:
    """A value as JSON can hold it (the run summary's and the benches'): NaN/inf -> null, numpy
    scalars -> Python ones, dict keys -> str, tuples -> lists."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): json_clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_clean(v) for v in x]
    if isinstance(x, np.generic):
        return json_clean(x.item())
    return x


# --- pure computations ------------------------------------------------------------------
def separation_series(truth: Truth) -> tuple[NDArray[np.float64], list[tuple[int, int] | None]]:
    """Minimum pairwise 3D separation at each sample (NaN if < 2 known) and the pair."""
    p = truth.pos_ned_m
    t_count, k = p.shape[0], p.shape[1]
    out = np.full(t_count, np.nan)
    pairs: list[tuple[int, int] | None] = [None] * t_count
    if k < 2:
        return out, pairs
    iu, ju = np.triu_indices(k, 1)
    d = np.linalg.norm(p[:, iu, :] - p[:, ju, :], axis=2)  # (T, pairs)
    d_masked = np.where(np.isnan(d), np.inf, d)
    best = np.argmin(d_masked, axis=1)
    vals = d_masked[np.arange(t_count), best]
    for t in range(t_count):
        if np.isfinite(vals[t]):
            out[t] = vals[t]
            pairs[t] = (truth.ids[iu[best[t]]], truth.ids[ju[best[t]]])
    return out, pairs


def count_episodes_below(series: NDArray[np.float64], threshold_m: float) -> int:
    """Number of separate episodes where the series dips below threshold (NaN breaks nothing)."""
    below = np.nan_to_num(series, nan=np.inf) < threshold_m
    if not below.any():
        return 0
    starts = below & ~np.concatenate(([False], below[:-1]))
    return int(starts.sum())


def shape_error_m(positions_ned_m: NDArray[np.float64], slots_ned_m: NDArray[np.float64]) -> float:
    """RMS distance to the formation's slots after removing the common translation, with the
    best drone-to-slot assignment (agents may re-assign slots on a shape change, so slot i
    is not necessarily drone i's). The optimal translation is the centroid difference for any
    assignment, so aligning first and then assigning is exact."""
    p = positions_ned_m - positions_ned_m.mean(axis=0)
    s = slots_ned_m - slots_ned_m.mean(axis=0)
    perm = assign_slots(p, s)
    return formation_error_rms(p, s[perm], aligned=False)


def formation_error_series(truth: Truth, phases: Sequence[PhaseSpan]) -> NDArray[np.float64]:
    """Shape error at each truth sample that lies in a formation phase (NaN elsewhere)."""
    out = np.full(truth.times_s.shape[0], np.nan)
    for ph in phases:
        if ph.slots_ned_m is None:
            continue
        idx = np.nonzero((truth.times_s >= ph.start_s) & (truth.times_s <= ph.end_s))[0]
        for t in idx:
            p = truth.pos_ned_m[t]
            if np.all(np.isfinite(p)):
                out[t] = shape_error_m(p, ph.slots_ned_m)
    return out


def final_formation_phase(phases: Sequence[PhaseSpan]) -> PhaseSpan | None:
    """The last formation phase that starts before the first landing phase (or the last one)."""
    land_start = min((ph.start_s for ph in phases if ph.name == "land"), default=math.inf)
    candidates = [ph for ph in phases if ph.slots_ned_m is not None and ph.start_s < land_start]
    return candidates[-1] if candidates else None


def final_formation_errors(
    truth: Truth, phases: Sequence[PhaseSpan], window_s: float = 0.5
) -> tuple[float | None, float | None, str | None]:
    """(shape error with best assignment, error with id-order slots, phase name) at the end of the
    final formation phase: the RMS over the truth samples in the last `window_s` of the phase."""
    ph = final_formation_phase(phases)
    if ph is None or ph.slots_ned_m is None:
        return None, None, None
    end = min(ph.end_s, float(truth.times_s[-1])) if truth.times_s.size else ph.end_s
    idx = np.nonzero((truth.times_s >= max(ph.start_s, end - window_s)) & (truth.times_s <= end))[0]
    if idx.size == 0:  # no sample in the window: nearest sample before the end
        before = np.nonzero(truth.times_s <= end)[0]
        if before.size == 0:
            return None, None, ph.name
        idx = before[-1:]
    best_sq, id_sq, n = 0.0, 0.0, 0
    for t in idx:
        p = truth.pos_ned_m[t]
        if not np.all(np.isfinite(p)):
            continue
        best_sq += shape_error_m(p, ph.slots_ned_m) ** 2
        id_sq += formation_error_rms(p, ph.slots_ned_m, aligned=True) ** 2
        n += 1
    if n == 0:
        return None, None, ph.name
    return math.sqrt(best_sq / n), math.sqrt(id_sq / n), ph.name


def reports_at_own_times(samples: Sequence[tuple[float, int, float, float, float]], ids: Sequence[int]) -> Truth:
    """Reports (t, id, n, e, d) on their own times, not resampled: one row per distinct time, NaN
    for the drones without a report at it. What `estimate_errors` compares with the truth (a
    resampled grid holds each report until the next and adds that hold to the error)."""
    ids = tuple(sorted(ids))
    times = np.array(sorted({s[0] for s in samples}), dtype=float)
    pos = np.full((times.size, len(ids), 3), np.nan)
    col = {v: k for k, v in enumerate(ids)}
    row = {t: k for k, t in enumerate(times.tolist())}
    for t, vid, n, e, d in samples:
        if vid in col:
            pos[row[t], col[vid]] = (n, e, d)
    return Truth(times, ids, pos, source="autopilot-reports")


def estimate_errors(truth: Truth, reports: Truth, report_times_truth_s: NDArray[np.float64]) -> dict[int, dict[str, float]]:
    """How far each agent's published position was from the truth at the same moment.

    `report_times_truth_s` are the reports' sample times mapped onto the truth clock. The truth
    is linearly interpolated to those times. Per drone: p50, p95 and max distance (m). A large
    figure means the agents fly on a wrong belief (frame origin, estimate lag, stale telemetry)."""
    out: dict[int, dict[str, float]] = {}
    if truth.times_s.size < 2:
        return out
    for k, vid in enumerate(reports.ids):
        if vid not in truth.ids:
            continue
        kt = truth.ids.index(vid)
        rep = reports.pos_ned_m[:, k, :]
        ok = np.all(np.isfinite(rep), axis=1) & (report_times_truth_s >= truth.times_s[0]) & (
            report_times_truth_s <= truth.times_s[-1])
        if not ok.any():
            continue
        t = report_times_truth_s[ok]
        tp = np.stack([np.interp(t, truth.times_s, truth.pos_ned_m[:, kt, a]) for a in range(3)], axis=1)
        d = np.linalg.norm(rep[ok] - tp, axis=1)
        d = d[np.isfinite(d)]
        if d.size:
            out[vid] = {"p50_m": float(np.percentile(d, 50)), "p95_m": float(np.percentile(d, 95)),
                        "max_m": float(d.max())}
    return out


def landed_flags(truth: Truth, landed_height_m: float = LANDED_HEIGHT_M) -> dict[int, bool]:
    """Per vehicle: within `landed_height_m` of its first known height at the end, and disarmed
    if arming is recorded. Uses each vehicle's own start height as its ground."""
    out: dict[int, bool] = {}
    p = truth.pos_ned_m
    for k, vid in enumerate(truth.ids):
        d = p[:, k, 2]
        known = np.nonzero(np.isfinite(d))[0]
        if known.size == 0:
            out[vid] = False
            continue
        ground_d = d[known[0]]
        height = ground_d - d[known[-1]]
        ok = bool(height < landed_height_m)
        if truth.on_ground is not None and truth.on_ground.shape == p.shape[:2] and truth.on_ground[-1, k] >= 0:
            ok = bool(truth.on_ground[-1, k] == 1)  # the autopilot's own verdict beats its drifting altitude
        if truth.armed is not None and truth.armed.shape == p.shape[:2]:
            ok = ok and not bool(truth.armed[known[-1], k])
        out[vid] = ok
    return out


def compute_summary(
    truth: Truth | None,
    phases: Sequence[PhaseSpan],
    loop_stats: Mapping[int, AgentLoopStats],
    *,
    drone_ids: Sequence[int],
    safety_distance_m: float,
    mission_completed: bool,
    lambda_2_config: float | None = None,
    agent_exit_codes: Mapping[int, int | None] | None = None,
    agents_exited_early: Sequence[int] = (),
    failure_reasons: Sequence[str] = (),
    duration_s: float | None = None,
    run_dir: str | None = None,
    estimate_errors_by_id: Mapping[int, Mapping[str, float]] | None = None,
    mock_realtime_factor: float | None = None,
    scheduling: Mapping[str, str] | None = None,
    notes: Sequence[str] = (),
    network: Mapping[str, Any] | None = None,
) -> Summary:
    """Everything summary.json says, from ground truth and the agents' loop figures."""
    reasons = list(failure_reasons)
    min_sep: float | None = None
    pair: tuple[int, int] | None = None
    t_min: float | None = None
    collisions = 0
    violations = 0
    landed: dict[int, bool] = {}
    final_best = final_id = None
    final_shape = None
    source = "none"
    if truth is None or truth.times_s.size == 0:
        reasons.append("no ground truth recorded")
        # Without truth we cannot vouch for safety: count it as unknown, not as zero collisions.
        collisions = -1
    else:
        source = truth.source
        seps, pairs = separation_series(truth)
        finite = np.nonzero(np.isfinite(seps))[0]
        if finite.size:
            i = int(finite[np.argmin(seps[finite])])
            min_sep, pair, t_min = float(seps[i]), pairs[i], float(truth.times_s[i])
        if truth.min_separation_m is not None and (min_sep is None or truth.min_separation_m <= min_sep):
            min_sep = float(truth.min_separation_m)
            pair = truth.min_separation_pair or pair
            t_min = truth.min_separation_time_s if truth.min_separation_time_s is not None else t_min
        if truth.collisions is not None:
            collisions = int(truth.collisions)
        elif truth.collision_radius_m is not None:
            collisions = count_episodes_below(seps, truth.collision_radius_m)
        violations = count_episodes_below(seps, safety_distance_m)
        if violations == 0 and min_sep is not None and min_sep < safety_distance_m:
            violations = 1  # the recorder's own (denser) minimum went below where the samples did not
        landed = landed_flags(truth)
        final_best, final_id, final_shape = final_formation_errors(truth, phases)
    all_landed = bool(landed) and all(landed.get(i, False) for i in drone_ids)
    if truth is not None and not all_landed:
        reasons.append("not landed: " + ", ".join(str(i) for i in drone_ids if not landed.get(i, False)))
    if collisions > 0:
        reasons.append(f"{collisions} collision(s)")
    if violations > 0:
        where = f", drones {pair[0]}-{pair[1]}" if pair else ""
        when = f" at {t_min:.1f} s" if t_min is not None else ""
        reasons.append(f"{violations} dip(s) below the safety distance {safety_distance_m:g} m "
                       f"(min {min_sep:.2f} m{where}{when})")
    if not mission_completed:
        reasons.append("mission not completed")
    stats = [loop_stats[i] for i in drone_ids if i in loop_stats]
    missing = tuple(i for i in drone_ids if i not in loop_stats)
    lam_values = [s.lambda_2 for s in stats if s.lambda_2 is not None and math.isfinite(s.lambda_2)]
    return Summary(
        drones=len(drone_ids),
        min_separation_m=min_sep,
        safety_distance_m=float(safety_distance_m),
        collisions=collisions,
        final_formation_error_m=final_best,
        all_landed=all_landed,
        max_deadline_miss_ratio=max((s.deadline_miss_ratio for s in stats), default=None),
        max_tick_p99_ms=max((s.tick_p99_ms for s in stats), default=None),
        lambda_2=min(lam_values) if lam_values else lambda_2_config,
        mission_completed=mission_completed,
        truth_source=source,
        lambda_2_config=lambda_2_config,
        final_formation_error_id_slots_m=final_id,
        final_formation_shape=final_shape,
        min_separation_pair=pair,
        min_separation_time_s=t_min,
        separation_violations=violations,
        landed=landed,
        agents_reported=tuple(s.drone_id for s in stats),
        agents_missing_stats=missing,
        agent_exit_codes=dict(agent_exit_codes or {}),
        agents_exited_early=tuple(agents_exited_early),
        phases=tuple({"name": p.name, "start_s": p.start_s, "end_s": p.end_s} for p in phases),
        failure_reasons=tuple(reasons),
        duration_s=duration_s,
        run_dir=run_dir,
        estimate_error_p95_m=max((e["p95_m"] for e in (estimate_errors_by_id or {}).values()), default=None),
        estimate_errors=dict(estimate_errors_by_id or {}),
        mock_realtime_factor=mock_realtime_factor,
        scheduling=dict(scheduling or {}),
        notes=tuple(notes),
        overload=overload_figures(loop_stats),
        network=dict(network or {}),
    )


def overload_figures(loop_stats: Mapping[int, AgentLoopStats]) -> dict[str, Any]:
    """The worst agent's in-flight figures that say whether it kept up (misses, own-state and
    neighbour ages, CPU share of one core) and the ticks its overload caution capped or held."""
    flights = {i: (s.raw.get("in_flight") or {}) for i, s in loop_stats.items()}

    def worst(key: str) -> tuple[float | None, int | None]:
        vals = [(float(f[key]), i) for i, f in flights.items() if isinstance(f.get(key), (int, float))]
        return max(vals) if vals else (None, None)

    out: dict[str, Any] = {}
    for key in ("deadline_miss_ratio", "own_state_age_p99_ms", "neighbour_age_p99_ms", "cpu_share_of_core"):
        value, drone = worst(key)
        out[f"max_in_flight_{key}"] = value
        out[f"max_in_flight_{key}_drone"] = drone
    capped = {i: int(f.get("overload_ticks") or 0) for i, f in flights.items()}
    held = {i: int(f.get("overload_holds") or 0) for i, f in flights.items()}
    out["overload_ticks"] = sum(capped.values())
    out["overload_holds"] = sum(held.values())
    out["overloaded_drones"] = sorted(i for i in flights if capped[i] or held[i])
    return out


# --- files ------------------------------------------------------------------------------
def parse_loop_stats(data: Mapping[str, Any]) -> AgentLoopStats:
    """Validate one agent's loop_stats.json (clear KeyError/ValueError on a bad file)."""

    def num(key: str, default: float | None = None) -> float:
        v = data.get(key, default)
        if v is None:
            raise KeyError(key)
        return float(v)

    lam = data.get("lambda_2")
    fallbacks = data.get("fallbacks") or {}
    return AgentLoopStats(
        drone_id=int(data["drone_id"]),
        ticks=int(num("ticks")),
        deadline_misses=int(num("deadline_misses")),
        deadline_miss_ratio=num("deadline_miss_ratio"),
        tick_p50_ms=num("tick_p50_ms"),
        tick_p99_ms=num("tick_p99_ms"),
        skipped_ticks=int(num("skipped_ticks", 0)),
        fallbacks={str(k): int(v) for k, v in dict(fallbacks).items()},
        lambda_2=None if lam is None else float(lam),
        raw=dict(data),
    )


def load_loop_stats(log_dir: Path, drone_ids: Sequence[int]) -> tuple[dict[int, AgentLoopStats], list[str]]:
    """Read log_dir/agent-N/loop_stats.json for every id; unreadable files become warnings."""
    out: dict[int, AgentLoopStats] = {}
    problems: list[str] = []
    for i in drone_ids:
        path = log_dir / f"agent-{i}" / "loop_stats.json"
        if not path.exists():
            problems.append(f"{path}: missing")
            continue
        try:
            out[i] = parse_loop_stats(json.loads(path.read_text()))
        except (OSError, ValueError, KeyError, TypeError) as e:
            problems.append(f"{path}: unreadable ({type(e).__name__}: {e})")
    return out, problems


def write_truth_npz(path: Path, truth: Truth) -> None:
    """The launcher's own truth format (used for autopilot reports, and as the run's archive)."""
    meta = {
        "source": truth.source,
        "ids": list(truth.ids),
        "min_separation_m": truth.min_separation_m,
        "min_separation_pair": list(truth.min_separation_pair) if truth.min_separation_pair else None,
        "min_separation_time_s": truth.min_separation_time_s,
        "collisions": truth.collisions,
        "collision_radius_m": truth.collision_radius_m,
    }
    arrays: dict[str, Any] = {"times_s": truth.times_s, "pos_ned_m": truth.pos_ned_m, "meta": json.dumps(meta)}
    if truth.armed is not None:
        arrays["armed"] = truth.armed
    if truth.monotonic_s is not None:
        arrays["monotonic_s"] = truth.monotonic_s
    if truth.on_ground is not None:
        arrays["on_ground"] = truth.on_ground
    np.savez_compressed(path, **arrays)


def read_truth_npz(path: Path) -> Truth:
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        pair = meta.get("min_separation_pair")
        return Truth(
            times_s=np.asarray(z["times_s"], dtype=float),
            ids=tuple(int(i) for i in meta["ids"]),
            pos_ned_m=np.asarray(z["pos_ned_m"], dtype=float),
            armed=np.asarray(z["armed"], dtype=bool) if "armed" in z.files else None,
            source=str(meta.get("source", "unknown")),
            min_separation_m=meta.get("min_separation_m"),
            min_separation_pair=tuple(pair) if pair else None,  # type: ignore[arg-type]
            min_separation_time_s=meta.get("min_separation_time_s"),
            collisions=meta.get("collisions"),
            collision_radius_m=meta.get("collision_radius_m"),
            monotonic_s=np.asarray(z["monotonic_s"], dtype=float) if "monotonic_s" in z.files else None,
            on_ground=np.asarray(z["on_ground"], dtype=np.int8) if "on_ground" in z.files else None,
        )


def truth_from_samples(
    samples: Sequence[tuple[float, int, float, float, float]],
    ids: Sequence[int],
    *,
    source: str,
    period_s: float = 0.1,
    armed_samples: Sequence[tuple[float, int, bool]] = (),
) -> Truth:
    """Resample (t, id, n, e, d) reports (e.g. the agents' published autopilot positions) onto a
    common clock: each vehicle's latest report at or before every tick (NaN before its first,
    and NaN when its last report is older than 1 s, so a silent vehicle is not frozen in place)."""
    ids = tuple(sorted(ids))
    if not samples:
        return Truth(np.zeros(0), ids, np.zeros((0, len(ids), 3)), source=source)
    t0 = min(s[0] for s in samples)
    t1 = max(s[0] for s in samples)
    grid = np.arange(t0, t1 + 1e-9, period_s)
    if grid[-1] < t1:  # the newest reports (e.g. the final landed state) always get a sample
        grid = np.append(grid, t1)
    pos = np.full((grid.size, len(ids), 3), np.nan)
    index = {v: k for k, v in enumerate(ids)}
    per: dict[int, list[tuple[float, float, float, float]]] = {v: [] for v in ids}
    for t, vid, n, e, d in samples:
        if vid in per:
            per[vid].append((t, n, e, d))
    for vid, rows in per.items():
        if not rows:
            continue
        arr = np.array(sorted(rows))
        j = np.searchsorted(arr[:, 0], grid, side="right") - 1
        valid = (j >= 0) & (grid - arr[np.clip(j, 0, None), 0] <= 1.0)
        pos[valid, index[vid], :] = arr[j[valid], 1:4]
    armed = None
    if armed_samples:
        armed = np.zeros((grid.size, len(ids)), dtype=bool)
        for vid in ids:
            rows_a = sorted((t, a) for t, v, a in armed_samples if v == vid)
            if not rows_a:
                continue
            ta = np.array([r[0] for r in rows_a])
            va = np.array([r[1] for r in rows_a], dtype=bool)
            j = np.searchsorted(ta, grid, side="right") - 1
            armed[:, index[vid]] = np.where(j >= 0, va[np.clip(j, 0, None)], False)
    return Truth(grid, ids, pos, armed=armed, source=source)


# --- figures ----------------------------------------------------------------------------
def plot_run(
    path: Path,
    truth: Truth,
    phases: Sequence[PhaseSpan],
    safety_distance_m: float,
    title: str = "swarm-sim run",
) -> None:
    """One PNG: top-down trajectories, separation vs safety distance, formation error over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seps, _ = separation_series(truth)
    ferr = formation_error_series(truth, phases)
    t = truth.times_s - (truth.times_s[0] if truth.times_s.size else 0.0)
    t_off = truth.times_s[0] if truth.times_s.size else 0.0
    fig, axes = plt.subplots(1, 3, figsize=(17, 5.2))
    ax = axes[0]
    for k, vid in enumerate(truth.ids):
        n, e = truth.pos_ned_m[:, k, 0], truth.pos_ned_m[:, k, 1]
        (line,) = ax.plot(e, n, lw=1.2, label=f"drone {vid}")
        known = np.nonzero(np.isfinite(n))[0]
        if known.size:
            ax.plot(e[known[0]], n[known[0]], "o", color=line.get_color(), ms=5)
            ax.plot(e[known[-1]], n[known[-1]], "s", color=line.get_color(), ms=5)
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_title("top-down trajectories (o start, s end)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    ax = axes[1]
    ax.plot(t, seps, lw=1.0, label="min pairwise separation")
    ax.axhline(safety_distance_m, color="r", ls="--", label=f"safety distance {safety_distance_m:g} m")
    if truth.collision_radius_m:
        ax.axhline(truth.collision_radius_m, color="k", ls=":", label=f"collision {truth.collision_radius_m:g} m")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("separation [m]")
    ax.set_title(f"ground-truth separation ({truth.source})")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax = axes[2]
    ax.plot(t, ferr, lw=1.0, color="tab:green")
    for ph in phases:
        ax.axvline(ph.start_s - t_off, color="0.7", lw=0.8)
        ax.text(ph.start_s - t_off, 1.0, ph.name, rotation=90, va="top", fontsize=7,
                transform=ax.get_xaxis_transform())
    ax.set_xlabel("time [s]")
    ax.set_ylabel("RMS shape error [m]")
    ax.set_title("formation error (translation-aligned)")
    finite = ferr[np.isfinite(ferr)]
    ax.set_ylim(0.0, max(0.5, float(np.nanpercentile(finite, 99)) * 1.1) if finite.size else 1.0)
    ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_loops(
    path: Path,
    loop_stats: Mapping[int, AgentLoopStats],
    rate_hz: float | None = None,
    health: Mapping[int, NDArray[np.float64]] | None = None,
) -> None:
    """Per-agent loop figures. Top: tick p50/p99 against the period, deadline-miss ratio,
    command source / fallbacks (from loop_stats.json). Bottom, when the agents' 1 Hz health was
    heard: tick p99, cumulative deadline-miss ratio and lambda_2 over time, one line per agent
    (health rows: t_s, miss_ratio, p99_ms, fresh_neighbours, lambda_2)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ids = sorted(loop_stats)
    rows = 2 if health else 1
    fig, axes_grid = plt.subplots(rows, 3, figsize=(15, 4.2 * rows), squeeze=False)
    axes = axes_grid[0]
    x = np.arange(len(ids))
    p50 = [loop_stats[i].tick_p50_ms for i in ids]
    p99 = [loop_stats[i].tick_p99_ms for i in ids]
    axes[0].bar(x - 0.2, p50, 0.4, label="p50")
    axes[0].bar(x + 0.2, p99, 0.4, label="p99")
    if rate_hz:
        axes[0].axhline(1000.0 / rate_hz, color="r", ls="--", label=f"period {1000.0 / rate_hz:g} ms")
    axes[0].set_ylabel("tick compute [ms]")
    axes[0].set_title("tick time")
    axes[1].bar(x, [100.0 * loop_stats[i].deadline_miss_ratio for i in ids], color="tab:red")
    axes[1].set_ylabel("deadline misses [%]")
    axes[1].set_title("deadline-miss ratio")
    kinds = sorted({k for i in ids for k in loop_stats[i].fallbacks})
    bottom = np.zeros(len(ids))
    for kind in kinds:
        vals = np.array([loop_stats[i].fallbacks.get(kind, 0) for i in ids], dtype=float)
        axes[2].bar(x, vals, bottom=bottom, label=kind)
        bottom += vals
    axes[2].set_ylabel("ticks")
    axes[2].set_title("command source / fallbacks")
    for ax in axes:
        ax.set_xticks(x, [str(i) for i in ids])
        ax.set_xlabel("drone")
        ax.grid(alpha=0.3, axis="y")
    axes[0].legend(fontsize=7)
    if kinds:
        axes[2].legend(fontsize=7)
    if health:
        bottom_axes = axes_grid[1]
        for i, h in sorted(health.items()):
            if h.ndim != 2 or h.shape[0] == 0:
                continue
            bottom_axes[0].plot(h[:, 0], h[:, 2], lw=1, label=f"drone {i}")
            bottom_axes[1].plot(h[:, 0], 100.0 * h[:, 1], lw=1, label=f"drone {i}")
            bottom_axes[2].plot(h[:, 0], h[:, 4], lw=1, label=f"drone {i}")
        if rate_hz:
            bottom_axes[0].axhline(1000.0 / rate_hz, color="r", ls="--", lw=0.8)
        for ax, title, ylabel in zip(bottom_axes, ("tick p99 over time", "deadline misses so far", "lambda_2 seen"),
                                     ("ms", "%", "lambda_2")):
            ax.set_title(title)
            ax.set_xlabel("time [s]")
            ax.set_ylabel(ylabel)
            ax.grid(alpha=0.3)
        bottom_axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def format_report(summary: Summary) -> str:
    """The human-readable end-of-run report the launcher prints."""

    def f(v: float | None, unit: str = "", fmt: str = ".3f") -> str:
        return "n/a" if v is None else f"{v:{fmt}}{unit}"

    lines = [
        f"swarm-sim: {'OK' if summary.ok else 'FAILED'}  ({summary.drones} drones, truth: {summary.truth_source})",
        f"  mission completed        {summary.mission_completed}",
        f"  min separation           {f(summary.min_separation_m, ' m')}"
        + (f" (drones {summary.min_separation_pair[0]}-{summary.min_separation_pair[1]})" if summary.min_separation_pair else "")
        + f"  safety distance {summary.safety_distance_m:g} m, dips below: {summary.separation_violations}",
        f"  collisions               {summary.collisions if summary.collisions >= 0 else 'unknown'}",
        f"  final formation error    {f(summary.final_formation_error_m, ' m')} RMS"
        + (f" ({summary.final_formation_shape})" if summary.final_formation_shape else ""),
        f"  all landed               {summary.all_landed}",
        f"  max deadline-miss ratio  {f(summary.max_deadline_miss_ratio, '', '.4%') if summary.max_deadline_miss_ratio is not None else 'n/a'}",
        f"  max tick p99             {f(summary.max_tick_p99_ms, ' ms', '.2f')}",
        f"  lambda_2                 {f(summary.lambda_2, '', '.3f')}",
    ]
    if summary.estimate_error_p95_m is not None:
        lines.append(f"  agents' position vs truth p95 {f(summary.estimate_error_p95_m, ' m')} (worst drone)")
    ov = summary.overload
    if ov.get("max_in_flight_deadline_miss_ratio") is not None:
        def worst(key: str, scale: float, unit: str, fmt: str) -> str:
            v = ov.get(f"max_in_flight_{key}")
            return "n/a" if v is None else f"{v * scale:{fmt}}{unit} (drone {ov.get(f'max_in_flight_{key}_drone')})"
        lines.append(f"  worst agent in flight    misses {worst('deadline_miss_ratio', 100, ' %', '.2f')}, "
                     f"own state p99 {worst('own_state_age_p99_ms', 1, ' ms', '.0f')}, "
                     f"neighbours p99 {worst('neighbour_age_p99_ms', 1, ' ms', '.0f')}, "
                     f"CPU {worst('cpu_share_of_core', 100, ' % of a core', '.0f')}")
        if ov.get("overloaded_drones"):
            lines.append(f"  overload                 speed capped {ov['overload_ticks']} ticks, held {ov['overload_holds']} "
                         f"ticks (drones {', '.join(map(str, ov['overloaded_drones']))})")
        else:
            lines.append("  overload                 none")
    if summary.agents_exited_early:
        lines.append(f"  agents exited early      {', '.join(map(str, summary.agents_exited_early))}")
    if summary.agents_missing_stats:
        lines.append(f"  no loop stats from       {', '.join(map(str, summary.agents_missing_stats))}")
    if summary.mock_realtime_factor is not None:
        lines.append(f"  mock real-time factor    {summary.mock_realtime_factor:.2f}")
    if summary.scheduling:
        lines.append("  scheduling               " + ", ".join(f"{k} {v}" for k, v in summary.scheduling.items()))
    for n in summary.notes:
        lines.append(f"  note: {n}")
    for r in summary.failure_reasons:
        lines.append(f"  ! {r}")
    if summary.run_dir:
        lines.append(f"  run folder               {summary.run_dir}")
    return "\n".join(lines)
