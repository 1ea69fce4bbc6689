"""End to end: 5 real agent processes fly 5 mock vehicles over real UDP and Zenoh.

Judged on the mock's ground truth, never on what the agents believe: the pentagon is
reached (RMS shape error below 0.2 m), the shape changes to a line, every drone lands and
is disarmed, and the true separation never drops below the safety distance.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from agent.control.formation import formation_slots
from agent.sim import runreport as rr
from agent.sim.launcher import SimOptions, run_sim

REPO = Path(__file__).resolve().parents[2]

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(420)]


def _config(tmp_path: Path) -> Path:
    cfg = yaml.safe_load((REPO / "config" / "swarm.yaml").read_text())
    # the coordinator moves on once the published formation error stays below this for 1 s
    cfg["mission"]["step_settle_error_m"] = 0.12
    path = tmp_path / "swarm.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def _phase_error(truth: rr.Truth, phase: dict, slots: np.ndarray, window_s: float = 0.5) -> float:
    end = float(phase["end_s"])
    idx = np.nonzero((truth.times_s >= end - window_s) & (truth.times_s <= end))[0]
    assert idx.size, f"no ground truth at the end of {phase['name']}"
    errs = [rr.shape_error_m(truth.pos_ned_m[t], slots) for t in idx]
    return math.sqrt(float(np.mean(np.square(errs))))


def test_five_drones_form_pentagon_change_to_line_and_land(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    summary = run_sim(
        SimOptions(drones=5, mission=REPO / "config" / "missions" / "short.yaml", config=_config(tmp_path),
                   headless=True, run_dir=run_dir, timeout_s=300.0)
    )
    assert summary.collisions == 0
    assert summary.min_separation_m is not None
    assert summary.min_separation_m >= summary.safety_distance_m, summary.min_separation_pair
    assert summary.all_landed, summary.landed
    assert summary.mission_completed, summary.failure_reasons
    assert all(code == 0 for code in summary.agent_exit_codes.values()), summary.agent_exit_codes

    truth = rr.read_truth_npz(next((run_dir / "truth").glob("*.npz")))
    phases = {p["name"]: p for p in summary.phases}
    pentagon = formation_slots("polygon", 5, 4.0, 0.0, 5.0)
    line = formation_slots("line", 5, 3.0, 0.0, 5.0)
    assert _phase_error(truth, phases["form polygon"], pentagon) < 0.2
    assert _phase_error(truth, phases["form line"], line) < 0.2
    # every vehicle disarmed at the end (the mock's own record)
    if truth.armed is not None:
        assert not truth.armed[-1].any()
    # Every tick sent a fresh, filtered command (the in-tick fallback covers a late compute):
    # no agent ever held with zero velocity in flight. The loop-rate floors themselves are a
    # benchmark matter (bench/loop.py); here five agents share two cores with the mock, so
    # only a coarse bound on missed deadlines is asserted.
    for drone_id in range(1, 6):
        stats = json.loads((run_dir / "agents" / f"agent-{drone_id}" / "loop_stats.json").read_text())
        assert stats["holds"] == 0, (drone_id, stats["fallbacks"])
        assert stats["fallbacks"].get("mpc", 0) > 0
    assert summary.max_deadline_miss_ratio is not None and summary.max_deadline_miss_ratio < 0.3
