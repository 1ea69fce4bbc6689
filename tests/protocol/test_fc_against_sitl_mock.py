"""FlightController against a real `sitl-mock` process over real UDP, PX4 and ArduPilot profiles.

Connect, wait ready (the mock's start-up delay must be honoured), see the streams asked for at
connect arrive at their rates, take off, enter offboard, fly north for 2 s and see the vehicle go north, land,
disarmed. The mock runs with --speedup so this takes seconds; ports are free ports (our udpin
socket binds port 0 and the mock is told to stream there).
"""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from agent.fc.client import FlightController, FlightControllerError

pytestmark = pytest.mark.protocol

SPEEDUP = 3.0
STARTUP_DELAY_S = 3.0  # simulation seconds
VEHICLE_ID = 1
TAKEOFF_ALT_M = 3.0


def _sitl_mock_cmd() -> list[str]:
    exe = shutil.which("sitl-mock", path=str(Path(sys.executable).parent))
    return [exe] if exe else [sys.executable, "-m", "sitl_mock.cli"]


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 120.0))


def _boot_s(fc: FlightController) -> float:
    """The autopilot's own clock (GLOBAL_POSITION_INT.time_boot_ms): simulation time in the mock.

    Rates and distances are judged against it, not against the wall clock, because on a loaded
    machine the mock may not keep up with --speedup (it counts that lateness itself).
    """
    return fc.telemetry.global_position.time_boot_ms * 1e-3


async def _rate_hz(fc: FlightController, name: str, wall_s: float) -> float:
    """Messages per autopilot-clock second."""
    before = fc.telemetry.counts.get(name, 0)
    t0 = _boot_s(fc)
    await asyncio.sleep(wall_s)
    return (fc.telemetry.counts.get(name, 0) - before) / (_boot_s(fc) - t0)


def _fc(**kw) -> FlightController:
    kw.setdefault("command_timeout_s", 0.5)
    kw.setdefault("takeoff_timeout_s", 40.0)
    return FlightController("udpin:127.0.0.1:0", **kw)


class SitlMock:
    """One `sitl-mock --id 1` process streaming to our (already bound) udpin port."""

    def __init__(self, fc: FlightController, profile: str, tmp_path: Path, *extra: str) -> None:
        port = fc.link.transport.local_address[1]
        self.ready_file = tmp_path / f"ready-{profile}.json"
        self.log_path = tmp_path / f"sitl-mock-{profile}.log"
        cmd = _sitl_mock_cmd() + [
            "--id", str(VEHICLE_ID),
            "--profile", profile,
            "--remote-port-base", str(port - VEHICLE_ID),
            "--local-port-base", "0",
            "--startup-delay-s", str(STARTUP_DELAY_S),
            "--speedup", str(SPEEDUP),
            "--ready-file", str(self.ready_file),
            *extra,
        ]
        self.ready_file.unlink(missing_ok=True)  # a previous mock in the same test wrote one
        with open(self.log_path, "wb") as log_fh:
            self.proc = subprocess.Popen(cmd, stdout=log_fh, stderr=subprocess.STDOUT, start_new_session=True)
        # On a loaded machine the interpreter start alone can take many seconds: the mock's own
        # clock (and its start-up delay) begins when it is listening, which the ready file says.
        deadline = time.monotonic() + 120.0
        while not self.ready_file.exists():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"sitl-mock did not come up:\n{self.log_path.read_text(errors='replace')[-2000:]}")
            time.sleep(0.05)
        self.t_spawn = time.monotonic()

    def speedup(self) -> float:
        return float(json.loads(self.ready_file.read_text()).get("speedup", SPEEDUP))

    def stop(self, failed: bool) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5.0)
        if failed:
            print(self.log_path.read_text(errors="replace")[-4000:])


