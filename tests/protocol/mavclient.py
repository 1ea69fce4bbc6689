"""A small blocking pymavlink-codec client over a real UDP socket, and an in-process mock fixture.

The client uses pymavlink's generated MAVLink 2 codec only (no mavutil), binds an ephemeral
port on 127.0.0.1 and talks to one mock vehicle port. `start_mock(...)` builds the server
exactly as `sitl-mock` does (through its argument parser) and runs it in a background thread.
"""

from __future__ import annotations

import math
import socket
import time
from typing import Any, Callable, Iterable

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from sitl_mock.cli import build_parser, build_server
from sitl_mock.server import BackgroundServer

NAN = math.nan


class MavClient:
    def __init__(self, sysid: int = 255, compid: int = 190, target: tuple[str, int] | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.target = target
        self.backlog: list[Any] = []
        self.auto_heartbeat = True
        self._last_hb = -1e9

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def close(self) -> None:
        self.sock.close()

    # -------------------------------------------------------------- send
    def send(self, msg: Any) -> None:
        assert self.target is not None
        frame = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        self.sock.sendto(frame, self.target)

    def send_raw(self, data: bytes) -> None:
        assert self.target is not None
        self.sock.sendto(data, self.target)

    def heartbeat(self) -> None:
        self._last_hb = time.monotonic()
        self.send(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))  # GCS, MAV_AUTOPILOT_INVALID

    # -------------------------------------------------------------- receive
    def _read(self, timeout_s: float) -> list[Any]:
        end = time.monotonic() + timeout_s
        out: list[Any] = []
        while True:
            if self.auto_heartbeat and self.target is not None and time.monotonic() - self._last_hb >= 1.0:
                self.heartbeat()  # a GCS beats at 1 Hz; the mock forgets clients silent for 5 s
            try:
                data, _ = self.sock.recvfrom(65535)
            except (socket.timeout, BlockingIOError):
                if time.monotonic() >= end:
                    return out
                continue
            msgs = mavlink2.MAVLink(None).parse_buffer(data) or []
            out.extend(m for m in msgs if m.get_type() != "BAD_DATA")
            if time.monotonic() >= end:
                return out

    def collect(self, duration_s: float) -> list[Any]:
        """Everything received for `duration_s` (plus the backlog)."""
        out = self.backlog + self._read(duration_s)
        self.backlog = []
        return out

    def wait(self, pred: str | Callable[[Any], bool], timeout_s: float = 5.0) -> Any:
        """Next matching message (type name or predicate). Like a cursor moving forward in time:
        messages received before the match are consumed, later ones stay for the next wait."""
        check = (lambda m: m.get_type() == pred) if isinstance(pred, str) else pred
        for i, m in enumerate(self.backlog):
            if check(m):
                self.backlog = self.backlog[i + 1:]
                return m
        self.backlog = []
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            batch = self._read(0.05)
            for i, m in enumerate(batch):
                if check(m):
                    self.backlog = batch[i + 1:]
                    return m
        raise TimeoutError(f"no message matching {pred!r} within {timeout_s} s")

    def drain(self) -> None:
        self.backlog = []
        self._read(0.02)

    # -------------------------------------------------------------- commands
    def command_long(self, sysid: int, command: int, *params: float, confirmation: int = 0, compid: int = 1) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.send(mavlink2.MAVLink_command_long_message(sysid, compid, command, confirmation, *p))

    def ack(self, sysid: int, command: int, *params: float, confirmation: int = 0, timeout_s: float = 3.0,
            tries: int = 3) -> Any:
        """Send COMMAND_LONG and return its ACK, resending (confirmation + 1) when none comes, as every
        real client must: PX4 now and then does not ACK the first ARM or LAND (the mock does the same)."""
        self.backlog = [m for m in self.backlog if m.get_type() != "COMMAND_ACK"]
        for n in range(tries):
            self.command_long(sysid, command, *params, confirmation=confirmation + n)
            try:
                return self.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == command, timeout_s / tries)
            except TimeoutError:
                if n == tries - 1:
                    raise

    def command_int(self, sysid: int, command: int, frame: int, p1: float = 0, p2: float = 0, p3: float = 0,
                    p4: float = 0, x: int = 0, y: int = 0, z: float = 0, tries: int = 3) -> Any:
        self.backlog = [m for m in self.backlog if m.get_type() != "COMMAND_ACK"]
        for n in range(tries):
            self.send(mavlink2.MAVLink_command_int_message(sysid, 1, frame, command, 0, 0, p1, p2, p3, p4, x, y, z))
            try:
                return self.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == command, 3.0 / tries)
            except TimeoutError:
                if n == tries - 1:
                    raise

    def request_streams(self, sysid: int, rates_hz: dict[str, float]) -> None:
        """SET_MESSAGE_INTERVAL for each message: what a client of ArduPilot must do first, since
        ArduPilot streams nothing but HEARTBEAT until asked (the mock's ArduPilot profile too)."""
        for name, hz in rates_hz.items():
            msg_id = getattr(mavlink2, f"MAVLINK_MSG_ID_{name}")
            assert self.ack(sysid, 511, msg_id, 1e6 / hz).result == 0, name

    def heartbeat_from(self, sysid: int, timeout_s: float = 3.0) -> Any:
        return self.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == sysid, timeout_s)


class Mock:
    """An in-process sitl-mock (built by its CLI parser) on a background thread."""

    def __init__(self, *args: str) -> None:
        self.args = build_parser().parse_args(list(args))
        self.server = build_server(self.args)
        self.bg = BackgroundServer(self.server)

    def __enter__(self) -> "Mock":
        self.bg.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.bg.__exit__(*exc)

    def port(self, vid: int = 1) -> int:
        return self.bg.ports[vid][1]

    def client(self, vid: int = 1, streams: dict[str, float] | None = None, **kw: Any) -> MavClient:
        """A client of vehicle `vid`; `streams`: ask for these (name -> Hz) first (ArduPilot sends
        nothing unasked)."""
        c = MavClient(target=("127.0.0.1", self.port(vid)), **kw)
        c.heartbeat()  # register as a client: the mock answers whoever sends to it
        if streams:
            c.request_streams(vid, streams)
        return c

    def call(self, fn: Callable[[], Any]) -> Any:
        return self.bg.call(fn)

    def autopilot(self, vid: int = 1) -> Any:
        return self.server.autopilots[vid]


def start_mock(*extra: str, profile: str = "px4", count: int | None = None, speedup: float = 4.0,
               startup_delay_s: float = 0.5) -> Mock:
    who = ["--id", "1"] if count is None else ["--count", str(count)]
    return Mock(*who, "--profile", profile, "--speedup", str(speedup), "--startup-delay-s", str(startup_delay_s),
                "--remote-port-base", "0", "--local-port-base", "0", "--log-level", "WARNING", *extra)


#: What the ArduPilot-profile tests ask for (a GCS or companion would ask for the same).
ARDUPILOT_STREAMS: dict[str, float] = {
    "GLOBAL_POSITION_INT": 20.0, "LOCAL_POSITION_NED": 20.0, "ATTITUDE": 10.0, "SYS_STATUS": 2.0,
    "GPS_RAW_INT": 2.0, "EXTENDED_SYS_STATE": 5.0, "HOME_POSITION": 1.0, "EKF_STATUS_REPORT": 2.0,
}


def px4_mode_params(mode: str) -> tuple[float, float, float]:
    from agent.fc.profiles import PX4

    return PX4.set_mode_params(mode)


def messages_of(msgs: Iterable[Any], kind: str) -> list[Any]:
    return [m for m in msgs if m.get_type() == kind]
