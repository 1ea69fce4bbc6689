"""Single-vehicle checks of the stack behaviours the agent relies on, against a real SITL binary
from the kit or against sitl-mock with the same profile. Run inside a private network namespace
(the tests do: `unshare -n`), one scenario per process; prints one JSON object.

    python scenarios.py guided_timeout --target real|mock --kit KIT --run-dir DIR
    python scenarios.py early_guided_revert ... | offboard_loss ... | link_drop ...

The scenarios use the agent's own flight-controller client where it is the thing under test, and
raw pymavlink where the point is what the autopilot does by itself.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

os.environ.setdefault("MAVLINK20", "1")
REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from agent.fc import profiles as pf  # noqa: E402
from agent.fc.client import FlightController  # noqa: E402
from agent.sim.ports import free_tcp_port, free_udp_port  # noqa: E402

ARDUCOPTER_URL = "tcp:127.0.0.1:5760"
PX4_URL = "udpin:127.0.0.1:14540"
MOCK_STARTUP_S = 8.0  # the mock's ArduPilot warm-up, shortened (its stages scale with it)


# ----------------------------------------------------------------------------- vehicles
class Vehicle:
    """One autopilot: the kit's binary (start.sh / stop.sh) or sitl-mock, listening where the
    kit's instance 0 would, so a scenario does not care which."""

    def __init__(self, stack: str, target: str, kit: Path, run_dir: Path, mock_args: tuple[str, ...] = ()) -> None:
        self.stack, self.target, self.kit, self.run_dir = stack, target, kit, run_dir
        self.mock_args = mock_args
        self.proc: subprocess.Popen | None = None
        self.t_start = 0.0

    @property
    def url(self) -> str:
        if self.target == "real":
            return ARDUCOPTER_URL if self.stack == "ardupilot" else PX4_URL
        return PX4_URL  # the mock stands where PX4 instance 0 does: it sends to 14540 from 14580

    def start(self) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.t_start = time.monotonic()
        if self.target == "real":
            script = self.kit / ("arducopter" if self.stack == "ardupilot" else "px4") / "start.sh"
            env = dict(os.environ, SITL_RUN_DIR=str(self.run_dir / "sitl"), PX4_RUN_DIR=str(self.run_dir / "sitl"))
            args = [str(script), "1"] + (["5"] if self.stack == "px4" else [])
            subprocess.run(args, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, timeout=150)
            return
        cmd = [sys.executable, "-m", "sitl_mock", "--id", "1", "--profile", self.stack, "--remote-port-base", "14539",
               "--local-port-base", "14579", "--startup-delay-s", str(MOCK_STARTUP_S), *self.mock_args]
        log = open(self.run_dir / "sitl-mock.log", "wb")
        self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                                     env=dict(os.environ, PYTHONPATH=str(REPO)))

    def stop(self) -> None:
        if self.target == "real":
            script = self.kit / ("arducopter" if self.stack == "ardupilot" else "px4") / "stop.sh"
            subprocess.run([str(script), str(self.run_dir / "sitl")], stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL, timeout=60)
        elif self.proc is not None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(10.0)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)


async def _until(cond: Callable[[], bool], timeout_s: float, what: str) -> float:
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    while not cond():
        if loop.time() - t0 > timeout_s:
            raise TimeoutError(f"{what}: not within {timeout_s:.0f} s")
        await asyncio.sleep(0.02)
    return loop.time() - t0


async def _airborne(fc: FlightController, altitude_m: float = 5.0) -> None:
    await fc.start()
    await fc.wait_connected(60.0)
    await fc.wait_ready(150.0)
    await fc.takeoff(altitude_m, retry_until_s=fc._clock() + 60.0)


# ----------------------------------------------------------------------------- scenarios
async def guided_timeout(v: Vehicle) -> dict[str, Any]:
    """ArduPilot GUIDED: one velocity setpoint, then silence: it flies on for GUID_TIMEOUT (3 s),
    then brakes to a hover and stays in GUIDED (the agent's keep-alive relies on that window)."""
    fc = FlightController(v.url, profile="ardupilot", keepalive_max_s=0.0)  # no zeros of our own
    await _airborne(fc)
    await fc.start_offboard()
    t_end = time.monotonic() + 1.5
    while time.monotonic() < t_end:
        fc.send_velocity_ned([1.0, 0.0, 0.0])
        await asyncio.sleep(0.05)
    t_last = time.monotonic()
    speeds: dict[str, float] = {}
    for label, at in (("1.5", 1.5), ("2.5", 2.5), ("5.0", 5.0), ("6.5", 6.5)):
        await asyncio.sleep(max(0.0, t_last + at - time.monotonic()))
        speeds[label] = abs(float(fc.state().vel_ned_m_s[0]))
    mode = fc.mode
    await fc.close()  # no landing: the simulator is stopped (landing is the swarm test's)
    return {"speed_after_s": speeds, "mode_after": mode}


