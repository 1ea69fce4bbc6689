"""Velocity step response of a real autopilot simulator or of sitl-mock, measured and fitted.

The experiment (identical for every target): take off to 10 m relative, hover 5 s streaming
zero velocity, then velocity steps each held 6 s and followed by 6 s at zero: north 0->2,
north 0->0.5, east 0->1, north 0->-1, down 0->0.5 (descend), down 0->-0.5 (climb) m/s.
SET_POSITION_TARGET_LOCAL_NED (LOCAL_NED, velocity only) streams at 50 Hz from the hover to the
landing command. Recorded at full rate: receipt time (time.monotonic), every setpoint sent
(with its send time), GLOBAL_POSITION_INT and LOCAL_POSITION_NED velocities and time_boot_ms.

Fit, per step and axis (the 0->A rise and the A->0 fall separately), on LOCAL_POSITION_NED
(GLOBAL_POSITION_INT if it came at < 20 Hz), time measured from the send time of the first
changed setpoint to the receipt time of the telemetry (what the agent sees):
FOPDT K, tau, dead time; SOPDT K, wn, zeta, dead time (scipy.optimize.least_squares), RMS
residuals, and model-free figures (5 % dead time, 10-90 % rise, 90 % rise from the command,
overshoot, value after the hold / step, 2 % settling, peak acceleration). A diagnostic third
model, TWO_LAG (unity gain, fast lag + slow tail), catches PI-loop-against-drag responses that
neither FOPDT nor SOPDT describes; `preferred_model` names the simplest model that fits.

Targets: `arducopter` and `px4` start the SITL kit (`--kit`, default $SWARM_SITL_KIT else
../shared/sitl beside the repository); `mock-px4` / `mock-ardupilot` start `sitl-mock --id 1 --profile ...`.
Every flight runs inside a private network namespace: the script re-executes itself under
`unshare -n` (root) or `unshare -rn`, brings lo up, and flies there (`--no-unshare`: the caller
already did so; checked: lo must be the only interface).

    python bench/step_response.py --target px4 --out /tmp/steps/px4
    python bench/step_response.py --analyse /tmp/steps/px4/samples.csv   # re-fit, no flight

Output in --out (default /tmp/steps/<target>): samples.csv (raw), events.json (modes, acks,
STATUSTEXT, timeline), result.json (also printed on stdout: per-step fits, per-axis medians,
telemetry rates and latency, the stack's controller parameters), and, under run/, the
simulator's own logs. Progress on stderr. The fitting functions (fit_fopdt, fit_sopdt,
fit_two_lag, step_metrics, extract_steps, analyse_record, summarise, latency_stats) are pure:
arrays in, dataclasses/dicts out.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import select
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

os.environ["MAVLINK20"] = "1"  # before pymavlink is imported

import numpy as np  # noqa: E402
from scipy.ndimage import uniform_filter1d  # noqa: E402
from scipy.optimize import least_squares  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
AXES = ("N", "E", "D")
TYPE_MASK_VELOCITY_ONLY = 0b110111000111  # 3527: ignore position, acceleration, yaw, yaw rate
MAV_FRAME_LOCAL_NED = 1
PREARM_BIT = 0x10000000  # MAV_SYS_STATUS_PREARM_CHECK
EKF_NEEDED = 0x01 | 0x02 | 0x04 | 0x10 | 0x20  # attitude, vel horiz/vert, pos horiz abs, pos vert abs
PARAMS_OF_INTEREST = {
    "arducopter": ["WPNAV_ACCEL", "WPNAV_ACCEL_Z", "WPNAV_SPEED", "PSC_JERK_XY", "PSC_JERK_Z", "PSC_POSXY_P",
                   "PSC_VELXY_P", "PSC_VELXY_I", "PSC_VELXY_D", "PSC_POSZ_P", "PSC_VELZ_P", "PSC_ACCZ_P",
                   "PSC_ACCZ_I", "GUID_TIMEOUT", "GUID_OPTIONS", "SCHED_LOOP_RATE"],
    "px4": ["MPC_XY_VEL_P_ACC", "MPC_XY_VEL_I_ACC", "MPC_XY_VEL_D_ACC", "MPC_Z_VEL_P_ACC", "MPC_Z_VEL_I_ACC",
            "MPC_Z_VEL_D_ACC", "MPC_XY_P", "MPC_Z_P", "MPC_ACC_HOR", "MPC_ACC_HOR_MAX", "MPC_ACC_UP_MAX",
            "MPC_ACC_DOWN_MAX", "MPC_JERK_MAX", "MPC_XY_VEL_MAX", "SIH_KDV", "SIH_KDW", "SIH_MASS",
            "COM_OF_LOSS_T"],
}
STEPS_M_S: tuple[tuple[int, float], ...] = ((0, 2.0), (0, 0.5), (1, 1.0), (0, -1.0), (2, 0.5), (2, -0.5))
LPN_MIN_RATE_HZ = 20.0


# ----------------------------------------------------------------------------------------
# Pure analysis
# ----------------------------------------------------------------------------------------


def fopdt_unit_step(t_s: np.ndarray, tau_s: float, dead_time_s: float) -> np.ndarray:
    """Unit step response of exp(-d s) / (tau s + 1)."""
    x = np.maximum(np.asarray(t_s, float) - dead_time_s, 0.0)
    return 1.0 - np.exp(-x / max(tau_s, 1e-9))


def sopdt_unit_step(t_s: np.ndarray, wn_rad_s: float, zeta: float, dead_time_s: float) -> np.ndarray:
    """Unit step response of wn^2 exp(-d s) / (s^2 + 2 zeta wn s + wn^2), any zeta > 0."""
    x = np.maximum(np.asarray(t_s, float) - dead_time_s, 0.0)
    if abs(zeta - 1.0) < 1e-4:
        return 1.0 - np.exp(-wn_rad_s * x) * (1.0 + wn_rad_s * x)
    if zeta < 1.0:
        r = math.sqrt(1.0 - zeta * zeta)
        wd = wn_rad_s * r
        return 1.0 - np.exp(-zeta * wn_rad_s * x) * (np.cos(wd * x) + zeta / r * np.sin(wd * x))
    r = math.sqrt(zeta * zeta - 1.0)
    p1, p2 = -wn_rad_s * (zeta - r), -wn_rad_s * (zeta + r)
    return 1.0 + (p2 * np.exp(p1 * x) - p1 * np.exp(p2 * x)) / (p1 - p2)


@dataclass
class FopdtFit:
    """y = y0 + gain step fopdt_unit_step(t, tau_s, dead_time_s); rms_m_s of the residual."""

    gain: float
    tau_s: float
    dead_time_s: float
    rms_m_s: float
    success: bool


@dataclass
class SopdtFit:
    """y = y0 + gain step sopdt_unit_step(t, wn_rad_s, zeta, dead_time_s); rms_m_s of the residual."""

    gain: float
    wn_rad_s: float
    zeta: float
    dead_time_s: float
    rms_m_s: float
    success: bool


@dataclass
class TwoLagFit:
    """step [a (1 - e^{-(t-d)/tau_fast}) + (1 - a)(1 - e^{-(t-d)/tau_slow})], unity DC gain (as an
    integrating velocity loop has): a fast loop plus a slow tail, e.g. a PI loop working off drag.
    Diagnostic, beyond FOPDT/SOPDT."""

    fast_fraction: float
    tau_fast_s: float
    tau_slow_s: float
    dead_time_s: float
    rms_m_s: float
    success: bool


@dataclass
class StepMetrics:
    """Model-free figures, relative to the commanded step (response r = (y - y0) / step)."""

    dead_time_5pct_s: float | None
    rise_10_90_s: float | None
    rise_90_from_cmd_s: float | None
    overshoot_pct: float  # (max r - r_final) / r_final on r smoothed over 5 samples, 0 if none
    value_after_hold_over_step: float  # r_final: mean r over the last 0.5 s of the hold
    settling_2pct_s: float | None  # last exit of smoothed r from r_final +- 0.02 (None: never settled)
    peak_accel_m_s2: float  # max |dy/dt|, 0.1 s smoothing
    n_samples: int


def _crossing_s(t_s: np.ndarray, r: np.ndarray, level: float) -> float | None:
    """First time r reaches level (linear interpolation between samples)."""
    idx = np.nonzero(r >= level)[0]
    if idx.size == 0:
        return None
    i = int(idx[0])
    if i == 0:
        return float(t_s[0])
    t0, t1, r0, r1 = t_s[i - 1], t_s[i], r[i - 1], r[i]
    return float(t0 + (level - r0) * (t1 - t0) / (r1 - r0)) if r1 != r0 else float(t1)


def step_metrics(t_s: np.ndarray, y: np.ndarray, y0: float, step: float, hold_s: float) -> StepMetrics:
    """Model-free step figures; t_s from the step command, y measured, step = commanded change."""
    t_s, y = np.asarray(t_s, float), np.asarray(y, float)
    r = (y - y0) / step
    final = r[t_s >= hold_s - 0.5]
    r_final = float(np.mean(final)) if final.size else float(r[-1])
    t10, t90 = _crossing_s(t_s, r, 0.1), _crossing_s(t_s, r, 0.9)
    rs = uniform_filter1d(r, size=5, mode="nearest") if r.size >= 5 else r  # ~0.1 s at 50 Hz: noise
    overshoot = max(0.0, (float(np.max(rs)) - r_final) / r_final * 100.0) if r_final > 0 else 0.0
    outside = np.nonzero(np.abs(rs - r_final) > 0.02)[0]
    if outside.size == 0:
        settling: float | None = float(t_s[0])
    elif outside[-1] + 1 < t_s.size:
        settling = float(t_s[outside[-1] + 1])
    else:
        settling = None
    peak_accel = 0.0
    if t_s.size > 4 and t_s[-1] - t_s[0] > 0.3:
        grid = np.arange(t_s[0], t_s[-1], 0.01)
        yg = np.interp(grid, t_s, y)
        k = 10  # 0.1 s moving average, then central difference
        ys = np.convolve(yg, np.ones(k) / k, mode="valid")
        if ys.size > 2:
            peak_accel = float(np.max(np.abs(np.gradient(ys, 0.01))))
    return StepMetrics(
        dead_time_5pct_s=_crossing_s(t_s, r, 0.05),
        rise_10_90_s=None if t10 is None or t90 is None else t90 - t10,
        rise_90_from_cmd_s=t90,
        overshoot_pct=overshoot,
        value_after_hold_over_step=r_final,
        settling_2pct_s=settling,
        peak_accel_m_s2=peak_accel,
        n_samples=int(t_s.size),
    )


def fit_fopdt(t_s: np.ndarray, y: np.ndarray, y0: float, step: float) -> FopdtFit:
    """Least-squares FOPDT y = y0 + K step (1 - exp(-(t - d) / tau)), multi-start."""
    t_s, y = np.asarray(t_s, float), np.asarray(y, float)

    def res(p: np.ndarray) -> np.ndarray:
        return y0 + p[0] * step * fopdt_unit_step(t_s, p[1], p[2]) - y

    best = None
    for tau0 in (0.15, 0.5, 1.5):
        for d0 in (0.02, 0.15, 0.4):
            sol = least_squares(res, [1.0, tau0, d0], bounds=([0.05, 0.005, 0.0], [5.0, 30.0, 3.0]), x_scale=[1.0, 0.3, 0.1])
            if best is None or sol.cost < best.cost:
                best = sol
    assert best is not None
    rms = float(np.sqrt(np.mean(best.fun**2)))
    return FopdtFit(float(best.x[0]), float(best.x[1]), float(best.x[2]), rms, bool(best.success))


def fit_sopdt(t_s: np.ndarray, y: np.ndarray, y0: float, step: float, tau_hint_s: float = 0.5) -> SopdtFit:
    """Least-squares SOPDT K wn^2 / (s^2 + 2 zeta wn s + wn^2) e^{-ds}, multi-start."""
    t_s, y = np.asarray(t_s, float), np.asarray(y, float)

    def res(p: np.ndarray) -> np.ndarray:
        return y0 + p[0] * step * sopdt_unit_step(t_s, p[1], p[2], p[3]) - y

    best = None
    w_hint = 1.0 / max(tau_hint_s, 0.02)
    for w0 in (0.7 * w_hint, 1.5 * w_hint, 3.0 * w_hint):
        for z0 in (0.5, 0.85, 1.3, 2.5):
            for d0 in (0.02, 0.2):
                p0 = [1.0, min(max(w0, 0.11), 99.0), z0, d0]
                sol = least_squares(res, p0, bounds=([0.05, 0.1, 0.05, 0.0], [5.0, 100.0, 8.0, 3.0]),
                                    x_scale=[1.0, 1.0, 0.3, 0.1])
                if best is None or sol.cost < best.cost:
                    best = sol
    assert best is not None
    rms = float(np.sqrt(np.mean(best.fun**2)))
    return SopdtFit(float(best.x[0]), float(best.x[1]), float(best.x[2]), float(best.x[3]), rms, bool(best.success))


def fit_two_lag(t_s: np.ndarray, y: np.ndarray, y0: float, step: float, fo: FopdtFit | None = None) -> TwoLagFit:
    """Least-squares TwoLagFit (unity gain), multi-start (also from a FOPDT fit, if given)."""
    t_s, y = np.asarray(t_s, float), np.asarray(y, float)

    def res(p: np.ndarray) -> np.ndarray:
        u = p[0] * fopdt_unit_step(t_s, p[1], p[3]) + (1.0 - p[0]) * fopdt_unit_step(t_s, p[2], p[3])
        return y0 + step * u - y

    starts = [[a0, 0.3, ts0, d0] for a0 in (0.6, 0.9) for ts0 in (1.5, 5.0) for d0 in (0.05, 0.25)]
    if fo is not None:
        starts += [[0.97, min(max(fo.tau_s, 0.006), 4.9), 5.0, min(fo.dead_time_s, 2.9)],
                   [0.7, min(max(0.6 * fo.tau_s, 0.006), 4.9), 3.0 * max(fo.tau_s, 0.1), min(fo.dead_time_s, 2.9)]]
    best = None
    for p0 in starts:
        sol = least_squares(res, p0, bounds=([0.0, 0.005, 0.05, 0.0], [1.0, 5.0, 100.0, 3.0]), x_scale=[0.3, 0.1, 1.0, 0.1])
        if best is None or sol.cost < best.cost:
            best = sol
    assert best is not None
    x = best.x
    if x[1] > x[2]:  # keep "fast" the faster one
        x = np.array([1.0 - x[0], x[2], x[1], x[3]])
    rms = float(np.sqrt(np.mean(best.fun**2)))
    return TwoLagFit(float(x[0]), float(x[1]), float(x[2]), float(x[3]), rms, bool(best.success))


@dataclass
class StepEvent:
    """One commanded change on one axis: send time of the first changed setpoint."""

    axis: int
    t_cmd_s: float  # monotonic send time
    u_before_m_s: float
    u_after_m_s: float
    hold_s: float  # until the next change on any axis, or the end of the setpoint stream

    @property
    def kind(self) -> str:
        return "rise" if abs(self.u_after_m_s) > abs(self.u_before_m_s) else "fall"


def extract_steps(t_sp_s: np.ndarray, cmd_m_s: np.ndarray, max_hold_s: float = 6.0) -> list[StepEvent]:
    """Step events from the setpoint stream (t_sp_s: send times, cmd_m_s: (n, 3) NED)."""
    t_sp_s, cmd_m_s = np.asarray(t_sp_s, float), np.asarray(cmd_m_s, float)
    changes: list[tuple[int, int]] = []
    for i in range(1, len(t_sp_s)):
        for a in range(3):
            if cmd_m_s[i, a] != cmd_m_s[i - 1, a]:
                changes.append((i, a))
    change_idx = sorted({i for i, _ in changes})
    events = []
    for i, a in changes:
        later = [j for j in change_idx if j > i]
        t_end = t_sp_s[later[0]] if later else t_sp_s[-1]
        events.append(StepEvent(a, float(t_sp_s[i]), float(cmd_m_s[i - 1, a]), float(cmd_m_s[i, a]),
                                float(min(max_hold_s, t_end - t_sp_s[i]))))
    return events


def preferred_model(fo: FopdtFit, so: SopdtFit, m: StepMetrics, step: float, tl: TwoLagFit | None = None) -> str:
    """Simplest model that fits. SOPDT over FOPDT if the response overshoots > 2 % and the SOPDT
    fit is underdamped (zeta < 1: the overshoot is systematic, not noise), or if SOPDT's RMS is
    < 0.7 x FOPDT's while FOPDT misfits materially (RMS > 1 % of the step). TWO_LAG over the
    winner by the same RMS rule (a slow tail that neither captures)."""
    best, rms = "FOPDT", fo.rms_m_s
    if (m.overshoot_pct > 2.0 and so.zeta < 1.0) or (so.rms_m_s < 0.7 * fo.rms_m_s and fo.rms_m_s > 0.01 * abs(step)):
        best, rms = "SOPDT", so.rms_m_s
    if tl is not None and tl.rms_m_s < 0.7 * rms and rms > 0.01 * abs(step):
        best = "TWO_LAG"
    return best


def analyse_step(t_s: np.ndarray, y: np.ndarray, ev: StepEvent, baseline_s: float = 0.5) -> dict[str, Any] | None:
    """Fit one step; t_s receipt times (monotonic), y measured velocity on ev.axis."""
    t_rel = np.asarray(t_s, float) - ev.t_cmd_s
    y = np.asarray(y, float)
    pre = (t_rel >= -baseline_s) & (t_rel <= 0.0)
    win = (t_rel >= 0.0) & (t_rel <= ev.hold_s)
    if pre.sum() < 2 or win.sum() < 10:
        return None
    y0 = float(np.median(y[pre]))
    step = ev.u_after_m_s - ev.u_before_m_s
    tw, yw = t_rel[win], y[win]
    m = step_metrics(tw, yw, y0, step, ev.hold_s)
    fo = fit_fopdt(tw, yw, y0, step)
    so = fit_sopdt(tw, yw, y0, step, tau_hint_s=fo.tau_s)
    tl = fit_two_lag(tw, yw, y0, step, fo)
    return {
        "axis": AXES[ev.axis],
        "kind": ev.kind,
        "u_from_m_s": ev.u_before_m_s,
        "u_to_m_s": ev.u_after_m_s,
        "step_m_s": step,
        "y0_m_s": y0,
        "hold_s": ev.hold_s,
        "fopdt": asdict(fo),
        "sopdt": asdict(so),
        "two_lag": asdict(tl),
        "metrics": asdict(m),
        "peak_accel_over_step_1_s": m.peak_accel_m_s2 / abs(step),
        "preferred_model": preferred_model(fo, so, m, step, tl),
    }


def _cross_axis_peaks(t_s: np.ndarray, v: np.ndarray, ev: StepEvent, baseline_s: float = 0.5) -> dict[str, float]:
    """Peak |deviation| from the pre-step value of the other two axes during the hold."""
    t_rel = t_s - ev.t_cmd_s
    pre = (t_rel >= -baseline_s) & (t_rel <= 0.0)
    win = (t_rel >= 0.0) & (t_rel <= ev.hold_s)
    out = {}
    for a in range(3):
        if a != ev.axis and pre.any() and win.any():
            out[AXES[a]] = float(np.max(np.abs(v[win, a] - np.median(v[pre, a]))))
    return out


def analyse_record(t_sp_s: np.ndarray, cmd_m_s: np.ndarray, t_lpn_s: np.ndarray, v_lpn_m_s: np.ndarray,
                   t_gpi_s: np.ndarray, v_gpi_m_s: np.ndarray, max_hold_s: float = 6.0) -> dict[str, Any]:
    """Steps from the setpoints, source choice (LPN if >= 20 Hz), per-step fits and per-axis summary."""
    events = extract_steps(t_sp_s, cmd_m_s, max_hold_s)
    span = (t_sp_s[0], t_sp_s[-1]) if len(t_sp_s) else (0.0, 0.0)

    def rate(t: np.ndarray) -> float:
        inside = t[(t >= span[0]) & (t <= span[1])]
        return float((inside.size - 1) / (inside[-1] - inside[0])) if inside.size > 2 else 0.0

    rates = {"LOCAL_POSITION_NED": rate(t_lpn_s), "GLOBAL_POSITION_INT": rate(t_gpi_s)}
    use_lpn = rates["LOCAL_POSITION_NED"] >= LPN_MIN_RATE_HZ
    t_v, v = (t_lpn_s, v_lpn_m_s) if use_lpn else (t_gpi_s, v_gpi_m_s)
    steps = []
    for ev in events:
        r = analyse_step(t_v, v[:, ev.axis], ev)
        if r is not None:
            r["cross_axis_peak_m_s"] = _cross_axis_peaks(t_v, v, ev)
            steps.append(r)
    sp_dt = np.diff(t_sp_s) if len(t_sp_s) > 1 else np.array([0.0])
    in_span = t_v[(t_v >= span[0]) & (t_v <= span[1])]
    tel_gap = float(np.max(np.diff(in_span))) if in_span.size > 1 else None
    hover_std = None
    if events and len(t_sp_s):  # the zero-velocity hover before the first step, minus its first second
        h = (t_v >= t_sp_s[0] + 1.0) & (t_v < events[0].t_cmd_s)
        if h.sum() > 10:
            hover_std = {AXES[a]: float(np.std(v[h, a])) for a in range(3)}
    return {
        "hover_velocity_std_m_s": hover_std,
        "velocity_source": "LOCAL_POSITION_NED" if use_lpn else "GLOBAL_POSITION_INT",
        "telemetry_rate_hz": rates,
        "setpoint_interval_s": {"median": float(np.median(sp_dt)), "p99": float(np.percentile(sp_dt, 99)),
                                "max": float(np.max(sp_dt)), "n": int(len(t_sp_s))},
        "telemetry_max_gap_s": tel_gap,  # > ~0.1 s: a stall (host, link or simulator) during the steps
        "steps": steps,
        "summary": summarise(steps),
    }


def _median(vals: Sequence[float | None]) -> float | None:
    v = [x for x in vals if x is not None and math.isfinite(x)]
    return float(np.median(v)) if v else None


def summarise(steps: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Per axis (N, E, D): medians over all its steps (rise and fall) of the fitted and model-free figures."""
    out: dict[str, Any] = {}
    for ax in AXES:
        s = [x for x in steps if x["axis"] == ax]
        if not s:
            continue
        out[ax] = {
            "n_steps": len(s),
            "K": _median([x["fopdt"]["gain"] for x in s]),
            "tau_s": _median([x["fopdt"]["tau_s"] for x in s]),
            "dead_time_s": _median([x["fopdt"]["dead_time_s"] for x in s]),
            "fopdt_rms_m_s": _median([x["fopdt"]["rms_m_s"] for x in s]),
            "sopdt_K": _median([x["sopdt"]["gain"] for x in s]),
            "wn_rad_s": _median([x["sopdt"]["wn_rad_s"] for x in s]),
            "zeta": _median([x["sopdt"]["zeta"] for x in s]),
            "sopdt_dead_time_s": _median([x["sopdt"]["dead_time_s"] for x in s]),
            "sopdt_rms_m_s": _median([x["sopdt"]["rms_m_s"] for x in s]),
            "dead_time_5pct_s": _median([x["metrics"]["dead_time_5pct_s"] for x in s]),
            "rise_10_90_s": _median([x["metrics"]["rise_10_90_s"] for x in s]),
            "rise_90_from_cmd_s": _median([x["metrics"]["rise_90_from_cmd_s"] for x in s]),
            "overshoot_pct": _median([x["metrics"]["overshoot_pct"] for x in s]),
            "settling_2pct_s": _median([x["metrics"]["settling_2pct_s"] for x in s]),
            "value_after_hold_over_step": _median([x["metrics"]["value_after_hold_over_step"] for x in s]),
            "two_lag_rms_m_s": _median([x["two_lag"]["rms_m_s"] for x in s]),
            "two_lag_fast_fraction": _median([x["two_lag"]["fast_fraction"] for x in s]),
            "two_lag_tau_fast_s": _median([x["two_lag"]["tau_fast_s"] for x in s]),
            "two_lag_tau_slow_s": _median([x["two_lag"]["tau_slow_s"] for x in s]),
            "preferred_model_votes": {m: sum(1 for x in s if x["preferred_model"] == m) for m in ("FOPDT", "SOPDT", "TWO_LAG")},
        }
    return out


