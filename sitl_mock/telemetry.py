"""Telemetry message builders of the mock autopilot: one function per streamed message.

Each `build_<message>(ap, now_s, est)` turns an autopilot's state (`sitl_mock.autopilot.Autopilot`)
and the vehicle's estimate (`VehicleEstimate`: what the autopilot believes, noise and glitches
included) into one pymavlink message. Units are converted here and only here (degE7, mm, cm/s,
cdeg). Pure: no I/O, no clock; the time is passed in.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Mapping

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from agent.fc import profiles as pf

Msg = Any  # a pymavlink MAVLink_message

# MAV_STATE
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_STATE_CRITICAL = 5

# SYS_STATUS sensor bits (MAV_SYS_STATUS_SENSOR).
S_GYRO = 0x1
S_ACCEL = 0x2
S_MAG = 0x4
S_BARO = 0x8
S_GPS = 0x20
S_RATE_CTRL = 0x400
S_ATT_STAB = 0x800
S_YAW_POS = 0x1000
S_Z_ALT = 0x2000
S_XY_POS = 0x4000
S_MOTORS = 0x8000
S_AHRS = 0x200000
S_BATTERY = 0x2000000
S_PREARM = 0x10000000
SENSORS_PRESENT = (
    S_GYRO | S_ACCEL | S_MAG | S_BARO | S_GPS | S_RATE_CTRL | S_ATT_STAB | S_YAW_POS | S_Z_ALT | S_XY_POS
    | S_MOTORS | S_AHRS | S_BATTERY | S_PREARM
)
#: Unhealthy until the position estimate is valid (MAVSDK: global position / armable); the GPS
#: bit comes with the GPS fix and the pre-arm bit with the stack's pre-arm verdict.
NEEDS_POSITION = S_GPS | S_XY_POS | S_PREARM

#: Streamable message name -> id.
STREAM_IDS: Mapping[str, int] = {
    "HEARTBEAT": mavlink2.MAVLINK_MSG_ID_HEARTBEAT,
    "SYS_STATUS": mavlink2.MAVLINK_MSG_ID_SYS_STATUS,
    "SYSTEM_TIME": mavlink2.MAVLINK_MSG_ID_SYSTEM_TIME,
    "GPS_RAW_INT": mavlink2.MAVLINK_MSG_ID_GPS_RAW_INT,
    "GLOBAL_POSITION_INT": mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    "LOCAL_POSITION_NED": mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    "ATTITUDE": mavlink2.MAVLINK_MSG_ID_ATTITUDE,
    "ATTITUDE_QUATERNION": mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    "EXTENDED_SYS_STATE": mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    "HOME_POSITION": mavlink2.MAVLINK_MSG_ID_HOME_POSITION,
    "BATTERY_STATUS": mavlink2.MAVLINK_MSG_ID_BATTERY_STATUS,
    "VFR_HUD": mavlink2.MAVLINK_MSG_ID_VFR_HUD,
    "EKF_STATUS_REPORT": mavlink2.MAVLINK_MSG_ID_EKF_STATUS_REPORT,
}
STREAM_BY_ID: Mapping[int, str] = {v: k for k, v in STREAM_IDS.items()}
#: Sent only once the position estimate is valid (neither stack sends a position before its EKF has one).
POSITION_STREAMS = frozenset({"GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "HOME_POSITION"})


def _clamp16(value: float) -> int:
    if not math.isfinite(value):
        return 0
    return max(-32768, min(32767, int(round(value))))


def _wrap_pi(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def _quat_from_euler(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def _system_status(ap) -> int:
    if ap.failsafe_active or float(ap.vehicle.battery_remaining) <= ap.config.battery_critical_fraction:
        return MAV_STATE_CRITICAL
    return MAV_STATE_ACTIVE if ap.armed else MAV_STATE_STANDBY


def build_heartbeat(ap, now_s: float, est: Any) -> Msg:
    return mavlink2.MAVLink_heartbeat_message(
        pf.MAV_TYPE_QUADROTOR,
        ap.profile.mav_autopilot,
        ap.profile.base_mode(ap.mode, ap.armed),
        ap.profile.encode_custom_mode(ap.mode),
        _system_status(ap),
        3,
    )


def build_sys_status(ap, now_s: float, est: Any) -> Msg:
    health = SENSORS_PRESENT if ap.ready else SENSORS_PRESENT & ~NEEDS_POSITION
    if ap.gps_fixed(now_s):
        health |= S_GPS
    if ap.prearm_good(now_s):
        health |= S_PREARM
    remaining = float(ap.vehicle.battery_remaining)
    if remaining <= ap.config.battery_critical_fraction:
        health &= ~S_BATTERY
    voltage_mv = int(max(0.0, float(ap.vehicle.battery_voltage_v)) * 1000)
    current_ca = int(float(ap.vehicle.battery_current_a) * 100)
    return mavlink2.MAVLink_sys_status_message(
        SENSORS_PRESENT, SENSORS_PRESENT, health, 150, min(voltage_mv, 65535),
        max(-1, min(current_ca, 32767)), int(max(0.0, min(1.0, remaining)) * 100), 0, 0, 0, 0, 0, 0,
    )


def build_system_time(ap, now_s: float, est: Any) -> Msg:
    return mavlink2.MAVLink_system_time_message(
        int((ap.config.unix_time_at_zero_s + now_s) * 1e6), ap.boot_ms(now_s)
    )


def _gps_fix(ap, now_s: float) -> tuple[int, int]:
    w = ap.tables.warmup
    return (w.gps_fix_type, 12) if ap.gps_fixed(now_s) else (w.gps_fix_type_before, 3 if w.gps_fix_type_before else 0)


def build_gps_raw_int(ap, now_s: float, est: Any) -> Msg:
    pos = est.pos_ned_m
    vel = est.vel_ned_m_s
    fix, sats = _gps_fix(ap, now_s)
    if not ap.gps_fixed(now_s):
        return mavlink2.MAVLink_gps_raw_int_message(ap.boot_us(now_s), fix, 0, 0, 0, 9999, 9999, 0, 0, sats)
    lat, lon, alt = ap.world_to_geo(pos)
    speed = math.hypot(vel[0], vel[1])
    cog = int(math.degrees(math.atan2(vel[1], vel[0])) % 360.0 * 100) if speed > 0.2 else 65535
    return mavlink2.MAVLink_gps_raw_int_message(
        ap.boot_us(now_s), fix, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
        70, 110, min(int(speed * 100), 65534), cog, sats,  # uint16; 65535 would mean "unknown"
    )


def build_global_position_int(ap, now_s: float, est: Any) -> Msg:
    if not ap.gps_fixed(now_s):  # ArduCopter streams it from boot: zeros until the GPS is found
        return mavlink2.MAVLink_global_position_int_message(ap.boot_ms(now_s), 0, 0, 0, 0, 0, 0, 0, 0)
    pos, vel = est.pos_ned_m, est.vel_ned_m_s
    lat, lon, alt = ap.world_to_geo(pos)
    rel_mm = int(round((float(ap.home_ned_m[2]) - float(pos[2])) * 1000))
    hdg = int(math.degrees(float(est.yaw_rad)) % 360.0 * 100) % 36000
    return mavlink2.MAVLink_global_position_int_message(
        ap.boot_ms(now_s), int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)), rel_mm,
        _clamp16(vel[0] * 100), _clamp16(vel[1] * 100), _clamp16(vel[2] * 100), hdg,
    )


def build_local_position_ned(ap, now_s: float, est: Any) -> Msg:
    p = est.pos_ned_m
    o = ap.ekf_origin_ned_m
    v = est.vel_ned_m_s
    return mavlink2.MAVLink_local_position_ned_message(
        ap.boot_ms(now_s), float(p[0] - o[0]), float(p[1] - o[1]), float(p[2] - o[2]),
        float(v[0]), float(v[1]), float(v[2]),
    )


def _rates(est: Any) -> tuple[float, float, float]:
    return est.rollspeed_rad_s, est.pitchspeed_rad_s, est.yawspeed_rad_s


def build_attitude(ap, now_s: float, est: Any) -> Msg:
    p, q, r = _rates(est)
    return mavlink2.MAVLink_attitude_message(
        ap.boot_ms(now_s), float(est.roll_rad), float(est.pitch_rad), _wrap_pi(float(est.yaw_rad)), p, q, r
    )


def build_attitude_quaternion(ap, now_s: float, est: Any) -> Msg:
    w, x, y, z = _quat_from_euler(float(est.roll_rad), float(est.pitch_rad), float(est.yaw_rad))
    p, q, r = _rates(est)
    return mavlink2.MAVLink_attitude_quaternion_message(ap.boot_ms(now_s), w, x, y, z, p, q, r)


def _landed_state(ap) -> int:
    return int(ap.vehicle.landed_state)


def build_extended_sys_state(ap, now_s: float, est: Any) -> Msg:
    return mavlink2.MAVLink_extended_sys_state_message(0, _landed_state(ap))


def build_home_position(ap, now_s: float, est: Any) -> Msg:
    lat, lon, alt = ap.world_to_geo(ap.home_ned_m)
    rel = ap.home_ned_m - ap.ekf_origin_ned_m
    return mavlink2.MAVLink_home_position_message(
        int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
        float(rel[0]), float(rel[1]), float(rel[2]), (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0,
        ap.boot_us(now_s),
    )


def build_battery_status(ap, now_s: float, est: Any) -> Msg:
    v = ap.vehicle
    volts = float(v.battery_voltage_v)
    cell_mv = int(max(0.0, volts) / 4 * 1000)
    voltages = [min(cell_mv, 65534)] * 4 + [65535] * 6
    remaining = float(v.battery_remaining)
    current = float(v.battery_current_a)
    consumed = int(v.battery_consumed_mah)
    return mavlink2.MAVLink_battery_status_message(
        0, 0, 1, 32767, voltages, max(-1, min(int(current * 100), 32767)), consumed, -1,
        int(max(0.0, min(1.0, remaining)) * 100),
    )


def build_vfr_hud(ap, now_s: float, est: Any) -> Msg:
    vel = est.vel_ned_m_s
    speed = math.hypot(float(vel[0]), float(vel[1]))
    alt = ap.config.world_origin.alt_m - float(est.pos_ned_m[2])
    throttle = 0 if not ap.armed else (15 if ap.vehicle.on_ground else 50)
    return mavlink2.MAVLink_vfr_hud_message(
        speed, speed, int(math.degrees(float(est.yaw_rad)) % 360.0), throttle, alt, -float(vel[2])
    )


def build_ekf_status_report(ap, now_s: float, est: Any) -> Msg:
    return mavlink2.MAVLink_ekf_status_report_message(ap.ekf_flags(now_s), 0.05, 0.05, 0.05, 0.02, 0.0)


#: STATUSTEXT.text is char[50]; a longer text goes in chunks (MAVLink 2 id + chunk_seq).
STATUSTEXT_CHUNK = 50
_MAX_CHUNKS = 256  # chunk_seq is a uint8


def build_statustext(severity: int, text: str, text_id: int) -> list[Msg]:
    """STATUSTEXT for `text`: one message if it fits (id 0), else chunks under `text_id` (1..65535),
    the last one shorter than 50 bytes (an empty one if need be) so a receiver knows it is the end."""
    raw = text.encode("ascii", errors="replace")
    if len(raw) <= STATUSTEXT_CHUNK:
        return [mavlink2.MAVLink_statustext_message(severity, raw)]
    chunks = [raw[i:i + STATUSTEXT_CHUNK] for i in range(0, len(raw), STATUSTEXT_CHUNK)][:_MAX_CHUNKS]
    if len(chunks[-1]) == STATUSTEXT_CHUNK and len(chunks) < _MAX_CHUNKS:
        chunks.append(b"")
    return [mavlink2.MAVLink_statustext_message(severity, c, text_id, seq) for seq, c in enumerate(chunks)]


def build_autopilot_version(ap) -> Msg:
    return mavlink2.MAVLink_autopilot_version_message(
        ap.tables.capabilities, ap.tables.flight_sw_version, 0, 0, 0,
        [0] * 8, [0] * 8, [0] * 8, 0, 0, ap.uid, [0] * 18,
    )


BUILDERS: Mapping[str, Callable[[Any, float, Any], Msg]] = {
    "HEARTBEAT": build_heartbeat,
    "SYS_STATUS": build_sys_status,
    "SYSTEM_TIME": build_system_time,
    "GPS_RAW_INT": build_gps_raw_int,
    "GLOBAL_POSITION_INT": build_global_position_int,
    "LOCAL_POSITION_NED": build_local_position_ned,
    "ATTITUDE": build_attitude,
    "ATTITUDE_QUATERNION": build_attitude_quaternion,
    "EXTENDED_SYS_STATE": build_extended_sys_state,
    "HOME_POSITION": build_home_position,
    "BATTERY_STATUS": build_battery_status,
    "VFR_HUD": build_vfr_hud,
    "EKF_STATUS_REPORT": build_ekf_status_report,
}