async def early_guided_revert(v: Vehicle) -> dict[str, Any]:
    """ArduCopter: GUIDED set in the first second after boot is ACKed, then silently reverted when
    it finishes booting; the same set a few seconds later sticks. Raw pymavlink, no retries."""
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(v.url, source_system=250, source_component=191)
    hb = conn.wait_heartbeat(timeout=20)
    sysid = hb.get_srcSystem() if hb is not None else 1
    guided = pf.ARDUPILOT.encode_custom_mode("GUIDED")
    t_boot = time.monotonic() - v.t_start

    def set_guided() -> int | None:
        conn.mav.command_long_send(sysid, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, guided, 0, 0, 0, 0, 0)
        end = time.monotonic() + 2.0
        while time.monotonic() < end:
            m = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
            if m is not None and m.command == mavlink.MAV_CMD_DO_SET_MODE:
                return int(m.result)
        return None

    def modes_for(seconds: float) -> list[int]:
        seen, end = [], time.monotonic() + seconds
        while time.monotonic() < end:
            m = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
            if m is not None and m.get_srcComponent() == 1:
                seen.append(int(m.custom_mode))
        return seen

    first_ack = set_guided()
    first_modes = modes_for(5.0)
    second_ack = set_guided()
    second_modes = modes_for(4.0)
    conn.close()
    return {"sent_at_s": t_boot, "first_ack": first_ack, "first_modes": first_modes, "second_ack": second_ack,
            "second_modes": second_modes, "guided": guided}


async def offboard_loss(v: Vehicle) -> dict[str, Any]:
    """PX4: OFFBOARD with a setpoint stream, then the stream stops: PX4 leaves OFFBOARD by itself
    (COM_OF_LOSS_T 1 s, seen in its next 1 Hz heartbeat) for hold, as the agent's safety relies on."""
    fc = FlightController(v.url, profile="px4", keepalive_max_s=0.0, command_retries=8)
    await _airborne(fc)
    await fc.start_offboard()
    t_end = time.monotonic() + 2.0
    while time.monotonic() < t_end:
        fc.send_velocity_ned([0.0, 0.0, 0.0])
        await asyncio.sleep(0.05)
    t_last = time.monotonic()
    await _until(lambda: fc.mode != "OFFBOARD", 10.0, "leave OFFBOARD")
    left_after = time.monotonic() - t_last
    mode = fc.mode
    armed = fc.armed
    await asyncio.sleep(2.0)
    still_air = fc.state().in_air
    await fc.close()  # no landing: the simulator is stopped (landing is the swarm test's)
    return {"left_offboard_after_s": left_after, "mode_after": mode, "armed_after": armed,
            "in_air_after": still_air}


class UdpLinkProxy:
    """A UDP relay between the agent and the autopilot that can be cut (a radio or cable drop):
    autopilot -> 127.0.0.1:in_port -> agent at 127.0.0.1:agent_port, and back."""

    def __init__(self, in_port: int, autopilot: tuple[str, int], agent_port: int) -> None:
        self.up = True
        self.autopilot = autopilot
        self.agent = ("127.0.0.1", agent_port)
        self.sock_ap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock_ap.bind(("127.0.0.1", in_port))
        self.sock_agent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock_agent.bind(("127.0.0.1", 0))
        self.dropped = 0

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        for s in (self.sock_ap, self.sock_agent):
            s.setblocking(False)
        ap_peer: list[tuple[str, int]] = [self.autopilot]

        def from_ap() -> None:
            while True:
                try:
                    data, addr = self.sock_ap.recvfrom(65536)
                except BlockingIOError:
                    return
                ap_peer[0] = addr
                if self.up:
                    self.sock_agent.sendto(data, self.agent)
                else:
                    self.dropped += 1

        def from_agent() -> None:
            while True:
                try:
                    data, _ = self.sock_agent.recvfrom(65536)
                except BlockingIOError:
                    return
                if self.up:
                    self.sock_ap.sendto(data, ap_peer[0])
                else:
                    self.dropped += 1

        loop.add_reader(self.sock_ap, from_ap)
        loop.add_reader(self.sock_agent, from_agent)


