"""A fixed-step harness around one Autopilot + Vehicle with no I/O: messages go through the
real MAVLink 2 codec (packed by a client codec, parsed by a fresh parser) so headers are real."""

from __future__ import annotations

from typing import Any, Callable

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from agent.fc import profiles as pf
from agent.geo import GeoPoint
from sitl_mock.autopilot import Autopilot, AutopilotConfig
from sitl_mock.vehicle import Vehicle

ORIGIN = GeoPoint(47.397742, 8.545594, 488.0)
DT_S = 0.004


class Harness:
    def __init__(self, profile: pf.AutopilotProfile = pf.PX4, system_id: int = 1, startup_delay_s: float = 0.5,
                 start_ned_m=(10.0, -5.0, 0.0), **config: Any) -> None:
        config.setdefault("first_ack_loss_probability", 0.0)  # tests of ACK loss ask for it
        self.vehicle = Vehicle(start_pos_ned_m=start_ned_m)
        self.ap = Autopilot(
            AutopilotConfig(system_id=system_id, profile=profile, world_origin=ORIGIN, startup_delay_s=startup_delay_s,
                            **config),
            self.vehicle,
        )
        self.now_s = 0.0
        self.client = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
        self.parser = mavlink2.MAVLink(None, srcSystem=0, srcComponent=0)
        self.out: list[Any] = []

    def _wire(self, msgs: list[Any]) -> list[Any]:
        """Pack with the autopilot's identity and parse back, as a client would see them."""
        enc = mavlink2.MAVLink(None, srcSystem=self.ap.system_id, srcComponent=1)
        got = []
        for m in msgs:
            got.extend(self.parser.parse_buffer(m.pack(enc)) or [])
        return got

    def send(self, msg: Any) -> list[Any]:
        raw = msg.pack(self.client)
        parsed = mavlink2.MAVLink(None).parse_buffer(raw)
        assert parsed and len(parsed) == 1
        replies = self._wire(self.ap.handle(parsed[0], self.now_s))
        self.out.extend(replies)
        return replies

    def command(self, command: int, *params: float, confirmation: int = 0, target: int | None = None) -> list[Any]:
        p = list(params) + [0.0] * (7 - len(params))
        return self.send(mavlink2.MAVLink_command_long_message(
            self.ap.system_id if target is None else target, 1, command, confirmation, *p))

    def ack(self, command: int, *params: float, **kw: Any) -> int:
        replies = self.command(command, *params, **kw)
        acks = [m for m in replies if m.get_type() == "COMMAND_ACK" and m.command == command]
        assert len(acks) == 1, replies
        return acks[0].result

    def run(self, duration_s: float, until: Callable[[], bool] | None = None) -> bool:
        end = self.now_s + duration_s
        while self.now_s < end - 1e-9:
            self.vehicle.step(DT_S)
            self.now_s += DT_S
            self.out.extend(self._wire(self.ap.tick(self.now_s)))
            if until is not None and until():
                return True
        return until is None

    def take(self, msg_type: str) -> list[Any]:
        return [m for m in self.out if m.get_type() == msg_type]

    def clear(self) -> None:
        self.out.clear()

    def velocity_setpoint(self, vn: float, ve: float, vd: float, frame: int = 1) -> list[Any]:
        return self.send(mavlink2.MAVLink_set_position_target_local_ned_message(
            int(self.now_s * 1000), self.ap.system_id, 1, frame, pf.TYPEMASK_VELOCITY_ONLY,
            0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0))

    def stream_velocity(self, vel: tuple[float, float, float], duration_s: float, rate_hz: float = 20.0) -> None:
        steps = int(round(duration_s * rate_hz))
        for _ in range(steps):
            self.velocity_setpoint(*vel)
            self.run(1.0 / rate_hz)
