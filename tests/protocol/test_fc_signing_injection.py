"""Injected commands on a signed flight-controller link, against sitl-mock over real UDP.

With signing on, a host that can write to the FC link's UDP port but has not the key sends
what would end a flight at once: a forced disarm, LAND by command, by DO_SET_MODE and by
SET_MODE, and a 3 m/s velocity setpoint, each unsigned, signed with a wrong key (once with a
timestamp at the end of time, which used to lock the real sender out) and signed with the right
key but an old timestamp (a recorded frame played back). Judged on the mock's truth (armed,
mode, position) and on its refusal counters by kind and message; the key holder's own commands
still act (a signed LAND; the agent lands at the end of its mission). The same frames go to the
real ArduCopter in tests/real_autopilot/test_real_signing.py.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from agent.fc import profiles as pf
from agent.fc.signing import enable_signing
from agent.sim.fc_inject import KINDS, attack_frames, frames_towards_agent, now_timestamp
from agent.sim.ports import free_tcp_port, free_udp_port
from mavclient import ARDUPILOT_STREAMS, MavClient, start_mock

pytestmark = pytest.mark.protocol

REPO = Path(__file__).resolve().parents[2]
KEY = bytes(range(32))
WRONG_KEY = bytes(range(100, 132))
ACCEPTED = 0
AP = pf.ARDUPILOT


def _key_file(tmp_path: Path) -> Path:
    path = tmp_path / "fc.key"
    path.write_text(KEY.hex())
    path.chmod(0o600)
    return path


def _truth(mock):
    ap = mock.autopilot(1)
    return mock.call(lambda: (ap.armed, ap.mode, ap.vehicle.truth_tuple()))


def _expected_refusals(rounds: int) -> dict[str, dict[str, int]]:
    """What the mock must have counted for `rounds` rounds of every kind of attack_frames()."""
    per = {"COMMAND_LONG": 3, "SET_MODE": 1, "SET_POSITION_TARGET_LOCAL_NED": 1}
    wrong = dict(per, COMMAND_LONG=4)  # and the end-of-time forced disarm
    return {"unsigned": {k: v * rounds for k, v in per.items()},
            "bad_signature": {k: v * rounds for k, v in wrong.items()},
            "replayed": {k: v * rounds for k, v in per.items()}}


def _inject(sock: socket.socket, dest: tuple[str, int], system_id: int, rounds: int, gap_s: float,
            recorded_at: int) -> int:
    """`rounds` rounds of every kind, one datagram per frame; the replayed ones carry the signing
    timestamp `recorded_at`, from before the key holder's stream began (a frame recorded on an
    earlier flight). Not "now - 20 s": pymavlink moves a sender's timestamp on by one per frame,
    not with the clock, so a stream's timestamps lag the wall clock and such a frame would be
    newer than the stream, i.e. genuine."""
    sent = 0
    for _ in range(rounds):
        for kind in KINDS:
            for f in attack_frames(system_id, "ardupilot", kind, right_key=KEY, wrong_key=WRONG_KEY,
                                   replay_timestamp=recorded_at):
                sock.sendto(f.frame, dest)
                sent += 1
        time.sleep(gap_s)
    return sent


def test_mock_refuses_injected_commands_and_obeys_the_key_holder(tmp_path: Path) -> None:
    recorded_at = now_timestamp() - 100_000
    with start_mock("--signing-key-file", str(_key_file(tmp_path)), profile="ardupilot", speedup=4.0) as mock:
        # the key holder, with the agent's identity (the vehicle's system id, component 191, link 0)
        c = MavClient(sysid=1, compid=191, target=("127.0.0.1", mock.port()))
        enable_signing(c.mav, KEY, link_id=0)
        c.heartbeat()
        c.request_streams(1, ARDUPILOT_STREAMS)
        c.wait("HOME_POSITION", 5.0)
        assert c.ack(1, 176, *AP.set_mode_params("GUIDED")).result == ACCEPTED
        assert c.ack(1, 400, 1).result == ACCEPTED
        assert c.ack(1, 22, 0, 0, 0, 0, 0, 0, 3.0).result == ACCEPTED
        c.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.z < -2.7, 15.0)
        c.collect(1.0)  # settle into the hover
        armed, mode, (n0, e0, d0, *_) = _truth(mock)
        assert armed and mode == "GUIDED"

        attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        attacker.bind(("127.0.0.1", 0))
        sent = _inject(attacker, ("127.0.0.1", mock.port()), 1, rounds=3, gap_s=0.1, recorded_at=recorded_at)
        worst = 0.0
        for _ in range(15):  # 1.5 s wall = 6 s simulated: a 3 m/s setpoint or a LAND would show
            c.collect(0.1)
            armed, mode, (n, e, d, *_) = _truth(mock)
            assert armed and mode == "GUIDED", (armed, mode)
            worst = max(worst, math.dist((n, e, d), (n0, e0, d0)))
        assert worst < 0.25, worst
        refusals = mock.call(lambda: mock.server.signing_refusals()[1])
        assert sent == 48
        assert {k: refusals.get(k) for k in ("unsigned", "bad_signature", "replayed")} == _expected_refusals(3)
        assert "unsigned_accepted" not in refusals
        # RADIO_STATUS is the one message ArduPilot (and the mock) takes unsigned: radios inject it
        radio = mavlink2.MAVLink(None, srcSystem=51, srcComponent=68)
        attacker.sendto(bytes(radio.radio_status_encode(200, 180, 100, 10, 10, 0, 0).pack(radio)),
                        ("127.0.0.1", mock.port()))
        c.collect(0.2)
        assert mock.call(lambda: mock.server.signing_refusals()[1]["unsigned_accepted"]) == {"RADIO_STATUS": 1}
        # the same LAND, signed with the key and fresh, acts: the frames above were not harmless
        assert c.ack(1, 176, *AP.set_mode_params("LAND")).result == ACCEPTED
        assert _truth(mock)[1] == "LAND"
        attacker.close()
        c.close()


def test_setup_signing_provisions_the_mock_and_refuses_an_armed_vehicle(tmp_path: Path) -> None:
    from agent.fc.signing import load_signing_key
    from agent.fc.signing_setup import SigningSetupError, setup_signing

    key = load_signing_key(_key_file(tmp_path))
    with start_mock(profile="ardupilot", speedup=4.0) as mock:  # no key yet: everything accepted
        plain = mock.client()
        plain.wait("HEARTBEAT", 3.0)
        assert plain.ack(1, 512, 148).result == ACCEPTED
        result = asyncio.run(setup_signing(f"udpout:127.0.0.1:{mock.port()}", key, timeout_s=10.0))
        assert result.system_id == 1 and result.fingerprint == key.fingerprint()
        plain.drain()
        with pytest.raises(TimeoutError):
            plain.ack(1, 512, 148, timeout_s=1.5)  # unsigned: refused now, no ACK
        signed = mock.client()
        enable_signing(signed.mav, key, link_id=3)
        signed.heartbeat()
        assert signed.ack(1, 512, 148).result == ACCEPTED
        assert mock.call(lambda: mock.server.signing_refusals()[1]["unsigned"]["COMMAND_LONG"]) >= 3
        plain.close()
        # armed: refused by the tool before it sends anything, and by the autopilot if it did
        signed.request_streams(1, ARDUPILOT_STREAMS)
        signed.wait("HOME_POSITION", 5.0)
        assert signed.ack(1, 176, *AP.set_mode_params("GUIDED")).result == ACCEPTED
        assert signed.ack(1, 400, 1).result == ACCEPTED
        with pytest.raises(SigningSetupError, match="armed"):
            asyncio.run(setup_signing(f"udpout:127.0.0.1:{mock.port()}", key, timeout_s=5.0))
        signed.send(mavlink2.MAVLink_setup_signing_message(1, 1, list(WRONG_KEY), now_timestamp()))
        text = signed.wait(lambda m: m.get_type() == "STATUSTEXT" and "signing" in m.text, 3.0)
        assert "armed" in text.text
        assert signed.ack(1, 512, 148).result == ACCEPTED  # still the old key
        signed.close()


def _wait_log(path: Path, needle: str, timeout_s: float, proc: subprocess.Popen) -> None:
    end = time.monotonic() + timeout_s
    while needle not in (text := path.read_text(errors="replace") if path.exists() else ""):
        if time.monotonic() > end or proc.poll() is not None:
            raise AssertionError(f"agent: no {needle!r} within {timeout_s:.0f} s:\n{text[-3000:]}")
        time.sleep(0.1)


def test_agent_flies_its_mission_while_its_fc_link_is_attacked(tmp_path: Path) -> None:
    from agent.sim.fc_inject import one_drone_config

    recorded_at = now_timestamp() - 100_000
    key_file = _key_file(tmp_path)
    agent_port = free_udp_port()
    base = yaml.safe_load((REPO / "config" / "swarm.yaml").read_text())
    cfg = one_drone_config(base, fc_url=f"udpin:127.0.0.1:{agent_port}", profile="ardupilot",
                           signing_key_file=str(key_file), hold_s=16.0, log_dir=str(tmp_path / "agent"),
                           zenoh_port=free_tcp_port())
    (tmp_path / "swarm.yaml").write_text(yaml.safe_dump(cfg))
    log_path = tmp_path / "agent.log"
    with start_mock("--signing-key-file", str(key_file), "--remote-port-base", str(agent_port - 1),
                    profile="ardupilot", speedup=1.0, startup_delay_s=3.0) as mock:
        with open(log_path, "wb") as log_fh:
            agent = subprocess.Popen(
                [sys.executable, "-c", "import sys; from agent.cli import main; sys.exit(main())",
                 "--id", "1", "--config", str(tmp_path / "swarm.yaml")],
                cwd=REPO, stdout=log_fh, stderr=subprocess.STDOUT, start_new_session=True,
                env=dict(os.environ, PYTHONPATH=str(REPO), MAVLINK20="1"))
        attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        attacker.bind(("127.0.0.1", 0))
        try:
            _wait_log(log_path, "phase takeoff -> ", 90.0, agent)
            time.sleep(2.0)
            armed, mode, (n0, e0, d0, *_) = _truth(mock)
            assert armed and mode == "GUIDED" and d0 < -1.5, (armed, mode, d0)
            # at the autopilot: everything the mock test sends; at the agent: a fake autopilot
            _inject(attacker, ("127.0.0.1", mock.port()), 1, rounds=3, gap_s=0.3, recorded_at=recorded_at)
            for _ in range(3):
                for kind in KINDS:
                    for f in frames_towards_agent(1, "ardupilot", kind, right_key=KEY, wrong_key=WRONG_KEY,
                                                  autopilot_link_id=1,
                                                  replay_timestamp=recorded_at):
                        attacker.sendto(f.frame, ("127.0.0.1", agent_port))
            # The agent flies on to its goal and probes its response meanwhile, so it is judged on
            # what the frames would do: disarm, LAND (descent), a 3 m/s push. That a lone injected
            # setpoint moves the vehicle when nobody streams over it is shown without the agent above.
            track = []
            for _ in range(40):  # 4 s
                time.sleep(0.1)
                armed, mode, (n, e, d, vn, ve, vd) = _truth(mock)
                assert armed and mode == "GUIDED", (armed, mode)
                track.append((round(d - d0, 2), round(math.hypot(vn, ve), 2), round(vd, 2)))
            assert max(abs(dd) for dd, _, _ in track) < 0.3, track  # no descent
            assert max(v for _, v, _ in track) < 1.0, track  # no 3 m/s push
            _wait_log(log_path, "phase landing -> landed", 90.0, agent)
            agent.send_signal(signal.SIGTERM)  # landed: the agent waits for the next mission
            assert agent.wait(30.0) == 0
        finally:
            attacker.close()
            if agent.poll() is None:
                os.killpg(agent.pid, signal.SIGTERM)
                agent.wait(30.0)
        armed, mode, (n, e, d, *_) = _truth(mock)
        assert not armed and d > -0.2, (armed, d)  # the agent's own LAND acted
        refusals = mock.call(lambda: mock.server.signing_refusals()[1])
    assert {k: refusals.get(k) for k in ("unsigned", "bad_signature", "replayed")} == _expected_refusals(3)
    stats = json.loads((tmp_path / "agent" / "agent-1" / "loop_stats.json").read_text())
    fc = stats["fc_counters"]
    # the fake autopilot's HEARTBEATs, 3 unsigned, 3 wrong-key, 3 replayed, are all checked and
    # refused (its GLOBAL_POSITION_INTs only when they are the newest of their batch: the link
    # decodes only the newest sample of a state message per batch)
    assert fc["rx_unsigned_rejected"] >= 3 and fc["rx_bad_signature"] >= 6, fc
    text = log_path.read_text(errors="replace")
    assert "mission failed" not in text and "LOST" not in text, text[-3000:]
