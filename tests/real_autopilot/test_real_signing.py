"""MAVLink signing on real ArduCopter 4.7-dev SITL: injected commands are refused, the agent's act.

`agent setup-signing` provisions the key over SERIAL0 (the USB stand-in); the whole agent flies
take off, hold 20 s, land over SERIAL1 with `fc.signing_key_file`; while it holds, the frames of
agent/sim/fc_inject.py (forced disarm, LAND by command, DO_SET_MODE and SET_MODE, a 3 m/s
setpoint; unsigned, wrong key, replayed) go in twice over: merged into the agent's own channel by a
relay, and on SERIAL2. Judged on ArduCopter's own reports on SERIAL2 (HEARTBEAT, GLOBAL_POSITION_INT)
and on the COMMAND_ACKs it sends: none for the injected commands. Also measured: which ports take
what unsigned (SERIAL0 everything, by ArduPilot's design; others only RADIO_STATUS/RADIO) and
what an unsigned RADIO_STATUS does to a port's telemetry. About 100 s wall (ArduCopter needs ~42 s
to be ready). See docs/fc.md, "Injected commands".
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from realkit import need_stack

pytestmark = [pytest.mark.real_autopilot, pytest.mark.timeout(600)]

GUIDED, LAND = 4, 9


def test_arducopter_refuses_injected_commands_and_obeys_the_signed_agent(kit: Path, netns, tmp_path: Path) -> None:
    need_stack(kit, "ardupilot")
    log = tmp_path / "scenario.log"
    proc = netns.run(f"exec {sys.executable} tests/real_autopilot/signing_scenario.py --kit {kit} "
                     f"--run-dir {tmp_path}", 500.0, log)
    text = log.read_text(errors="replace")
    lines = [ln for ln in text.splitlines() if ln.startswith("{")]
    assert proc.returncode == 0 and lines, text[-3000:]
    r = json.loads(lines[-1])
    why = f"{r}\n{(tmp_path / 'agent.log').read_text(errors='replace')[-3000:] if (tmp_path / 'agent.log').exists() else ''}"
    assert "error" not in r, why
    assert r["before"]["armed"] and r["before"]["mode"] == GUIDED and r["before"]["alt_m"] > 3.0, why
    assert r["sent"] == {"serial1": 48, "serial2": 48}, why
    d = r["during"]
    assert d["samples"] >= 30 and d["all_armed"] and d["modes"] == [GUIDED], why  # no disarm, no LAND
    assert d["max_alt_change_m"] < 0.5 and d["max_speed_m_s"] < 1.5, why  # no descent, no 3 m/s push
    assert r["acks_to_attacks"] == {"serial1": [], "serial2": []}, why  # not even answered
    # the agent's own commands act: it landed by its own LAND and ArduCopter disarmed
    assert r["agent_exit"] == 0 and not r["mission_failed"], why
    assert not r["after"]["armed"] and r["after"]["alt_m"] < 0.5, why
    assert r["agent_fc_counters"]["rx_bad_signature"] == 0 and r["agent_fc_counters"]["cmd_timeouts"] == 0, why
    # the control: the same port answers a signed request, not an unsigned one; SERIAL0 answers both
    assert r["serial2_unsigned_request_ack"] is None and r["serial2_signed_request_ack"] == 0, why
    assert r["serial0_unsigned_request_ack"] == 0, why
    # RADIO_STATUS passes unsigned, and txbuf 0 throttles that port's streams (documented risk)
    hz_before, hz_after = r["serial2_position_hz_before_after_radio_status"]
    assert hz_before > 5.0 and hz_after < hz_before / 3, why