async def _fly(profile: str, tmp_path: Path) -> None:
    fc = FlightController(
        "udpin:127.0.0.1:0",
        profile="auto",
        command_timeout_s=0.5,
        telemetry_rate_hz=10.0,
        takeoff_timeout_s=40.0,
    )
    await fc.start()
    mock = SitlMock(fc, profile, tmp_path)
    t_spawn = mock.t_spawn
    failed = True
    try:
        await fc.wait_connected(timeout_s=20.0)
        t_connected = time.monotonic()
        assert fc.profile is not None and fc.profile.name == profile
        assert fc.link.target_system == VEHICLE_ID
        speedup = mock.speedup()

        # -- ready only after the start-up delay (no position before then) --------------------
        assert not fc.ready
        await fc.wait_ready(timeout_s=30.0)
        t_ready = time.monotonic()
        assert t_ready - t_spawn >= 0.8 * STARTUP_DELAY_S / speedup, (t_spawn, t_connected, t_ready)
        assert _boot_s(fc) >= STARTUP_DELAY_S  # no position estimate before the delay, by its own clock
        s = fc.state()
        assert s is not None and s.landed and not s.armed and s.gps_fix_type >= 3

        # -- the streams asked for at connect arrive at the rate asked for -------------------
        # (the mock's own default is 30 Hz on PX4 and nothing at all on ArduPilot until asked)
        rate_after = await _rate_hz(fc, "GLOBAL_POSITION_INT", 1.5)
        assert rate_after == pytest.approx(10.0, rel=0.35), rate_after
        assert fc.counters["stream_requests"] >= len(fc.telemetry_rates_hz()), fc.counters

        # -- take off, the profile's way --------------------------------------------------------
        await fc.takeoff(TAKEOFF_ALT_M)
        s = fc.state()
        assert s.armed and s.in_air and s.relative_alt_m == pytest.approx(TAKEOFF_ALT_M, abs=0.6)

        # -- offboard, 2 s north at 1 m/s -------------------------------------------------------
        await fc.start_offboard()
        assert fc.mode == fc.profile.offboard_mode
        start = fc.state().pos_ned_m.copy()
        t_start = _boot_s(fc)
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end:
            fc.send_velocity_ned([1.0, 0.0, 0.0])
            await asyncio.sleep(0.02)
        moved = fc.state().pos_ned_m - start
        sim_s = _boot_s(fc) - t_start
        assert sim_s > 1.0, sim_s
        print(f"{profile}: connect {t_connected - t_spawn:.2f} s, ready {t_ready - t_spawn:.2f} s, "
              f"GPI {rate_after:.1f} Hz, moved {np.round(moved, 2)} in {sim_s:.1f} sim s")
        assert moved[0] > 0.4 * sim_s, moved  # north, most of the commanded 1 m/s
        assert abs(moved[1]) < 0.2 * moved[0], moved
        assert abs(moved[2]) < 0.5, moved
        p = fc.predicted_state(time.monotonic())
        assert p is not None and p.horizon_s < 0.5  # telemetry keeps arriving

        # -- land and disarm ------------------------------------------------------------------
        await fc.land()
        await fc.wait_landed(timeout_s=60.0, disarmed=False)
        try:
            await fc.wait_landed(timeout_s=20.0 / speedup + 5.0, disarmed=True)  # auto-disarm
        except Exception:
            await fc.disarm()
        assert not fc.armed and fc.state().landed

        c = fc.counters
        assert c["rx_bad"] == 0 and c["link_losses"] == 0, c
        assert c["heartbeats_sent"] >= 1 and c["rx_frames"] > 100, c
        failed = False
    finally:
        await fc.close()
        mock.stop(failed)


@pytest.mark.parametrize("profile", ["px4", "ardupilot"])
def test_fly_against_sitl_mock(profile: str, tmp_path: Path) -> None:
    run(_fly(profile, tmp_path))


