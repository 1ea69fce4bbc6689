"""Fit the mock's velocity-setpoint path to step responses recorded from a real autopilot.

Input: a samples.csv of `bench/step_response.py --target arducopter|px4` (velocity steps flown on
the real SITL binary). The mock's vehicle model (sitl_mock.vehicle, pure) flies the same steps from
hover; its parameters (dead time, shaping or slow share, loop time constant) are chosen by least
squares on the normalised responses of every step (rise and fall, every amplitude, every axis),
then both are summarised with the same model-free figures (10-90 % rise, 90 % rise from the
command, overshoot) and the same FOPDT fit. Prints JSON; the values it finds are written down in
sitl_mock/params.py (VELOCITY_RESPONSE_PARAMS) and docs/sitl_vehicle_model.md.

    python bench/fit_mock_response.py --real /tmp/steps/arducopter/samples.csv --family ardupilot
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from scipy.optimize import minimize

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from sitl_mock.vehicle import Vehicle, VehicleParams  # noqa: E402
from step_response import extract_steps, fit_fopdt, read_samples, step_metrics  # noqa: E402

PHYSICS_DT_S = 0.005
SAMPLE_DT_S = 0.02  # the mock's telemetry at 50 Hz, like the real recording
#: Parameters fitted per family, with their bounds; everything else stays at its default.
FAMILIES: dict[str, dict[str, tuple[float, float]]] = {
    "ardupilot": {"tau_xy_s": (0.05, 1.0), "velocity_dead_time_s": (0.0, 0.3),
                  "shaping_jerk_xy_m_s3": (1.0, 20.0), "shaping_accel_xy_m_s2": (0.5, 6.0),
                  "shaping_gain_xy_1_s": (0.5, 10.0)},
    "ardupilot_z": {"tau_z_s": (0.05, 1.0), "z_loop_zeta": (0.2, 1.5), "velocity_dead_time_s": (0.0, 0.3),
                    "shaping_jerk_z_m_s3": (1.0, 20.0), "shaping_accel_z_m_s2": (0.3, 5.0),
                    "shaping_gain_z_1_s": (0.5, 10.0)},
    "px4": {"tau_xy_s": (0.05, 1.5), "velocity_dead_time_s": (0.0, 0.3), "slow_share": (0.0, 0.7),
            "slow_tau_s": (1.0, 30.0)},
    "px4_z": {"tau_z_s": (0.05, 1.0), "velocity_dead_time_s": (0.0, 0.3)},
}


def real_steps(path: Path, axes: Sequence[int], max_hold_s: float) -> list[dict[str, Any]]:
    """Each recorded step on `axes`: command time, before/after, and the normalised response."""
    s = read_samples(path)
    t_sp, cmd = s["SP"][0], s["SP"][1]
    t_v, v = (s["LPN"][0], s["LPN"][1]) if s["LPN"][0].size > 100 else (s["GPI"][0], s["GPI"][1])
    out = []
    for ev in extract_steps(t_sp, cmd, max_hold_s):
        if ev.axis not in axes or ev.hold_s < 3.0:
            continue
        m = (t_v >= ev.t_cmd_s) & (t_v <= ev.t_cmd_s + ev.hold_s)
        pre = (t_v >= ev.t_cmd_s - 0.5) & (t_v < ev.t_cmd_s)
        y0 = float(np.mean(v[pre, ev.axis])) if pre.any() else ev.u_before_m_s
        step = ev.u_after_m_s - ev.u_before_m_s
        row = {"axis": ev.axis, "u0": ev.u_before_m_s, "u1": ev.u_after_m_s, "hold_s": ev.hold_s,
               "t_s": t_v[m] - ev.t_cmd_s, "y": v[m, ev.axis], "y0": y0, "step": step}
        row["figures"] = figures(row["t_s"], row["y"], y0, step, ev.hold_s, fopdt=False)
        out.append(row)
    return out


def simulate(params: VehicleParams, steps: list[dict[str, Any]]) -> list[np.ndarray]:
    """The mock flying each step from a hover at u0 (it had held u0 for a while, as in the
    recording): its velocity on the step's axis at the real samples' times."""
    out = []
    for st in steps:
        veh = Vehicle(params, (0.0, 0.0, 0.0))
        veh.set_armed(True)
        veh.command_takeoff(10.0)
        for _ in range(int(6.0 / PHYSICS_DT_S)):
            veh.step(PHYSICS_DT_S)
        u0 = np.zeros(3)
        u0[st["axis"]] = st["u0"]
        u1 = np.zeros(3)
        u1[st["axis"]] = st["u1"]
        t = -6.0  # settle on u0 (commands streamed at 50 Hz, as the recording did)
        while t < 0.0:
            veh.command_velocity(u0)
            for _ in range(4):
                veh.step(PHYSICS_DT_S)
            t += SAMPLE_DT_S
        ts, ys = [], []
        t = 0.0
        while t <= st["hold_s"] + 1e-9:
            veh.command_velocity(u1)
            ts.append(t)
            ys.append(float(veh.vel_ned_m_s[st["axis"]]))
            for _ in range(4):
                veh.step(PHYSICS_DT_S)
            t += SAMPLE_DT_S
        out.append(np.interp(st["t_s"], np.array(ts), np.array(ys)))
    return out


def objective(x: np.ndarray, names: list[str], base: VehicleParams, steps: list[dict[str, Any]],
              bounds: list[tuple[float, float]]) -> float:
    if any(not lo <= xi <= hi for xi, (lo, hi) in zip(x, bounds)):
        return 1e6
    try:
        params = replace(base, **dict(zip(names, (float(v) for v in x))))
    except ValueError:
        return 1e6
    err = 0.0
    for st, y in zip(steps, simulate(params, steps)):
        r_real = (st["y"] - st["y0"]) / st["step"]
        r_sim = (y - st["u0"]) / st["step"]
        err += float(np.mean((r_real - r_sim) ** 2))
        # and the figures the mock is judged on: rise times relative to the real ones
        real, mock = st["figures"], figures(st["t_s"], y, st["u0"], st["step"], st["hold_s"], fopdt=False)
        for k in ("rise_10_90_s", "rise_90_from_cmd_s", "rise_50_from_cmd_s"):
            if real[k] and mock[k]:
                err += 0.01 * ((mock[k] - real[k]) / real[k]) ** 2
        err += 1e-4 * (mock["overshoot_pct"] - real["overshoot_pct"]) ** 2
    return err / len(steps)


def _first_crossing_s(t_s: np.ndarray, r: np.ndarray, level: float) -> float | None:
    idx = np.nonzero(r >= level)[0]
    return float(t_s[idx[0]]) if idx.size else None


def figures(t_s: np.ndarray, y: np.ndarray, y0: float, step: float, hold_s: float,
            fopdt: bool = True) -> dict[str, float | None]:
    m = step_metrics(t_s, y, y0, step, hold_s)
    r = (np.asarray(y, float) - y0) / step
    out: dict[str, float | None] = {"rise_10_90_s": m.rise_10_90_s, "rise_90_from_cmd_s": m.rise_90_from_cmd_s,
                                    "rise_50_from_cmd_s": _first_crossing_s(t_s, r, 0.5),
                                    "overshoot_pct": m.overshoot_pct}
    if fopdt:
        f = fit_fopdt(t_s, y, y0, step)
        out.update(fopdt_tau_s=f.tau_s, fopdt_dead_time_s=f.dead_time_s)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--real", type=Path, required=True, help="samples.csv of bench/step_response.py")
    ap.add_argument("--family", choices=sorted(FAMILIES), required=True)
    ap.add_argument("--max-hold-s", type=float, default=6.0)
    a = ap.parse_args(argv)
    axes = (2,) if a.family.endswith("_z") else (0, 1)
    steps = real_steps(a.real, axes, a.max_hold_s)
    if not steps:
        print(json.dumps({"error": f"no steps on axes {axes} in {a.real}"}))
        return 2
    space = FAMILIES[a.family]
    names = list(space)
    bounds = [space[n] for n in names]
    base = VehicleParams()
    x0 = np.array([0.5 * (lo + hi) if n not in ("velocity_dead_time_s",) else 0.05 for n, (lo, hi) in zip(names, bounds)])
    for n, v in (("tau_xy_s", 0.15), ("tau_z_s", 0.15), ("slow_share", 0.3), ("slow_tau_s", 8.0),
                 ("shaping_jerk_xy_m_s3", 5.0), ("shaping_accel_xy_m_s2", 2.5), ("shaping_gain_xy_1_s", 2.4),
                 ("shaping_jerk_z_m_s3", 5.0), ("shaping_accel_z_m_s2", 1.0), ("z_loop_zeta", 0.6)):
        if n in names:
            x0[names.index(n)] = v
    res = minimize(objective, x0, args=(names, base, steps, bounds), method="Nelder-Mead",
                   options={"maxiter": 400, "xatol": 1e-3, "fatol": 1e-6})
    fitted = dict(zip(names, (round(float(v), 4) for v in res.x)))
    params = replace(base, **fitted)
    sims = simulate(params, steps)
    rows = []
    for st, y in zip(steps, sims):
        real = figures(st["t_s"], st["y"], st["y0"], st["step"], st["hold_s"])
        mock = figures(st["t_s"], y, st["u0"], st["step"], st["hold_s"])
        rel = {k: (None if real[k] in (None, 0) or mock[k] is None else round((mock[k] - real[k]) / real[k], 3))
               for k in ("rise_10_90_s", "rise_90_from_cmd_s", "rise_50_from_cmd_s")}
        rows.append({"axis": "NED"[st["axis"]], "from_m_s": st["u0"], "to_m_s": st["u1"], "real": real, "mock": mock,
                     "mock_vs_real_rel": rel,
                     "overshoot_diff_pct": None if real["overshoot_pct"] is None or mock["overshoot_pct"] is None
                     else round(mock["overshoot_pct"] - real["overshoot_pct"], 2)})
    worst = max((abs(v) for r in rows for v in r["mock_vs_real_rel"].values() if v is not None), default=None)
    print(json.dumps({"family": a.family, "real": str(a.real), "fitted": fitted, "objective": res.fun,
                      "worst_rise_time_error_rel": worst, "steps": rows}, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
