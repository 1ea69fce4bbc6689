"""Autopilot telemetry -> the drone's own state in the swarm's shared NED frame. Pure.

Why pure: the conversion (units, frames, which message wins) and the forward prediction
are where subtle bugs hide, so they take decoded messages and receipt stamps as plain
arguments, with no I/O, no asyncio and no clock, and are tested directly.

Frames: position comes from GLOBAL_POSITION_INT (lat/lon/alt AMSL) converted with
`agent.geo.geodetic_to_ned` to the configured swarm origin (or, without one, the autopilot's
HOME_POSITION), never from LOCAL_POSITION_NED, whose origin differs per vehicle. Velocity
is NED everywhere and needs no conversion; LOCAL_POSITION_NED's float m/s is preferred
over GLOBAL_POSITION_INT's cm/s integers when it is at least as fresh.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from agent.fc.profiles import MAV_MODE_FLAG_SAFETY_ARMED, AutopilotProfile
from agent.geo import GeoPoint, local_frame

MAV_LANDED_STATE_UNDEFINED = 0
MAV_LANDED_STATE_ON_GROUND = 1
MAV_LANDED_STATE_IN_AIR = 2
MAV_LANDED_STATE_TAKEOFF = 3
MAV_LANDED_STATE_LANDING = 4
MAV_SYS_STATUS_PREARM_CHECK = 0x10000000
GPS_FIX_TYPE_3D = 3
# ESTIMATOR_STATUS_FLAGS (EKF_STATUS_REPORT.flags): an estimate good enough to fly on has
# attitude, horizontal and vertical velocity and absolute horizontal and vertical position,
# and is not in constant-position mode (ArduPilot's "no GPS yet" dead-reckoning) or uninitialised.
EKF_ATTITUDE = 1
EKF_VELOCITY_HORIZ = 2
EKF_VELOCITY_VERT = 4
EKF_POS_HORIZ_ABS = 16
EKF_POS_VERT_ABS = 32
EKF_CONST_POS_MODE = 128
EKF_UNINITIALIZED = 1024
EKF_GPS_GLITCH = 32768
EKF_FLAGS_NEEDED = EKF_ATTITUDE | EKF_VELOCITY_HORIZ | EKF_VELOCITY_VERT | EKF_POS_HORIZ_ABS | EKF_POS_VERT_ABS
EKF_FLAGS_FORBIDDEN = EKF_CONST_POS_MODE | EKF_UNINITIALIZED | EKF_GPS_GLITCH
#: Without EXTENDED_SYS_STATE, "landed" is judged from height above home and vertical speed.
_LANDED_FALLBACK_ALT_M = 0.3
_LANDED_FALLBACK_VZ_M_S = 0.3
#: A LOCAL_POSITION_NED velocity older than the position sample by more than this is not used.
_VELOCITY_MATCH_S = 0.1


def _frozen(v: np.ndarray) -> np.ndarray:
    a = np.array(v, dtype=float).reshape(3)
    a.setflags(write=False)
    return a


def _frozen3(x: float, y: float, z: float) -> np.ndarray:
    """A read-only (3,) array of three floats (one allocation, no copy)."""
    a = np.array((x, y, z))
    a.flags.writeable = False
    return a


@dataclass(frozen=True, slots=True)
class OwnState:
    """The drone's own state, as used by the control loop.

    stamp_s: local monotonic time the position sample was received (or predicted to).
    pos_ned_m / vel_ned_m_s: shared swarm NED frame, metres and m/s, shape (3,), read-only.
    horizon_s: how far this state was extrapolated past the last real sample (0 = measured).
    """

    stamp_s: float
    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    yaw_rad: float
    armed: bool
    mode: str | None
    landed: bool
    in_air: bool
    relative_alt_m: float
    battery_remaining: int | None  # percent, None if the autopilot does not know
    gps_fix_type: int
    horizon_s: float = 0.0


@dataclass(frozen=True, slots=True)
class Readiness:
    """Why the vehicle is, or is not yet, ready to arm (each item is one check)."""

    position: bool
    gps_fix: bool
    home: bool
    prearm: bool
    estimator: bool = True

    @property
    def ready(self) -> bool:
        return self.position and self.gps_fix and self.home and self.prearm and self.estimator

    def missing(self) -> list[str]:
        names = {
            "position": "position estimate",
            "gps_fix": "3D GPS fix",
            "home": "home position",
            "prearm": "pre-arm checks",
            "estimator": "EKF using GPS",
        }
        return [text for key, text in names.items() if not getattr(self, key)]


def estimator_good(flags: int) -> bool:
    """EKF_STATUS_REPORT.flags say the estimate can be flown on (see EKF_FLAGS_NEEDED)."""
    return (flags & EKF_FLAGS_NEEDED) == EKF_FLAGS_NEEDED and not flags & EKF_FLAGS_FORBIDDEN


class ReadinessGate:
    """Ready only once every check has held for `hold_s` without a break.

    Why: ArduCopter's checks flap while its EKF settles (the pre-arm bit is good ~20 s before the
    EKF uses GPS, and its switch to GPS can clear it again), so a vehicle that is ready for one
    sample is not ready to arm. Pure: time comes in as an argument.
    """

    def __init__(self, hold_s: float) -> None:
        if not hold_s >= 0.0:
            raise ValueError(f"hold_s must be >= 0, got {hold_s!r}")
        self.hold_s = hold_s
        self._since_s: float | None = None
        self.flaps = 0  # times the checks were all good and then broke again

    def update(self, now_s: float, ready: bool) -> bool:
        if not ready:
            if self._since_s is not None:
                self.flaps += 1
            self._since_s = None
            return False
        if self._since_s is None:
            self._since_s = now_s
        return now_s - self._since_s >= self.hold_s

    def held_s(self, now_s: float) -> float:
        """How long the checks have been good without a break (0 if they are not)."""
        return 0.0 if self._since_s is None else now_s - self._since_s


def prearm_healthy(present: int, enabled: int, health: int) -> bool:
    """SYS_STATUS pre-arm verdict.

    If the autopilot reports the PREARM_CHECK bit as enabled (ArduPilot, recent PX4), its
    health bit is the verdict. Otherwise every present and enabled sensor must be healthy.
    """
    if enabled & MAV_SYS_STATUS_PREARM_CHECK:
        return bool(health & MAV_SYS_STATUS_PREARM_CHECK)
    relevant = present & enabled & ~MAV_SYS_STATUS_PREARM_CHECK
    return (relevant & ~health) == 0


def predict(state: OwnState, now_s: float, max_horizon_s: float) -> OwnState:
    """`state` moved forward to `now_s` at constant velocity, extrapolating at most `max_horizon_s`.

    Beyond the bound the position stops moving (a stale velocity must not carry the estimate
    away) and `horizon_s` reports how old the underlying sample really is, so the caller can
    treat a long gap as a lost estimate rather than trusting it.
    """
    age_s = now_s - state.stamp_s
    if age_s <= 0.0:
        return state
    dt = min(age_s, max_horizon_s)
    pos = state.pos_ned_m + state.vel_ned_m_s * dt
    return replace(
        state,
        stamp_s=now_s,
        pos_ned_m=_frozen(pos),
        relative_alt_m=state.relative_alt_m - float(state.vel_ned_m_s[2]) * dt,
        horizon_s=state.horizon_s + age_s,
    )


class TimedVectors:
    """A bounded log of (time, 3-vector) samples, oldest first: the setpoints sent and the velocities
    measured, which the controller's dead-time prediction and the response identifier read back.

    A ring written twice (at i and i + n), so the newest n samples are always one contiguous
    slice: `since` is a binary search and one copy, cheap enough for every tick.
    """

    def __init__(self, max_len: int = 1024) -> None:
        self._n = max_len
        self._t = np.zeros(2 * max_len)
        self._v = np.zeros((2 * max_len, 3))
        self._count = 0

    def __len__(self) -> int:
        return min(self._count, self._n)

    def append(self, t_s: float, vec) -> None:
        i = self._count % self._n
        self._t[i] = self._t[i + self._n] = t_s
        self._v[i] = self._v[i + self._n] = vec
        self._count += 1

    def _window(self) -> tuple[np.ndarray, np.ndarray]:
        if self._count <= self._n:
            return self._t[: self._count], self._v[: self._count]
        w = self._count % self._n
        return self._t[w: w + self._n], self._v[w: w + self._n]

    def since(self, t_s: float, include_before: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the samples after `t_s` (and, by default, the one before it: the value in
        effect at t_s)."""
        times, vecs = self._window()
        k = int(np.searchsorted(times, t_s, side="right"))
        if include_before and k > 0:
            k -= 1
        return times[k:].copy(), vecs[k:].copy()


