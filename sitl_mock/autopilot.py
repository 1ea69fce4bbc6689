"""The per-vehicle MAVLink autopilot of the mock: modes, commands + ACKs, setpoints, params,
telemetry streams, failsafes and the start-up readiness period.

Pure-ish by design: `Autopilot.handle(msg, now_s)` takes one decoded MAVLink message and the
simulation time and returns the messages to send back; `Autopilot.tick(now_s)` (called after
every physics step) runs the timers (failsafes, auto-disarm, takeoff completion, streams) and
returns the messages due. No sockets, no asyncio, no clock: the server does the I/O, so every
behaviour here is unit-testable with a hand-driven time.

Frames: the vehicle model works in the *world* NED frame (origin `world_origin`). Like a real
autopilot, each vehicle reports LOCAL_POSITION_NED relative to its own EKF origin (where it
booted), and GLOBAL_POSITION_INT as WGS84 computed from the world frame with `agent.geo`.
Every PX4/ArduPilot difference comes from `agent.fc.profiles` (wire conventions) or
`sitl_mock.params` (behaviour tables); nothing here branches on the stack's name.
"""

from __future__ import annotations

import collections
import logging
import math
import random
import struct
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from agent.fc import profiles as pf
from agent.geo import GeoPoint, local_frame
from sitl_mock import intervals, params as tbl
from sitl_mock.telemetry import (
    BUILDERS,
    POSITION_STREAMS as _POSITION_STREAMS,
    STREAM_BY_ID as _STREAM_BY_ID,
    STREAM_IDS,
    build_autopilot_version,
    build_heartbeat,
    build_home_position,
    build_statustext,
)

log = logging.getLogger("sitl_mock.autopilot")

Msg = Any  # a pymavlink MAVLink_message

# MAV_CMD values handled.
CMD_NAV_RETURN_TO_LAUNCH = 20
CMD_NAV_LAND = 21
CMD_NAV_TAKEOFF = 22
CMD_DO_SET_MODE = 176
CMD_DO_CHANGE_SPEED = 178
CMD_DO_REPOSITION = 192
CMD_PREFLIGHT_REBOOT_SHUTDOWN = 246
CMD_COMPONENT_ARM_DISARM = 400
CMD_GET_HOME_POSITION = 410
CMD_GET_MESSAGE_INTERVAL = 510
CMD_SET_MESSAGE_INTERVAL = 511
CMD_REQUEST_MESSAGE = 512
CMD_REQUEST_PROTOCOL_VERSION = 519
CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520

#: Commands whose only effect is to send something: re-running them on a retry is harmless
#: and is what the client needs when the reply was lost, so they are never deduplicated.
_IDEMPOTENT_COMMANDS = frozenset(
    {CMD_REQUEST_MESSAGE, CMD_REQUEST_AUTOPILOT_CAPABILITIES, CMD_GET_HOME_POSITION, CMD_GET_MESSAGE_INTERVAL}
)
ARM_FORCE_MAGIC = 21196.0
#: Commands whose first ACK after boot the profile may lose (`first_ack_loss_probability`).
_FIRST_ACK_MAY_BE_LOST = frozenset({CMD_COMPONENT_ARM_DISARM, CMD_NAV_LAND})
COMMAND_RETRY_WINDOW_S = 2.0
REBOOT_DURATION_S = 1.0
MAV_DO_REPOSITION_FLAGS_CHANGE_MODE = 1

# MAV_SEVERITY
SEV_CRITICAL = 2
SEV_WARNING = 4
SEV_NOTICE = 5
SEV_INFO = 6


@dataclass(frozen=True, slots=True)
class AutopilotConfig:
    """Static configuration of one mock autopilot."""

    system_id: int
    profile: pf.AutopilotProfile
    world_origin: GeoPoint
    startup_delay_s: float = 3.0
    #: Unix time at sim time 0 (SYSTEM_TIME); the server passes the wall clock at start.
    unix_time_at_zero_s: float = 1.7e9
    #: Streams at boot (Hz); None: the profile's (PX4 streams unasked, ArduPilot sends only HEARTBEAT).
    stream_rates_hz: Mapping[str, float] | None = None
    #: Parameter overrides at boot (name -> value), e.g. from a world config.
    param_overrides: Mapping[str, float] = field(default_factory=dict)
    #: AUTOPILOT_VERSION.uid; 0 -> derived from the system id (unique within a process).
    uid: int = 0
    #: Battery remaining (0..1) at or below which the vehicle lands (a battery failsafe).
    battery_critical_fraction: float = 0.10
    #: Seed of the protocol's own randomness (the profile's lost first ACKs).
    seed: int = 0
    #: Chance the first ARM / LAND ACK after boot is lost; None: the profile's (PX4 0.25, ArduPilot 0).
    first_ack_loss_probability: float | None = None


@dataclass(slots=True)
class AutopilotCounters:
    """What the autopilot received and refused; the server adds its transport counters."""

    messages_in: int = 0
    ignored_other_target: int = 0
    ignored_unhandled: int = 0
    ignored_rebooting: int = 0
    invalid_fields: int = 0
    commands_in: int = 0
    commands_retried: int = 0
    commands_refused: int = 0
    commands_unsupported: int = 0
    setpoints_in: int = 0
    setpoints_inactive: int = 0
    setpoints_rejected: int = 0
    failsafes: int = 0
    #: Stream intervals clamped into 1 us .. 60 s (SET_MESSAGE_INTERVAL, boot rates), so GET fits int32.
    intervals_clamped: int = 0
    #: Requests that crash the real stack this profile mimics (ArduCopter: a param2 outside int32);
    #: the mock answers them and goes on. An agent must never cause one.
    crash_hazards: int = 0


@dataclass(frozen=True, slots=True)
class Setpoint:
    """A decoded companion setpoint, in the world NED frame."""

    stamp_s: float
    pos_ned_m: np.ndarray | None
    vel_ned_m_s: np.ndarray | None
    accel_ned_m_s2: np.ndarray | None
    yaw_rad: float | None
    yaw_rate_rad_s: float | None


@dataclass(frozen=True, slots=True)
class _Command:
    command: int
    confirmation: int
    params: tuple[float, float, float, float, float, float, float]
    frame: int | None  # COMMAND_INT only
    is_int: bool
    src: tuple[int, int]


@dataclass(slots=True)
class _Stream:
    interval_s: float | None  # None = off
    next_due_s: float


@dataclass(slots=True)
class _Retry:
    params_key: bytes
    confirmation: int
    result: int
    stamp_s: float


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def _valid_msg_id(value: float) -> bool:
    """A MAVLink message id as a command parameter: an integer in 0..2^24 (MAVLink 2 ids)."""
    return math.isfinite(value) and value == int(value) and 0 <= value < (1 << 24)


