"""PX4 and ArduPilot differences, one object each.

Everything a companion computer (or a mock autopilot) must know to tell the two stacks
apart lives here and nowhere else: MAV_AUTOPILOT id, flight-mode numbers and how they
are packed into HEARTBEAT.custom_mode, how DO_SET_MODE carries a mode, the takeoff
procedure, the SET_POSITION_TARGET type masks, parameter names and parameter value
encoding. Both `agent.fc` and `sitl_mock` use these objects, so the agent and the mock
can never disagree about, say, what custom_mode 0x06060000 means. Pure: no I/O.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Mapping

from agent.control.response import VelocityResponse

# MAVLink enum values used here (common.xml), named so no magic numbers leak out.
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
MAV_TYPE_QUADROTOR = 2

MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_TEST_ENABLED = 2
MAV_MODE_FLAG_AUTO_ENABLED = 4
MAV_MODE_FLAG_GUIDED_ENABLED = 8
MAV_MODE_FLAG_STABILIZE_ENABLED = 16
MAV_MODE_FLAG_HIL_ENABLED = 32
MAV_MODE_FLAG_MANUAL_INPUT_ENABLED = 64
MAV_MODE_FLAG_SAFETY_ARMED = 128

MAV_PARAM_TYPE_UINT8 = 1
MAV_PARAM_TYPE_INT8 = 2
MAV_PARAM_TYPE_UINT16 = 3
MAV_PARAM_TYPE_INT16 = 4
MAV_PARAM_TYPE_UINT32 = 5
MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9

# POSITION_TARGET_TYPEMASK bits.
TYPEMASK_X_IGNORE = 1
TYPEMASK_Y_IGNORE = 2
TYPEMASK_Z_IGNORE = 4
TYPEMASK_VX_IGNORE = 8
TYPEMASK_VY_IGNORE = 16
TYPEMASK_VZ_IGNORE = 32
TYPEMASK_AX_IGNORE = 64
TYPEMASK_AY_IGNORE = 128
TYPEMASK_AZ_IGNORE = 256
TYPEMASK_FORCE_SET = 512
TYPEMASK_YAW_IGNORE = 1024
TYPEMASK_YAW_RATE_IGNORE = 2048

TYPEMASK_POSITION_IGNORE = TYPEMASK_X_IGNORE | TYPEMASK_Y_IGNORE | TYPEMASK_Z_IGNORE
TYPEMASK_VELOCITY_IGNORE = TYPEMASK_VX_IGNORE | TYPEMASK_VY_IGNORE | TYPEMASK_VZ_IGNORE
TYPEMASK_ACCEL_IGNORE = TYPEMASK_AX_IGNORE | TYPEMASK_AY_IGNORE | TYPEMASK_AZ_IGNORE
#: Velocity only, yaw and yaw rate ignored: what the agent streams every tick.
TYPEMASK_VELOCITY_ONLY = (
    TYPEMASK_POSITION_IGNORE | TYPEMASK_ACCEL_IGNORE | TYPEMASK_YAW_IGNORE | TYPEMASK_YAW_RATE_IGNORE
)

_INT_PARAM_TYPES = frozenset(
    {
        MAV_PARAM_TYPE_UINT8,
        MAV_PARAM_TYPE_INT8,
        MAV_PARAM_TYPE_UINT16,
        MAV_PARAM_TYPE_INT16,
        MAV_PARAM_TYPE_UINT32,
        MAV_PARAM_TYPE_INT32,
    }
)
_INT_STRUCT = {
    MAV_PARAM_TYPE_UINT8: "<B",
    MAV_PARAM_TYPE_INT8: "<b",
    MAV_PARAM_TYPE_UINT16: "<H",
    MAV_PARAM_TYPE_INT16: "<h",
    MAV_PARAM_TYPE_UINT32: "<I",
    MAV_PARAM_TYPE_INT32: "<i",
}


@dataclass(frozen=True, slots=True)
class ParamNames:
    """Names of the parameters the agent and the mock care about; None where the stack has none."""

    takeoff_alt_m: str | None
    offboard_loss_timeout_s: str | None
    offboard_loss_action: str | None
    guided_timeout_s: str | None
    max_speed_xy: str
    max_speed_up: str
    max_speed_down: str
    system_id: str
    disarm_after_land_s: str
    speed_unit_scale: float  # parameter value * scale = m/s (ArduPilot speeds are cm/s)


@dataclass(frozen=True, slots=True)
class StartupTimings:
    """What a stack does after boot, measured on its SITL (docs/fc.md has the measurements).

    typical_ready_s: boot until EKF, GPS and pre-arm checks are good (ArduCopter ~42 s, PX4 SIH ~6 s).
    startup_window_s: how long the agent keeps retrying refused arm / mode / takeoff commands
    after the link came up, before a refusal counts as a failure.
    early_mode_revert_s: a mode set this soon after boot may be ACKed and then silently reverted
    (ArduCopter re-applies its boot mode); 0: no such behaviour.
    """

    typical_ready_s: float
    startup_window_s: float
    early_mode_revert_s: float = 0.0


@dataclass(frozen=True)
class AutopilotProfile:
    """One autopilot stack's conventions. Subclasses fill the tables; the methods are shared."""

    name: str
    mav_autopilot: int
    #: Mode name -> custom_mode as it appears in HEARTBEAT.
    custom_modes: Mapping[str, int]
    #: The mode in which the companion computer's velocity setpoints act.
    offboard_mode: str
    #: Mode that holds position with no companion input.
    hold_mode: str
    land_mode: str
    rtl_mode: str
    #: Mode the vehicle is in while executing NAV_TAKEOFF.
    takeoff_mode: str
    #: True: arm in `offboard_mode` and send NAV_TAKEOFF (ArduPilot GUIDED).
    #: False: arm, NAV_TAKEOFF (the autopilot switches to `takeoff_mode`), then switch to offboard.
    takeoff_in_offboard_mode: bool
    #: Offboard can be entered only while setpoints are already streaming (PX4).
    offboard_needs_stream: bool
    #: "bytewise" (PX4: integer bits reinterpreted as float) or "c_cast" (ArduPilot: value cast).
    param_encoding: str
    params: ParamNames
    startup: StartupTimings
    #: How the stack's velocity loop answers a companion's setpoint (setpoint sent -> telemetry
    #: received), fitted to step responses of the real SITL binaries (bench/step_response.py;
    #: docs/fc.md gives the figures). The agent starts from it and identifies its own vehicle in
    #: flight; the mock flies with it.
    velocity_response: VelocityResponse
    #: Flags OR-ed into HEARTBEAT.base_mode for each mode besides CUSTOM_MODE_ENABLED.
    mode_base_flags: Mapping[str, int] = field(default_factory=dict)
    velocity_type_mask: int = TYPEMASK_VELOCITY_ONLY
    #: Message that reports the estimator's health and must say "good" before arming
    #: (ArduPilot's EKF_STATUS_REPORT); None: the SYS_STATUS pre-arm bit covers it (PX4).
    estimator_report: str | None = None
    #: Telemetry this stack must be asked for besides the common set (name -> Hz).
    extra_streams_hz: Mapping[str, float] = field(default_factory=dict)
    #: REQUEST_DATA_STREAM stream id carrying each message (the fallback where
    #: SET_MESSAGE_INTERVAL is refused); empty: the stack has no data streams (PX4).
    data_stream_groups: Mapping[str, int] = field(default_factory=dict)
    #: Modes the stack's own offboard-loss failsafe may leave the vehicle in while it holds in the
    #: air (PX4 COM_OBL_RC_ACT: POSCTL by default, seen on PX4 SIH; Hold without RC).
    failsafe_modes: frozenset[str] = frozenset()

    # --- modes -------------------------------------------------------------------------
    def encode_custom_mode(self, mode: str) -> int:
        try:
            return self.custom_modes[mode]
        except KeyError:
            raise ValueError(f"{self.name}: unknown flight mode {mode!r}") from None

    def decode_custom_mode(self, custom_mode: int) -> str | None:
        """Mode name for a HEARTBEAT custom_mode, or None if this stack has no such mode."""
        for name, value in self.custom_modes.items():
            if value == custom_mode:
                return name
        return None

    def base_mode(self, mode: str, armed: bool) -> int:
        flags = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | self.mode_base_flags.get(mode, 0)
        if armed:
            flags |= MAV_MODE_FLAG_SAFETY_ARMED
        return flags

    def set_mode_params(self, mode: str) -> tuple[float, float, float]:
        """(param1, param2, param3) of MAV_CMD_DO_SET_MODE selecting `mode`."""
        raise NotImplementedError

    def mode_from_set_mode_params(self, param1: float, param2: float, param3: float) -> str | None:
        """Inverse of set_mode_params; None if the parameters name no mode of this stack."""
        raise NotImplementedError

    def legacy_set_mode_custom(self, mode: str) -> int:
        """custom_mode field of the legacy SET_MODE message for `mode`."""
        return self.encode_custom_mode(mode)

    # --- takeoff -------------------------------------------------------------------------
    def takeoff_command_params(
        self, altitude_rel_m: float | None, home_amsl_m: float
    ) -> tuple[float, float, float, float, float, float, float]:
        """The seven params of MAV_CMD_NAV_TAKEOFF for a climb to `altitude_rel_m` above home."""
        raise NotImplementedError

    def takeoff_altitude_rel_m(
        self, params: tuple[float, ...], home_amsl_m: float, default_rel_m: float
    ) -> float:
        """Target altitude above home that a received NAV_TAKEOFF asks for."""
        raise NotImplementedError

    # --- parameters ----------------------------------------------------------------------
    def encode_param_value(self, value: float, param_type: int) -> float:
        """The float that goes into PARAM_VALUE/PARAM_SET.param_value for `value`."""
        if param_type not in _INT_PARAM_TYPES:
            return float(value)
        if self.param_encoding == "c_cast":
            return float(int(value))
        raw = struct.pack(_INT_STRUCT[param_type], int(value))
        raw = raw.ljust(4, b"\x00")
        return struct.unpack("<f", raw)[0]

    def decode_param_value(self, wire_value: float, param_type: int) -> float | int:
        """Inverse of encode_param_value: the parameter's real value."""
        if param_type not in _INT_PARAM_TYPES:
            return float(wire_value)
        if self.param_encoding == "c_cast":
            return int(round(wire_value))
        raw = struct.pack("<f", wire_value)
        size = struct.calcsize(_INT_STRUCT[param_type])
        return struct.unpack(_INT_STRUCT[param_type], raw[:size])[0]