async def _link_drop(tmp_path: Path) -> None:
    # Link down for 18 simulation seconds = 6 wall seconds, starting 2 wall seconds in.
    fc = _fc()
    await fc.start()
    mock = SitlMock(fc, "px4", tmp_path, "--fault-link-drop", f"{2.0 * SPEEDUP}:{6.0 * SPEEDUP}")
    failed = True
    try:
        await fc.wait_connected(timeout_s=20.0)
        assert fc.link_up
        loop = asyncio.get_running_loop()
        deadline = loop.time() + 60.0  # generous: under load the mock runs slower than --speedup
        while fc.link_up and loop.time() < deadline:
            await asyncio.sleep(0.02)
        assert not fc.link_up, "link loss not detected"
        t_lost = time.monotonic()
        silence_s = t_lost - fc.link.last_heartbeat_s
        # detected right after the 3 s timeout (the watch runs every 0.1 s; slack for a loaded machine)
        assert 3.0 <= silence_s < 4.5, silence_s
        hb_sent = fc.counters["heartbeats_sent"]
        while not fc.link_up and loop.time() < deadline:
            await asyncio.sleep(0.02)
        assert fc.link_up, "link did not recover"
        assert fc.counters["heartbeats_sent"] > hb_sent  # we kept beating through the outage
        assert fc.counters["link_losses"] == 1
        # and the link is usable again: the streams were asked for again and arrive
        requests_before = fc.counters["stream_requests"]
        await fc.wait_ready(timeout_s=10.0)
        while fc.counters["stream_requests"] <= requests_before and loop.time() < deadline:
            await asyncio.sleep(0.05)
        assert fc.counters["stream_requests"] > requests_before
        assert (await _rate_hz(fc, "GLOBAL_POSITION_INT", 1.5)) > 0.5 * fc.telemetry_rate_hz
        failed = False
    finally:
        await fc.close()
        mock.stop(failed)


def test_link_drop_detected_after_3_s_and_recovered(tmp_path: Path) -> None:
    run(_link_drop(tmp_path))


async def _lossy_flight(tmp_path: Path) -> None:
    # 20 % loss each way loses a command or its ACK 36 % of the time: give each command enough
    # tries that a whole flight's worth of them goes through reliably (0.36**13 per command).
    fc = _fc(command_retries=12)
    await fc.start()
    mock = SitlMock(fc, "ardupilot", tmp_path, "--fault-loss-up", "0.2", "--fault-loss-down", "0.2", "--seed", "3")
    failed = True
    try:
        await fc.wait_connected(timeout_s=20.0)
        await fc.wait_ready(timeout_s=30.0)
        await fc.takeoff(TAKEOFF_ALT_M)
        await fc.start_offboard()
        await fc.land()
        await fc.wait_landed(timeout_s=60.0, disarmed=False)
        c = fc.counters
        print("lossy flight counters:", c)
        assert c["rx_lost"] > 50, c  # the loss was real (sequence gaps) and the flight went through
        failed = False
    finally:
        await fc.close()
        mock.stop(failed)


def test_commands_complete_through_20_percent_packet_loss(tmp_path: Path) -> None:
    run(_lossy_flight(tmp_path))


async def _signed(tmp_path: Path) -> None:
    from agent.fc.signing import load_signing_key

    key_path = tmp_path / "fc.key"
    key_path.write_text(bytes(range(32)).hex())
    key_path.chmod(0o600)
    key = load_signing_key(key_path)
    wrong = _fc(signing_key=bytes(32))
    await wrong.start()
    mock = SitlMock(wrong, "px4", tmp_path, "--signing-key-file", str(key_path))
    failed = True
    try:
        loop = asyncio.get_running_loop()
        deadline = loop.time() + 20.0
        while wrong.counters["rx_bad_signature"] < 5 and loop.time() < deadline:
            await asyncio.sleep(0.05)
        assert wrong.counters["rx_bad_signature"] >= 5  # its frames arrive and are all refused
        with pytest.raises(Exception, match="no heartbeat"):
            await wrong.wait_connected(timeout_s=1.0)
        assert wrong.link.target_system is None
        failed = False
    finally:
        await wrong.close()
        mock.stop(failed)
    fc = _fc(signing_key=key)
    await fc.start()
    mock = SitlMock(fc, "px4", tmp_path, "--signing-key-file", str(key_path))
    failed = True
    try:
        await fc.wait_connected(timeout_s=20.0)
        await fc.wait_ready(timeout_s=30.0)
        await fc.arm()  # a signed command is obeyed
        await fc.disarm()
        assert fc.counters["rx_bad"] == 0
        failed = False
    finally:
        await fc.close()
        mock.stop(failed)