class TelemetryTracker:
    """Keeps the latest of each telemetry message and builds `OwnState` from them.

    Mutable but pure: `update(msg, stamp_s)` takes a decoded pymavlink message and its local
    receipt time; nothing here reads a clock or does I/O.
    """

    def __init__(self, origin: GeoPoint | None = None, profile: AutopilotProfile | None = None) -> None:
        self.configured_origin = origin
        self.profile = profile
        self.home: GeoPoint | None = None
        self.home_stamp_s: float | None = None
        self.latest_home: GeoPoint | None = None
        self.armed = False
        self.mode: str | None = None
        self.custom_mode: int | None = None
        self.heartbeat_count = 0
        self.landed_state = MAV_LANDED_STATE_UNDEFINED
        self.gps_fix_type = 0
        self.gps_satellites = 0
        self.battery_remaining: int | None = None
        self.sensors_present = 0
        self.sensors_enabled = 0
        self.sensors_health = 0
        self.sys_status_seen = False
        self.ekf_flags: int | None = None
        #: The autopilot's own uptime (time_boot_ms) and our receipt time of that sample.
        self.boot_ms: int | None = None
        self.boot_ms_stamp_s: float | None = None
        self.yaw_rad: float | None = None
        self.local_vel_ned_m_s: np.ndarray | None = None
        self.local_vel_stamp_s: float | None = None
        self.global_position = None  # the last GLOBAL_POSITION_INT
        self.global_stamp_s: float | None = None
        #: Every GLOBAL_POSITION_INT velocity (NED m/s) with its receipt time: the response identifier's input.
        self.velocity_log = TimedVectors()
        self.counts: dict[str, int] = {}
        self.last_stamp_s: dict[str, float] = {}
        self._state: OwnState | None = None
        self._dirty = True

    @property
    def origin(self) -> GeoPoint | None:
        """The shared-frame origin in use: the configured one, else the autopilot's home."""
        return self.configured_origin if self.configured_origin is not None else self.home

    def update(self, msg: object, stamp_s: float) -> None:
        """One decoded message. The OwnState is built anew (lazily, at the next `state()`) once
        per position sample, or when a field it carries from another message changes (armed,
        mode, landed state, battery, fix, home); a new LOCAL_POSITION_NED velocity or ATTITUDE
        yaw is taken with the next position sample (at most one GLOBAL_POSITION_INT period later)."""
        mtype = msg.get_type()
        self.counts[mtype] = self.counts.get(mtype, 0) + 1
        self.last_stamp_s[mtype] = stamp_s
        handler = getattr(self, "_on_" + mtype, None)
        if handler is not None:
            if handler(msg, stamp_s) is not False:
                self._dirty = True

    def note_superseded(self, mtype: str) -> None:
        """A sample read in a backlog behind a newer one of its kind: it counts for the stream's
        rate (agent.fc.streams) but is not used."""
        self.counts[mtype] = self.counts.get(mtype, 0) + 1

    # --- per-message handlers ------------------------------------------------------------
    # A handler returns False when the message changed nothing the OwnState carries (see update).
    def _on_HEARTBEAT(self, msg, stamp_s: float) -> bool:
        self.heartbeat_count += 1
        before = (self.armed, self.mode)
        self.armed = bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
        self.custom_mode = msg.custom_mode
        self.mode = self.profile.decode_custom_mode(msg.custom_mode) if self.profile is not None else None
        return (self.armed, self.mode) != before

    def _on_GLOBAL_POSITION_INT(self, msg, stamp_s: float) -> None:
        self.global_position = msg
        self.global_stamp_s = stamp_s
        self.velocity_log.append(stamp_s, (msg.vx * 0.01, msg.vy * 0.01, msg.vz * 0.01))
        self.boot_ms = int(msg.time_boot_ms)
        self.boot_ms_stamp_s = stamp_s

    def _on_EKF_STATUS_REPORT(self, msg, stamp_s: float) -> bool:
        self.ekf_flags = int(msg.flags)
        return False

    def _on_LOCAL_POSITION_NED(self, msg, stamp_s: float) -> bool:
        vx, vy, vz = msg.vx, msg.vy, msg.vz
        if math.isfinite(vx) and math.isfinite(vy) and math.isfinite(vz):
            self.local_vel_ned_m_s = _frozen3(vx, vy, vz)  # read-only: an OwnState shares it as is
            self.local_vel_stamp_s = stamp_s
        return False

    def _on_ATTITUDE(self, msg, stamp_s: float) -> bool:
        if math.isfinite(msg.yaw):
            self.yaw_rad = float(msg.yaw)
        return False

    def _on_EXTENDED_SYS_STATE(self, msg, stamp_s: float) -> bool:
        before = self.landed_state
        self.landed_state = int(msg.landed_state)
        return self.landed_state != before

    def _on_SYS_STATUS(self, msg, stamp_s: float) -> bool:
        before = self.battery_remaining
        self.sys_status_seen = True
        self.sensors_present = int(msg.onboard_control_sensors_present)
        self.sensors_enabled = int(msg.onboard_control_sensors_enabled)
        self.sensors_health = int(msg.onboard_control_sensors_health)
        self.battery_remaining = None if msg.battery_remaining < 0 else int(msg.battery_remaining)
        return self.battery_remaining != before

    def _on_GPS_RAW_INT(self, msg, stamp_s: float) -> bool:
        before = self.gps_fix_type
        self.gps_fix_type = int(msg.fix_type)
        self.gps_satellites = int(msg.satellites_visible)
        return self.gps_fix_type != before

    def _on_HOME_POSITION(self, msg, stamp_s: float) -> bool | None:
        try:
            home = GeoPoint(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
        except ValueError:
            return False  # nonsense home: ignore it rather than poison the frame
        # The first home fixes the frame when no origin is configured; a later home (re-armed
        # elsewhere) is remembered but must not make the shared frame jump mid-flight.
        if self.home is None:
            self.home = home
        self.latest_home = home
        self.home_stamp_s = stamp_s

    # --- derived -------------------------------------------------------------------------
    @property
    def home_amsl_m(self) -> float | None:
        return None if self.home is None else self.home.alt_m

    def uptime_s(self, now_s: float) -> float | None:
        """The autopilot's time since boot at `now_s` (from its time_boot_ms), None before a sample."""
        if self.boot_ms is None or self.boot_ms_stamp_s is None:
            return None
        return self.boot_ms * 1e-3 + max(0.0, now_s - self.boot_ms_stamp_s)

    def readiness(self, now_s: float, max_position_age_s: float = 1.0) -> Readiness:
        position = self.global_stamp_s is not None and now_s - self.global_stamp_s <= max_position_age_s
        if position and self.global_position is not None:
            position = not (self.global_position.lat == 0 and self.global_position.lon == 0)
        prearm = self.sys_status_seen and prearm_healthy(
            self.sensors_present, self.sensors_enabled, self.sensors_health
        )
        estimator = True
        if self.profile is not None and self.profile.estimator_report is not None:
            estimator = self.ekf_flags is not None and estimator_good(self.ekf_flags)
        return Readiness(
            position=bool(position),
            gps_fix=self.gps_fix_type >= GPS_FIX_TYPE_3D,
            home=self.home is not None,
            prearm=prearm,
            estimator=estimator,
        )

    def landed(self, relative_alt_m: float, vz_m_s: float) -> tuple[bool, bool]:
        """(landed, in_air) from EXTENDED_SYS_STATE, or a height/speed guess without it."""
        ls = self.landed_state
        if ls == MAV_LANDED_STATE_ON_GROUND:
            return True, False
        if ls in (MAV_LANDED_STATE_IN_AIR, MAV_LANDED_STATE_TAKEOFF, MAV_LANDED_STATE_LANDING):
            return False, True
        on_ground = relative_alt_m < _LANDED_FALLBACK_ALT_M and abs(vz_m_s) < _LANDED_FALLBACK_VZ_M_S
        return on_ground, not on_ground

    def state(self) -> OwnState | None:
        """The latest measured OwnState (None until a position and an origin exist)."""
        if not self._dirty:
            return self._state
        self._dirty = False
        gpi = self.global_position
        origin = self.origin
        if gpi is None or origin is None:
            self._state = None
            return None
        lat_deg, lon_deg = gpi.lat * 1e-7, gpi.lon * 1e-7
        if not (-90.0 <= lat_deg <= 90.0 and -180.0 <= lon_deg <= 360.0):
            return self._state  # nonsense position (GeoPoint's range): keep the last good state
        # agent.geo's shared frame directly (the cached LocalFrame, floats): no GeoPoint, no copies
        pos = _frozen3(*local_frame(origin).to_ned(lat_deg, lon_deg, gpi.alt * 1e-3))
        if (
            self.local_vel_ned_m_s is not None
            and self.local_vel_stamp_s is not None
            and self.local_vel_stamp_s >= self.global_stamp_s - _VELOCITY_MATCH_S
        ):
            vel = self.local_vel_ned_m_s
        else:
            vel = _frozen3(gpi.vx * 0.01, gpi.vy * 0.01, gpi.vz * 0.01)
        if self.yaw_rad is not None:
            yaw = self.yaw_rad
        elif gpi.hdg != 65535:
            yaw = math.radians(gpi.hdg * 0.01)
            yaw = math.atan2(math.sin(yaw), math.cos(yaw))
        else:
            yaw = 0.0
        rel_alt_m = gpi.relative_alt * 1e-3
        landed, in_air = self.landed(rel_alt_m, float(vel[2]))
        self._state = OwnState(
            stamp_s=self.global_stamp_s,
            pos_ned_m=pos,
            vel_ned_m_s=vel,
            yaw_rad=yaw,
            armed=self.armed,
            mode=self.mode,
            landed=landed,
            in_air=in_air,
            relative_alt_m=rel_alt_m,
            battery_remaining=self.battery_remaining,
            gps_fix_type=self.gps_fix_type,
        )
        return self._state
