"""MAVSDK-Python (4.x, the native binding) flies `sitl-mock --id 1`, spawned as a real process.

Connect, wait until health reports global position and home ok, arm, take off, offboard
velocity NED north for a few seconds and see the position move north in telemetry, stop
offboard, land, see it landed and disarmed. Both profiles: MAVSDK drives PX4 and ArduPilot
differently (PX4: AUTO.TAKEOFF then OFFBOARD; ArduPilot: GUIDED + NAV_TAKEOFF, GUIDED offboard).
"""

from __future__ import annotations

import asyncio
import socket
import subprocess
import sys
from pathlib import Path

import pytest

mavsdk = pytest.importorskip("mavsdk", reason="mavsdk (test extra) is not installed")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync  # noqa: E402

pytestmark = pytest.mark.protocol

SPEEDUP = 2.0


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


async def _first(gen, pred, timeout_s: float):
    async def run():
        async for item in gen:
            if pred(item):
                return item
    try:
        return await asyncio.wait_for(run(), timeout_s)
    finally:
        await gen.aclose()


async def _fly(profile: str, log_path: Path) -> None:
    port = _free_udp_port()
    cmd = [sys.executable, "-m", "sitl_mock", "--id", "1", "--profile", profile, "--speedup", str(SPEEDUP),
           "--startup-delay-s", "2", "--remote-port-base", str(port - 1), "--local-port-base", "0"]
    with open(log_path, "wb") as log_fh:
        proc = subprocess.Popen(cmd, stdout=log_fh, stderr=subprocess.STDOUT)
    try:
        config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(config) as drone:
            await drone.add_any_connection(f"udpin://127.0.0.1:{port}")
            system = await drone.first_autopilot(timeout_s=30.0)
            assert system is not None, "MAVSDK saw no autopilot"
            assert await system.get_system_id() == 1
            tel, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
            if profile == "ardupilot":
                # ArduPilot streams nothing but HEARTBEAT until asked (real ArduCopter and the mock
                # alike): a MAVSDK app must set the rates it needs (MAVSDK issue 2572).
                for set_rate, hz in ((tel.set_rate_health, 2.0), (tel.set_rate_gps_info, 2.0),
                                     (tel.set_rate_position, 10.0), (tel.set_rate_position_velocity_ned, 10.0),
                                     (tel.set_rate_home, 1.0), (tel.set_rate_landed_state, 2.0)):
                    await set_rate(hz)
            health = await _first(tel.subscribe_health(), lambda h: h.is_global_position_ok and h.is_home_position_ok,
                                  30.0)
            assert health.is_armable
            await action.arm()
            await _first(tel.subscribe_armed(), bool, 5.0)
            await action.takeoff()
            await _first(tel.subscribe_position(), lambda p: p.relative_altitude_m > 1.5, 20.0)
            # then the climb settles, so offboard starts from a hover (the stacks answer a setpoint
            # only after their dead time: stopping a 1.5 m/s climb takes half a metre)
            await _first(tel.subscribe_position_velocity_ned(), lambda pv: abs(pv.velocity.down_m_s) < 0.15, 20.0)
            await offboard.set_velocity_ned(VelocityNedYaw(2.0, 0.0, 0.0, 0.0))
            await offboard.start()
            start = await _first(tel.subscribe_position_velocity_ned(), lambda pv: True, 5.0)
            # Telemetry decides, not wall time: wait until it has gone 5 m north at about 2 m/s.
            now = await _first(tel.subscribe_position_velocity_ned(),
                               lambda pv: pv.position.north_m - start.position.north_m > 5.0, 30.0)
            moved_e = now.position.east_m - start.position.east_m
            assert abs(moved_e) < 0.5 and 1.5 < now.velocity.north_m_s < 2.2
            assert abs(now.position.down_m - start.position.down_m) < 0.5
            await offboard.stop()
            await action.land()
            await _first(tel.subscribe_landed_state(), lambda s: s.name == "ON_GROUND", 40.0)
            await _first(tel.subscribe_armed(), lambda a: not a, 20.0)
    finally:
        proc.terminate()
        try:
            rc = proc.wait(10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            rc = proc.wait(5.0)
    assert rc == 0, log_path.read_text(errors="replace")[-3000:]
    assert "stopped:" in log_path.read_text(errors="replace")  # clean SIGTERM shutdown


@pytest.mark.parametrize("profile", ["px4", "ardupilot"])
def test_mavsdk_flies_the_mock(profile: str, tmp_path: Path) -> None:
    asyncio.run(asyncio.wait_for(_fly(profile, tmp_path / f"sitl-mock-{profile}.log"), 150.0))
