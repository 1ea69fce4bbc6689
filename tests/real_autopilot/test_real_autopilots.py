"""The agent flies the real autopilots of the SITL kit (ArduCopter 4.7-dev SITL, PX4 SIH), and
the stack behaviours it relies on hold on them and on the mock alike.

* Swarms: 3 real vehicles, 3 agent processes, swarm-sim as coordinator, the default mission
  (take off, pentagon/triangle, 30 m north, line, hold, land). Judged on the autopilots' own
  position reports read passively (ArduCopter's monitor ports, PX4's GCS port), never on what
  the agents say: every step completes well inside its timeout, the final formation error, the
  true separation, every vehicle landed and disarmed.
* Single vehicle (tests/real_autopilot/scenarios.py): ArduPilot's GUIDED timeout and its
  early-GUIDED revert (this one parameterised over the real binary and the mock), PX4's
  offboard-loss failsafe, and the whole agent getting its vehicle back after the FC link drops
  for 5 s.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from realkit import REPO, need_stack, run_scenario, swarm_script

pytestmark = [pytest.mark.real_autopilot, pytest.mark.timeout(900)]

@pytest.mark.parametrize("stack", ["ardupilot", "px4"])
def test_three_real_autopilots_fly_the_default_mission(stack: str, kit: Path, netns, tmp_path: Path) -> None:
    need_stack(kit, stack)
    script = swarm_script(stack, kit, tmp_path / "sitl", tmp_path / "run", tmp_path / "summary.json")
    proc = netns.run(script, 800.0, tmp_path / "run.log")
    log = (tmp_path / "run.log").read_text(errors="replace")
    assert (tmp_path / "summary.json").is_file(), f"no summary (rc {proc.returncode}):\n{log[-4000:]}"
    s = json.loads((tmp_path / "summary.json").read_text())
    why = f"{s.get('failure_reasons')}\n{log[-3000:]}"
    assert s["truth_source"] == "autopilot-monitor", why
    assert s["mission_completed"], why
    assert s["final_formation_error_m"] is not None and s["final_formation_error_m"] <= 0.3, why
    assert s["collisions"] == 0 and s["min_separation_m"] >= s["safety_distance_m"], why
    assert s["all_landed"], why  # on the ground and disarmed, by the autopilots' own reports
    assert all(code == 0 for code in s["agent_exit_codes"].values()), why
    timeout_s = yaml.safe_load((REPO / "config" / "missions" / "demo.yaml").read_text())["step_timeout_s"]
    for ph in s["phases"]:
        if ph["name"] in ("form polygon", "move", "form line"):
            assert ph["end_s"] - ph["start_s"] < 0.75 * timeout_s, (ph, why)  # well inside, no limit cycle
    assert proc.returncode == 0, why


# The mock's side of these two is in tests/protocol/test_sitl_mock_flight.py (at 4x speed);
# scenarios.py runs them against the mock too (--target mock) for a side-by-side check.
def test_ardupilot_guided_timeout_brakes_and_stays_guided(kit: Path, netns, tmp_path: Path) -> None:
    need_stack(kit, "ardupilot")
    r = run_scenario(netns, kit, "guided_timeout", "real", tmp_path)
    speeds = r["speed_after_s"]
    assert speeds["1.5"] > 0.7 and speeds["2.5"] > 0.5, r  # flies on after the last setpoint ...
    assert speeds["5.0"] < 0.3 and speeds["6.5"] < 0.15, r  # ... until GUID_TIMEOUT (3 s), then brakes
    assert r["mode_after"] == "GUIDED", r


@pytest.mark.parametrize("target", ["mock", "real"])
def test_ardupilot_reverts_a_guided_set_right_after_boot(target: str, kit: Path, netns, tmp_path: Path) -> None:
    if target == "real":
        need_stack(kit, "ardupilot")
    r = run_scenario(netns, kit, "early_guided_revert", target, tmp_path)
    guided = r["guided"]
    assert r["first_ack"] == 0, r  # ACCEPTED ...
    modes = r["first_modes"]
    assert guided in modes and modes[-1] != guided, r  # ... shown, then silently gone
    assert r["second_ack"] == 0 and r["second_modes"] and all(m == guided for m in r["second_modes"]), r


def test_px4_leaves_offboard_when_the_setpoints_stop(kit: Path, netns, tmp_path: Path) -> None:
    need_stack(kit, "px4")
    r = run_scenario(netns, kit, "offboard_loss", "real", tmp_path)
    # COM_OF_LOSS_T 1 s, seen in the next 1 Hz heartbeat: the agent's keep-alive window must be shorter
    assert 0.8 <= r["left_offboard_after_s"] <= 3.0, r
    # COM_OBL_RC_ACT 0: position control, also without RC (seen on PX4 SIH), holding position
    assert r["mode_after"] == "POSCTL" and r["armed_after"] and r["in_air_after"], r


def test_agent_recovers_its_vehicle_after_the_fc_link_drops_for_5_s(kit: Path, netns, tmp_path: Path) -> None:
    need_stack(kit, "px4")
    r = run_scenario(netns, kit, "link_drop", "real", tmp_path)
    assert r["dropped_datagrams"] > 50, r  # the link really was cut
    assert r["lost"] and r["recovered"] and r["link_losses"] == 1, r
    # PX4's failsafe took the vehicle out of offboard during the drop (POSCTL); afterwards it flies
    # offboard again (PX4 main restores the mode once setpoints return; the agent re-enters otherwise)
    assert "POSCTL" in r["modes_during_drop"] or r["reentered_offboard"], r
    assert r["offboard_again"], r
    assert r["landed"] and not r["mission_failed"] and r["exit_code"] == 0, r