# ----------------------------------------------------------------------------------------
# CSV
# ----------------------------------------------------------------------------------------

CSV_FIELDS = ("t_mono_s", "kind", "time_boot_ms", "vn_m_s", "ve_m_s", "vd_m_s", "pos_n_m", "pos_e_m", "pos_d_m")


def read_samples(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """samples.csv -> {kind: (t_s (n,), v_m_s (n, 3), time_boot_ms (n,), pos_ned_m (n, 3))} for SP,
    LPN, GPI; NaN where a column is empty or absent."""
    rows: dict[str, list[list[float]]] = {"SP": [], "LPN": [], "GPI": []}

    def num(r: dict[str, str], k: str) -> float:
        x = r.get(k) or ""
        return float(x) if x else float("nan")

    cols = ("t_mono_s", "vn_m_s", "ve_m_s", "vd_m_s", "time_boot_ms", "pos_n_m", "pos_e_m", "pos_d_m")
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            if r["kind"] in rows:
                rows[r["kind"]].append([num(r, k) for k in cols])
    out = {}
    for k, v in rows.items():
        a = np.array(v, float).reshape(-1, len(cols))
        out[k] = (a[:, 0], a[:, 1:4], a[:, 4], a[:, 5:8])
    return out


def velocity_position_consistency(t_s: np.ndarray, v_m_s: np.ndarray, pos_m: np.ndarray,
                                  events: Sequence[StepEvent], skip_s: float = 2.0) -> list[dict[str, Any]]:
    """Per step, after skip_s: the mean reported velocity on the step's axis against the slope of
    the reported position (an estimator whose velocity disagrees with its own position shows here)."""
    out = []
    for ev in events:
        m = (t_s >= ev.t_cmd_s + skip_s) & (t_s <= ev.t_cmd_s + ev.hold_s) & np.isfinite(pos_m[:, ev.axis])
        if m.sum() < 10:
            continue
        out.append({"axis": AXES[ev.axis], "u_from_m_s": ev.u_before_m_s, "u_to_m_s": ev.u_after_m_s,
                    "mean_velocity_m_s": float(np.mean(v_m_s[m, ev.axis])),
                    "position_slope_m_s": float(np.polyfit(t_s[m], pos_m[m, ev.axis], 1)[0])})
    return out


def analyse_csv(path: Path, max_hold_s: float = 6.0) -> dict[str, Any]:
    """analyse_record, latency_stats and velocity_position_consistency of a samples.csv."""
    s = read_samples(path)
    res = analyse_record(s["SP"][0], s["SP"][1], s["LPN"][0], s["LPN"][1], s["GPI"][0], s["GPI"][1], max_hold_s)
    span = (float(s["SP"][0][0]), float(s["SP"][0][-1])) if s["SP"][0].size else None
    res["telemetry_latency"] = {k: latency_stats(s[k][0], s[k][2], span) for k in ("LPN", "GPI")}
    res["velocity_vs_position_slope"] = velocity_position_consistency(
        s["LPN"][0], s["LPN"][1], s["LPN"][3], extract_steps(s["SP"][0], s["SP"][1], max_hold_s))
    return res


# ----------------------------------------------------------------------------------------
# Flight
# ----------------------------------------------------------------------------------------


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


@dataclass
class Profile:
    """What differs between the ArduPilot and PX4 flows."""

    name: str  # "ardupilot" | "px4"
    url: str
    sysid: int = 1
    need_ekf: bool = False  # wait for EKF_STATUS_REPORT flags (real ArduCopter)


class Flight:
    """One vehicle over one pymavlink link; single-threaded pump that streams setpoints at rate_hz."""

    def __init__(self, prof: Profile, t_origin: float, rate_hz: float = 50.0) -> None:
        from pymavlink import mavutil

        self.mavutil = mavutil
        self.prof = prof
        self.t0 = t_origin  # monotonic time of the simulator start (timeline origin)
        self.dt_sp = 1.0 / rate_hz
        self.conn = self._connect(prof.url)
        self.cmd: np.ndarray | None = None  # None: no setpoint stream
        self.next_sp = self.next_hb = time.monotonic()
        self.rows: list[tuple] = []
        self.events: list[dict[str, Any]] = []
        self.timeline: dict[str, float] = {}
        self.acks: list[tuple[float, int, int]] = []
        self.custom_mode: int | None = None
        self.armed = False
        self.health = 0
        self.ekf_flags = 0
        self.rel_alt_m = float("nan")
        self.alt_amsl_m = float("nan")
        self.vd_m_s = float("nan")
        self.heartbeats = 0
        self.have_gpi = False
        self.expect_mode: Callable[[int], bool] | None = None
        self.mode_losses = 0
        self.params: dict[str, tuple[float, int]] = {}
        self.param_values: dict[str, float | None] = {}
        self.target_name = ""

    def _connect(self, url: str) -> Any:
        deadline = time.monotonic() + 20
        while True:
            try:
                return self.mavutil.mavlink_connection(url, source_system=250, source_component=191)
            except OSError as e:
                if time.monotonic() > deadline:
                    raise
                log(f"connect {url}: {e}; retrying")
                time.sleep(0.5)

    def mark(self, name: str) -> None:
        self.timeline[name] = round(time.monotonic() - self.t0, 3)
        log(f"t={self.timeline[name]:7.2f} s  {name}")

    def event(self, kind: str, **kw: Any) -> None:
        e = {"t_s": round(time.monotonic() - self.t0, 3), "kind": kind, **kw}
        self.events.append(e)
        log(f"t={e['t_s']:7.2f} s  {kind} {kw}")

    # -- I/O ------------------------------------------------------------------------------

    def _send_setpoint(self, now: float) -> None:
        assert self.cmd is not None
        vn, ve, vd = (float(x) for x in self.cmd)
        self.conn.mav.set_position_target_local_ned_send(
            int((now - self.t0) * 1000) & 0xFFFFFFFF, self.prof.sysid, 1, MAV_FRAME_LOCAL_NED,
            TYPE_MASK_VELOCITY_ONLY, 0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0)
        self.rows.append((now, "SP", "", vn, ve, vd, "", "", ""))

    def _handle(self, m: Any, now: float) -> None:
        if m.get_srcSystem() != self.prof.sysid:
            return
        t = m.get_type()
        if t == "LOCAL_POSITION_NED":
            self.rows.append((now, "LPN", m.time_boot_ms, m.vx, m.vy, m.vz, m.x, m.y, m.z))
        elif t == "GLOBAL_POSITION_INT":
            self.have_gpi = True
            self.rel_alt_m, self.alt_amsl_m, self.vd_m_s = m.relative_alt / 1000.0, m.alt / 1000.0, m.vz / 100.0
            self.rows.append((now, "GPI", m.time_boot_ms, m.vx / 100.0, m.vy / 100.0, m.vz / 100.0, "", "",
                              -m.relative_alt / 1000.0))
        elif t == "HEARTBEAT":
            if m.get_srcComponent() != 1 or m.type == 6:
                return
            self.heartbeats += 1
            armed = bool(m.base_mode & 128)
            if m.custom_mode != self.custom_mode:
                self.event("mode", custom_mode=m.custom_mode, decoded=self.decode_mode(m.custom_mode))
                if self.expect_mode is not None and not self.expect_mode(m.custom_mode):
                    self.mode_losses += 1
                    self.event("mode_lost_during_experiment", custom_mode=m.custom_mode)
            if armed != self.armed:
                self.event("armed" if armed else "disarmed")
                if not armed and self.expect_mode is not None:
                    self.mode_losses += 1
                    self.event("disarmed_during_experiment", rel_alt_m=self.rel_alt_m)
            self.custom_mode, self.armed = m.custom_mode, armed
        elif t == "SYS_STATUS":
            self.health = m.onboard_control_sensors_health
        elif t == "EKF_STATUS_REPORT":
            self.ekf_flags = m.flags
        elif t == "COMMAND_ACK":
            self.acks.append((now, m.command, m.result))
            if m.result not in (0, 5):
                self.event("command_refused", command=m.command, result=m.result)
        elif t == "PARAM_VALUE":
            self.params[m.param_id] = (m.param_value, m.param_type)
        elif t == "STATUSTEXT":
            self.event("statustext", severity=m.severity, text=m.text)

    def decode_mode(self, cm: int) -> str:
        if self.prof.name == "px4":
            return f"main {(cm >> 16) & 0xFF} sub {(cm >> 24) & 0xFF}"
        return {0: "STABILIZE", 4: "GUIDED", 5: "LOITER", 6: "RTL", 9: "LAND"}.get(cm, str(cm))

    def pump(self, duration_s: float, until: Callable[[], bool] | None = None) -> bool:
        """Receive, stream setpoints (if cmd is set) and 1 Hz heartbeats for up to duration_s."""
        deadline = time.monotonic() + duration_s
        while True:
            now = time.monotonic()
            if until is not None and until():
                return True
            if now >= deadline:
                return False
            if self.cmd is not None and now >= self.next_sp:
                self._send_setpoint(now)
                self.next_sp += self.dt_sp
                if self.next_sp < now:  # fell behind: no burst, restart the schedule
                    self.next_sp = now + self.dt_sp
            if now >= self.next_hb:
                self.conn.mav.heartbeat_send(6, 8, 0, 0, 4)
                self.next_hb = now + 1.0
            wake = min(deadline, self.next_hb, self.next_sp if self.cmd is not None else deadline)
            r, _, _ = select.select([self.conn.fd], [], [], max(0.0, wake - time.monotonic()))
            if r:
                while True:
                    data = self.conn.recv(65535)
                    if not data:
                        break
                    now = time.monotonic()
                    for m in self.conn.mav.parse_buffer(data) or []:
                        if m.get_type() != "BAD_DATA":
                            self._handle(m, now)
                    if self.prof.url.startswith("udp"):
                        continue  # drain every datagram queued
                    if len(data) < 65535:
                        break

    def start_stream(self, cmd: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        if self.cmd is None:
            self.next_sp = time.monotonic()
        self.cmd = np.array(cmd, float)

    def command(self, cmd: int, params: Sequence[float], timeout_s: float = 10.0, resend_s: float = 1.0) -> int | None:
        """COMMAND_LONG with resend (no ACK within resend_s, or refused); returns the last result."""
        t_first = time.monotonic()
        conf, last = 0, None
        while time.monotonic() - t_first < timeout_s:
            t_sent = time.monotonic()
            p = list(params) + [0.0] * (7 - len(params))
            self.conn.mav.command_long_send(self.prof.sysid, 1, cmd, conf, *p)
            n0 = len(self.acks)
            got = self.pump(resend_s, until=lambda: any(a[1] == cmd for a in self.acks[n0:]))
            if got:
                res = [a for a in self.acks[n0:] if a[1] == cmd][-1][2]
                last = res
                if res == 0:
                    return 0
                if res == 5:  # in progress: wait for the final ACK
                    self.pump(max(0.0, timeout_s - (time.monotonic() - t_first)),
                              until=lambda: any(a[1] == cmd and a[2] != 5 for a in self.acks[n0:]))
                    fin = [a for a in self.acks[n0:] if a[1] == cmd and a[2] != 5]
                    return fin[-1][2] if fin else 5
                self.pump(max(0.0, resend_s - (time.monotonic() - t_sent)))
            else:
                self.event("no_ack", command=cmd, confirmation=conf)
            conf = min(conf + 1, 255)
        return last

    def set_interval(self, msg_id: int, hz: float) -> bool:
        return self.command(511, [msg_id, 1e6 / hz], timeout_s=4.0) == 0

    def set_mode(self, check: Callable[[int], bool], params: Sequence[float], label: str, tries: int = 5,
                 stable_s: float = 2.0) -> None:
        """DO_SET_MODE until the heartbeat shows it and it stays for stable_s (ArduCopter may revert)."""
        for i in range(tries):
            res = self.command(176, params)
            ok = self.pump(3.0, until=lambda: self.custom_mode is not None and check(self.custom_mode))
            if ok and not self.pump(stable_s, until=lambda: not check(self.custom_mode or 0)):
                self.mark(f"mode_{label}")
                return
            self.event("mode_not_taken_or_reverted", wanted=label, ack=res, attempt=i + 1, custom_mode=self.custom_mode)
        raise RuntimeError(f"mode {label} not taken")

    def read_params(self, names: Sequence[str]) -> dict[str, float | None]:
        """PARAM_REQUEST_READ each name (two tries); PX4 integers are decoded bytewise."""
        import struct

        out: dict[str, float | None] = {}
        for name in names:
            for _ in range(2):
                self.conn.mav.param_request_read_send(self.prof.sysid, 1, name.encode(), -1)
                if self.pump(1.0, until=lambda: name in self.params):
                    break
            if name not in self.params:
                out[name] = None
                continue
            val, ptype = self.params[name]
            if self.prof.name == "px4" and ptype in (1, 2, 3, 4, 5, 6):
                raw = struct.pack("<f", val)
                val = float(struct.unpack("<i" if ptype in (2, 4, 6) else "<I", raw)[0])
                if ptype in (1, 2):
                    val = float(int(val) & 0xFF)
                elif ptype in (3, 4):
                    val = float(int(val) & 0xFFFF)
            out[name] = float(val)
        return out

    def rows_csv(self, path: Path) -> None:
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(CSV_FIELDS)
            for r in self.rows:
                w.writerow([f"{r[0]:.6f}", r[1], r[2], *(f"{x:.5f}" if isinstance(x, float) else x for x in r[3:])])


def fly(f: Flight, alt_m: float, hover_s: float, hold_s: float) -> None:
    """Ready, take off, hover, steps, land (per-stack flow)."""
    ap = f.prof.name == "ardupilot"
    if not f.pump(30, until=lambda: f.heartbeats > 0):
        raise RuntimeError("no heartbeat")
    f.mark("first_heartbeat")
    streams = [(33, 50), (32, 50), (1, 2), (24, 5), (245, 5)] + ([(193, 2)] if ap else [])
    for mid, hz in streams:
        if not f.set_interval(mid, hz):
            f.event("set_message_interval_failed", msg_id=mid)
            if ap:  # fallback: REQUEST_DATA_STREAM POSITION / EXTENDED_STATUS / EXTRA3
                for sid, r in ((6, 50), (2, 2), (12, 2)):
                    f.conn.mav.request_data_stream_send(f.prof.sysid, 1, sid, r, 1)
    names = PARAMS_OF_INTEREST.get(f.target_name, [])
    if names:
        f.param_values = f.read_params(names)
    if ap:
        def ready() -> bool:
            ekf_ok = not f.prof.need_ekf or (f.ekf_flags & EKF_NEEDED) == EKF_NEEDED
            return f.have_gpi and bool(f.health & PREARM_BIT) and ekf_ok

        if not f.pump(180, until=ready):
            raise RuntimeError(f"not ready: health {f.health:#x} ekf {f.ekf_flags:#x}")
        f.mark("prearm_ready")
        f.set_mode(lambda cm: cm == 4, [1, 4, 0], "GUIDED")
        if f.command(400, [1], timeout_s=30) != 0:
            raise RuntimeError("arm refused")
        f.pump(3, until=lambda: f.armed)
        f.mark("armed")
        if f.command(22, [0, 0, 0, 0, 0, 0, alt_m]) != 0:
            raise RuntimeError("takeoff refused")
        f.mark("takeoff_accepted")
    else:
        if not f.pump(60, until=lambda: f.have_gpi and math.isfinite(f.alt_amsl_m)):
            raise RuntimeError("no position")
        f.pump(1.0)
        home_amsl = f.alt_amsl_m - f.rel_alt_m
        f.mark("position_ok")
        if f.command(400, [1], timeout_s=40) != 0:
            raise RuntimeError("arm refused")
        f.pump(3, until=lambda: f.armed)
        f.mark("armed")
        nan = float("nan")
        if f.command(22, [nan, 0, 0, nan, nan, nan, home_amsl + alt_m]) != 0:
            raise RuntimeError("takeoff refused")
        f.mark("takeoff_accepted")
    at_alt = lambda: f.rel_alt_m >= alt_m - 0.3 or (f.rel_alt_m >= alt_m - 1.5 and abs(f.vd_m_s) < 0.15)
    if not f.pump(90, until=at_alt):
        raise RuntimeError(f"takeoff: only {f.rel_alt_m:.1f} m")
    f.mark(f"at_altitude_{f.rel_alt_m:.2f}m")
    f.start_stream()
    if ap:
        guided = lambda cm: cm == 4
        f.expect_mode = guided
    else:
        f.pump(1.0)
        offboard = lambda cm: (cm >> 16) & 0xFF == 6
        f.set_mode(offboard, [1, 6, 0], "OFFBOARD", stable_s=1.5)
        f.expect_mode = offboard
    f.mark("hover_start")
    f.pump(hover_s)
    f.mark("steps_start")
    for axis, amp in STEPS_M_S:
        v = [0.0, 0.0, 0.0]
        v[axis] = amp
        f.start_stream(v)
        f.pump(hold_s)
        f.start_stream()
        f.pump(hold_s)
    f.mark("steps_end")
    f.expect_mode = None
    if ap:
        f.set_mode(lambda cm: cm == 9, [1, 9, 0], "LAND", stable_s=0.5)
    else:
        nan = float("nan")
        if f.command(21, [0, 0, 0, nan, nan, nan, nan]) != 0:
            f.event("land_not_acked")
        f.pump(3, until=lambda: (f.custom_mode or 0) >> 16 & 0xFF == 4)
    f.cmd = None
    f.mark("land_commanded")
    if not f.pump(120, until=lambda: not f.armed):
        f.event("not_disarmed_after_120s", rel_alt_m=f.rel_alt_m)
    else:
        f.mark("disarmed")


# ----------------------------------------------------------------------------------------
# Targets and namespace
# ----------------------------------------------------------------------------------------


def _netns_inode() -> int:
    return os.stat("/proc/self/ns/net").st_ino


def loopback_only() -> bool:
    """True when this network namespace has no interface but lo."""
    with open("/proc/self/net/dev") as f:
        names = [line.split(":")[0].strip() for line in f.readlines()[2:]]
    return names == ["lo"]


def in_private_netns() -> bool:
    """True in the namespace our own re-exec created (its inode differs from the parent's)."""
    parent = os.environ.get("STEP_RESPONSE_PARENT_NETNS")
    return parent is not None and parent != str(_netns_inode())


def reexec_in_netns() -> int:
    """Run this script again under unshare -n (root) / -rn, with loopback up; return its exit code."""
    unshare = ["unshare", "-n"] if os.geteuid() == 0 else ["unshare", "-rn"]
    inner = 'ip link set lo up && exec "$@"'
    cmd = [*unshare, "bash", "-c", inner, "bash", sys.executable, str(Path(__file__).resolve()), *sys.argv[1:]]
    env = dict(os.environ, STEP_RESPONSE_PARENT_NETNS=str(_netns_inode()))
    return subprocess.call(cmd, env=env)


class Target:
    """Starts and stops one simulator; gives the link Profile."""

    def __init__(self, name: str, kit: Path, out: Path) -> None:
        self.name, self.kit, self.out = name, kit, out
        self.run_dir = out / "run"
        self.proc: subprocess.Popen | None = None
        self.started = False

    def start(self) -> Profile:
        if self.name == "arducopter":
            env = dict(os.environ, SITL_RUN_DIR=str(self.run_dir))
            subprocess.run([str(self.kit / "arducopter/start.sh"), "1"], env=env, check=True, stdout=sys.stderr)
            self.started = True
            return Profile("ardupilot", "tcp:127.0.0.1:5760", need_ekf=True)
        if self.name == "px4":
            env = dict(os.environ, PX4_RUN_DIR=str(self.run_dir))
            self.started = True  # start.sh stops what it started on failure; stop.sh is harmless then
            subprocess.run([str(self.kit / "px4/start.sh"), "1", "5"], env=env, check=True, stdout=sys.stderr)
            return Profile("px4", "udpin:127.0.0.1:14540")
        profile = self.name.split("-", 1)[1]
        self.out.mkdir(parents=True, exist_ok=True)
        logf = open(self.out / "mock.log", "w")
        self.proc = subprocess.Popen([sys.executable, "-m", "sitl_mock", "--id", "1", "--profile", profile,
                                      "--log-level", "INFO"], cwd=REPO, stdout=logf, stderr=subprocess.STDOUT)
        return Profile("px4" if profile == "px4" else "ardupilot", "udpin:127.0.0.1:14541")

    def stop(self) -> None:
        if self.proc is not None:
            if self.proc.poll() is None:
                self.proc.send_signal(signal.SIGTERM)
                try:
                    self.proc.wait(15)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait()
            self.proc = None
        if self.started:
            sub = "arducopter" if self.name == "arducopter" else "px4"
            subprocess.run([str(self.kit / sub / "stop.sh"), str(self.run_dir)], stdout=sys.stderr, stderr=sys.stderr)
            self.started = False


def run_target(args: argparse.Namespace) -> dict[str, Any]:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    target = Target(args.target, Path(args.kit), out)

    def on_term(signum: int, _frame: Any) -> None:
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGHUP, on_term)
    t_wall0 = time.monotonic()
    flight: Flight | None = None
    error = None
    try:
        prof = target.start()
        t_started = time.monotonic()
        flight = Flight(prof, t_origin=t_started, rate_hz=args.rate_hz)
        flight.timeline["start_script_s"] = round(t_started - t_wall0, 3)
        flight.target_name = args.target
        fly(flight, args.alt_m, args.hover_s, args.hold_s)
    except (Exception, KeyboardInterrupt) as e:  # noqa: BLE001 - keep the data, report the failure
        error = f"{type(e).__name__}: {e}"
        log(f"FAILED: {error}")
    finally:
        target.stop()  # also on failure or SIGTERM/SIGHUP; SIGKILL of this process leaves it running
    if flight is None:
        raise SystemExit(f"no flight: {error}")
    flight.rows_csv(out / "samples.csv")
    events = {"timeline_s": flight.timeline, "events": flight.events, "error": error,
              "mode_or_arm_losses_during_experiment": flight.mode_losses,
              "acks": [(round(t - flight.t0, 3), c, r) for t, c, r in flight.acks]}
    (out / "events.json").write_text(json.dumps(events, indent=1))
    result: dict[str, Any] = {"target": args.target, "error": error, "wall_s": round(time.monotonic() - t_wall0, 1),
                              "timeline_s": flight.timeline, "mode_or_arm_losses_during_experiment": flight.mode_losses,
                              "params": flight.param_values}
    if sum(1 for r in flight.rows if r[1] == "SP") > 10:
        result.update(analyse_csv(out / "samples.csv", args.hold_s))
    return result


def latency_stats(t_recv_s: np.ndarray, time_boot_ms: np.ndarray,
                  window_s: tuple[float, float] | None = None) -> dict[str, float] | None:
    """Receipt time - time_boot_ms of one message stream (within window_s, monotonic): the vehicle
    clock's rate against time.monotonic (drift, s/s) and, after removing that line, the excess over
    the fastest sample (transport and scheduling delay, s; a stall of either side shows here)."""
    t = np.asarray(t_recv_s, float)
    b = np.asarray(time_boot_ms, float) / 1000.0
    if window_s is not None:
        m = (t >= window_s[0]) & (t <= window_s[1])
        t, b = t[m], b[m]
    if t.size <= 10 or np.ptp(b) <= 1:
        return None
    off = t - b
    drift, c = np.polyfit(b, off, 1)
    exc = off - (drift * b + c)
    exc -= exc.min()
    return {"boot_clock_drift_s_per_s": float(drift), "excess_p50_s": float(np.median(exc)),
            "excess_p95_s": float(np.percentile(exc, 95)), "excess_max_s": float(exc.max())}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--target", choices=["arducopter", "px4", "mock-px4", "mock-ardupilot"])
    default_kit = os.environ.get("SWARM_SITL_KIT") or str(Path(__file__).resolve().parents[2] / "shared" / "sitl")
    p.add_argument("--kit", default=default_kit, help="SITL kit folder (default: $SWARM_SITL_KIT, else ../shared/sitl)")
    p.add_argument("--out", help="output folder (default /tmp/steps/<target>)")
    p.add_argument("--analyse", metavar="CSV", help="re-fit an existing samples.csv; no flight")
    p.add_argument("--alt-m", type=float, default=10.0, help="take-off altitude, relative (>= 0.5 m/s x hold + 3)")
    p.add_argument("--hover-s", type=float, default=5.0)
    p.add_argument("--hold-s", type=float, default=6.0, help="each step and each return to zero (also the fit window)")
    p.add_argument("--rate-hz", type=float, default=50.0, help="setpoint rate")
    p.add_argument("--no-unshare", action="store_true",
                   help="the caller already runs us in a private network namespace (checked: lo only)")
    args = p.parse_args(argv)
    if args.analyse:
        print(json.dumps(analyse_csv(Path(args.analyse), args.hold_s), indent=1))
        return 0
    if not args.target:
        p.error("--target is required (or --analyse)")
    if args.no_unshare:
        if not loopback_only():
            raise SystemExit("--no-unshare: this network namespace has interfaces besides lo")
    elif not in_private_netns():
        if "STEP_RESPONSE_PARENT_NETNS" in os.environ:
            raise SystemExit("unshare did not give a private network namespace")
        if not shutil.which("unshare"):
            raise SystemExit("needs unshare (util-linux) for a private network namespace")
        return reexec_in_netns()
    descent_m = max(a for ax, a in STEPS_M_S if ax == 2) * args.hold_s
    if args.alt_m - descent_m < 3.0:
        p.error(f"the descend step travels {descent_m:.0f} m: --alt-m must be at least {descent_m + 3:.0f}")
    args.out = args.out or f"/tmp/steps/{args.target}"
    result = run_target(args)
    Path(args.out, "result.json").write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))
    return 0 if result.get("error") is None else 1


if __name__ == "__main__":
    sys.exit(main())