def _px4_mode(main: int, sub: int = 0) -> int:
    """PX4 packs custom_mode as {uint16 reserved; uint8 main_mode; uint8 sub_mode}."""
    return (main << 16) | (sub << 24)


PX4_MAIN_MANUAL = 1
PX4_MAIN_ALTCTL = 2
PX4_MAIN_POSCTL = 3
PX4_MAIN_AUTO = 4
PX4_MAIN_ACRO = 5
PX4_MAIN_OFFBOARD = 6
PX4_MAIN_STABILIZED = 7
PX4_AUTO_READY = 1
PX4_AUTO_TAKEOFF = 2
PX4_AUTO_LOITER = 3
PX4_AUTO_MISSION = 4
PX4_AUTO_RTL = 5
PX4_AUTO_LAND = 6


class Px4Profile(AutopilotProfile):
    def set_mode_params(self, mode: str) -> tuple[float, float, float]:
        custom = self.encode_custom_mode(mode)
        return (float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float((custom >> 16) & 0xFF), float((custom >> 24) & 0xFF))

    def mode_from_set_mode_params(self, param1: float, param2: float, param3: float) -> str | None:
        if not int(param1) & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        main, sub = int(param2), int(param3)
        found = self.decode_custom_mode(_px4_mode(main, sub))
        if found is None and main != PX4_MAIN_AUTO:
            found = self.decode_custom_mode(_px4_mode(main, 0))
        return found

    def takeoff_command_params(self, altitude_rel_m, home_amsl_m):
        nan = float("nan")
        alt_amsl = nan if altitude_rel_m is None else home_amsl_m + altitude_rel_m
        return (nan, 0.0, 0.0, nan, nan, nan, alt_amsl)

    def takeoff_altitude_rel_m(self, params, home_amsl_m, default_rel_m):
        alt = params[6]
        if alt != alt:  # NaN: use MIS_TAKEOFF_ALT, as PX4 does
            return default_rel_m
        return alt - home_amsl_m


