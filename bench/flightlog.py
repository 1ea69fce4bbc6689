"""Flight-log cost as the control loop sees it: the time `FlightLog.log_step` takes in the loop's
thread (snapshot + enqueue; serialising, compressing and writing happen on the writer thread),
and the bytes per tick on disk. Prints JSON. Run: .venv/bin/python bench/flightlog.py
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from agent.flightlog import FlightLog, read_flight_log  # noqa: E402


def main(ticks: int = 3000, rate_hz: float = 100.0) -> dict:
    own = SimpleNamespace(pos_ned_m=np.array([1.0, 2.0, -5.0]), vel_ned_m_s=np.array([0.5, 0.0, 0.0]),
                          yaw_rad=0.1, mode="OFFBOARD", armed=True)
    cert = SimpleNamespace(min_barrier=0.4, active=("neighbour:2",), correction_m_s=0.2, feasible=True, braking=False,
                           clearances_m=((2, 1.1), (4, 2.3)))
    out = SimpleNamespace(requested_vel_ned_m_s=np.array([1.0, 0.0, 0.0]), command_vel_ned_m_s=np.array([0.8, 0.1, 0.0]),
                          source="mpc", mpc_status="solved", mpc_iterations=25, mpc_over_budget=False, mpc_s=0.0012,
                          filter_s=0.0002, certificate=cert)
    view = SimpleNamespace(phase=SimpleNamespace(value="fly"), mission_step=2, lambda_2=1.38)
    timing = SimpleNamespace(index=0, lateness_s=1e-4, compute_s=0.002, stages_s=(1e-5, 1.2e-3, 2e-4, 1e-4, 1e-4),
                             deadline_missed=False)
    neighbours = [{"id": j, "age_s": 0.02, "state": "fresh", "used": True} for j in (2, 4)]
    with tempfile.TemporaryDirectory() as d:
        log = FlightLog(d, 3)
        costs = []
        next_t = time.perf_counter()
        for i in range(ticks):
            t0 = time.perf_counter()
            log.log_step(time.time_ns(), own, out, view, timing=timing, neighbours=neighbours, period_s=1 / rate_hz)
            costs.append(time.perf_counter() - t0)
            next_t += 1.0 / rate_hz
            time.sleep(max(0.0, next_t - time.perf_counter()))
        log.close()
        stats = log.stats()
        size = sum(os.path.getsize(f) for f in stats.files)
        n_read = len(read_flight_log(stats.files[0]).topic("/own_state"))
    costs_us = sorted(c * 1e6 for c in costs)
    return {
        "bench": "flightlog.log_step (loop thread)", "ticks": ticks, "rate_hz": rate_hz,
        "median_us": round(statistics.median(costs_us), 1), "p99_us": round(costs_us[int(0.99 * len(costs_us))], 1),
        "max_us": round(costs_us[-1], 1), "bytes_per_tick": round(size / ticks, 1),
        "mib_per_hour": round(size / ticks * rate_hz * 3600 / 2**20, 1), "dropped": stats.dropped,
        "ticks_read_back": n_read,
        "note": "pessimistic: measured on a shared 2-core machine under load",
    }


if __name__ == "__main__":
    print(json.dumps(main()))