def _yaw_rotate(vec: np.ndarray, yaw_rad: float) -> np.ndarray:
    """Body-yaw frame (forward, right, down) -> NED."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([c * vec[0] - s * vec[1], s * vec[0] + c * vec[1], vec[2]])


class Autopilot:
    """One vehicle's autopilot. Drive it with `handle` (per received message) and `tick` (per physics step)."""

    def __init__(self, config: AutopilotConfig, vehicle: Any, now_s: float = 0.0) -> None:
        if not 1 <= config.system_id <= 255:
            raise ValueError(f"system id must be 1..255, got {config.system_id}")
        self.config = config
        self.profile = config.profile
        self.tables = tbl.tables_for(config.profile)
        self.vehicle = vehicle
        self.counters = AutopilotCounters()
        self._frame = local_frame(config.world_origin)
        self._names = self.profile.params
        # Parameters persist across reboots (they are the vehicle's EEPROM).
        self._params: dict[str, float] = {spec.name: float(spec.default) for spec in self.tables.params}
        self._params[self._names.system_id] = float(config.system_id)
        for name, value in config.param_overrides.items():
            spec = self.tables.param_spec(name)
            if spec is None or not spec.accepts(float(value)):
                raise ValueError(f"invalid parameter override {name}={value!r}")
            self._params[name] = float(value)
        self.system_id = config.system_id
        self._rng = random.Random(config.seed * 1000 + config.system_id)
        self._stream_defaults = (config.stream_rates_hz if config.stream_rates_hz is not None
                                 else self.tables.default_stream_rates_hz)
        # Deterministic and unique per (stack, system id): "SMOCK" + autopilot type + sysid.
        self.uid = config.uid or (0x534D4F434B000000 | (self.profile.mav_autopilot & 0xFF) << 16 | config.system_id)
        #: Outgoing text queue, drained into the next returned batch.
        self._out: list[Msg] = []
        self._text_id = 0  # STATUSTEXT.id of the last text sent in chunks
        #: (sim time, severity, text) of every STATUSTEXT, newest last: what happened when.
        self.events: collections.deque[tuple[float, int, str]] = collections.deque(maxlen=500)
        self._now_s = now_s
        self._boot(now_s)

    # ------------------------------------------------------------------ boot / reboot
    def _boot(self, now_s: float) -> None:
        self.boot_time_s = now_s
        delay = max(0.0, self.config.startup_delay_s)
        w = self.tables.warmup
        self.ready_at_s = now_s + delay
        self._ready = False
        self._gps_at_s = now_s + w.gps_fix * delay
        self._origin_at_s = now_s + w.origin * delay
        self._origin_set = False
        self._prearm_without_position_at_s = now_s + w.prearm_without_position * delay
        self._ekf_aligned_at_s = now_s + w.ekf_aligned * delay
        self._boot_complete_at_s = now_s + min(w.boot_complete_s, 0.5 * delay) if w.boot_complete_s > 0 else None
        self._acks_lost: set[int] = set()  # commands whose first accepted ACK after boot was already judged
        self.mode = self.tables.boot_mode
        self.armed = False
        self._armed_at_s = 0.0
        self._airborne_since_arm = False
        self._landed_since_s: float | None = None
        self._takeoff_pending = False
        self._failsafe = False
        self._offboard_lost_mode: str | None = None  # the mode PX4's offboard-loss failsafe chose
        self._setpoint: Setpoint | None = None
        self._setpoint_applied: Setpoint | None = None
        self._guided_braked = False
        self._retries: dict[tuple[int, int, int], _Retry] = {}
        self._rebooting_until_s = -math.inf
        self._last_hb_state: tuple[str, bool] | None = None
        self.ekf_origin_ned_m = np.array(self.vehicle.pos_ned_m, dtype=float)
        self.home_ned_m = self.ekf_origin_ned_m.copy()  # world NED; reset on arming
        self._next_due_s = -math.inf  # earliest stream due time (recomputed by tick)
        self._streams = {name: _Stream(None, now_s) for name in STREAM_IDS}
        for name in STREAM_IDS:
            self._set_interval(name, self._default_interval_s(name), now_s)
        self._apply_speed_params()

    @property
    def rebooting(self) -> bool:
        return self._rebooting_until_s > -math.inf

    def is_ready(self, now_s: float) -> bool:
        return now_s >= self.ready_at_s

    def gps_fixed(self, now_s: float) -> bool:
        return self._ready or now_s >= self._gps_at_s

    def prearm_good(self, now_s: float) -> bool:
        """The SYS_STATUS pre-arm verdict: a valid estimate, or (ArduPilot, after its checks settle)
        a current mode that needs no position (STABILIZE)."""
        if self._ready:
            return True
        return now_s >= self._prearm_without_position_at_s and self._behaviour() == tbl.BEHAVIOUR_NEEDS_RC

    def ekf_flags(self, now_s: float) -> int:
        """EKF_STATUS_REPORT.flags as ArduCopter reports them through its start-up."""
        if self._ready:
            return 0x33F  # attitude, velocities, relative + absolute position, predicted positions
        if now_s >= self._ekf_aligned_at_s:
            return 0xA7  # attitude, velocities, vertical position, constant-position mode
        return 0x400  # uninitialised

    def _position_available(self, name: str) -> bool:
        """Whether a position message can be sent yet (neither stack sends one it does not have)."""
        if self._ready:
            return True
        if name == "HOME_POSITION":
            return self._origin_set
        return name == "GLOBAL_POSITION_INT" and self.tables.warmup.position_before_ready

    def param(self, name: str) -> float:
        return self._params[name]

    # ------------------------------------------------------------------ frames
    def _geo_to_world(self, lat_deg: float, lon_deg: float, alt_amsl_m: float) -> np.ndarray:
        return np.array(self._frame.to_ned(lat_deg, lon_deg, alt_amsl_m))

    @property
    def home_amsl_m(self) -> float:
        return self.config.world_origin.alt_m - float(self.home_ned_m[2])

    # ------------------------------------------------------------------ entry points
    def handle(self, msg: Msg, now_s: float) -> list[Msg]:
        """React to one received message; returns the replies (and any state-change heartbeat)."""
        self.counters.messages_in += 1
        self._now_s = now_s
        if self.rebooting:
            self.counters.ignored_rebooting += 1
            return []
        if msg.get_srcSystem() == self.system_id and msg.get_srcComponent() == 1:
            self.counters.ignored_other_target += 1  # our own echo (a loop in the network)
            return []
        target = getattr(msg, "target_system", None)
        if target is not None and target not in (0, self.system_id):
            self.counters.ignored_other_target += 1
            return []
        target_comp = getattr(msg, "target_component", None)
        if target_comp is not None and target_comp not in (0, 1) and msg.get_msgId() != mavlink2.MAVLINK_MSG_ID_PING:
            self.counters.ignored_other_target += 1
            return []
        handler = self._HANDLERS.get(msg.get_msgId())
        if handler is None:
            self.counters.ignored_unhandled += 1
            return self._drain(now_s)
        try:
            out = handler(self, msg, now_s) or []
        except (ValueError, OverflowError, struct.error) as exc:  # a field the codec let through but we cannot use
            self.counters.invalid_fields += 1
            log.debug("sys %d: refused %s: %s", self.system_id, msg.get_type(), exc)
            out = []
        return out + self._drain(now_s)

    def tick(self, now_s: float) -> list[Msg]:
        """Run timers after a physics step; returns the messages due now."""
        self._now_s = now_s
        if self.rebooting:
            if now_s < self._rebooting_until_s:
                return []
            self._finish_reboot(now_s)
        if self._boot_complete_at_s is not None and now_s >= self._boot_complete_at_s:
            self._boot_complete_at_s = None
            if self.mode != self.tables.boot_mode and not self.armed:
                # ArduCopter re-applies its boot mode when it finishes booting: a GUIDED set
                # before then was ACKed and is now silently gone.
                log.info("sys %d: boot complete, mode %s -> %s", self.system_id, self.mode, self.tables.boot_mode)
                self.mode = self.tables.boot_mode
            if self.tables.warmup.boot_complete_text:
                self._say(SEV_INFO, self.tables.warmup.boot_complete_text)
        if not self._origin_set and (now_s >= self._origin_at_s or self.is_ready(now_s)):
            self._origin_set = True  # the EKF origin, and home with it
            self.home_ned_m = np.array(self.vehicle.estimate().pos_ned_m, dtype=float)
            self._stream_now("HOME_POSITION", now_s)
        if not self._ready and self.is_ready(now_s):
            self._ready = True
            self._say(SEV_INFO, self.tables.text_ready)
        self._run_failsafes(now_s)
        out = self._drain(now_s) if self._out or (self.mode, self.armed) != self._last_hb_state else []
        if now_s < self._next_due_s:
            return out  # nothing due: the common case at a 200 Hz physics rate
        est = None
        for name, stream in self._streams.items():
            if stream.interval_s is None or now_s < stream.next_due_s:
                continue
            stream.next_due_s += stream.interval_s
            if stream.next_due_s <= now_s:  # fell behind (a long pause): re-phase, no catch-up burst
                stream.next_due_s = now_s + stream.interval_s
            if name in _POSITION_STREAMS and not self._position_available(name):
                continue
            if est is None:
                est = self.vehicle.estimate()
            out.append(BUILDERS[name](self, now_s, est))
        self._next_due_s = min((s.next_due_s for s in self._streams.values() if s.interval_s is not None),
                               default=math.inf)
        return out

    # ------------------------------------------------------------------ output helpers
    def _say(self, severity: int, text: str) -> None:
        log.info("sys %d: %s", self.system_id, text)
        self.events.append((self._now_s, severity, text))
        if len(text) > 50:  # sent in chunks, as both stacks do, under an id of its own (never 0)
            self._text_id = self._text_id % 0xFFFF + 1
        self._out.extend(build_statustext(severity, text, self._text_id))

    def _drain(self, now_s: float) -> list[Msg]:
        out = self._out
        self._out = []
        state = (self.mode, self.armed)
        last = self._last_hb_state
        if last is not None and state[0] != last[0] and self.tables.heartbeat_on_mode_change:
            out.append(build_heartbeat(self, now_s, None))  # ArduPilot announces a new mode at once
        self._last_hb_state = state
        return out

    def _stream_now(self, name: str, now_s: float) -> None:
        if name in _POSITION_STREAMS and not self._position_available(name):
            return
        self._out.append(BUILDERS[name](self, now_s, self.vehicle.estimate()))

    def _ack(self, cmd: _Command, result: int, progress: int = 0) -> Msg:
        if result not in (tbl.MAV_RESULT_ACCEPTED, tbl.MAV_RESULT_IN_PROGRESS):
            if result == tbl.MAV_RESULT_UNSUPPORTED:
                self.counters.commands_unsupported += 1
            else:
                self.counters.commands_refused += 1
        return mavlink2.MAVLink_command_ack_message(cmd.command, result, progress, 0, cmd.src[0], cmd.src[1])

    # ------------------------------------------------------------------ modes and arming
    def _behaviour(self, mode: str | None = None) -> str:
        return self.tables.mode_behaviour[mode or self.mode]

    def _set_mode(self, mode: str, now_s: float) -> tuple[int, str | None]:
        """Try to enter `mode`. Returns (MAV_RESULT, refusal text or None)."""
        behaviour = self._behaviour(mode)
        t = self.tables
        if behaviour == tbl.BEHAVIOUR_NEEDS_RC and not (t.pilot_modes_on_ground and self.vehicle.on_ground):
            return t.result_mode_refused, f"{mode} not available: no manual control"
        if behaviour == tbl.BEHAVIOUR_NEEDS_MISSION:
            return t.result_mode_refused, f"{mode} not available: no mission"
        if behaviour in (tbl.BEHAVIOUR_RTL, tbl.BEHAVIOUR_LAND, tbl.BEHAVIOUR_HOLD) and not self._ready:
            return t.result_mode_refused, self.tables.text_not_ready
        if behaviour == tbl.BEHAVIOUR_OFFBOARD and self.profile.offboard_needs_stream and not self._stream_fresh(now_s):
            return t.result_mode_refused, t.text_offboard_no_stream
        if behaviour == tbl.BEHAVIOUR_TAKEOFF and self.armed and self.vehicle.on_ground:
            if not self._ready:
                return t.result_not_ready, t.text_not_ready
        self._enter_mode(mode, now_s)
        return tbl.MAV_RESULT_ACCEPTED, None

    def _enter_mode(self, mode: str, now_s: float) -> None:
        """Switch mode and make the vehicle do what the mode means. No checks: callers check."""
        previous = self.mode
        self.mode = mode
        behaviour = self._behaviour(mode)
        self._failsafe = False if behaviour == tbl.BEHAVIOUR_OFFBOARD else self._failsafe
        if mode != previous:
            log.info("sys %d: mode %s -> %s", self.system_id, previous, mode)
        if behaviour != tbl.BEHAVIOUR_TAKEOFF:
            self._takeoff_pending = False
        if not self.armed and behaviour != tbl.BEHAVIOUR_OFFBOARD:
            return
        if behaviour == tbl.BEHAVIOUR_HOLD or (behaviour == tbl.BEHAVIOUR_NEEDS_RC and not self.vehicle.on_ground):
            self.vehicle.command_hold()  # a pilot mode entered by a failsafe: sticks centred, it holds
        elif behaviour == tbl.BEHAVIOUR_LAND:
            self.vehicle.command_land()
        elif behaviour == tbl.BEHAVIOUR_RTL:
            self.vehicle.command_return(self.home_ned_m.copy(), self._rtl_alt_m())
        elif behaviour == tbl.BEHAVIOUR_TAKEOFF:
            if self.vehicle.on_ground and self.armed:
                self._start_takeoff(self._default_takeoff_alt_m())
            else:
                self.vehicle.command_hold()
        elif behaviour == tbl.BEHAVIOUR_OFFBOARD:
            self._guided_braked = False
            if self.profile.offboard_needs_stream:
                if self._setpoint is not None and self.armed:
                    self._apply_setpoint(self._setpoint)
            elif self.armed and not self.vehicle.on_ground and not self._takeoff_pending:
                self.vehicle.command_hold()  # ArduPilot GUIDED starts by holding position

    def _rtl_alt_m(self) -> float:
        return float(self._params[self.tables.rtl_alt_param]) * self.tables.rtl_alt_scale

    def _default_takeoff_alt_m(self) -> float:
        name = self._names.takeoff_alt_m
        return float(self._params[name]) if name else 2.5

    def _arm(self, force: bool, now_s: float) -> tuple[int, str | None]:
        t = self.tables
        if self.armed:
            return tbl.MAV_RESULT_ACCEPTED, None
        if not force:
            if not self.prearm_good(now_s):
                return t.result_not_ready, t.text_not_ready
            behaviour = self._behaviour()
            if behaviour not in t.armable_behaviours:
                return t.result_mode_refused, t.text_arm_refused_mode
            if behaviour == tbl.BEHAVIOUR_OFFBOARD and self.profile.offboard_needs_stream and not self._stream_fresh(now_s):
                return t.result_mode_refused, t.text_offboard_no_stream
        self.armed = True
        self._armed_at_s = now_s
        self._airborne_since_arm = False
        self._landed_since_s = None
        self.home_ned_m = np.array(self.vehicle.estimate().pos_ned_m, dtype=float)  # home is set at arming
        self.vehicle.set_armed(True)
        self._stream_now("HOME_POSITION", now_s)
        self._enter_mode(self.mode, now_s)
        return tbl.MAV_RESULT_ACCEPTED, None

    def _disarm(self, force: bool, reason: str | None = None) -> tuple[int, str | None]:
        if not self.armed:
            return tbl.MAV_RESULT_ACCEPTED, None
        if not force and not self.vehicle.on_ground:
            return self.tables.result_disarm_in_air, "Disarming denied: not landed"
        self.armed = False
        self._takeoff_pending = False
        self.vehicle.set_armed(False)
        if reason:
            self._say(SEV_INFO, reason)
        return tbl.MAV_RESULT_ACCEPTED, None

    def _start_takeoff(self, alt_rel_m: float) -> None:
        # The vehicle model climbs to `alt_rel_m` above its current ground point.
        self._takeoff_pending = True
        self.vehicle.command_takeoff(alt_rel_m)

    # ------------------------------------------------------------------ timers and failsafes
    def _stream_fresh(self, now_s: float) -> bool:
        name = self._names.offboard_loss_timeout_s
        timeout_s = float(self._params[name]) if name else 1.0
        return self._setpoint is not None and now_s - self._setpoint.stamp_s <= timeout_s

    def _run_failsafes(self, now_s: float) -> None:
        v = self.vehicle
        if not self.armed:
            return
        if not v.armed:  # the model disarmed itself (e.g. crash or battery dead)
            self.armed = False
            return
        behaviour = self._behaviour()
        if not v.on_ground:
            self._airborne_since_arm = True
            self._landed_since_s = None
        # Takeoff completion.
        if self._takeoff_pending and bool(v.takeoff_complete) and not v.on_ground:
            self._takeoff_pending = False
            if self.mode != self.tables.after_takeoff_mode:
                self._enter_mode(self.tables.after_takeoff_mode, now_s)
            elif self._behaviour() == tbl.BEHAVIOUR_OFFBOARD:
                self.vehicle.command_hold()
        # PX4 main: the offboard-loss failsafe ends when the setpoints come back, and the vehicle
        # returns to OFFBOARD by itself (seen on PX4 SIH after a 5 s link drop).
        if (self._offboard_lost_mode is not None and self.mode == self._offboard_lost_mode
                and self.tables.restores_offboard_after_loss and self._stream_fresh(now_s)):
            self._offboard_lost_mode = None
            self._say(SEV_INFO, "Failsafe deactivated: offboard signal regained")
            self._enter_mode(self.profile.offboard_mode, now_s)
            behaviour = self._behaviour()
        elif self._offboard_lost_mode is not None and self.mode != self._offboard_lost_mode:
            self._offboard_lost_mode = None  # someone chose another mode: the failsafe is over
        # PX4 offboard loss.
        if behaviour == tbl.BEHAVIOUR_OFFBOARD and self.profile.offboard_needs_stream and not self._stream_fresh(now_s):
            action = int(self._params[self._names.offboard_loss_action or ""])
            # Position mode by default (COM_OBL_RC_ACT 0), as PX4 SIH does without any RC: with
            # centred (absent) sticks it holds position.
            target = pf.PX4_OFFBOARD_LOSS_ACTIONS.get(action, self.profile.hold_mode)
            self.counters.failsafes += 1
            self._failsafe = True
            self._say(SEV_CRITICAL, self.tables.text_offboard_lost)
            self._enter_mode(target, now_s)
            self._offboard_lost_mode = target
        # ArduPilot GUIDED velocity timeout: brake and hover, stay in GUIDED.
        elif (
            behaviour == tbl.BEHAVIOUR_OFFBOARD
            and self._names.guided_timeout_s
            and self._setpoint_applied is not None
            and self._setpoint_applied.pos_ned_m is None
            and not self._guided_braked
            and now_s - self._setpoint_applied.stamp_s > float(self._params[self._names.guided_timeout_s])
        ):
            self._guided_braked = True
            self.vehicle.command_velocity((0.0, 0.0, 0.0))
            self.events.append((now_s, SEV_INFO, "guided velocity target timed out: braking"))
            if self.tables.text_guided_timeout:
                self._say(SEV_WARNING, self.tables.text_guided_timeout)
        # Battery failsafe.
        remaining = float(v.battery_remaining)
        if (
            remaining <= self.config.battery_critical_fraction
            and not v.on_ground
            and self._behaviour() not in (tbl.BEHAVIOUR_LAND,)
        ):
            self.counters.failsafes += 1
            self._say(SEV_CRITICAL, "Failsafe: battery critical, landing")
            self._enter_mode(self.profile.land_mode, now_s)
        # Auto-disarm: after landing, and when armed but never taking off.
        if v.on_ground and bool(v.landed) and not self._takeoff_pending:
            if self._airborne_since_arm:
                if self._landed_since_s is None:
                    self._landed_since_s = now_s
                delay = self.tables.land_disarm_delay_s
                if delay is None:
                    delay = float(self._params[self._names.disarm_after_land_s])
                if delay >= 0 and now_s - self._landed_since_s >= delay:
                    self._disarm(force=True, reason="Landing detected, disarming")
            else:
                delay = float(self._params[self.tables.preflight_disarm_param])
                if delay > 0 and now_s - self._armed_at_s >= delay:
                    self._disarm(force=True, reason=self.tables.text_auto_disarm)

    # ------------------------------------------------------------------ parameters
    def _apply_speed_params(self) -> None:
        """Push the speed parameters into the model (a parameter write changes the maxima;
        it also resets any DO_CHANGE_SPEED limit, as PX4 does)."""
        scale = self._names.speed_unit_scale
        self.vehicle.update_params(
            max_speed_xy_m_s=self._params[self._names.max_speed_xy] * scale,
            max_speed_up_m_s=self._params[self._names.max_speed_up] * scale,
            max_speed_down_m_s=self._params[self._names.max_speed_down] * scale,
            land_speed_m_s=self._params[self.tables.land_speed_param] * scale,
        )

    def _param_value_msg(self, index: int) -> Msg:
        spec = self.tables.params[index]
        wire = self.profile.encode_param_value(self._params[spec.name], spec.param_type)
        return mavlink2.MAVLink_param_value_message(
            spec.name.encode("ascii"), wire, spec.param_type, len(self.tables.params), index
        )

    def _index_of(self, name: str) -> int | None:
        for i, spec in enumerate(self.tables.params):
            if spec.name == name:
                return i
        return None

    def _on_param_request_list(self, msg: Msg, now_s: float) -> list[Msg]:
        return [self._param_value_msg(i) for i in range(len(self.tables.params))]

    def _on_param_request_read(self, msg: Msg, now_s: float) -> list[Msg]:
        index = msg.param_index
        if index < 0:
            found = self._index_of(msg.param_id)
            if found is None:
                self.counters.invalid_fields += 1
                return []
            index = found
        if index >= len(self.tables.params):
            self.counters.invalid_fields += 1
            return []
        return [self._param_value_msg(index)]

    def _on_param_set(self, msg: Msg, now_s: float) -> list[Msg]:
        index = self._index_of(msg.param_id)
        if index is None:
            self.counters.invalid_fields += 1
            self._say(SEV_WARNING, f"Unknown parameter {msg.param_id[:16]}")
            return []
        spec = self.tables.params[index]
        try:
            value = float(self.profile.decode_param_value(msg.param_value, spec.param_type))
        except (struct.error, OverflowError, ValueError):
            value = math.nan
        if msg.param_type != spec.param_type or not spec.accepts(value):
            # Refused: answer with the unchanged value, as both stacks do.
            self.counters.invalid_fields += 1
            self._say(SEV_WARNING, f"Parameter {spec.name} not set: invalid value or type")
            return [self._param_value_msg(index)]
        self._params[spec.name] = value
        if not spec.reboot_required:
            self._apply_speed_params()
        return [self._param_value_msg(index)]

    # ------------------------------------------------------------------ commands
    def _on_command_long(self, msg: Msg, now_s: float) -> list[Msg]:
        cmd = _Command(
            msg.command,
            msg.confirmation,
            (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7),
            None,
            False,
            (msg.get_srcSystem(), msg.get_srcComponent()),
        )
        return self._run_command(cmd, now_s)

    def _on_command_int(self, msg: Msg, now_s: float) -> list[Msg]:
        cmd = _Command(
            msg.command,
            0,
            (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z),
            msg.frame,
            True,
            (msg.get_srcSystem(), msg.get_srcComponent()),
        )
        return self._run_command(cmd, now_s)

    def _run_command(self, cmd: _Command, now_s: float) -> list[Msg]:
        self.counters.commands_in += 1
        key = (cmd.src[0], cmd.src[1], cmd.command)
        params_key = struct.pack("<7f?", *cmd.params, cmd.is_int) if _finite(*cmd.params) else repr(cmd.params).encode()
        previous = self._retries.get(key)
        if (
            previous is not None
            and cmd.command not in _IDEMPOTENT_COMMANDS
            and previous.params_key == params_key
            and cmd.confirmation >= previous.confirmation
            and now_s - previous.stamp_s <= COMMAND_RETRY_WINDOW_S
        ):
            self.counters.commands_retried += 1
            previous.confirmation = cmd.confirmation
            previous.stamp_s = now_s
            return [mavlink2.MAVLink_command_ack_message(cmd.command, previous.result, 0, 0, cmd.src[0], cmd.src[1])]
        handler = self._COMMANDS.get(cmd.command)
        if handler is None:
            return [self._ack(cmd, tbl.MAV_RESULT_UNSUPPORTED)]
        result, text, extra = handler(self, cmd, now_s)
        log.debug("sys %d: command %d %s from %d/%d -> result %d", self.system_id, cmd.command,
                  cmd.params, cmd.src[0], cmd.src[1], result)
        if text:
            self._say(SEV_CRITICAL if result != tbl.MAV_RESULT_ACCEPTED else SEV_INFO, text)
        if result in (tbl.MAV_RESULT_ACCEPTED, tbl.MAV_RESULT_IN_PROGRESS):
            self._retries[key] = _Retry(params_key, cmd.confirmation, result, now_s)
        else:
            self._retries.pop(key, None)
        if (cmd.command in _FIRST_ACK_MAY_BE_LOST and cmd.command not in self._acks_lost
                and result == tbl.MAV_RESULT_ACCEPTED):
            # PX4 with several clients now and then does not ACK the first ARM or LAND: the
            # command acts, the answer is lost, and only a resend gets one (from the retry cache).
            self._acks_lost.add(cmd.command)
            p_loss = self.config.first_ack_loss_probability
            if p_loss is None:
                p_loss = self.tables.first_ack_loss_probability
            if self._rng.random() < p_loss:
                log.info("sys %d: command %d done, its ACK lost (first after boot)", self.system_id, cmd.command)
                return extra
        return [self._ack(cmd, result)] + extra

    _CmdResult = tuple[int, str | None, list]

    def _cmd_arm(self, cmd: _Command, now_s: float) -> _CmdResult:
        p1, p2 = cmd.params[0], cmd.params[1]
        if not _finite(p1) or p1 not in (0.0, 1.0):
            self.counters.invalid_fields += 1
            return tbl.MAV_RESULT_DENIED, None, []
        force = p2 == ARM_FORCE_MAGIC
        if p1 == 1.0:
            result, text = self._arm(force, now_s)
        else:
            result, text = self._disarm(force)
        return result, text, []

    def _cmd_takeoff(self, cmd: _Command, now_s: float) -> _CmdResult:
        t = self.tables
        if not self._ready:
            return t.result_not_ready, t.text_not_ready, []
        if not self.armed:
            return t.result_not_armed, t.text_takeoff_not_armed, []
        if not self.vehicle.on_ground:
            return t.result_mode_refused, "Takeoff denied: already flying", []
        if t.takeoff_allowed_modes is not None and self.mode not in t.takeoff_allowed_modes:
            return t.result_mode_refused, f"Takeoff denied: not in {'/'.join(sorted(t.takeoff_allowed_modes))}", []
        params = cmd.params
        if cmd.is_int and cmd.frame == tbl.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT and math.isfinite(params[6]):
            alt_rel = float(params[6])
        else:
            alt_rel = self.profile.takeoff_altitude_rel_m(params, self.home_amsl_m, self._default_takeoff_alt_m())
        if not math.isfinite(alt_rel) or not 0.5 <= alt_rel <= 500.0:
            self.counters.invalid_fields += 1
            return tbl.MAV_RESULT_DENIED, f"Takeoff denied: altitude {alt_rel:.1f} m out of range", []
        if self.mode != self.profile.takeoff_mode:
            self.mode = self.profile.takeoff_mode
        self._start_takeoff(alt_rel)
        return tbl.MAV_RESULT_ACCEPTED, None, []

    def _cmd_land(self, cmd: _Command, now_s: float) -> _CmdResult:
        result, text = self._set_mode(self.profile.land_mode, now_s)
        return result, text, []

    def _cmd_rtl(self, cmd: _Command, now_s: float) -> _CmdResult:
        result, text = self._set_mode(self.profile.rtl_mode, now_s)
        return result, text, []

    def _cmd_set_mode(self, cmd: _Command, now_s: float) -> _CmdResult:
        p1, p2, p3 = cmd.params[:3]
        if not _finite(p1, p2, p3):
            self.counters.invalid_fields += 1
            return tbl.MAV_RESULT_DENIED, None, []
        mode = self.profile.mode_from_set_mode_params(p1, p2, p3)
        if mode is None:
            self.counters.invalid_fields += 1
            return tbl.MAV_RESULT_DENIED, None, []
        result, text = self._set_mode(mode, now_s)
        return result, text, []

    def _cmd_change_speed(self, cmd: _Command, now_s: float) -> _CmdResult:
        speed_type, speed = cmd.params[0], cmd.params[1]
        if not _finite(speed_type, speed) or int(speed_type) not in (0, 1, 2, 3):
            self.counters.invalid_fields += 1
            return tbl.MAV_RESULT_DENIED, None, []
        if speed == -1.0:  # "no change"
            return tbl.MAV_RESULT_ACCEPTED, None, []
        # A runtime limit below the parameter maximum (the parameter itself is unchanged).
        v = self.vehicle
        setter, maximum = {
            0: (v.set_speed_limit_xy, v.params.max_speed_xy_m_s),
            1: (v.set_speed_limit_xy, v.params.max_speed_xy_m_s),
            2: (v.set_speed_limit_up, v.params.max_speed_up_m_s),
            3: (v.set_speed_limit_down, v.params.max_speed_down_m_s),
        }[int(speed_type)]
        if not setter(maximum if speed == -2.0 else speed):
            self.counters.invalid_fields += 1
            return tbl.MAV_RESULT_DENIED, None, []
        return tbl.MAV_RESULT_ACCEPTED, None, []

    def _cmd_reposition(self, cmd: _Command, now_s: float) -> _CmdResult:
        p = cmd.params
        if not self.armed or self.vehicle.on_ground:
            return self.tables.result_mode_refused, "Reposition denied: not flying", []
        est = self.vehicle.estimate()
        cur = np.array(est.pos_ned_m, dtype=float)
        if cmd.is_int:
            lat = p[4] * 1e-7 if p[4] != 0 or p[5] != 0 else math.nan
            lon = p[5] * 1e-7 if p[4] != 0 or p[5] != 0 else math.nan
            frame = cmd.frame
        else:
            lat, lon = p[4], p[5]
            frame = tbl.MAV_FRAME_GLOBAL
        alt = p[6]
        if frame not in self.tables.global_frames | {tbl.MAV_FRAME_GLOBAL, tbl.MAV_FRAME_GLOBAL_RELATIVE_ALT}:
            return tbl.MAV_RESULT_DENIED, None, []
        if (math.isfinite(lat) and not -90 <= lat <= 90) or (math.isfinite(lon) and not -180 <= lon <= 180):
            self.counters.invalid_fields += 1
            return tbl.MAV_RESULT_DENIED, None, []
        target = cur.copy()
        if math.isfinite(lat) and math.isfinite(lon):
            target[:2] = self._geo_to_world(lat, lon, 0.0)[:2]
        if math.isfinite(alt):
            relative = frame in (tbl.MAV_FRAME_GLOBAL_RELATIVE_ALT, tbl.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
            amsl = alt + self.home_amsl_m if relative else alt
            target[2] = self.config.world_origin.alt_m - amsl
        yaw = math.radians(p[3]) if math.isfinite(p[3]) else None
        mode = self.tables.reposition_mode
        if self.mode != mode:
            if self.tables.reposition_needs_mode_flag and not (
                math.isfinite(p[1]) and int(p[1]) & MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
            ):
                return self.tables.result_mode_refused, f"Reposition denied: not in {mode}", []
            self.mode = mode
        self._setpoint_applied = None  # a goto, not a velocity target: no GUIDED timeout
        if math.isfinite(p[0]) and p[0] > 0:
            self.vehicle.set_speed_limit_xy(p[0])
        self.vehicle.command_position(target, yaw_rad=yaw)
        return tbl.MAV_RESULT_ACCEPTED, None, []

    def _cmd_reboot(self, cmd: _Command, now_s: float) -> _CmdResult:
        p1 = cmd.params[0]
        if not _finite(p1):
            self.counters.invalid_fields += 1
            return tbl.MAV_RESULT_DENIED, None, []
        if int(p1) == 0:
            return tbl.MAV_RESULT_ACCEPTED, None, []
        if int(p1) != 1:
            return tbl.MAV_RESULT_UNSUPPORTED, None, []
        if self.armed:
            return tbl.MAV_RESULT_DENIED, "Reboot denied: vehicle armed", []
        self._rebooting_until_s = now_s + REBOOT_DURATION_S
        return tbl.MAV_RESULT_ACCEPTED, "Rebooting autopilot", []

    def _finish_reboot(self, now_s: float) -> None:
        self.system_id = int(self._params[self._names.system_id])
        self._boot(now_s)

    def _cmd_set_message_interval(self, cmd: _Command, now_s: float) -> _CmdResult:
        msg_id, param2 = cmd.params[0], cmd.params[1]
        rules = self.tables.message_intervals
        decision = intervals.decide_set(rules, param2)
        if decision.hazard:  # the real stack casts param2 before it even looks at the message id
            self._crash_hazard(cmd, decision.hazard)
        if not _valid_msg_id(msg_id) or not _finite(param2):
            self.counters.invalid_fields += 1
            return tbl.MAV_RESULT_DENIED, None, []
        name = _STREAM_BY_ID.get(int(msg_id))
        if name is None or int(msg_id) in rules.unsettable_ids:
            return rules.result_set_unknown, None, []
        if decision.too_fast:
            self._say(SEV_WARNING, rules.too_fast_text.format(msg_id=int(msg_id)))
        elif decision.action == intervals.ACTION_NONE:
            self.counters.invalid_fields += 1  # a negative interval the stack refuses
        elif decision.action == intervals.ACTION_OFF:
            self._set_interval(name, None, now_s)
        elif decision.action == intervals.ACTION_DEFAULT:
            self._set_interval(name, self._default_interval_s(name), now_s)
        else:
            if decision.clamped:
                self.counters.intervals_clamped += 1
                log.warning("sys %d: SET_MESSAGE_INTERVAL %s %.6g us clamped to %d us", self.system_id, name,
                            param2, decision.interval_us)
            self._set_interval(name, decision.interval_us * 1e-6, now_s)
        return decision.result, None, []

    def _cmd_get_message_interval(self, cmd: _Command, now_s: float) -> _CmdResult:
        msg_id = cmd.params[0]
        rules = self.tables.message_intervals
        if not _valid_msg_id(msg_id):
            self.counters.invalid_fields += 1
            return tbl.MAV_RESULT_DENIED, None, []
        name = _STREAM_BY_ID.get(int(msg_id))
        if name is None:  # both stacks still answer, the id cut to MESSAGE_INTERVAL's uint16
            return rules.result_get_unknown, None, [mavlink2.MAVLink_message_interval_message(int(msg_id) & 0xFFFF, 0)]
        interval_us = intervals.report_us(self._streams[name].interval_s, rules)
        return tbl.MAV_RESULT_ACCEPTED, None, [mavlink2.MAVLink_message_interval_message(int(msg_id), interval_us)]

    def _default_interval_s(self, name: str) -> float | None:
        rate = self._stream_defaults.get(name, 0.0)
        return 1.0 / rate if rate > 0 else None

    def _set_interval(self, name: str, interval_s: float | None, now_s: float) -> None:
        """Store a stream's interval (None: off), within 1 us .. 60 s so GET always fits int32.
        A clamp here (a boot rate from the config) is counted and logged; SET clamps before."""
        stream = self._streams[name]
        if interval_s is not None:
            interval_s, clamped = intervals.clamp_interval_s(interval_s)
            if clamped:
                self.counters.intervals_clamped += 1
                log.warning("sys %d: %s interval clamped to %.6g s", self.system_id, name, interval_s)
            stream.next_due_s = min(stream.next_due_s, now_s + interval_s)
        stream.interval_s = interval_s
        self._next_due_s = -math.inf  # recompute the schedule at the next tick

    def _crash_hazard(self, cmd: _Command, what: str) -> None:
        self.counters.crash_hazards += 1
        log.warning("sys %d: command %d %s: %s; the mock answers and goes on", self.system_id, cmd.command,
                    cmd.params, what)

    def _cmd_request_message(self, cmd: _Command, now_s: float) -> _CmdResult:
        msg_id = cmd.params[0]
        if not _valid_msg_id(msg_id):
            self.counters.invalid_fields += 1
            return tbl.MAV_RESULT_DENIED, None, []
        out = self._one_shot(int(msg_id), now_s)
        if out is None:
            return tbl.MAV_RESULT_DENIED, None, []
        return tbl.MAV_RESULT_ACCEPTED, None, out

    def _one_shot(self, msg_id: int, now_s: float) -> list[Msg] | None:
        if msg_id == mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return [build_autopilot_version(self)]
        name = _STREAM_BY_ID.get(msg_id)
        if name is None:
            return None
        if name in _POSITION_STREAMS and not self._position_available(name):
            return []  # accepted; sent once the estimate is valid (HOME_POSITION at the EKF origin)
        return [BUILDERS[name](self, now_s, self.vehicle.estimate())]

    def _cmd_request_autopilot_version(self, cmd: _Command, now_s: float) -> _CmdResult:
        return tbl.MAV_RESULT_ACCEPTED, None, [build_autopilot_version(self)]

    def _cmd_get_home(self, cmd: _Command, now_s: float) -> _CmdResult:
        if not self._origin_set:
            return tbl.MAV_RESULT_TEMPORARILY_REJECTED, None, []
        return tbl.MAV_RESULT_ACCEPTED, None, [build_home_position(self, now_s, None)]

    _COMMANDS: dict[int, Callable[["Autopilot", _Command, float], "_CmdResult"]] = {}

    # ------------------------------------------------------------------ legacy messages
    def _on_set_mode(self, msg: Msg, now_s: float) -> list[Msg]:
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        mode = None
        if msg.base_mode & pf.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            mode = self.profile.decode_custom_mode(msg.custom_mode)
        if mode is None:
            self.counters.invalid_fields += 1
            self.counters.commands_refused += 1
            return [mavlink2.MAVLink_command_ack_message(mavlink2.MAVLINK_MSG_ID_SET_MODE, tbl.MAV_RESULT_DENIED, 0, 0, *src)]
        result, text = self._set_mode(mode, now_s)
        if text:
            self._say(SEV_CRITICAL, text)
        if result != tbl.MAV_RESULT_ACCEPTED:
            self.counters.commands_refused += 1
        return [mavlink2.MAVLink_command_ack_message(mavlink2.MAVLINK_MSG_ID_SET_MODE, result, 0, 0, *src)]

    def _on_request_data_stream(self, msg: Msg, now_s: float) -> list[Msg]:
        if not self.tables.honours_request_data_stream:
            self.counters.ignored_unhandled += 1
            return []
        if msg.req_stream_id == 0:
            names = tuple(n for group in tbl.DATA_STREAM_GROUPS.values() for n in group)
        else:
            names = tbl.DATA_STREAM_GROUPS.get(msg.req_stream_id, ())
        if not names:
            self.counters.invalid_fields += 1
        on = msg.start_stop and msg.req_message_rate > 0
        for name in names:
            self._set_interval(name, 1.0 / msg.req_message_rate if on else None, now_s)
        return []

    # ------------------------------------------------------------------ misc messages
    def _on_heartbeat(self, msg: Msg, now_s: float) -> list[Msg]:
        return []  # client liveness is tracked by the server (per address)

    def _on_mission_request_list(self, msg: Msg, now_s: float) -> list[Msg]:
        return [mavlink2.MAVLink_mission_count_message(msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type)]

    def _on_mission_clear_all(self, msg: Msg, now_s: float) -> list[Msg]:
        return [mavlink2.MAVLink_mission_ack_message(msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type)]

    def _on_mission_count(self, msg: Msg, now_s: float) -> list[Msg]:
        # Uploads are not modelled: refuse honestly (MAV_MISSION_UNSUPPORTED) unless empty.
        result = 0 if msg.count == 0 else 3
        return [mavlink2.MAVLink_mission_ack_message(msg.get_srcSystem(), msg.get_srcComponent(), result, msg.mission_type)]

    def _on_ping(self, msg: Msg, now_s: float) -> list[Msg]:
        if msg.target_system != 0 or msg.target_component != 0:
            return []  # a response to someone's ping, not a request
        return [mavlink2.MAVLink_ping_message(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent())]

    def _on_timesync(self, msg: Msg, now_s: float) -> list[Msg]:
        if msg.tc1 != 0:
            return []  # a reply to a request of ours (we send none)
        return [mavlink2.MAVLink_timesync_message(self.boot_us(now_s) * 1000, msg.ts1)]

    def _on_system_time(self, msg: Msg, now_s: float) -> list[Msg]:
        return []

    # ------------------------------------------------------------------ setpoints
    def _on_set_position_target_local_ned(self, msg: Msg, now_s: float) -> list[Msg]:
        self.counters.setpoints_in += 1
        frame = msg.coordinate_frame
        if frame not in self.tables.local_frames:
            self.counters.setpoints_rejected += 1
            return []
        vecs = (
            np.array([msg.x, msg.y, msg.z], dtype=float),
            np.array([msg.vx, msg.vy, msg.vz], dtype=float),
            np.array([msg.afx, msg.afy, msg.afz], dtype=float),
        )
        decoded = self._decode_mask(msg.type_mask, *vecs, msg.yaw, msg.yaw_rate)
        if decoded is None:
            self.counters.setpoints_rejected += 1
            return []
        pos, vel, acc, yaw, yaw_rate = decoded
        body = frame in (tbl.MAV_FRAME_BODY_NED, tbl.MAV_FRAME_BODY_OFFSET_NED)
        offset = frame in (tbl.MAV_FRAME_LOCAL_OFFSET_NED, tbl.MAV_FRAME_BODY_OFFSET_NED)
        est = self.vehicle.estimate() if body or offset else None
        yaw_now = float(est.yaw_rad) if est is not None else 0.0
        if body:  # velocity/acceleration (and BODY_OFFSET positions) in the heading frame
            vel = None if vel is None else _yaw_rotate(vel, yaw_now)
            acc = None if acc is None else _yaw_rotate(acc, yaw_now)
        if pos is not None:
            if offset:
                rel = _yaw_rotate(pos, yaw_now) if body else pos
                pos = np.array(est.pos_ned_m, dtype=float) + rel
            else:  # LOCAL_NED and BODY_NED positions are relative to the EKF origin
                pos = self.ekf_origin_ned_m + pos
        self._accept_setpoint(Setpoint(now_s, pos, vel, acc, yaw, yaw_rate))
        return []

    def _on_set_position_target_global_int(self, msg: Msg, now_s: float) -> list[Msg]:
        self.counters.setpoints_in += 1
        frame = msg.coordinate_frame
        if frame not in self.tables.global_frames:
            self.counters.setpoints_rejected += 1
            return []
        lat, lon = msg.lat_int * 1e-7, msg.lon_int * 1e-7
        geo_ok = -90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0
        vecs = (
            np.array([lat, lon, msg.alt] if geo_ok else [math.nan] * 3, dtype=float),
            np.array([msg.vx, msg.vy, msg.vz], dtype=float),
            np.array([msg.afx, msg.afy, msg.afz], dtype=float),
        )
        decoded = self._decode_mask(msg.type_mask, *vecs, msg.yaw, msg.yaw_rate)
        if decoded is None:
            self.counters.setpoints_rejected += 1
            return []
        pos, vel, acc, yaw, yaw_rate = decoded
        if pos is not None:
            relative = frame in (tbl.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, tbl.MAV_FRAME_GLOBAL_RELATIVE_ALT)
            amsl = float(pos[2]) + self.home_amsl_m if relative else float(pos[2])
            pos = self._geo_to_world(float(pos[0]), float(pos[1]), amsl)
        self._accept_setpoint(Setpoint(now_s, pos, vel, acc, yaw, yaw_rate))
        return []

    def _decode_mask(
        self, mask: int, pos: np.ndarray, vel: np.ndarray, acc: np.ndarray, yaw: float, yaw_rate: float
    ) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None, float | None, float | None] | None:
        """Apply a POSITION_TARGET_TYPEMASK: the vectors in use (others None) and yaw/yaw rate,
        or None if the combination is refused. Both stacks use whole vectors; the partial
        ones (say, z position with xy velocity) are not modelled and are refused, counted."""
        parts: list[np.ndarray | None] = []
        for vec, bits in ((pos, pf.TYPEMASK_POSITION_IGNORE), (vel, pf.TYPEMASK_VELOCITY_IGNORE),
                          (acc, pf.TYPEMASK_ACCEL_IGNORE)):  # fmt: skip
            ignored = mask & bits
            if ignored not in (0, bits):
                return None
            if ignored:
                parts.append(None)
                continue
            if not np.all(np.isfinite(vec)):
                self.counters.invalid_fields += 1
                return None
            parts.append(vec)
        p, v, a = parts
        if p is None and v is None and a is None:
            return None
        if self.tables.strict_type_masks and p is None and v is None and a is not None and mask & pf.TYPEMASK_FORCE_SET:
            return None  # force setpoints are not supported by either stack's copter code
        if (v is not None and float(np.max(np.abs(v))) > 100.0) or (a is not None and float(np.max(np.abs(a))) > 50.0):
            self.counters.invalid_fields += 1
            return None
        yaw_out = None if mask & pf.TYPEMASK_YAW_IGNORE or not math.isfinite(yaw) else float(yaw)
        rate_out = None if mask & pf.TYPEMASK_YAW_RATE_IGNORE or not math.isfinite(yaw_rate) else float(yaw_rate)
        if rate_out is not None and abs(rate_out) > 20.0:
            self.counters.invalid_fields += 1
            return None
        return p, v, a, yaw_out, rate_out

    def _accept_setpoint(self, sp: Setpoint) -> None:
        """Store the setpoint (PX4 needs the stream before OFFBOARD) and apply it if the mode lets it act."""
        self._setpoint = sp
        if self._behaviour() != tbl.BEHAVIOUR_OFFBOARD or not self.armed:
            self.counters.setpoints_inactive += 1
            return
        if not self.profile.offboard_needs_stream and (self.vehicle.on_ground or self._takeoff_pending):
            # ArduPilot: GUIDED setpoints do nothing until NAV_TAKEOFF has lifted the vehicle off.
            self.counters.setpoints_inactive += 1
            return
        self._apply_setpoint(sp)

    def _apply_setpoint(self, sp: Setpoint) -> None:
        self._setpoint_applied = sp
        self._guided_braked = False
        v = self.vehicle
        if sp.pos_ned_m is not None:
            ok = v.command_position(sp.pos_ned_m, yaw_rad=sp.yaw_rad, vel_ff_ned_m_s=sp.vel_ned_m_s,
                                    yaw_rate_rad_s=sp.yaw_rate_rad_s)  # fmt: skip
        elif sp.vel_ned_m_s is not None:
            ok = v.command_velocity(sp.vel_ned_m_s, yaw_rad=sp.yaw_rad, yaw_rate_rad_s=sp.yaw_rate_rad_s,
                                    accel_ff_ned_m_s2=sp.accel_ned_m_s2)  # fmt: skip
        else:
            ok = v.command_accel(sp.accel_ned_m_s2, yaw_rad=sp.yaw_rad, yaw_rate_rad_s=sp.yaw_rate_rad_s)
        if not ok:
            self.counters.setpoints_rejected += 1

    # ------------------------------------------------------------------ read-outs for telemetry
    @property
    def ready(self) -> bool:
        """The position estimate is valid (the start-up period is over)."""
        return self._ready

    @property
    def failsafe_active(self) -> bool:
        return self._failsafe

    def boot_ms(self, now_s: float) -> int:
        return int((now_s - self.boot_time_s) * 1000.0) & 0xFFFFFFFF

    def boot_us(self, now_s: float) -> int:
        return int((now_s - self.boot_time_s) * 1e6)

    def world_to_geo(self, ned_m: Sequence[float]) -> tuple[float, float, float]:
        """World NED -> (lat_deg, lon_deg, alt_amsl_m)."""
        return self._frame.to_geodetic(float(ned_m[0]), float(ned_m[1]), float(ned_m[2]))

    _HANDLERS: dict[int, Callable[["Autopilot", Msg, float], list[Msg]]] = {}


