"""Real ArduCopter SITL with MAVLink signing: provisioned by `agent setup-signing` over SERIAL0,
flown by the whole agent over SERIAL1 with `fc.signing_key_file`, attacked meanwhile on its own
channel (a relay between agent and autopilot that merges frames in, as a MAVLink router on the
companion would) and on SERIAL2 (another port). Run inside a private network namespace (the test
does: `unshare -n`); prints one JSON object.

    python signing_scenario.py --kit KIT --run-dir DIR
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

import yaml  # noqa: E402
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from agent.fc.signing import enable_signing, load_signing_key  # noqa: E402
from agent.fc.signing_setup import setup_signing  # noqa: E402
from agent.sim.fc_inject import KINDS, attack_frames, now_timestamp, one_drone_config  # noqa: E402
from agent.sim.ports import free_tcp_port  # noqa: E402

KEY = bytes(range(32))
WRONG_KEY = bytes(range(100, 132))
GUIDED, LAND = 4, 9
ATTACKED_COMMANDS = (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_NAV_LAND, mavlink.MAV_CMD_DO_SET_MODE)


def _frames(buf: bytearray) -> list[bytes]:
    """Whole frames (or junk up to the next magic) cut from the front of `buf`."""
    out = []
    while buf:
        if buf[0] not in (0xFD, 0xFE):
            nxt = [i for i in (buf.find(b"\xfd"), buf.find(b"\xfe")) if i > 0]
            cut = min(nxt) if nxt else len(buf)
            out.append(bytes(buf[:cut]))
            del buf[:cut]
            continue
        if len(buf) < 3:
            break
        total = (12 + buf[1] + (13 if buf[2] & 1 else 0)) if buf[0] == 0xFD else 8 + buf[1]
        if len(buf) < total:
            break
        out.append(bytes(buf[:total]))
        del buf[:total]
    return out


class Relay:
    """agent <-TCP-> relay <-TCP-> ArduCopter SERIAL1; `inject()` merges frames into the agent's
    stream between its frames; COMMAND_ACKs for the attacked commands are counted on the way back."""

    def __init__(self, listen_port: int, autopilot_port: int) -> None:
        self.srv = socket.create_server(("127.0.0.1", listen_port))
        self.autopilot_port = autopilot_port
        self.lock = threading.Lock()
        self.up: socket.socket | None = None
        self.acks: list[tuple[float, int, int]] = []  # (time, command, result)
        self.injected = 0
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        agent, _ = self.srv.accept()
        self.up = socket.create_connection(("127.0.0.1", self.autopilot_port))
        threading.Thread(target=self._agent_to_ap, args=(agent,), daemon=True).start()
        threading.Thread(target=self._ap_to_agent, args=(agent,), daemon=True).start()

    def _agent_to_ap(self, agent: socket.socket) -> None:
        buf = bytearray()
        while data := agent.recv(65536):
            buf += data
            with self.lock:
                for f in _frames(buf):
                    self.up.sendall(f)

    def _ap_to_agent(self, agent: socket.socket) -> None:
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
        while data := self.up.recv(65536):
            agent.sendall(data)
            for m in parser.parse_buffer(data) or []:
                if m.get_type() == "COMMAND_ACK":
                    self.acks.append((time.monotonic(), int(m.command), int(m.result)))

    def inject(self, frame: bytes) -> None:
        with self.lock:
            self.up.sendall(frame)
            self.injected += 1


class Monitor:
    """ArduCopter's SERIAL2: its position and heartbeats (it streams them unasked), and a port to
    inject on. Never asks for anything, so it changes nothing on the vehicle."""

    def __init__(self, port: int) -> None:
        self.conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=250, source_component=190)
        self.hb: Any = None
        self.gpi: Any = None
        self.acks: list[tuple[float, int, int]] = []
        self.gpi_times: list[float] = []
        self.running = True
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self) -> None:
        while self.running:
            m = self.conn.recv_match(blocking=True, timeout=0.2)
            if m is None or m.get_srcSystem() != 1 or m.get_srcComponent() != 1:
                continue
            t = m.get_type()
            if t == "HEARTBEAT":
                self.hb = m
            elif t == "GLOBAL_POSITION_INT":
                self.gpi = m
                self.gpi_times.append(time.monotonic())
            elif t == "COMMAND_ACK":
                self.acks.append((time.monotonic(), int(m.command), int(m.result)))

    def state(self) -> tuple[bool, int, float, float]:
        """armed, custom_mode, height above home (m), horizontal speed (m/s)"""
        hb, g = self.hb, self.gpi
        return (bool(hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED), int(hb.custom_mode),
                g.relative_alt / 1000.0, math.hypot(g.vx, g.vy) / 100.0)

    def rate_hz(self, seconds: float) -> float:
        t0 = time.monotonic()
        time.sleep(seconds)
        return sum(1 for t in self.gpi_times if t >= t0) / seconds


def _ack_on(conn: Any, command: int, timeout_s: float) -> int | None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        m = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
        if m is not None and m.command == command:
            return int(m.result)
    return None


def _ack_seen(mon: Monitor, since: float, command: int, timeout_s: float) -> int | None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        for t, cmd, res in list(mon.acks):
            if t >= since and cmd == command:
                return res
        time.sleep(0.05)
    return None


def _wait_log(path: Path, needle: str, timeout_s: float, proc: subprocess.Popen) -> None:
    end = time.monotonic() + timeout_s
    while needle not in (path.read_text(errors="replace") if path.exists() else ""):
        if time.monotonic() > end or proc.poll() is not None:
            raise RuntimeError(f"agent: no {needle!r} within {timeout_s:.0f} s:\n"
                               + path.read_text(errors="replace")[-2500:])
        time.sleep(0.2)


def run(kit: Path, run_dir: Path) -> dict[str, Any]:
    result: dict[str, Any] = {}
    recorded_at = now_timestamp() - 100_000  # "recorded on an earlier flight": before any stream here
    key_file = run_dir / "fc.key"
    key_file.write_text(KEY.hex())
    key_file.chmod(0o600)
    t0 = time.monotonic()
    # 1. provisioning on the bench link (SERIAL0 stands for USB)
    setup = asyncio.run(setup_signing("tcp:127.0.0.1:5760", load_signing_key(key_file), timeout_s=20.0))
    result["setup_s"] = round(setup.seconds, 1)
    # 2. the agent on SERIAL1 through the relay; the monitor on SERIAL2
    relay_port = free_tcp_port()
    relay = Relay(relay_port, 5761)
    mon = Monitor(5762)
    base = yaml.safe_load((REPO / "config" / "swarm.yaml").read_text())
    cfg = one_drone_config(base, fc_url=f"tcp:127.0.0.1:{relay_port}", profile="ardupilot",
                           signing_key_file=str(key_file), hold_s=20.0, log_dir=str(run_dir / "agent"),
                           zenoh_port=free_tcp_port())
    (run_dir / "swarm.yaml").write_text(yaml.safe_dump(cfg))
    log = run_dir / "agent.log"
    with open(log, "wb") as fh:
        agent = subprocess.Popen([sys.executable, "-c", "import sys; from agent.cli import main; sys.exit(main())",
                                  "--id", "1", "--config", str(run_dir / "swarm.yaml")], cwd=REPO, stdout=fh,
                                 stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONPATH=str(REPO), MAVLINK20="1"))
    try:
        _wait_log(log, "phase takeoff -> ", 150.0, agent)
        result["airborne_after_s"] = round(time.monotonic() - t0, 1)
        time.sleep(3.0)
        armed, mode, alt0, _ = mon.state()
        result["before"] = {"armed": armed, "mode": mode, "alt_m": round(alt0, 2)}
        t_attack = time.monotonic()
        sent = {"serial1": 0, "serial2": 0}
        for _ in range(3):
            for kind in KINDS:
                for f in attack_frames(1, "ardupilot", kind, right_key=KEY, wrong_key=WRONG_KEY,
                                       replay_timestamp=recorded_at):
                    relay.inject(f.frame)
                    sent["serial1"] += 1
                    mon.conn.write(f.frame)
                    sent["serial2"] += 1
            time.sleep(0.5)
        result["sent"] = sent
        samples = []
        end = time.monotonic() + 6.0
        while time.monotonic() < end:
            samples.append(mon.state())
            time.sleep(0.1)
        result["during"] = {
            "all_armed": all(s[0] for s in samples),
            "modes": sorted({s[1] for s in samples}),
            "max_alt_change_m": round(max(abs(s[2] - alt0) for s in samples), 2),
            "max_speed_m_s": round(max(s[3] for s in samples), 2),
            "samples": len(samples),
        }
        result["acks_to_attacks"] = {
            "serial1": [a for a in relay.acks if a[0] >= t_attack and a[1] in ATTACKED_COMMANDS],
            "serial2": [a for a in mon.acks if a[0] >= t_attack and a[1] in ATTACKED_COMMANDS],
        }
        _wait_log(log, "phase landing -> landed", 120.0, agent)
        agent.send_signal(signal.SIGTERM)
        result["agent_exit"] = agent.wait(30.0)
        time.sleep(1.0)
        armed, mode, alt, _ = mon.state()
        result["after"] = {"armed": armed, "mode": mode, "alt_m": round(alt, 2)}
    finally:
        if agent.poll() is None:
            agent.kill()
    stats = json.loads((run_dir / "agent" / "agent-1" / "loop_stats.json").read_text())
    result["agent_fc_counters"] = {k: v for k, v in stats.get("fc_counters", {}).items()
                                   if k in ("rx_bad", "rx_bad_signature", "rx_unsigned_rejected", "cmd_timeouts")}
    text = log.read_text(errors="replace")
    result["mission_failed"] = "mission failed" in text
    # 3. what the ports accept, by request (harmless REQUEST_MESSAGE AUTOPILOT_VERSION)
    c2 = mon.conn  # its reader thread collects the ACKs (mon.acks)
    t = time.monotonic()
    c2.mav.command_long_send(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0)
    result["serial2_unsigned_request_ack"] = _ack_seen(mon, t, 512, 2.0)
    # allow_unsigned: ArduCopter answers this first signed frame before it signs on this port
    enable_signing(c2.mav, KEY, link_id=2, allow_unsigned=True)
    t = time.monotonic()
    c2.mav.command_long_send(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0)
    result["serial2_signed_request_ack"] = _ack_seen(mon, t, 512, 2.0)
    c2.mav.signing.sign_outgoing = False
    c0 = mavutil.mavlink_connection("tcp:127.0.0.1:5760", source_system=250, source_component=190)
    c0.wait_heartbeat(timeout=5)
    c0.mav.command_long_send(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0)
    result["serial0_unsigned_request_ack"] = _ack_on(c0, 512, 2.0)
    # 4. RADIO_STATUS is accepted unsigned: txbuf 0 throttles the port's streams
    c2.mav.signing.secret_key = None
    before = mon.rate_hz(3.0)
    radio = mavlink.MAVLink(None, srcSystem=51, srcComponent=68)
    for _ in range(40):
        c2.write(bytes(radio.radio_status_encode(200, 200, 0, 10, 10, 0, 0).pack(radio)))
        time.sleep(0.02)
    result["serial2_position_hz_before_after_radio_status"] = [round(before, 1), round(mon.rate_hz(3.0), 1)]
    mon.running = False
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kit", type=Path, required=True)
    ap.add_argument("--run-dir", type=Path, required=True)
    a = ap.parse_args(argv)
    a.run_dir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, SITL_RUN_DIR=str(a.run_dir / "sitl"))
    t0 = time.monotonic()
    result: dict[str, Any] = {"scenario": "signing"}
    try:
        subprocess.run([str(a.kit / "arducopter" / "start.sh"), "1"], env=env, check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, timeout=150)
        result.update(run(a.kit, a.run_dir))
    except Exception as e:  # reported, so the test can show what happened
        result["error"] = f"{type(e).__name__}: {e}"
    finally:
        subprocess.run([str(a.kit / "arducopter" / "stop.sh"), str(a.run_dir / "sitl")],
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=60)
    result["wall_s"] = round(time.monotonic() - t0, 1)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
