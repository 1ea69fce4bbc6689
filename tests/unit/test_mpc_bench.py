"""Smoke test of bench/control.py --quick: it runs and prints the one JSON object promised.

Only the shape of the output is checked here; speed is the bench's business, not a unit test's.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.mark.timeout(600)
def test_bench_quick_prints_one_json_object_with_every_case() -> None:
    out = subprocess.run([sys.executable, os.path.join(ROOT, "bench", "control.py"), "--quick"],
                         capture_output=True, text=True, timeout=600, cwd=ROOT, check=True)
    lines = [ln for ln in out.stdout.splitlines() if ln.strip()]
    assert len(lines) == 1
    result = json.loads(lines[0])
    cases = {(c["horizon"], c["neighbours"]): c for c in result["cases"]}
    assert set(cases) == {(h, k) for h in (10, 20, 40) for k in (2, 6, 12)}
    for c in cases.values():
        assert c["samples"] > 0
        assert 0 < c["p50_us"] <= c["p99_us"]
        assert c["solve_only_p50_us"] > 0
        assert sum(c["sources"].values()) == c["samples"]
    steps = {c["avoidance_only_neighbours"]: c for c in result["control_step_cases"]}
    assert set(steps) == {0, 10}  # the agent's whole ControlStep.run, H = 20, 6 formation neighbours
    for c in steps.values():
        assert c["samples"] > 0 and 0 < c["p50_us"] <= c["p99_us"]
        assert c["mpc_p50_us"] > 0 and c["glue_p50_us"] > 0
        assert sum(c["sources"].values()) == c["samples"]
    assert result["speedup_vs_cvxpy"] > 0 and result["cvxpy_p50_us"] > 0
    assert result["cvxpy_vs_mpc_cost_rel_diff_max"] is None or result["cvxpy_vs_mpc_cost_rel_diff_max"] < 1e-2