def test_signed_link_flies_and_a_wrong_key_is_refused(tmp_path: Path) -> None:
    run(_signed(tmp_path))


async def _udpout(tmp_path: Path) -> None:
    # The mock streams to nobody by default (--remote-port-base 0) and answers whoever speaks
    # to its own port: our udpout link must speak first (its heartbeat) and then be answered.
    ready_file = tmp_path / "ready-udpout.json"
    log_path = tmp_path / "sitl-mock-udpout.log"
    cmd = _sitl_mock_cmd() + [
        "--id", "2", "--profile", "ardupilot", "--remote-port-base", "0", "--local-port-base", "0",
        "--startup-delay-s", "1", "--speedup", str(SPEEDUP), "--ready-file", str(ready_file),
    ]
    with open(log_path, "wb") as log_fh:
        proc = subprocess.Popen(cmd, stdout=log_fh, stderr=subprocess.STDOUT, start_new_session=True)
    fc = None
    try:
        deadline = time.monotonic() + 20.0
        while not ready_file.exists():
            assert time.monotonic() < deadline and proc.poll() is None, log_path.read_text()
            await asyncio.sleep(0.05)
        port = json.loads(ready_file.read_text())["vehicles"][0]["local_port"]
        fc = FlightController(f"udpout:127.0.0.1:{port}", command_timeout_s=0.5, heartbeat_period_s=0.2)
        await fc.start()
        await fc.wait_connected(timeout_s=20.0)
        assert fc.link.target_system == 2 and fc.profile.name == "ardupilot"
        await fc.wait_ready(timeout_s=30.0)
        await fc.set_mode("GUIDED")
        await fc.arm()
        await fc.disarm()
    finally:
        if fc is not None:
            await fc.close()
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(5.0)


def test_udpout_link_speaks_first_and_is_answered(tmp_path: Path) -> None:
    run(_udpout(tmp_path))


async def _setpoint_loss_timeout(profile: str, boot_s: float, tmp_path: Path) -> None:
    fc = _fc()
    await fc.start()
    name = "COM_OF_LOSS_T" if profile == "px4" else "GUID_TIMEOUT"
    mock = SitlMock(fc, profile, tmp_path, "--param", f"{name}={boot_s}")
    failed = True
    try:
        await fc.wait_connected(timeout_s=20.0)
        assert await fc.read_param(name) == (pytest.approx(boot_s), 9)  # REAL32
        # only read and warned about when not enforced
        assert await fc.limit_setpoint_loss_timeout(1.0, enforce=False) == (name, pytest.approx(boot_s),
                                                                             pytest.approx(boot_s))
        got = await fc.limit_setpoint_loss_timeout(1.0)
        assert got == (name, pytest.approx(boot_s), pytest.approx(1.0))
        assert (await fc.read_param(name))[0] == pytest.approx(1.0)  # the autopilot keeps it
        assert await fc.limit_setpoint_loss_timeout(1.0) == (name, pytest.approx(1.0), pytest.approx(1.0))
        if profile == "ardupilot":  # GUID_TIMEOUT is 0.1..5 s: a shorter limit is refused, and said
            with pytest.raises(FlightControllerError, match="GUID_TIMEOUT is 1 s and the autopilot refused 0.05 s"):
                await fc.limit_setpoint_loss_timeout(0.05)
        failed = False
    finally:
        await fc.close()
        mock.stop(failed)


@pytest.mark.parametrize("profile", ["px4", "ardupilot"])
def test_the_setpoint_loss_timeout_is_read_set_and_a_refusal_stops_the_flight(profile: str, tmp_path: Path) -> None:
    """A drone whose agent died must stop within neighbours.silent_run_on_s: the agent sets the
    autopilot's own timeout (PARAM_SET answered by PARAM_VALUE) before it flies."""
    run(_setpoint_loss_timeout(profile, 3.0, tmp_path))
