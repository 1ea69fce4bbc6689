"""A minimal MAVLink autopilot on a real UDP socket: the boundary fake for agent.fc unit tests.

Only what the unit tests need, with knobs for the awkward cases (no ACK for the first N
tries, IN_PROGRESS first, mode that silently reverts, heartbeats that stop). The protocol
tests use the real `sitl-mock` instead.
"""

from __future__ import annotations

import asyncio
import os

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from agent.fc import profiles as pf  # noqa: E402

LAT0_DEG = 47.397742
LON0_DEG = 8.545594
ALT0_M = 488.0


class FakeAutopilot(asyncio.DatagramProtocol):
    def __init__(self, profile: pf.AutopilotProfile = pf.PX4, sysid: int = 1, hb_period_s: float = 0.05) -> None:
        self.profile = profile
        self.sysid = sysid
        self.hb_period_s = hb_period_s
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.rx = mavlink.MAVLink(None, srcSystem=0, srcComponent=0)
        self.transport: asyncio.DatagramTransport | None = None
        self.peer: tuple | None = None
        self.mode = "AUTO.LOITER" if profile is pf.PX4 else "STABILIZE"
        self.armed = False
        self.heartbeats_on = True
        self.received: list = []
        # knobs
        self.ignore_first_n: dict[int, int] = {}  # command id -> how many to ignore
        self.in_progress_first: set[int] = set()
        self.never_ack: set[int] = set()
        self.results: dict[int, int] = {}  # command id -> forced MAV_RESULT
        self.refuse_first_n: dict[int, tuple[int, int]] = {}  # command id -> (how many, MAV_RESULT)
        self.revert_mode_times = 0  # ACK a mode change but keep the old mode this many times
        self.boot_ms0 = 100_000  # the autopilot has been up a while (past any early-boot quirk)
        self.velocity = (0.0, 0.0, 0.0)
        self.pos_ned = [0.0, 0.0, 0.0]
        self._tasks: list[asyncio.Task] = []

    async def start(self, agent_port: int) -> None:
        loop = asyncio.get_running_loop()
        self.peer = ("127.0.0.1", agent_port)
        self.transport, _ = await loop.create_datagram_endpoint(lambda: self, local_addr=("127.0.0.1", 0))
        self._tasks.append(loop.create_task(self._heartbeats()))

    def close(self) -> None:
        for t in self._tasks:
            t.cancel()
        if self.transport is not None:
            self.transport.close()

    def send(self, msg) -> None:
        if self.transport is not None and self.peer is not None:
            self.transport.sendto(msg.pack(self.mav), self.peer)
            self.mav.seq = (self.mav.seq + 1) % 256

    def send_raw(self, data: bytes) -> None:
        assert self.transport is not None and self.peer is not None
        self.transport.sendto(data, self.peer)

    def heartbeat_msg(self):
        return self.mav.heartbeat_encode(
            mavlink.MAV_TYPE_QUADROTOR,
            self.profile.mav_autopilot,
            self.profile.base_mode(self.mode, self.armed),
            self.profile.encode_custom_mode(self.mode),
            mavlink.MAV_STATE_STANDBY,
        )

    async def _heartbeats(self) -> None:
        while True:
            if self.heartbeats_on:
                self.send(self.heartbeat_msg())
            await asyncio.sleep(self.hb_period_s)

    def send_ekf_status(self, flags: int) -> None:
        self.send(self.mav.ekf_status_report_encode(flags, 0.1, 0.1, 0.1, 0.1, 0.1))

    def stream_telemetry(self, period_s: float = 0.05) -> None:
        """Send send_telemetry() every period_s from now on (a vehicle that keeps streaming)."""

        async def loop() -> None:
            while True:
                self.send_telemetry()
                await asyncio.sleep(period_s)

        self._tasks.append(asyncio.get_running_loop().create_task(loop()))

    def send_telemetry(self, rel_alt_m: float = 0.0, vel=(0.0, 0.0, 0.0)) -> None:
        boot_ms = self.boot_ms0 + int(asyncio.get_running_loop().time() * 1000) % 1_000_000
        self.send(self.mav.global_position_int_encode(boot_ms, int(LAT0_DEG * 1e7), int(LON0_DEG * 1e7),
                                                      int((ALT0_M + rel_alt_m) * 1000), int(rel_alt_m * 1000),
                                                      int(vel[0] * 100), int(vel[1] * 100), int(vel[2] * 100), 0))
        self.send(self.mav.home_position_encode(int(LAT0_DEG * 1e7), int(LON0_DEG * 1e7), int(ALT0_M * 1000),
                                                0, 0, 0, [1, 0, 0, 0], 0, 0, 0))
        self.send(self.mav.gps_raw_int_encode(0, 3, int(LAT0_DEG * 1e7), int(LON0_DEG * 1e7),
                                              int(ALT0_M * 1000), 100, 100, 0, 0, 10))
        bits = 0x10000000 | 1 | 2 | 4
        self.send(self.mav.sys_status_encode(bits, bits, bits, 0, 12000, 0, 80, 0, 0, 0, 0, 0, 0))

    def datagram_received(self, data: bytes, addr) -> None:
        self.peer = addr
        msgs = self.rx.parse_buffer(data) or []
        for m in msgs:
            self.received.append(m)
            if m.get_type() == "COMMAND_LONG":
                self._command(m)

    def ack(self, command: int, result: int) -> None:
        self.send(self.mav.command_ack_encode(command, result, 0, 0, 0, 0))

    def _command(self, m) -> None:
        c = m.command
        if self.ignore_first_n.get(c, 0) > 0:
            self.ignore_first_n[c] -= 1
            return
        if c in self.never_ack:
            return
        if c in self.in_progress_first:
            self.in_progress_first.discard(c)
            self.ack(c, mavlink.MAV_RESULT_IN_PROGRESS)
            loop = asyncio.get_running_loop()
            loop.call_later(0.1, self.ack, c, mavlink.MAV_RESULT_IN_PROGRESS)
            loop.call_later(0.25, self._command, m)
            return
        if c in self.results:
            self.ack(c, self.results[c])
            return
        n, result = self.refuse_first_n.get(c, (0, 0))
        if n > 0:
            self.refuse_first_n[c] = (n - 1, result)
            self.ack(c, result)
            return
        if c == mavlink.MAV_CMD_DO_SET_MODE:
            mode = self.profile.mode_from_set_mode_params(m.param1, m.param2, m.param3)
            if mode is None:
                self.ack(c, mavlink.MAV_RESULT_DENIED)
                return
            if self.revert_mode_times > 0:
                self.revert_mode_times -= 1
            else:
                self.mode = mode
            self.ack(c, mavlink.MAV_RESULT_ACCEPTED)
            return
        if c == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            self.armed = m.param1 > 0.5
        self.ack(c, mavlink.MAV_RESULT_ACCEPTED)

    def commands(self, command: int) -> list:
        return [m for m in self.received if m.get_type() == "COMMAND_LONG" and m.command == command]


def async_test(fn):
    """Run an `async def` test on a fresh event loop (no pytest-asyncio in this project)."""
    import functools

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        return asyncio.run(asyncio.wait_for(fn(*args, **kwargs), 20.0))

    return wrapper


async def until(cond, timeout_s: float = 5.0, what: str = "condition") -> None:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while not cond():
        if loop.time() > deadline:
            raise AssertionError(f"{what} not reached within {timeout_s} s")
        await asyncio.sleep(0.005)
