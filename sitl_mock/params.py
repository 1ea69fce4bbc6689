"""Per-profile tables for the mock autopilot: parameters, mode behaviours, refusal codes, streams.

Everything the agent must also know (mode numbers, custom_mode packing, parameter value
encoding, takeoff convention) lives in `agent.fc.profiles`; this module holds only what the
mock needs on top of that to *behave* like PX4 or ArduPilot: which parameters exist with which
defaults and ranges, what each flight mode does, which result code each stack answers a
refusal with, the texts it refuses with, which setpoint frames it accepts and the default
telemetry rates of a companion-computer link. One table per stack, looked up by profile name,
so the state machine in `autopilot.py` never branches on the autopilot's name.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Mapping

from agent.fc import profiles as pf
from sitl_mock.intervals import IntervalRules

# MAV_RESULT
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
MAV_RESULT_FAILED = 4
MAV_RESULT_IN_PROGRESS = 5

# MAV_FRAME values used by setpoints.
MAV_FRAME_GLOBAL = 0
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_GLOBAL_RELATIVE_ALT = 3
MAV_FRAME_GLOBAL_INT = 5
MAV_FRAME_GLOBAL_RELATIVE_ALT_INT = 6
MAV_FRAME_LOCAL_OFFSET_NED = 7
MAV_FRAME_BODY_NED = 8
MAV_FRAME_BODY_OFFSET_NED = 9
MAV_FRAME_GLOBAL_TERRAIN_ALT = 10
MAV_FRAME_GLOBAL_TERRAIN_ALT_INT = 11

# AUTOPILOT_VERSION capability bits (MAV_PROTOCOL_CAPABILITY).
CAP_MISSION_FLOAT = 1
CAP_PARAM_FLOAT = 2
CAP_MISSION_INT = 4
CAP_COMMAND_INT = 8
CAP_PARAM_ENCODE_BYTEWISE = 16
CAP_SET_ATTITUDE_TARGET = 128
CAP_SET_POSITION_TARGET_LOCAL_NED = 256
CAP_SET_POSITION_TARGET_GLOBAL_INT = 512
CAP_MAVLINK2 = 8192
CAP_PARAM_ENCODE_C_CAST = 1 << 17

_COMMON_CAPS = (
    CAP_MISSION_FLOAT
    | CAP_PARAM_FLOAT
    | CAP_MISSION_INT
    | CAP_COMMAND_INT
    | CAP_SET_POSITION_TARGET_LOCAL_NED
    | CAP_SET_POSITION_TARGET_GLOBAL_INT
    | CAP_MAVLINK2
)


@dataclass(frozen=True, slots=True)
class ParamSpec:
    """One parameter: MAVLink type, default and inclusive range. `reboot_required`: stored now, acts after reboot."""

    name: str
    param_type: int
    default: float
    min_value: float
    max_value: float
    reboot_required: bool = False

    @property
    def is_integer(self) -> bool:
        return self.param_type != pf.MAV_PARAM_TYPE_REAL32

    def accepts(self, value: float) -> bool:
        if not math.isfinite(value) or not self.min_value <= value <= self.max_value:
            return False
        return not self.is_integer or float(value).is_integer()


@dataclass(frozen=True, slots=True)
class WarmUp:
    """A stack's start-up as a companion computer sees it, milestones as fractions of the mock's
    start-up delay (the time until the estimate can be flown on: `--startup-delay-s`).

    Seen on ArduCopter 4.7 SITL (ready after 41.3 s): GLOBAL_POSITION_INT streams from the start,
    lat/lon 0 until the GPS is detected (9.5 s, fix type 6); the EKF origin and HOME_POSITION at
    19.7 s; the SYS_STATUS pre-arm bit good at 24.7 s, but only in modes that need no position
    (STABILIZE: in GUIDED it stays bad and an arm is refused "Arm: Need Position Estimate" until the
    EKF uses GPS); EKF_STATUS_REPORT flags 0x400, then 0xa7 (constant-position mode) from 5.8 s,
    0x33f once "EKF3 IMU0 is using GPS" (41.3 s); LOCAL_POSITION_NED only from then on. A mode set
    before "ArduPilot Ready" (2.2 s after start) is ACKed and then silently reverted to STABILIZE.
    PX4 SIH has none of these stages: everything comes at once when its estimate is valid.
    """

    gps_fix: float = 1.0
    origin: float = 1.0
    prearm_without_position: float = 1.0
    ekf_aligned: float = 1.0
    #: Seconds after boot until modes stick (capped at half the start-up delay); 0: none revert.
    boot_complete_s: float = 0.0
    boot_complete_text: str = ""
    #: GLOBAL_POSITION_INT is streamed before the estimate is valid (lat/lon 0 until the GPS).
    position_before_ready: bool = False
    gps_fix_type: int = 3
    #: GPS_RAW_INT fix type before the fix (PX4 SIH reports a 2D-less "no fix" 1, ArduCopter 0: no GPS).
    gps_fix_type_before: int = 1


#: How VELOCITY_RESPONSE values were obtained (docs/sitl_vehicle_model.md has the tables):
#: bench/step_response.py flew velocity steps (0.5, 1 and 2 m/s horizontal, 0.5 m/s vertical, rise
#: and fall, 6 s and 20 s holds) on ArduCopter 4.7-dev SITL and PX4 SIH from ../shared/sitl;
#: bench/fit_mock_response.py then fitted this model to the recorded responses by least squares
#: (PX4: to the mean of its 20 s steps, its estimate is noisy). Mock against real: ArduCopter
#: horizontal 10-90 % and 90 % rise within 6.3 %, overshoot within 1 point; ArduCopter vertical
#: 90 % rise within 5 %, 50 % within 9 %, overshoot within 1.5 points, but 10-90 % rise 21 %
#: short; PX4 10 / 50 / 90 % rise within 8 % (its slow tail: 90 % at 6.7 s real, 7.0 s mock).
VELOCITY_RESPONSE_NOTE = "bench/fit_mock_response.py on bench/step_response.py recordings of the kit"
PX4_VELOCITY_RESPONSE = MappingProxyType({
    # A fast loop carrying two thirds of a step, the rest creeping in through its velocity
    # integrator against SIH's linear drag (MPC_XY_VEL_P_ACC 1.8, I 0.4, SIH_KDV 1.0).
    "tau_xy_s": 0.346, "velocity_dead_time_s": 0.125, "slow_share": 0.327, "slow_tau_s": 5.53,
    "tau_z_s": 0.21,
})
ARDUPILOT_VELOCITY_RESPONSE = MappingProxyType({
    # GUIDED input shaping (PSC_JERK_XY 5, WPNAV_ACCEL 2.5 m/s^2 on the vehicle; fitted: jerk
    # 3.7 m/s^3, no acceleration cap reached by these steps), then a 0.32 s loop: the bigger the
    # step, the later it answers (FOPDT dead time 0.22 s at 0.5 m/s, 0.39 s at 2 m/s).
    "tau_xy_s": 0.325, "velocity_dead_time_s": 0.056, "shaping_jerk_xy_m_s3": 3.73,
    "shaping_accel_xy_m_s2": 6.0, "shaping_gain_xy_1_s": 2.71,
    # Climb rate: shaped (WPNAV_ACCEL_Z 1 m/s^2 on the vehicle) and ringing (~11 % overshoot on
    # 0.5 m/s), a second-order loop.
    "tau_z_s": 0.165, "z_loop_zeta": 0.373, "shaping_jerk_z_m_s3": 6.70, "shaping_accel_z_m_s2": 1.19,
    "shaping_gain_z_1_s": 4.92,
})

PX4_WARMUP = WarmUp()
ARDUPILOT_WARMUP = WarmUp(gps_fix=9.5 / 41.3, origin=19.7 / 41.3, prearm_without_position=24.7 / 41.3,
                          ekf_aligned=5.8 / 41.3, boot_complete_s=2.2, boot_complete_text="ArduPilot Ready",
                          position_before_ready=True, gps_fix_type=6, gps_fix_type_before=0)

#: What a flight mode makes the vehicle do.
BEHAVIOUR_OFFBOARD = "offboard"  # companion setpoints act (PX4 OFFBOARD, ArduPilot GUIDED)
BEHAVIOUR_HOLD = "hold"
BEHAVIOUR_LAND = "land"
BEHAVIOUR_RTL = "rtl"
BEHAVIOUR_TAKEOFF = "takeoff"
BEHAVIOUR_NEEDS_RC = "needs_rc"  # a pilot mode: refused, there is no RC on this link
BEHAVIOUR_NEEDS_MISSION = "needs_mission"  # refused: the mission is empty


@dataclass(frozen=True, slots=True)
class ProfileTables:
    """The mock-side behaviour of one autopilot stack."""

    profile: pf.AutopilotProfile
    params: tuple[ParamSpec, ...]
    mode_behaviour: Mapping[str, str]
    #: Mode the vehicle boots in.
    boot_mode: str
    #: Mode after NAV_TAKEOFF finishes (PX4 loiters; ArduPilot stays in GUIDED).
    after_takeoff_mode: str
    #: NAV_TAKEOFF accepted only in these modes (None: any mode; the stack switches itself).
    takeoff_allowed_modes: frozenset[str] | None
    #: Modes (by behaviour) the vehicle can be armed in.
    armable_behaviours: frozenset[str]
    #: Pilot modes (BEHAVIOUR_NEEDS_RC) can be selected on the ground: ArduPilot SITL has its
    #: simulated RC at idle, so arming in STABILIZE works; in the air they need a pilot.
    pilot_modes_on_ground: bool
    #: Result codes for refusals.
    result_not_ready: int
    result_mode_refused: int
    result_not_armed: int
    result_disarm_in_air: int
    #: STATUSTEXT texts.
    text_not_ready: str
    text_arm_refused_mode: str
    text_takeoff_not_armed: str
    text_offboard_no_stream: str
    text_offboard_lost: str
    text_guided_timeout: str | None
    text_auto_disarm: str
    text_ready: str
    #: Setpoint frames accepted by SET_POSITION_TARGET_LOCAL_NED / GLOBAL_INT.
    local_frames: frozenset[int]
    global_frames: frozenset[int]
    #: True: velocity-only, accel-only, pos, pos+vel, pos+vel+accel are the only masks honoured (ArduPilot).
    strict_type_masks: bool
    #: True: REQUEST_DATA_STREAM is honoured (ArduPilot); PX4 ignores it.
    honours_request_data_stream: bool
    #: Landed -> disarm delay; None: use the disarm-after-land parameter.
    land_disarm_delay_s: float | None
    #: Parameter naming the armed-but-no-takeoff disarm delay.
    preflight_disarm_param: str
    capabilities: int
    flight_sw_version: int
    #: Return altitude above home: parameter name and its unit in metres.
    rtl_alt_param: str
    rtl_alt_scale: float
    #: Final landing speed parameter (same unit scale as the speed parameters).
    land_speed_param: str
    #: DO_REPOSITION: the mode it flies in, and whether it needs the CHANGE_MODE flag to get there.
    reposition_mode: str
    reposition_needs_mode_flag: bool
    #: Start-up stages (see WarmUp).
    warmup: WarmUp
    #: Streams at boot, before any client asks (Hz). ArduPilot: HEARTBEAT only.
    default_stream_rates_hz: Mapping[str, float]
    #: A mode change is announced by an immediate HEARTBEAT (ArduPilot), or only by the next 1 Hz one (PX4).
    heartbeat_on_mode_change: bool
    #: How SET/GET_MESSAGE_INTERVAL are read and answered (sitl_mock.intervals).
    message_intervals: IntervalRules
    #: The vehicle model's velocity-setpoint path for this stack (VehicleParams overrides), fitted
    #: to step responses of the real SITL binary (see VELOCITY_RESPONSE_NOTE).
    velocity_response: Mapping[str, float] = field(default_factory=dict)
    #: The offboard-loss failsafe ends when setpoints come back: back to offboard by itself (PX4 main).
    restores_offboard_after_loss: bool = False
    #: Chance that the ACK of the first accepted ARM / LAND after boot is lost (PX4 with several
    #: clients; the command acts, and a resend is ACKed at once).
    first_ack_loss_probability: float = 0.0

    def param_spec(self, name: str) -> ParamSpec | None:
        for spec in self.params:
            if spec.name == name:
                return spec
        return None


_R32 = pf.MAV_PARAM_TYPE_REAL32
_I32 = pf.MAV_PARAM_TYPE_INT32
_I16 = pf.MAV_PARAM_TYPE_INT16
_I8 = pf.MAV_PARAM_TYPE_INT8

#: Default stream rates (Hz) on a companion-computer link. Positions and attitude at 30 Hz:
#: PX4's "onboard" MAVLink mode streams them at 30-50 Hz, ArduPilot's SRx_POSITION/EXTRA1 are
#: typically raised to that for companions.
DEFAULT_STREAM_RATES_HZ: Mapping[str, float] = MappingProxyType(
    {
        "HEARTBEAT": 1.0,
        "SYS_STATUS": 2.0,
        "SYSTEM_TIME": 1.0,
        "GPS_RAW_INT": 5.0,
        "GLOBAL_POSITION_INT": 30.0,
        "LOCAL_POSITION_NED": 30.0,
        "ATTITUDE": 30.0,
        "ATTITUDE_QUATERNION": 30.0,
        "EXTENDED_SYS_STATE": 5.0,
        "HOME_POSITION": 0.5,
        "BATTERY_STATUS": 1.0,
        "VFR_HUD": 4.0,
    }
)
#: Measured on the kit's SITL binaries with SET then GET of GLOBAL_POSITION_INT (docs/sitl_mock.md).
PX4_INTERVALS = IntervalRules(
    int32_cast=False, default_within_us=1e-5, negative_disables=True, resolution_us=1, min_interval_us=0,
    too_fast_text="", disabled_report_us=0, result_set_unknown=MAV_RESULT_FAILED,
    result_get_unknown=MAV_RESULT_ACCEPTED, unsettable_ids=frozenset({0}),
)
ARDUPILOT_INTERVALS = IntervalRules(
    int32_cast=True, default_within_us=0.0, negative_disables=False, resolution_us=1000,
    min_interval_us=3000,  # 2999 us (2 ms after truncation) refused, 3000 taken: SCHED_LOOP_RATE 400
    too_fast_text="Requested rate for message ID {msg_id} too fast. Increase SCHED_LOOP_RATE",
    disabled_report_us=-1, result_set_unknown=MAV_RESULT_DENIED, result_get_unknown=MAV_RESULT_FAILED,
)

PX4_TABLES = ProfileTables(
    profile=pf.PX4,
    params=(
        ParamSpec("MIS_TAKEOFF_ALT", _R32, 2.5, 0.0, 80.0),
        ParamSpec("COM_OF_LOSS_T", _R32, 1.0, 0.0, 60.0),
        ParamSpec("COM_OBL_RC_ACT", _I32, 0, 0, 5),
        ParamSpec("COM_DISARM_LAND", _R32, 2.0, -1.0, 20.0),
        ParamSpec("COM_DISARM_PRFLT", _R32, 10.0, -1.0, 30.0),
        ParamSpec("MPC_XY_VEL_MAX", _R32, 12.0, 0.0, 20.0),
        ParamSpec("MPC_Z_VEL_MAX_UP", _R32, 3.0, 0.5, 8.0),
        ParamSpec("MPC_Z_VEL_MAX_DN", _R32, 1.5, 0.5, 4.0),
        ParamSpec("MPC_XY_CRUISE", _R32, 5.0, 3.0, 20.0),
        ParamSpec("MPC_LAND_SPEED", _R32, 0.7, 0.6, 4.0),
        ParamSpec("RTL_RETURN_ALT", _R32, 30.0, 0.0, 150.0),
        ParamSpec("MAV_SYS_ID", _I32, 1, 1, 250, reboot_required=True),
        ParamSpec("MAV_COMP_ID", _I32, 1, 1, 250, reboot_required=True),
        ParamSpec("SYS_AUTOSTART", _I32, 4001, 0, 9999999, reboot_required=True),
    ),
    mode_behaviour=MappingProxyType(
        {
            "MANUAL": BEHAVIOUR_NEEDS_RC,
            "ALTCTL": BEHAVIOUR_NEEDS_RC,
            "POSCTL": BEHAVIOUR_NEEDS_RC,
            "ACRO": BEHAVIOUR_NEEDS_RC,
            "STABILIZED": BEHAVIOUR_NEEDS_RC,
            "OFFBOARD": BEHAVIOUR_OFFBOARD,
            "AUTO.READY": BEHAVIOUR_HOLD,
            "AUTO.TAKEOFF": BEHAVIOUR_TAKEOFF,
            "AUTO.LOITER": BEHAVIOUR_HOLD,
            "AUTO.MISSION": BEHAVIOUR_NEEDS_MISSION,
            "AUTO.RTL": BEHAVIOUR_RTL,
            "AUTO.LAND": BEHAVIOUR_LAND,
        }
    ),
    boot_mode="AUTO.LOITER",
    after_takeoff_mode="AUTO.LOITER",
    takeoff_allowed_modes=None,
    armable_behaviours=frozenset({BEHAVIOUR_OFFBOARD, BEHAVIOUR_HOLD, BEHAVIOUR_TAKEOFF}),
    pilot_modes_on_ground=False,
    result_not_ready=MAV_RESULT_TEMPORARILY_REJECTED,
    result_mode_refused=MAV_RESULT_TEMPORARILY_REJECTED,
    result_not_armed=MAV_RESULT_TEMPORARILY_REJECTED,
    result_disarm_in_air=MAV_RESULT_TEMPORARILY_REJECTED,
    text_not_ready="Arming denied: no valid position estimate",
    text_arm_refused_mode="Arming denied: mode not armable",
    text_takeoff_not_armed="Takeoff denied: disarmed",
    text_offboard_no_stream="Offboard not available: no setpoint stream",
    text_offboard_lost="Failsafe activated: offboard signal lost",
    text_guided_timeout=None,
    text_auto_disarm="Disarmed by auto preflight disarming",
    text_ready="Ready for takeoff!",
    local_frames=frozenset({MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_NED}),
    global_frames=frozenset({MAV_FRAME_GLOBAL_INT, MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}),
    strict_type_masks=False,
    honours_request_data_stream=False,
    land_disarm_delay_s=None,
    preflight_disarm_param="COM_DISARM_PRFLT",
    capabilities=_COMMON_CAPS | CAP_PARAM_ENCODE_BYTEWISE | CAP_SET_ATTITUDE_TARGET,
    # PX4 v1.15.0 release: major.minor.patch.type(0xFF = release)
    flight_sw_version=(1 << 24) | (15 << 16) | (0 << 8) | 0xFF,
    rtl_alt_param="RTL_RETURN_ALT",
    rtl_alt_scale=1.0,
    land_speed_param="MPC_LAND_SPEED",
    reposition_mode="AUTO.LOITER",
    reposition_needs_mode_flag=False,
    warmup=PX4_WARMUP,
    default_stream_rates_hz=DEFAULT_STREAM_RATES_HZ,  # PX4 streams on its links unasked
    heartbeat_on_mode_change=False,
    velocity_response=PX4_VELOCITY_RESPONSE,
    restores_offboard_after_loss=True,
    first_ack_loss_probability=0.25,
    message_intervals=PX4_INTERVALS,
)

ARDUPILOT_TABLES = ProfileTables(
    profile=pf.ARDUPILOT,
    params=(
        ParamSpec("GUID_TIMEOUT", _R32, 3.0, 0.1, 5.0),
        ParamSpec("WPNAV_SPEED", _R32, 1000.0, 10.0, 2000.0),
        ParamSpec("WPNAV_SPEED_UP", _R32, 250.0, 10.0, 1000.0),
        ParamSpec("WPNAV_SPEED_DN", _R32, 150.0, 10.0, 500.0),
        ParamSpec("LAND_SPEED", _I16, 50, 30, 200),
        ParamSpec("RTL_ALT", _I32, 1500, 200, 300000),
        ParamSpec("DISARM_DELAY", _I8, 10, 0, 127),
        ParamSpec("MAV_SYSID", _I16, 1, 1, 255, reboot_required=True),
        ParamSpec("FRAME_CLASS", _I8, 1, 0, 15, reboot_required=True),
    ),
    mode_behaviour=MappingProxyType(
        {
            "STABILIZE": BEHAVIOUR_NEEDS_RC,
            "ACRO": BEHAVIOUR_NEEDS_RC,
            "ALT_HOLD": BEHAVIOUR_NEEDS_RC,
            "POSHOLD": BEHAVIOUR_NEEDS_RC,
            "AUTO": BEHAVIOUR_NEEDS_MISSION,
            "GUIDED": BEHAVIOUR_OFFBOARD,
            "LOITER": BEHAVIOUR_HOLD,
            "BRAKE": BEHAVIOUR_HOLD,
            "CIRCLE": BEHAVIOUR_HOLD,
            "RTL": BEHAVIOUR_RTL,
            "SMART_RTL": BEHAVIOUR_RTL,
            "LAND": BEHAVIOUR_LAND,
        }
    ),
    boot_mode="STABILIZE",
    after_takeoff_mode="GUIDED",
    takeoff_allowed_modes=frozenset({"GUIDED"}),
    armable_behaviours=frozenset({BEHAVIOUR_OFFBOARD, BEHAVIOUR_HOLD, BEHAVIOUR_NEEDS_RC}),
    pilot_modes_on_ground=True,
    result_not_ready=MAV_RESULT_FAILED,
    result_mode_refused=MAV_RESULT_FAILED,
    result_not_armed=MAV_RESULT_FAILED,
    result_disarm_in_air=MAV_RESULT_FAILED,
    text_not_ready="Arm: Need Position Estimate",
    text_arm_refused_mode="Arm: Mode not armable",
    text_takeoff_not_armed="Takeoff: not armed",
    text_offboard_no_stream="",
    text_offboard_lost="",
    text_guided_timeout=None,  # ArduPilot brakes silently
    text_auto_disarm="Disarming motors",
    text_ready="EKF3 IMU0 is using GPS",
    local_frames=frozenset(
        {MAV_FRAME_LOCAL_NED, MAV_FRAME_LOCAL_OFFSET_NED, MAV_FRAME_BODY_NED, MAV_FRAME_BODY_OFFSET_NED}
    ),
    global_frames=frozenset(
        {MAV_FRAME_GLOBAL_INT, MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, MAV_FRAME_GLOBAL, MAV_FRAME_GLOBAL_RELATIVE_ALT}
    ),
    strict_type_masks=True,
    honours_request_data_stream=True,
    land_disarm_delay_s=0.0,
    preflight_disarm_param="DISARM_DELAY",
    capabilities=_COMMON_CAPS | CAP_PARAM_ENCODE_C_CAST,
    # ArduCopter 4.5.0 official
    flight_sw_version=(4 << 24) | (5 << 16) | (0 << 8) | 0xFF,
    rtl_alt_param="RTL_ALT",
    rtl_alt_scale=0.01,
    land_speed_param="LAND_SPEED",
    reposition_mode="GUIDED",
    reposition_needs_mode_flag=True,
    warmup=ARDUPILOT_WARMUP,
    default_stream_rates_hz=MappingProxyType({"HEARTBEAT": 1.0}),
    heartbeat_on_mode_change=True,
    velocity_response=ARDUPILOT_VELOCITY_RESPONSE,
    message_intervals=ARDUPILOT_INTERVALS,
)

TABLES: Mapping[str, ProfileTables] = MappingProxyType({"px4": PX4_TABLES, "ardupilot": ARDUPILOT_TABLES})


def tables_for(profile: pf.AutopilotProfile) -> ProfileTables:
    try:
        return TABLES[profile.name]
    except KeyError:
        raise ValueError(f"sitl_mock has no tables for autopilot profile {profile.name!r}") from None

#: REQUEST_DATA_STREAM stream id -> messages (ArduPilot's grouping).
DATA_STREAM_GROUPS: Mapping[int, tuple[str, ...]] = MappingProxyType(
    {
        1: ("GPS_RAW_INT",),  # RAW_SENSORS
        2: ("SYS_STATUS", "GPS_RAW_INT", "EXTENDED_SYS_STATE", "BATTERY_STATUS", "SYSTEM_TIME"),  # EXTENDED_STATUS
        6: ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"),  # POSITION
        10: ("ATTITUDE", "ATTITUDE_QUATERNION"),  # EXTRA1
        11: ("VFR_HUD",),  # EXTRA2
        12: ("HOME_POSITION", "EKF_STATUS_REPORT"),  # EXTRA3
    }
)