async def link_drop(v: Vehicle) -> dict[str, Any]:
    """The whole agent, one drone, its FC link through a relay that is cut for 5 s while it holds
    in the air: the agent must see the link go and come back, get its vehicle back from the
    autopilot's failsafe into offboard, finish the mission and land."""
    import yaml

    agent_port = free_udp_port()
    proxy = UdpLinkProxy(14540, ("127.0.0.1", 14580), agent_port)
    await proxy.run()
    cfg = yaml.safe_load((REPO / "config" / "swarm.yaml").read_text())
    cfg["swarm"]["ids"] = [1]
    cfg["swarm"]["origin"] = None
    cfg["graph"] = {"kind": "complete"}
    cfg["formation"]["shape"] = "points"
    cfg["formation"]["points"] = [[0.0, 0.0, 0.0]]
    cfg["mission"] = {"steps": [{"takeoff": {}}, {"hold": {"duration_s": 16.0}}, {"land": {}}],
                      "coordinator_wait_s": 0.0, "coordinated_start_timeout_s": 0.0}
    cfg["zenoh"] = {"mode": "peer", "multicast_scouting": False, "gossip_scouting": False,
                    "listen": [f"tcp/127.0.0.1:{free_tcp_port()}"]}
    cfg["fc"]["url"] = f"udpin:127.0.0.1:{agent_port}"
    cfg["fc"]["profile"] = "px4"
    cfg["logging"]["dir"] = str(v.run_dir / "agent")
    path = v.run_dir / "swarm.yaml"
    path.write_text(yaml.safe_dump(cfg))
    import threading

    modes: list[tuple[float, str]] = []  # the autopilot's mode changes, read passively where it streams to a GCS
    watching = threading.Event()
    watching.set()
    if v.target == "real":
        threading.Thread(target=_watch_gcs_modes, args=(modes, watching), daemon=True).start()
    log = open(v.run_dir / "agent.log", "wb")
    agent = subprocess.Popen([sys.executable, "-c", "import sys; from agent.cli import main; sys.exit(main())",
                              "--id", "1", "--config", str(path)], cwd=REPO, stdout=log, stderr=subprocess.STDOUT,
                             env=dict(os.environ, PYTHONPATH=str(REPO), MAVLINK20="1"))
    text = ""
    try:
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        # wait until it flies (the log says so), cut the link for 5 s, then let it finish
        while "phase takeoff -> fly" not in (text := (v.run_dir / "agent.log").read_text(errors="replace")):
            if loop.time() - t0 > 150 or agent.poll() is not None:
                raise RuntimeError("the agent never started flying:\n" + text[-2000:])
            await asyncio.sleep(0.2)
        await asyncio.sleep(6.0)
        proxy.up = False
        t_cut = time.monotonic()
        await asyncio.sleep(5.0)
        proxy.up = True
        t_restored = time.monotonic()
        t_up = loop.time()
        while "phase landing -> landed" not in (text := (v.run_dir / "agent.log").read_text(errors="replace")):
            if loop.time() - t_up > 120 or agent.poll() is not None:
                raise RuntimeError("the agent did not finish:\n" + text[-3000:])
            await asyncio.sleep(0.5)
    finally:
        watching.clear()
        if agent.poll() is None:
            agent.send_signal(signal.SIGTERM)
            try:
                agent.wait(30)
            except subprocess.TimeoutExpired:
                agent.kill()
    text = (v.run_dir / "agent.log").read_text(errors="replace")
    stats_path = v.run_dir / "agent" / "agent-1" / "loop_stats.json"
    stats = json.loads(stats_path.read_text()) if stats_path.exists() else {}
    during = [m for t, m in modes if t_cut <= t < t_restored + 1.0]
    after = [m for t, m in modes if t_restored + 1.0 <= t]
    return {
        "exit_code": agent.returncode,
        "lost": "LOST" in text,
        "recovered": "RECOVERED" in text,
        "reentered_offboard": "re-entering OFFBOARD" in text,
        "modes_during_drop": sorted(set(during)),
        "offboard_again": "re-entering OFFBOARD" in text or "OFFBOARD" in after,
        "landed": "phase landing -> landed" in text,
        "link_losses": stats.get("fc_counters", {}).get("link_losses"),
        "dropped_datagrams": proxy.dropped,
        "mission_failed": "mission failed" in text,
    }


def _watch_gcs_modes(out: list[tuple[float, str]], watching: Any) -> None:
    """PX4's mode changes from the heartbeats it sends to the GCS port (never sending there),
    while `watching` (a threading.Event) is set."""
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection("udpin:127.0.0.1:14550")
    last = None
    while watching.is_set():
        m = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
        if m is None or m.get_srcComponent() != 1:
            continue
        mode = pf.PX4.decode_custom_mode(m.custom_mode) or str(m.custom_mode)
        if mode != last:
            out.append((time.monotonic(), mode))
            last = mode
    conn.close()


SCENARIOS = {
    "guided_timeout": ("ardupilot", guided_timeout, ()),
    "early_guided_revert": ("ardupilot", early_guided_revert, ()),
    "offboard_loss": ("px4", offboard_loss, ("--first-ack-loss", "0")),
    "link_drop": ("px4", link_drop, ()),
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", choices=sorted(SCENARIOS))
    ap.add_argument("--target", choices=("real", "mock"), required=True)
    ap.add_argument("--kit", type=Path, required=True)
    ap.add_argument("--run-dir", type=Path, required=True)
    a = ap.parse_args(argv)
    stack, fn, mock_args = SCENARIOS[a.scenario]
    v = Vehicle(stack, a.target, a.kit, a.run_dir, mock_args)
    t0 = time.monotonic()
    result: dict[str, Any] = {"scenario": a.scenario, "target": a.target}
    try:
        v.start()
        result.update(asyncio.run(asyncio.wait_for(fn(v), 300.0)))
    except Exception as e:  # reported, so the test can show what happened
        result["error"] = f"{type(e).__name__}: {e}"
    finally:
        v.stop()
    result["wall_s"] = round(time.monotonic() - t0, 1)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