Autopilot._COMMANDS = {
    CMD_COMPONENT_ARM_DISARM: Autopilot._cmd_arm,
    CMD_NAV_TAKEOFF: Autopilot._cmd_takeoff,
    CMD_NAV_LAND: Autopilot._cmd_land,
    CMD_NAV_RETURN_TO_LAUNCH: Autopilot._cmd_rtl,
    CMD_DO_SET_MODE: Autopilot._cmd_set_mode,
    CMD_DO_CHANGE_SPEED: Autopilot._cmd_change_speed,
    CMD_DO_REPOSITION: Autopilot._cmd_reposition,
    CMD_PREFLIGHT_REBOOT_SHUTDOWN: Autopilot._cmd_reboot,
    CMD_SET_MESSAGE_INTERVAL: Autopilot._cmd_set_message_interval,
    CMD_GET_MESSAGE_INTERVAL: Autopilot._cmd_get_message_interval,
    CMD_REQUEST_MESSAGE: Autopilot._cmd_request_message,
    CMD_REQUEST_AUTOPILOT_CAPABILITIES: Autopilot._cmd_request_autopilot_version,
    CMD_GET_HOME_POSITION: Autopilot._cmd_get_home,
}
Autopilot._HANDLERS = {
    mavlink2.MAVLINK_MSG_ID_HEARTBEAT: Autopilot._on_heartbeat,
    mavlink2.MAVLINK_MSG_ID_COMMAND_LONG: Autopilot._on_command_long,
    mavlink2.MAVLINK_MSG_ID_COMMAND_INT: Autopilot._on_command_int,
    mavlink2.MAVLINK_MSG_ID_SET_MODE: Autopilot._on_set_mode,
    mavlink2.MAVLINK_MSG_ID_REQUEST_DATA_STREAM: Autopilot._on_request_data_stream,
    mavlink2.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: Autopilot._on_param_request_list,
    mavlink2.MAVLINK_MSG_ID_PARAM_REQUEST_READ: Autopilot._on_param_request_read,
    mavlink2.MAVLINK_MSG_ID_PARAM_SET: Autopilot._on_param_set,
    mavlink2.MAVLINK_MSG_ID_MISSION_REQUEST_LIST: Autopilot._on_mission_request_list,
    mavlink2.MAVLINK_MSG_ID_MISSION_CLEAR_ALL: Autopilot._on_mission_clear_all,
    mavlink2.MAVLINK_MSG_ID_MISSION_COUNT: Autopilot._on_mission_count,
    mavlink2.MAVLINK_MSG_ID_PING: Autopilot._on_ping,
    mavlink2.MAVLINK_MSG_ID_TIMESYNC: Autopilot._on_timesync,
    mavlink2.MAVLINK_MSG_ID_SYSTEM_TIME: Autopilot._on_system_time,
    mavlink2.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: Autopilot._on_set_position_target_local_ned,
    mavlink2.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT: Autopilot._on_set_position_target_global_int,
}