class ArduPilotProfile(AutopilotProfile):
    def set_mode_params(self, mode: str) -> tuple[float, float, float]:
        return (float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(self.encode_custom_mode(mode)), 0.0)

    def mode_from_set_mode_params(self, param1: float, param2: float, param3: float) -> str | None:
        if not int(param1) & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        return self.decode_custom_mode(int(param2))

    def takeoff_command_params(self, altitude_rel_m, home_amsl_m):
        alt = 0.0 if altitude_rel_m is None else altitude_rel_m
        return (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, alt)

    def takeoff_altitude_rel_m(self, params, home_amsl_m, default_rel_m):
        alt = params[6]
        return default_rel_m if alt != alt or alt <= 0.0 else alt


_AUTO = MAV_MODE_FLAG_AUTO_ENABLED | MAV_MODE_FLAG_GUIDED_ENABLED | MAV_MODE_FLAG_STABILIZE_ENABLED
_GUIDED = MAV_MODE_FLAG_GUIDED_ENABLED | MAV_MODE_FLAG_STABILIZE_ENABLED
_MANUAL = MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | MAV_MODE_FLAG_STABILIZE_ENABLED

PX4 = Px4Profile(
    name="px4",
    mav_autopilot=MAV_AUTOPILOT_PX4,
    custom_modes=MappingProxyType(
        {
            "MANUAL": _px4_mode(PX4_MAIN_MANUAL),
            "ALTCTL": _px4_mode(PX4_MAIN_ALTCTL),
            "POSCTL": _px4_mode(PX4_MAIN_POSCTL),
            "ACRO": _px4_mode(PX4_MAIN_ACRO),
            "STABILIZED": _px4_mode(PX4_MAIN_STABILIZED),
            "OFFBOARD": _px4_mode(PX4_MAIN_OFFBOARD),
            "AUTO.READY": _px4_mode(PX4_MAIN_AUTO, PX4_AUTO_READY),
            "AUTO.TAKEOFF": _px4_mode(PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF),
            "AUTO.LOITER": _px4_mode(PX4_MAIN_AUTO, PX4_AUTO_LOITER),
            "AUTO.MISSION": _px4_mode(PX4_MAIN_AUTO, PX4_AUTO_MISSION),
            "AUTO.RTL": _px4_mode(PX4_MAIN_AUTO, PX4_AUTO_RTL),
            "AUTO.LAND": _px4_mode(PX4_MAIN_AUTO, PX4_AUTO_LAND),
        }
    ),
    offboard_mode="OFFBOARD",
    hold_mode="AUTO.LOITER",
    land_mode="AUTO.LAND",
    rtl_mode="AUTO.RTL",
    takeoff_mode="AUTO.TAKEOFF",
    takeoff_in_offboard_mode=False,
    offboard_needs_stream=True,
    failsafe_modes=frozenset({"POSCTL", "ALTCTL", "AUTO.LOITER"}),
    param_encoding="bytewise",
    params=ParamNames(
        takeoff_alt_m="MIS_TAKEOFF_ALT",
        offboard_loss_timeout_s="COM_OF_LOSS_T",
        offboard_loss_action="COM_OBL_RC_ACT",
        guided_timeout_s=None,
        max_speed_xy="MPC_XY_VEL_MAX",
        max_speed_up="MPC_Z_VEL_MAX_UP",
        max_speed_down="MPC_Z_VEL_MAX_DN",
        system_id="MAV_SYS_ID",
        disarm_after_land_s="COM_DISARM_LAND",
        speed_unit_scale=1.0,
    ),
    startup=StartupTimings(typical_ready_s=6.0, startup_window_s=60.0),
    velocity_response=VelocityResponse(tau_xy_s=0.70, dead_time_xy_s=0.08, tau_z_s=0.25, dead_time_z_s=0.08),
    mode_base_flags=MappingProxyType(
        {
            "MANUAL": _MANUAL,
            "ALTCTL": _MANUAL,
            "POSCTL": _MANUAL | MAV_MODE_FLAG_GUIDED_ENABLED,
            "STABILIZED": _MANUAL,
            "ACRO": MAV_MODE_FLAG_MANUAL_INPUT_ENABLED,
            "OFFBOARD": _AUTO,
            "AUTO.READY": _AUTO,
            "AUTO.TAKEOFF": _AUTO,
            "AUTO.LOITER": _AUTO,
            "AUTO.MISSION": _AUTO,
            "AUTO.RTL": _AUTO,
            "AUTO.LAND": _AUTO,
        }
    ),
)

#: PX4 COM_OBL_RC_ACT values (offboard loss action).
PX4_OFFBOARD_LOSS_ACTIONS = MappingProxyType(
    {0: "POSCTL", 1: "ALTCTL", 2: "MANUAL", 3: "AUTO.RTL", 4: "AUTO.LAND", 5: "AUTO.LOITER"}
)

ARDUPILOT = ArduPilotProfile(
    name="ardupilot",
    mav_autopilot=MAV_AUTOPILOT_ARDUPILOTMEGA,
    custom_modes=MappingProxyType(
        {
            "STABILIZE": 0,
            "ACRO": 1,
            "ALT_HOLD": 2,
            "AUTO": 3,
            "GUIDED": 4,
            "LOITER": 5,
            "RTL": 6,
            "CIRCLE": 7,
            "LAND": 9,
            "POSHOLD": 16,
            "BRAKE": 17,
            "SMART_RTL": 21,
        }
    ),
    offboard_mode="GUIDED",
    hold_mode="BRAKE",
    land_mode="LAND",
    rtl_mode="RTL",
    takeoff_mode="GUIDED",
    takeoff_in_offboard_mode=True,
    offboard_needs_stream=False,
    failsafe_modes=frozenset({"BRAKE", "LOITER"}),
    param_encoding="c_cast",
    params=ParamNames(
        takeoff_alt_m=None,
        offboard_loss_timeout_s=None,
        offboard_loss_action=None,
        guided_timeout_s="GUID_TIMEOUT",
        max_speed_xy="WPNAV_SPEED",
        max_speed_up="WPNAV_SPEED_UP",
        max_speed_down="WPNAV_SPEED_DN",
        system_id="MAV_SYSID",  # SYSID_THISMAV before ArduPilot 4.7
        disarm_after_land_s="DISARM_DELAY",
        speed_unit_scale=0.01,
    ),
    startup=StartupTimings(typical_ready_s=42.0, startup_window_s=120.0, early_mode_revert_s=3.0),
    velocity_response=VelocityResponse(tau_xy_s=0.50, dead_time_xy_s=0.38, tau_z_s=0.25, dead_time_z_s=0.38,
                                       command_accel_m_s2=1.5),
    estimator_report="EKF_STATUS_REPORT",
    extra_streams_hz=MappingProxyType({"EKF_STATUS_REPORT": 2.0}),
    data_stream_groups=MappingProxyType(
        {
            "SYS_STATUS": 2,  # MAV_DATA_STREAM_EXTENDED_STATUS
            "GPS_RAW_INT": 2,
            "EXTENDED_SYS_STATE": 2,
            "GLOBAL_POSITION_INT": 6,  # MAV_DATA_STREAM_POSITION
            "LOCAL_POSITION_NED": 6,
            "ATTITUDE": 10,  # MAV_DATA_STREAM_EXTRA1
            "EKF_STATUS_REPORT": 12,  # MAV_DATA_STREAM_EXTRA3
        }
    ),
    mode_base_flags=MappingProxyType(
        {
            "STABILIZE": _MANUAL,
            "ACRO": MAV_MODE_FLAG_MANUAL_INPUT_ENABLED,
            "ALT_HOLD": _MANUAL,
            "AUTO": _AUTO,
            "GUIDED": _GUIDED,
            "LOITER": _GUIDED,
            "RTL": _AUTO,
            "CIRCLE": _AUTO,
            "LAND": _AUTO,
            "POSHOLD": _MANUAL,
            "BRAKE": _GUIDED,
            "SMART_RTL": _AUTO,
        }
    ),
)

PROFILES: Mapping[str, AutopilotProfile] = MappingProxyType({"px4": PX4, "ardupilot": ARDUPILOT})
_BY_AUTOPILOT = {p.mav_autopilot: p for p in PROFILES.values()}


def profile_named(name: str) -> AutopilotProfile:
    try:
        return PROFILES[name]
    except KeyError:
        raise ValueError(f"unknown autopilot profile {name!r}; expected one of {sorted(PROFILES)}") from None


def profile_for_autopilot(mav_autopilot: int) -> AutopilotProfile | None:
    """Profile matching a HEARTBEAT.autopilot value (for --profile auto), or None."""
    return _BY_AUTOPILOT.get(mav_autopilot)
