"""An honest multirotor model in the world NED frame (metres, z down).

Why this shape: the agent is tuned against this model, so it must respond the
way a PX4/ArduPilot multirotor responds where a companion computer can see the
difference: the velocity loop's time constants, acceleration/jerk/speed limits,
tilt that follows acceleration, ground contact and a landed detector with a
delay, the autonomous behaviours (takeoff, land, hold, return) and a battery
that drains. The autopilot's mode logic (sitl_mock.autopilot) decides *which*
guidance is active; this module only flies it.

Pure: no I/O, no clock, no asyncio. Time advances only through ``step(dt_s)``.
Deterministic for a given seed (numpy Generator, only drawn from when noise or
gusts are enabled). Scalar ``math`` on slotted attributes, because for one
vehicle a handful of floats is far faster than tiny numpy arrays.

Equations and default numbers: docs/sitl_vehicle_model.md.
"""

from __future__ import annotations

import bisect
import collections
import math
from dataclasses import dataclass, fields, replace
from enum import Enum, IntEnum
from typing import Literal, Sequence

import numpy as np

GRAVITY_M_S2 = 9.80665
#: Strongest wind (mean per axis, and gust standard deviation) the model takes: a hurricane. A
#: 1000 m/s wind blew the vehicle past GPS_RAW_INT.vel's uint16 cm/s (655 m/s): unencodable.
MAX_WIND_M_S = 50.0
#: A position target must be this far above the ground to make a landed vehicle take off.
LIFTOFF_TARGET_HEIGHT_M = 0.5
_TWO_PI = 2.0 * math.pi


class Guidance(str, Enum):
    """Which behaviour the vehicle is flying (set by the autopilot's mode logic)."""

    IDLE = "idle"  # nothing commanded: sits on the ground (armed: motors idle); in the air: holds
    VELOCITY = "velocity"
    ACCEL = "accel"
    POSITION = "position"
    TAKEOFF = "takeoff"
    LAND = "land"
    HOLD = "hold"
    RETURN = "return"


class LandedState(IntEnum):
    """MAV_LANDED_STATE values, for EXTENDED_SYS_STATE."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class ReturnPhase(str, Enum):
    NONE = "none"
    CLIMB = "climb"
    CRUISE = "cruise"
    LAND = "land"


# Resting LiPo cell voltage against state of charge (typical discharge curve).
_OCV_SOC = (0.0, 0.05, 0.10, 0.20, 0.30, 0.50, 0.70, 0.80, 0.90, 1.0)
_OCV_CELL_V = (3.30, 3.50, 3.60, 3.68, 3.73, 3.80, 3.90, 3.98, 4.08, 4.20)


def cell_open_circuit_voltage_v(remaining: float) -> float:
    """Resting cell voltage at a state of charge in [0, 1] (piecewise linear)."""
    soc = min(1.0, max(0.0, remaining))
    i = bisect.bisect_right(_OCV_SOC, soc)
    if i >= len(_OCV_SOC):
        return _OCV_CELL_V[-1]
    s0, s1 = _OCV_SOC[i - 1], _OCV_SOC[i]
    v0, v1 = _OCV_CELL_V[i - 1], _OCV_CELL_V[i]
    return v0 + (v1 - v0) * (soc - s0) / (s1 - s0)


@dataclass(frozen=True, slots=True)
class VehicleParams:
    """Every number of the model, with units. Defaults follow PX4 multicopter defaults."""

    # Velocity loop (first order, like PX4's tuned MPC velocity loop).
    tau_xy_s: float = 0.5
    tau_z_s: float = 0.25
    max_accel_xy_m_s2: float = 5.0  # PX4 MPC_ACC_HOR_MAX
    max_accel_z_m_s2: float = 3.0  # PX4 MPC_ACC_UP_MAX / MPC_ACC_DOWN_MAX
    max_jerk_m_s3: float = 20.0
    max_speed_xy_m_s: float = 12.0  # PX4 MPC_XY_VEL_MAX
    max_speed_up_m_s: float = 3.0  # PX4 MPC_Z_VEL_MAX_UP
    max_speed_down_m_s: float = 1.5  # PX4 MPC_Z_VEL_MAX_DN
    # Attitude (a read-out of the acceleration with a short lag) and yaw.
    attitude_tau_s: float = 0.1
    max_yaw_rate_rad_s: float = math.radians(90.0)
    yaw_gain_1_s: float = 2.8  # PX4 MC_YAW_P
    # Position loop (P on top of the velocity loop, like PX4 MPC_XY_P / MPC_Z_P).
    pos_gain_xy_1_s: float = 0.95
    pos_gain_z_1_s: float = 1.0
    brake_accel_fraction: float = 0.5  # position targets: approach speed <= sqrt(2 * f * a_max * d)
    hold_brake_speed_m_s: float = 0.2  # hold: latch the position once slower than this
    # Takeoff / land / return.
    takeoff_speed_m_s: float = 1.5  # PX4 MPC_TKO_SPEED
    takeoff_accept_m: float = 0.3  # takeoff_complete once this close to the takeoff altitude
    liftoff_speed_m_s: float = 0.1  # an armed vehicle on the ground leaves it only for a climb faster than this
    land_speed_m_s: float = 0.7  # PX4 MPC_LAND_SPEED
    land_slow_height_m: float = 5.0  # below this height descend at land_speed (PX4 MPC_LAND_ALT2)
    return_accept_radius_m: float = 1.0  # return: start landing once this close to home (horizontally)
    return_climb_accept_m: float = 0.3
    # Landed detector (PX4 land detector: low speeds on ground contact for a while).
    land_detect_speed_z_m_s: float = 0.25
    land_detect_speed_xy_m_s: float = 1.5
    land_detect_time_s: float = 1.0
    liftoff_detect_time_s: float = 0.1
    # Battery.
    battery_cells: int = 4
    battery_capacity_mah: float = 5000.0
    battery_internal_resistance_ohm: float = 0.03
    hover_current_a: float = 15.0  # current at 1 g of thrust; scales with (thrust/g)^1.5
    idle_current_a: float = 2.0  # armed on the ground, props at idle
    avionics_current_a: float = 0.3  # always drawn
    # Position/velocity estimate errors (0 = off). A first-order Gauss-Markov error
    # like an EKF output under GPS: smooth wander, not white jumps.
    gps_noise_std_xy_m: float = 0.0
    gps_noise_std_z_m: float = 0.0
    gps_noise_tau_s: float = 2.0
    vel_noise_std_m_s: float = 0.0
    gps_update_hz: float = 10.0
    # Wind (0 = off): mean + first-order gusts, acting through linear drag; the
    # velocity loop's integrator (a disturbance observer) removes it with wind_comp_tau_s.
    wind_mean_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    wind_gust_std_m_s: float = 0.0
    wind_gust_tau_s: float = 2.0
    wind_update_hz: float = 20.0
    drag_1_s: float = 0.3
    wind_comp_tau_s: float = 1.0
    # How a companion's velocity setpoint reaches the velocity loop (the stack's own path, fitted
    # per profile to the real SITL binaries: sitl_mock.params.VELOCITY_RESPONSE_PARAMS):
    #  * a dead time (the stack's processing and telemetry path);
    #  * ArduCopter's input shaping: a kinematic target that approaches the setpoint with a
    #    square-root law, accelerations at most shaping_accel and changing at most shaping_jerk
    #    (0: no shaping), tracked with its acceleration as feed-forward;
    #  * a slow share (PX4 SIH, horizontal): that share of a step arrives only through a slow
    #    lag (its velocity integrator working against the simulated drag).
    velocity_dead_time_s: float = 0.0
    shaping_jerk_xy_m_s3: float = 0.0
    shaping_accel_xy_m_s2: float = 0.0
    shaping_jerk_z_m_s3: float = 0.0
    shaping_accel_z_m_s2: float = 0.0
    shaping_gain_xy_1_s: float = 0.0  # velocity error -> acceleration near zero; 0: jerk / accel
    shaping_gain_z_1_s: float = 0.0
    #: Vertical loop damping: 0 first order (tau_z_s); > 0 second order with wn = 1 / tau_z_s and
    #: this damping ratio (ArduCopter's climb-rate loop overshoots ~11 % on a 0.5 m/s step).
    z_loop_zeta: float = 0.0
    slow_share: float = 0.0
    slow_tau_s: float = 8.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "wind_mean_ned_m_s":
                if len(value) != 3 or not all(abs(float(v)) <= MAX_WIND_M_S for v in value):  # NaN fails
                    raise ValueError(f"VehicleParams.{f.name} must be 3 numbers within +-{MAX_WIND_M_S:g} m/s, "
                                     f"got {value!r}")
                continue
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"VehicleParams.{f.name} must be a finite number, got {value!r}")
            if value < 0:
                raise ValueError(f"VehicleParams.{f.name} must be >= 0, got {value!r}")
        for name in (
            "tau_xy_s", "tau_z_s", "max_accel_xy_m_s2", "max_accel_z_m_s2", "max_jerk_m_s3",
            "attitude_tau_s", "takeoff_speed_m_s", "land_speed_m_s", "battery_capacity_mah",
            "gps_noise_tau_s", "gps_update_hz", "wind_gust_tau_s", "wind_update_hz",
            "wind_comp_tau_s", "battery_cells", "slow_tau_s",
        ):  # fmt: skip
            if getattr(self, name) <= 0:
                raise ValueError(f"VehicleParams.{name} must be > 0, got {getattr(self, name)!r}")
        if self.wind_gust_std_m_s > MAX_WIND_M_S:
            raise ValueError(f"VehicleParams.wind_gust_std_m_s must be <= {MAX_WIND_M_S:g}, got {self.wind_gust_std_m_s!r}")
        if self.max_accel_z_m_s2 >= GRAVITY_M_S2:
            raise ValueError("VehicleParams.max_accel_z_m_s2 must be < g (a multirotor cannot push down)")
        if self.slow_share >= 1.0:
            raise ValueError("VehicleParams.slow_share must be < 1")
        for jerk, accel in (("shaping_jerk_xy_m_s3", "shaping_accel_xy_m_s2"),
                            ("shaping_jerk_z_m_s3", "shaping_accel_z_m_s2")):
            if (getattr(self, jerk) > 0) != (getattr(self, accel) > 0):
                raise ValueError(f"VehicleParams.{jerk} and {accel} are set together (or both 0)")


def _sqrt_controller(error: float, gain: float, second_order_limit: float) -> float:
    """ArduPilot's sqrt_controller: proportional near zero, a square root further out, so the
    approach decelerates at the limit instead of overshooting."""
    if second_order_limit <= 0.0:
        return gain * error
    linear = second_order_limit / (gain * gain)
    if error > linear:
        return math.sqrt(2.0 * second_order_limit * (error - 0.5 * linear))
    if error < -linear:
        return -math.sqrt(2.0 * second_order_limit * (-error - 0.5 * linear))
    return gain * error


def _shape_axis2(dt: float, target: tuple[float, float], vel: tuple[float, float], acc: tuple[float, float],
                 accel_max: float, jerk_max: float, gain: float = 0.0) -> tuple[float, float, float, float]:
    """One step of 2D velocity shaping: (vn, ve, an, ae) of the kinematic target."""
    en, ee = target[0] - vel[0], target[1] - vel[1]
    err = math.hypot(en, ee)
    gain = gain or jerk_max / accel_max
    want = min(accel_max, _sqrt_controller(err, gain, jerk_max))
    dn, de = (en / err * want, ee / err * want) if err > 1e-12 else (0.0, 0.0)
    jn, je = dn - acc[0], de - acc[1]
    j = math.hypot(jn, je)
    if j > jerk_max * dt:
        s = jerk_max * dt / j
        jn, je = jn * s, je * s
    an, ae = acc[0] + jn, acc[1] + je
    return vel[0] + an * dt, vel[1] + ae * dt, an, ae


def _shape_axis1(dt: float, target: float, vel: float, acc: float, accel_max: float,
                 jerk_max: float, gain: float = 0.0) -> tuple[tuple[float], tuple[float]]:
    """One step of 1D velocity shaping: ((v,), (a,)) of the kinematic target."""
    want = max(-accel_max, min(accel_max, _sqrt_controller(target - vel, gain or jerk_max / accel_max, jerk_max)))
    step = max(-jerk_max * dt, min(jerk_max * dt, want - acc))
    a = acc + step
    return (vel + a * dt,), (a,)


@dataclass(frozen=True, slots=True)
class VehicleEstimate:
    """What the autopilot believes and reports: truth plus estimate error (noise, glitch).

    Vectors are NED tuples. Rates are body rates (MAVLink ATTITUDE rollspeed...).
    """

    time_s: float
    pos_ned_m: tuple[float, float, float]
    vel_ned_m_s: tuple[float, float, float]
    accel_ned_m_s2: tuple[float, float, float]
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    rollspeed_rad_s: float
    pitchspeed_rad_s: float
    yawspeed_rad_s: float
    gps_glitch_active: bool

    def quaternion_wxyz(self) -> tuple[float, float, float, float]:
        """Attitude as a unit quaternion (w, x, y, z), ZYX Euler convention like MAVLink."""
        cr, sr = math.cos(self.roll_rad * 0.5), math.sin(self.roll_rad * 0.5)
        cp, sp = math.cos(self.pitch_rad * 0.5), math.sin(self.pitch_rad * 0.5)
        cy, sy = math.cos(self.yaw_rad * 0.5), math.sin(self.yaw_rad * 0.5)
        return (
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        )


@dataclass(frozen=True, slots=True)
class _Fault:
    kind: str  # "gps_glitch" | "battery_drop" | "battery_fast_drain"
    start_s: float
    end_s: float
    vec: tuple[float, float, float] = (0.0, 0.0, 0.0)
    value: float = 0.0


def _wrap_pi(angle_rad: float) -> float:
    return (angle_rad + math.pi) % _TWO_PI - math.pi


def _finite(*values: float) -> bool:
    try:
        return all(math.isfinite(v) for v in values)
    except TypeError:
        return False


def _vec3(v: Sequence[float] | np.ndarray | None) -> tuple[float, float, float] | None:
    """A finite 3-vector as floats, or None if it is not one."""
    if v is None:
        return None
    try:
        if len(v) != 3:
            return None
        a, b, c = float(v[0]), float(v[1]), float(v[2])
    except (TypeError, ValueError):
        return None
    if not (math.isfinite(a) and math.isfinite(b) and math.isfinite(c)):
        return None
    return a, b, c


class Vehicle:
    """One multirotor. Commands select a guidance; ``step(dt_s)`` integrates.

    Commands return True when applied and False when ignored (disarmed, or a
    non-finite argument), and never raise on bad numbers, so the autopilot can
    turn the result into a COMMAND_ACK without pre-checking everything.
    """

    __slots__ = (
        "_p", "_seed", "_rng", "_t", "_ground_z",
        "_pn", "_pe", "_pd", "_vn", "_ve", "_vd", "_an", "_ae", "_ad",
        "_cn", "_ce", "_cd",  # velocity-loop output (jerk-limited), excludes wind
        "_roll", "_pitch", "_yaw", "_roll_rate", "_pitch_rate", "_yaw_rate",
        "_p_rate", "_q_rate", "_r_rate",
        "_armed", "_on_ground", "_landed", "_land_timer", "_air_timer", "_touchdown_speed",
        "_guidance", "_yaw_sp", "_yaw_rate_sp",
        "_vsp", "_asp", "_psp", "_vff", "_vsp_queue", "_shaped", "_slow", "_zloop",
        "_hold_target", "_takeoff_target", "_takeoff_complete", "_land_xy",
        "_home", "_return_alt_z", "_return_phase",
        "_lim_xy", "_lim_up", "_lim_down",
        "_consumed_mah", "_current_a", "_batt_sag_v", "_drain_factor",
        "_faults", "_glitch", "_err_n", "_err_e", "_err_d", "_err_vn", "_err_ve", "_err_vd",
        "_gps_next_s", "_gps_prev_s", "_noise_prev", "_noise_next", "_wind_n", "_wind_e", "_wind_d", "_gust_n", "_gust_e", "_gust_d",
        "_wind_next_s", "_dhat_n", "_dhat_e", "_dhat_d", "_noise_on", "_wind_on",
    )  # fmt: skip

    def __init__(
        self,
        params: VehicleParams | None = None,
        start_pos_ned_m: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0),
        seed: int = 0,
        yaw_rad: float = 0.0,
        ground_z_m: float | None = None,
    ) -> None:
        """``ground_z_m``: NED down of the (flat) ground under this vehicle; default: the start point."""
        start = _vec3(start_pos_ned_m)
        if start is None:
            raise ValueError(f"start_pos_ned_m must be 3 finite numbers, got {start_pos_ned_m!r}")
        if not _finite(yaw_rad):
            raise ValueError(f"yaw_rad must be finite, got {yaw_rad!r}")
        self._p = params if params is not None else VehicleParams()
        self._seed = seed
        self._rng = np.random.default_rng(seed)
        self._t = 0.0
        self._ground_z = float(start[2] if ground_z_m is None else ground_z_m)
        if not math.isfinite(self._ground_z):
            raise ValueError(f"ground_z_m must be finite, got {ground_z_m!r}")
        self._pn, self._pe, self._pd = start[0], start[1], min(start[2], self._ground_z)
        self._vn = self._ve = self._vd = 0.0
        self._an = self._ae = self._ad = 0.0
        self._cn = self._ce = self._cd = 0.0
        self._roll = self._pitch = 0.0
        self._yaw = _wrap_pi(float(yaw_rad))
        self._roll_rate = self._pitch_rate = self._yaw_rate = 0.0
        self._p_rate = self._q_rate = self._r_rate = 0.0
        self._armed = False
        self._on_ground = self._pd >= self._ground_z
        self._landed = self._on_ground
        self._land_timer = 0.0
        self._air_timer = 0.0
        self._touchdown_speed = 0.0
        self._guidance = Guidance.IDLE
        self._yaw_sp: float | None = None
        self._yaw_rate_sp: float | None = None
        self._vsp = (0.0, 0.0, 0.0)
        self._asp = (0.0, 0.0, 0.0)
        self._psp = (0.0, 0.0, 0.0)
        self._vff = (0.0, 0.0, 0.0)
        #: Velocity setpoints on their way through the dead time: (acting time, velocity, accel).
        self._vsp_queue: collections.deque = collections.deque()
        #: The shaped kinematic target [vn, ve, vd, an, ae, ad] and the slow share's state.
        self._shaped: list[float] | None = None
        self._slow: list[float] | None = None
        self._zloop = 0.0  # second-order vertical loop's acceleration state (z_loop_zeta > 0)
        self._hold_target: tuple[float, float, float] | None = None
        self._takeoff_target = (0.0, 0.0, 0.0)
        self._takeoff_complete = False
        self._land_xy = (0.0, 0.0)
        self._home = (0.0, 0.0, 0.0)
        self._return_alt_z = 0.0
        self._return_phase = ReturnPhase.NONE
        self._lim_xy = self._p.max_speed_xy_m_s
        self._lim_up = self._p.max_speed_up_m_s
        self._lim_down = self._p.max_speed_down_m_s
        self._consumed_mah = 0.0
        self._current_a = self._p.avionics_current_a
        self._batt_sag_v = 0.0
        self._drain_factor = 1.0
        self._faults: list[_Fault] = []
        self._glitch = (0.0, 0.0, 0.0)
        self._err_n = self._err_e = self._err_d = 0.0
        self._err_vn = self._err_ve = self._err_vd = 0.0
        self._gps_next_s = 0.0
        self._gps_prev_s = 0.0
        self._noise_prev = (0.0,) * 6
        self._noise_next = (0.0,) * 6
        self._wind_n, self._wind_e, self._wind_d = self._p.wind_mean_ned_m_s
        self._gust_n = self._gust_e = self._gust_d = 0.0
        self._wind_next_s = 0.0
        self._dhat_n = self._dhat_e = self._dhat_d = 0.0
        self._refresh_switches()

    # ------------------------------------------------------------------ params
    def _refresh_switches(self) -> None:
        p = self._p
        self._noise_on = p.gps_noise_std_xy_m > 0 or p.gps_noise_std_z_m > 0 or p.vel_noise_std_m_s > 0
        self._wind_on = p.wind_gust_std_m_s > 0 or any(w != 0.0 for w in p.wind_mean_ned_m_s)
        if not self._wind_on:
            self._wind_n = self._wind_e = self._wind_d = 0.0
        if not self._noise_on:
            self._err_n = self._err_e = self._err_d = 0.0
            self._err_vn = self._err_ve = self._err_vd = 0.0
            self._noise_prev = self._noise_next = (0.0,) * 6

    @property
    def params(self) -> VehicleParams:
        return self._p

    def set_params(self, params: VehicleParams) -> None:
        """Replace the model parameters (a parameter write on the autopilot). Runtime
        speed limits are reset to the new maxima, as PX4 does when MPC_*_VEL_MAX changes."""
        self._p = params
        self._lim_xy = params.max_speed_xy_m_s
        self._lim_up = params.max_speed_up_m_s
        self._lim_down = params.max_speed_down_m_s
        self._refresh_switches()

    def update_params(self, **changes: float) -> None:
        """``set_params(dataclasses.replace(params, **changes))``."""
        self.set_params(replace(self._p, **changes))

    def set_speed_limit_xy(self, speed_m_s: float) -> bool:
        """Horizontal speed limit for every guidance (DO_CHANGE_SPEED), clamped to the parameter maximum."""
        if not _finite(speed_m_s) or speed_m_s <= 0:
            return False
        self._lim_xy = min(float(speed_m_s), self._p.max_speed_xy_m_s)
        return True

    def set_speed_limit_up(self, speed_m_s: float) -> bool:
        if not _finite(speed_m_s) or speed_m_s <= 0:
            return False
        self._lim_up = min(float(speed_m_s), self._p.max_speed_up_m_s)
        return True

    def set_speed_limit_down(self, speed_m_s: float) -> bool:
        if not _finite(speed_m_s) or speed_m_s <= 0:
            return False
        self._lim_down = min(float(speed_m_s), self._p.max_speed_down_m_s)
        return True

    @property
    def speed_limit_xy_m_s(self) -> float:
        return self._lim_xy

    @property
    def speed_limit_up_m_s(self) -> float:
        return self._lim_up

    @property
    def speed_limit_down_m_s(self) -> float:
        return self._lim_down

    # ---------------------------------------------------------------- commands
    def set_armed(self, armed: bool) -> bool:
        """Arm or disarm. Disarming in the air cuts the motors: the vehicle falls."""
        armed = bool(armed)
        if armed == self._armed:
            return True
        self._armed = armed
        self._takeoff_complete = False
        self._return_phase = ReturnPhase.NONE
        self._cn = self._ce = self._cd = 0.0
        self._dhat_n = self._dhat_e = self._dhat_d = 0.0
        self._yaw_sp = None
        self._yaw_rate_sp = None
        self._hold_target = None
        if armed and not self._on_ground:
            self._guidance = Guidance.HOLD
            self._hold_target = None
        else:
            self._guidance = Guidance.IDLE
        return True

    def _set_yaw(self, yaw_rad: float | None, yaw_rate_rad_s: float | None) -> bool:
        if yaw_rad is not None and not _finite(yaw_rad):
            return False
        if yaw_rate_rad_s is not None and not _finite(yaw_rate_rad_s):
            return False
        self._yaw_sp = None if yaw_rad is None else _wrap_pi(float(yaw_rad))
        self._yaw_rate_sp = None if yaw_rate_rad_s is None else float(yaw_rate_rad_s)
        return True

    def command_velocity(
        self,
        vel_ned_m_s: Sequence[float] | np.ndarray,
        yaw_rad: float | None = None,
        yaw_rate_rad_s: float | None = None,
        accel_ff_ned_m_s2: Sequence[float] | np.ndarray | None = None,
    ) -> bool:
        """Velocity setpoint in NED (offboard / guided velocity control). Yaw: an angle,
        a rate (takes precedence) or neither (hold heading). Speed-limited in ``step``."""
        v = _vec3(vel_ned_m_s)
        a = (0.0, 0.0, 0.0) if accel_ff_ned_m_s2 is None else _vec3(accel_ff_ned_m_s2)
        if not self._armed or v is None or a is None:
            return False
        if not self._set_yaw(yaw_rad, yaw_rate_rad_s):
            return False
        if self._guidance is not Guidance.VELOCITY:
            # entering velocity control: the path starts from what the vehicle does now
            self._vsp_queue.clear()
            self._vsp = (self._vn, self._ve, self._vd)
            self._asp = (0.0, 0.0, 0.0)
            self._shaped = [self._vn, self._ve, self._vd, self._cn, self._ce, self._cd]
            self._slow = [self._vn, self._ve, self._vd]
        if self._p.velocity_dead_time_s > 0.0:
            self._vsp_queue.append((self._t + self._p.velocity_dead_time_s, v, a))
        else:
            self._vsp = v
            self._asp = a
        self._guidance = Guidance.VELOCITY
        return True

    def command_accel(
        self,
        accel_ned_m_s2: Sequence[float] | np.ndarray,
        yaw_rad: float | None = None,
        yaw_rate_rad_s: float | None = None,
    ) -> bool:
        """Acceleration setpoint in NED (still limited in speed, acceleration and jerk)."""
        a = _vec3(accel_ned_m_s2)
        if not self._armed or a is None or not self._set_yaw(yaw_rad, yaw_rate_rad_s):
            return False
        self._asp = a
        self._guidance = Guidance.ACCEL
        return True

    def command_position(
        self,
        pos_ned_m: Sequence[float] | np.ndarray,
        yaw_rad: float | None = None,
        vel_ff_ned_m_s: Sequence[float] | np.ndarray | None = None,
        yaw_rate_rad_s: float | None = None,
    ) -> bool:
        """Go to / hold a NED position (P-loop on the velocity loop, speed-limited).
        The loop closes on the *estimated* position, as on a real vehicle."""
        pos = _vec3(pos_ned_m)
        vff = (0.0, 0.0, 0.0) if vel_ff_ned_m_s is None else _vec3(vel_ff_ned_m_s)
        if not self._armed or pos is None or vff is None or not self._set_yaw(yaw_rad, yaw_rate_rad_s):
            return False
        self._psp = pos
        self._vff = vff
        self._guidance = Guidance.POSITION
        return True

    def command_takeoff(self, altitude_m: float, yaw_rad: float | None = None) -> bool:
        """Climb to ``altitude_m`` above this vehicle's ground level, holding xy."""
        if not self._armed or not _finite(altitude_m) or altitude_m <= 0 or not self._set_yaw(yaw_rad, None):
            return False
        en, ee, _ = self._est_pos()
        self._takeoff_target = (en, ee, self._ground_z - float(altitude_m))
        self._takeoff_complete = False
        self._guidance = Guidance.TAKEOFF
        return True

    def command_land(self) -> bool:
        """Descend where it is (fast above land_slow_height_m, then land_speed) and stay down."""
        if not self._armed:
            return False
        en, ee, _ = self._est_pos()
        self._land_xy = (en, ee)
        self._yaw_sp = None
        self._yaw_rate_sp = None
        self._guidance = Guidance.LAND
        return True

    def command_hold(self) -> bool:
        """Brake to a stop, then hold the position where it stopped (PX4 Hold / AP BRAKE+LOITER)."""
        if not self._armed:
            return False
        self._hold_target = None
        self._yaw_sp = None
        self._yaw_rate_sp = None
        self._guidance = Guidance.HOLD
        return True

    def command_return(self, home_pos_ned_m: Sequence[float] | np.ndarray, return_alt_m: float) -> bool:
        """Climb to ``return_alt_m`` above home (or keep a higher altitude), fly home, land."""
        home = _vec3(home_pos_ned_m)
        if not self._armed or home is None or not _finite(return_alt_m) or return_alt_m < 0:
            return False
        en, ee, ed = self._est_pos()
        self._home = home
        self._return_alt_z = min(ed, home[2] - float(return_alt_m))
        self._return_phase = ReturnPhase.CLIMB
        self._land_xy = (en, ee)
        self._yaw_sp = None
        self._yaw_rate_sp = None
        self._guidance = Guidance.RETURN
        return True

    # ------------------------------------------------------------------ faults
    def inject_gps_glitch(
        self, offset_ned_m: Sequence[float] | np.ndarray, duration_s: float, start_s: float | None = None
    ) -> None:
        """Offset the position *estimate* by ``offset_ned_m`` for ``duration_s`` from
        ``start_s`` (vehicle time; default now). Truth does not jump, but position-holding
        guidance then flies the vehicle by -offset, as a real vehicle would."""
        off = _vec3(offset_ned_m)
        if off is None or not _finite(duration_s) or duration_s <= 0:
            raise ValueError(f"bad GPS glitch: offset={offset_ned_m!r} duration_s={duration_s!r}")
        t0 = self._t if start_s is None else float(start_s)
        self._faults.append(_Fault("gps_glitch", t0, t0 + float(duration_s), vec=off))

    def inject_battery_failure(
        self,
        kind: Literal["drop", "fast_drain"] = "drop",
        *,
        remaining_drop: float = 0.3,
        voltage_sag_v: float = 1.0,
        drain_factor: float = 10.0,
        duration_s: float = math.inf,
        start_s: float | None = None,
    ) -> None:
        """A failing battery. "drop": at ``start_s`` the charge drops by ``remaining_drop``
        (fraction of capacity) and the voltage sags by ``voltage_sag_v`` for ``duration_s``
        (a failing cell). "fast_drain": charge is consumed ``drain_factor`` times faster
        than the measured current says, for ``duration_s`` (a degraded pack)."""
        t0 = self._t if start_s is None else float(start_s)
        if not _finite(t0) or math.isnan(duration_s) or duration_s <= 0:
            raise ValueError(f"bad battery failure timing: start_s={start_s!r} duration_s={duration_s!r}")
        if kind == "drop":
            if not (_finite(remaining_drop, voltage_sag_v) and 0 <= remaining_drop <= 1 and voltage_sag_v >= 0):
                raise ValueError(f"bad battery drop: remaining_drop={remaining_drop!r} voltage_sag_v={voltage_sag_v!r}")
            self._faults.append(
                _Fault("battery_drop", t0, t0 + duration_s, vec=(float(remaining_drop), 0.0, 0.0), value=voltage_sag_v)
            )
        elif kind == "fast_drain":
            if not _finite(drain_factor) or drain_factor < 1:
                raise ValueError(f"bad battery fast_drain: drain_factor={drain_factor!r} (must be >= 1)")
            self._faults.append(_Fault("battery_fast_drain", t0, t0 + duration_s, value=float(drain_factor)))
        else:
            raise ValueError(f"unknown battery failure kind {kind!r} (expected 'drop' or 'fast_drain')")

    def clear_faults(self) -> None:
        self._faults.clear()
        self._glitch = (0.0, 0.0, 0.0)
        self._batt_sag_v = 0.0
        self._drain_factor = 1.0

    def _update_faults(self) -> None:
        t = self._t
        gn = ge = gd = 0.0
        sag = 0.0
        drain = 1.0
        keep: list[_Fault] = []
        for f in self._faults:
            if t < f.start_s:
                keep.append(f)
                continue
            if f.kind == "battery_drop" and f.vec[0] > 0.0:
                # One-off charge loss at the start, then only the sag persists.
                self._consumed_mah += f.vec[0] * self._p.battery_capacity_mah
                f = replace(f, vec=(0.0, 0.0, 0.0))
            if t >= f.end_s:
                continue
            keep.append(f)
            if f.kind == "gps_glitch":
                gn += f.vec[0]
                ge += f.vec[1]
                gd += f.vec[2]
            elif f.kind == "battery_drop":
                sag += f.value
            else:
                drain *= f.value
        self._faults = keep
        self._glitch = (gn, ge, gd)
        self._batt_sag_v = sag
        self._drain_factor = drain

    # ------------------------------------------------------------------- noise
    def _update_noise(self) -> None:
        """Next sample of the estimate error (Gauss-Markov position error, white velocity
        error) at gps_update_hz; ``_apply_noise`` interpolates between samples, so the
        reported estimate is continuous like an EKF output rather than stepping at 10 Hz."""
        p = self._p
        dt = 1.0 / p.gps_update_hz
        phi = math.exp(-dt / p.gps_noise_tau_s)
        k = math.sqrt(max(0.0, 1.0 - phi * phi))
        w = self._rng.standard_normal(6)
        n = self._noise_next
        self._noise_prev = n
        self._noise_next = (
            phi * n[0] + k * p.gps_noise_std_xy_m * float(w[0]),
            phi * n[1] + k * p.gps_noise_std_xy_m * float(w[1]),
            phi * n[2] + k * p.gps_noise_std_z_m * float(w[2]),
            p.vel_noise_std_m_s * float(w[3]),
            p.vel_noise_std_m_s * float(w[4]),
            p.vel_noise_std_m_s * float(w[5]),
        )
        self._gps_prev_s = self._gps_next_s
        self._gps_next_s += dt

    def _apply_noise(self) -> None:
        f = (self._t - self._gps_prev_s) * self._p.gps_update_hz
        f = 0.0 if f < 0.0 else (1.0 if f > 1.0 else f)
        a, b = self._noise_prev, self._noise_next
        self._err_n = a[0] + (b[0] - a[0]) * f
        self._err_e = a[1] + (b[1] - a[1]) * f
        self._err_d = a[2] + (b[2] - a[2]) * f
        self._err_vn = a[3] + (b[3] - a[3]) * f
        self._err_ve = a[4] + (b[4] - a[4]) * f
        self._err_vd = a[5] + (b[5] - a[5]) * f

    def _update_wind(self) -> None:
        p = self._p
        dt = 1.0 / p.wind_update_hz
        if p.wind_gust_std_m_s > 0:
            phi = math.exp(-dt / p.wind_gust_tau_s)
            k = math.sqrt(max(0.0, 1.0 - phi * phi)) * p.wind_gust_std_m_s
            w = self._rng.standard_normal(3)
            self._gust_n = phi * self._gust_n + k * float(w[0])
            self._gust_e = phi * self._gust_e + k * float(w[1])
            self._gust_d = phi * self._gust_d + k * float(w[2]) * 0.3
        m = p.wind_mean_ned_m_s
        self._wind_n = m[0] + self._gust_n
        self._wind_e = m[1] + self._gust_e
        self._wind_d = m[2] + self._gust_d
        self._wind_next_s += dt

    def _est_pos(self) -> tuple[float, float, float]:
        g = self._glitch
        return self._pn + self._err_n + g[0], self._pe + self._err_e + g[1], self._pd + self._err_d + g[2]

    # -------------------------------------------------------------------- step
    def step(self, dt_s: float) -> None:
        """Advance the model by ``dt_s`` (fixed step, ~0.004-0.01 s)."""
        if not dt_s > 0.0 or not math.isfinite(dt_s):
            raise ValueError(f"dt_s must be a positive finite number, got {dt_s!r}")
        p = self._p
        self._t += dt_s
        if self._faults:
            self._update_faults()
        if self._noise_on:
            while self._t >= self._gps_next_s:
                self._update_noise()
            self._apply_noise()
        if self._wind_on and self._t >= self._wind_next_s:
            self._update_wind()

        if self._armed:
            vn_sp, ve_sp, vd_sp, ffn, ffe, ffd = self._guidance_setpoint(dt_s)
            on_ground = self._on_ground
            if on_ground and (vd_sp >= -p.liftoff_speed_m_s or not self._wants_liftoff()):
                # Sitting on the ground, motors at idle: nothing moves.
                self._cn = self._ce = self._cd = 0.0
                self._zloop = 0.0
                an = ae = ad = 0.0
                self._vn = self._ve = self._vd = 0.0
                self._dhat_n = self._dhat_e = self._dhat_d = 0.0
                thrust_g = 0.0
            else:
                an, ae, ad = self._velocity_loop(dt_s, vn_sp, ve_sp, vd_sp, ffn, ffe, ffd)
                if self._wind_on:
                    k = p.drag_1_s
                    dn, de, dd = k * self._wind_n, k * self._wind_e, k * self._wind_d
                    c = dt_s / (p.wind_comp_tau_s + dt_s)
                    self._dhat_n += (dn - self._dhat_n) * c
                    self._dhat_e += (de - self._dhat_e) * c
                    self._dhat_d += (dd - self._dhat_d) * c
                    an += dn - self._dhat_n
                    ae += de - self._dhat_e
                    ad += dd - self._dhat_d
                fd = ad - GRAVITY_M_S2
                thrust_g = math.sqrt(an * an + ae * ae + fd * fd) / GRAVITY_M_S2
                self._integrate(dt_s, an, ae, ad)
                an, ae, ad = self._an, self._ae, self._ad
        else:
            thrust_g = -1.0
            self._cn = self._ce = self._cd = 0.0
            if self._on_ground:
                self._vn = self._ve = self._vd = 0.0
                an = ae = ad = 0.0
            else:
                # Motors off: gravity and air drag relative to the wind.
                k = p.drag_1_s
                an = k * (self._wind_n - self._vn)
                ae = k * (self._wind_e - self._ve)
                ad = GRAVITY_M_S2 + k * (self._wind_d - self._vd)
                self._integrate(dt_s, an, ae, ad)
                an, ae, ad = self._an, self._ae, self._ad
        self._an, self._ae, self._ad = an, ae, ad

        self._attitude(dt_s, an, ae, ad)
        self._land_detector(dt_s)
        self._battery(dt_s, thrust_g)

    def _wants_liftoff(self) -> bool:
        """Only an explicit climb leaves the ground: hold/land/idle/return never do (PX4 and
        ArduPilot refuse to "hold" themselves into the air), so estimate noise on the ground
        cannot make a parked, armed vehicle hop."""
        g = self._guidance
        if g is Guidance.TAKEOFF or g is Guidance.VELOCITY or g is Guidance.ACCEL:
            return True
        if g is Guidance.POSITION:
            return self._psp[2] < self._ground_z - LIFTOFF_TARGET_HEIGHT_M
        return False

    def _guidance_setpoint(self, dt_s: float) -> tuple[float, float, float, float, float, float]:
        """Velocity setpoint (NED) and acceleration feed-forward of the active guidance."""
        p = self._p
        g = self._guidance
        if g is Guidance.VELOCITY:
            q = self._vsp_queue
            while q and q[0][0] <= self._t + 1e-12:
                _, self._vsp, self._asp = q.popleft()
            vn, ve, vd = self._limit_velocity(*self._vsp)
            an, ae, ad = self._asp
            if p.slow_share > 0.0:
                vn, ve, vd = self._slow_path(dt_s, vn, ve, vd)
            if p.shaping_jerk_xy_m_s3 > 0.0 or p.shaping_jerk_z_m_s3 > 0.0:
                return self._shape(dt_s, vn, ve, vd)
            return vn, ve, vd, an, ae, ad
        if g is Guidance.ACCEL:
            an, ae, ad = self._asp
            # Track the acceleration: the velocity setpoint leads the velocity by a * tau.
            vn = self._vn + an * p.tau_xy_s
            ve = self._ve + ae * p.tau_xy_s
            vd = self._vd + ad * p.tau_z_s
            return (*self._limit_velocity(vn, ve, vd), 0.0, 0.0, 0.0)
        en, ee, ed = self._est_pos()
        if g is Guidance.POSITION:
            return (*self._goto(self._psp, self._vff, en, ee, ed, self._lim_up), 0.0, 0.0, 0.0)
        if g is Guidance.TAKEOFF:
            tgt = self._takeoff_target
            if not self._takeoff_complete and abs(ed - tgt[2]) <= p.takeoff_accept_m:
                self._takeoff_complete = True
            up = min(self._lim_up, p.takeoff_speed_m_s)
            return (*self._goto(tgt, (0.0, 0.0, 0.0), en, ee, ed, up), 0.0, 0.0, 0.0)
        if g is Guidance.LAND:
            return (*self._land(en, ee, ed), 0.0, 0.0, 0.0)
        if g is Guidance.RETURN:
            return (*self._return(en, ee, ed), 0.0, 0.0, 0.0)
        # HOLD, and IDLE while armed (sits on the ground; in the air it holds).
        if self._hold_target is None:
            vh = math.hypot(self._vn, self._ve)
            if (vh <= p.hold_brake_speed_m_s and abs(self._vd) <= p.hold_brake_speed_m_s) or self._on_ground:
                self._hold_target = (en, ee, ed)
            else:
                return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
        return (*self._goto(self._hold_target, (0.0, 0.0, 0.0), en, ee, ed, self._lim_up), 0.0, 0.0, 0.0)

    def _slow_path(self, dt: float, vn: float, ve: float, vd: float) -> tuple[float, float, float]:
        """Horizontally, (1 - share) of the setpoint at once, the rest through a slow lag (PX4 SIH:
        its vertical answer has no such tail)."""
        p = self._p
        st = self._slow if self._slow is not None else [vn, ve, vd]
        c = dt / (p.slow_tau_s + dt)
        st[0] += c * (vn - st[0])
        st[1] += c * (ve - st[1])
        self._slow = st
        w = p.slow_share
        return (1 - w) * vn + w * st[0], (1 - w) * ve + w * st[1], vd

    def _shape(self, dt: float, vn: float, ve: float, vd: float) -> tuple[float, float, float, float, float, float]:
        """ArduCopter's velocity input shaping: the kinematic target moves toward the setpoint with
        a square-root law (accel at most A, changing at most J per second; horizontal as one
        vector, vertical on its own); the loop tracks the target with its acceleration as
        feed-forward."""
        p = self._p
        sh = self._shaped if self._shaped is not None else [vn, ve, vd, 0.0, 0.0, 0.0]
        if p.shaping_jerk_xy_m_s3 > 0.0:
            sh[0], sh[1], sh[3], sh[4] = _shape_axis2(
                dt, (vn, ve), (sh[0], sh[1]), (sh[3], sh[4]), p.shaping_accel_xy_m_s2, p.shaping_jerk_xy_m_s3,
                p.shaping_gain_xy_1_s)
        else:
            sh[0], sh[1], sh[3], sh[4] = vn, ve, 0.0, 0.0
        if p.shaping_jerk_z_m_s3 > 0.0:
            (sh[2],), (sh[5],) = _shape_axis1(dt, vd, sh[2], sh[5], p.shaping_accel_z_m_s2, p.shaping_jerk_z_m_s3,
                                              p.shaping_gain_z_1_s)
        else:
            sh[2], sh[5] = vd, 0.0
        self._shaped = sh
        # A second-order vertical loop tracks the shaped climb rate without its feed-forward: that
        # lag is what rings (ArduCopter's climb-rate overshoot).
        ffd = 0.0 if p.z_loop_zeta > 0.0 else sh[5]
        return sh[0], sh[1], sh[2], sh[3], sh[4], ffd

    def _limit_velocity(self, vn: float, ve: float, vd: float) -> tuple[float, float, float]:
        h = math.hypot(vn, ve)
        if h > self._lim_xy:
            s = self._lim_xy / h
            vn *= s
            ve *= s
        if vd < -self._lim_up:
            vd = -self._lim_up
        elif vd > self._lim_down:
            vd = self._lim_down
        return vn, ve, vd

    def _goto(
        self,
        tgt: tuple[float, float, float],
        vff: tuple[float, float, float],
        en: float,
        ee: float,
        ed: float,
        up_limit_m_s: float,
    ) -> tuple[float, float, float]:
        p = self._p
        dn, de, dd = tgt[0] - en, tgt[1] - ee, tgt[2] - ed
        vn = vff[0] + p.pos_gain_xy_1_s * dn
        ve = vff[1] + p.pos_gain_xy_1_s * de
        vd = vff[2] + p.pos_gain_z_1_s * dd
        lim_xy = self._lim_xy
        if vff[0] == 0.0 and vff[1] == 0.0:
            # Approach no faster than we can brake from (a P-loop alone overshoots from 12 m/s).
            lim_xy = min(lim_xy, math.sqrt(2.0 * p.brake_accel_fraction * p.max_accel_xy_m_s2 * math.hypot(dn, de)))
        h = math.hypot(vn, ve)
        if h > lim_xy:
            s = lim_xy / h
            vn *= s
            ve *= s
        lim_z = math.sqrt(2.0 * p.brake_accel_fraction * p.max_accel_z_m_s2 * abs(dd)) if vff[2] == 0.0 else math.inf
        up = min(up_limit_m_s, self._lim_up, lim_z)
        down = min(self._lim_down, lim_z)
        if vd < -up:
            vd = -up
        elif vd > down:
            vd = down
        return vn, ve, vd

    def _land(self, en: float, ee: float, ed: float) -> tuple[float, float, float]:
        p = self._p
        kx = p.pos_gain_xy_1_s
        vn, ve, _ = self._limit_velocity(kx * (self._land_xy[0] - en), kx * (self._land_xy[1] - ee), 0.0)
        height = self._ground_z - ed
        down = self._lim_down if height > p.land_slow_height_m else min(p.land_speed_m_s, self._lim_down)
        return vn, ve, down

    def _return(self, en: float, ee: float, ed: float) -> tuple[float, float, float]:
        p = self._p
        home = self._home
        if self._return_phase is ReturnPhase.CLIMB:
            if abs(ed - self._return_alt_z) <= p.return_climb_accept_m:
                self._return_phase = ReturnPhase.CRUISE
            else:
                return self._goto((self._land_xy[0], self._land_xy[1], self._return_alt_z), (0.0, 0.0, 0.0), en, ee, ed, self._lim_up)
        if self._return_phase is ReturnPhase.CRUISE:
            if math.hypot(home[0] - en, home[1] - ee) <= p.return_accept_radius_m and math.hypot(self._vn, self._ve) < 0.5:
                self._return_phase = ReturnPhase.LAND
                self._land_xy = (home[0], home[1])
            else:
                return self._goto((home[0], home[1], self._return_alt_z), (0.0, 0.0, 0.0), en, ee, ed, self._lim_up)
        return self._land(en, ee, ed)

    def _velocity_loop(
        self, dt: float, vn_sp: float, ve_sp: float, vd_sp: float, ffn: float, ffe: float, ffd: float
    ) -> tuple[float, float, float]:
        """First-order velocity loop -> acceleration, limited in acceleration and jerk."""
        p = self._p
        an = (vn_sp - self._vn) / p.tau_xy_s + ffn
        ae = (ve_sp - self._ve) / p.tau_xy_s + ffe
        if p.z_loop_zeta > 0.0:  # second order: the loop's own acceleration state rings
            wn = 1.0 / p.tau_z_s
            self._zloop += dt * (wn * wn * (vd_sp - self._vd) - 2.0 * p.z_loop_zeta * wn * self._zloop)
            ad = self._zloop + ffd
        else:
            ad = (vd_sp - self._vd) / p.tau_z_s + ffd
        h = math.hypot(an, ae)
        amax = p.max_accel_xy_m_s2
        if self._p.battery_capacity_mah * (1.0 - 1e-9) <= self._consumed_mah:
            amax_up = -0.5  # depleted: cannot even hover; it sinks
        else:
            amax_up = p.max_accel_z_m_s2
        if h > amax:
            s = amax / h
            an *= s
            ae *= s
        if ad < -amax_up:
            ad = -amax_up
        elif ad > p.max_accel_z_m_s2:
            ad = p.max_accel_z_m_s2
        # Jerk: the acceleration vector moves at most max_jerk * dt per step.
        jn, je, jd = an - self._cn, ae - self._ce, ad - self._cd
        j = math.sqrt(jn * jn + je * je + jd * jd)
        jmax = p.max_jerk_m_s3 * dt
        if j > jmax:
            s = jmax / j
            an = self._cn + jn * s
            ae = self._ce + je * s
            ad = self._cd + jd * s
        self._cn, self._ce, self._cd = an, ae, ad
        return an, ae, ad

    def _integrate(self, dt: float, an: float, ae: float, ad: float) -> None:
        """Semi-implicit Euler plus ground contact (the ground stops it; it never goes below)."""
        vn = self._vn + an * dt
        ve = self._ve + ae * dt
        vd = self._vd + ad * dt
        pd = self._pd + vd * dt
        if pd >= self._ground_z:
            # Contact: the ground takes the vertical speed and friction the horizontal.
            if vd > 0.0:
                self._touchdown_speed = vd
            self._pn += vn * dt
            self._pe += ve * dt
            self._pd = self._ground_z
            self._vn = self._ve = self._vd = 0.0
            self._an = self._ae = self._ad = 0.0
            self._cn = self._ce = self._cd = 0.0
            self._on_ground = True
            return
        self._pn += vn * dt
        self._pe += ve * dt
        self._pd = pd
        self._vn, self._ve, self._vd = vn, ve, vd
        self._an, self._ae, self._ad = an, ae, ad
        self._on_ground = False

    def _attitude(self, dt: float, an: float, ae: float, ad: float) -> None:
        """Roll/pitch = the tilt that produces the acceleration, lagged; yaw rate-limited."""
        p = self._p
        cy, sy = math.cos(self._yaw), math.sin(self._yaw)
        if self._armed and not self._on_ground:
            a_fwd = cy * an + sy * ae
            a_right = -sy * an + cy * ae
            lift = GRAVITY_M_S2 - ad
            pitch_sp = math.atan2(-a_fwd, lift)
            roll_sp = math.atan2(a_right, math.sqrt(a_fwd * a_fwd + lift * lift))
            # Yaw.
            if self._yaw_rate_sp is not None:
                r_sp = self._yaw_rate_sp
            elif self._yaw_sp is not None:
                r_sp = p.yaw_gain_1_s * _wrap_pi(self._yaw_sp - self._yaw)
            else:
                r_sp = 0.0
            rmax = p.max_yaw_rate_rad_s
            r_sp = rmax if r_sp > rmax else (-rmax if r_sp < -rmax else r_sp)
        else:
            pitch_sp = roll_sp = 0.0
            r_sp = 0.0
        c = dt / (p.attitude_tau_s + dt)
        roll = self._roll + (roll_sp - self._roll) * c
        pitch = self._pitch + (pitch_sp - self._pitch) * c
        yaw_rate = self._yaw_rate + (r_sp - self._yaw_rate) * c
        self._roll_rate = (roll - self._roll) / dt
        self._pitch_rate = (pitch - self._pitch) / dt
        self._yaw_rate = yaw_rate
        self._roll, self._pitch = roll, pitch
        self._yaw = _wrap_pi(self._yaw + yaw_rate * dt)
        # Euler rates -> body rates (p, q, r).
        sr, cr = math.sin(roll), math.cos(roll)
        sp, cp = math.sin(pitch), math.cos(pitch)
        self._p_rate = self._roll_rate - sp * yaw_rate
        self._q_rate = cr * self._pitch_rate + sr * cp * yaw_rate
        self._r_rate = -sr * self._pitch_rate + cr * cp * yaw_rate

    def _land_detector(self, dt: float) -> None:
        """PX4-like: landed after ground contact at low speed for land_detect_time_s;
        in the air after leaving the ground for liftoff_detect_time_s. Disarmed on the ground: landed."""
        p = self._p
        if self._landed:
            if self._on_ground:
                self._air_timer = 0.0
            else:
                self._air_timer += dt
                if self._air_timer >= p.liftoff_detect_time_s:
                    self._landed = False
                    self._land_timer = 0.0
            return
        if not self._armed and self._on_ground:
            self._landed = True
            self._air_timer = 0.0
            return
        candidate = (
            self._on_ground
            and abs(self._vd) <= p.land_detect_speed_z_m_s
            and math.hypot(self._vn, self._ve) <= p.land_detect_speed_xy_m_s
        )
        if candidate:
            self._land_timer += dt
            if self._land_timer >= p.land_detect_time_s:
                self._landed = True
                self._air_timer = 0.0
                self._takeoff_complete = False
        else:
            self._land_timer = 0.0

    def _battery(self, dt: float, thrust_g: float) -> None:
        p = self._p
        if thrust_g < 0.0:  # disarmed
            current = p.avionics_current_a
        elif thrust_g == 0.0:  # armed, idle on the ground
            current = p.avionics_current_a + p.idle_current_a
        else:
            current = p.avionics_current_a + p.hover_current_a * thrust_g**1.5
        self._current_a = current
        self._consumed_mah = min(
            p.battery_capacity_mah, self._consumed_mah + current * self._drain_factor * dt * (1000.0 / 3600.0)
        )

    # --------------------------------------------------------------- read-outs
    def __repr__(self) -> str:
        return (
            f"Vehicle(t={self._t:.3f}s, pos_ned_m=({self._pn:.2f}, {self._pe:.2f}, {self._pd:.2f}), "
            f"vel_ned_m_s=({self._vn:.2f}, {self._ve:.2f}, {self._vd:.2f}), armed={self._armed}, "
            f"guidance={self._guidance.value}, landed={self._landed}, battery={self.battery_remaining:.3f})"
        )

    @property
    def time_s(self) -> float:
        return self._t

    @property
    def pos_ned_m(self) -> np.ndarray:
        return np.array((self._pn, self._pe, self._pd))

    @property
    def vel_ned_m_s(self) -> np.ndarray:
        return np.array((self._vn, self._ve, self._vd))

    @property
    def accel_ned_m_s2(self) -> np.ndarray:
        return np.array((self._an, self._ae, self._ad))

    def truth_tuple(self) -> tuple[float, float, float, float, float, float]:
        """(n, e, d, vn, ve, vd) true, without array allocation (for the World)."""
        return self._pn, self._pe, self._pd, self._vn, self._ve, self._vd

    @property
    def roll_rad(self) -> float:
        return self._roll

    @property
    def pitch_rad(self) -> float:
        return self._pitch

    @property
    def yaw_rad(self) -> float:
        return self._yaw

    @property
    def body_rates_rad_s(self) -> tuple[float, float, float]:
        """(p, q, r) body angular rates."""
        return self._p_rate, self._q_rate, self._r_rate

    @property
    def euler_rates_rad_s(self) -> tuple[float, float, float]:
        return self._roll_rate, self._pitch_rate, self._yaw_rate

    @property
    def ground_z_m(self) -> float:
        return self._ground_z

    @property
    def height_above_ground_m(self) -> float:
        return self._ground_z - self._pd

    @property
    def on_ground(self) -> bool:
        """Truth: in contact with the ground."""
        return self._on_ground

    @property
    def landed(self) -> bool:
        """The land detector's verdict (lags ground contact, as PX4's does)."""
        return self._landed

    @property
    def landed_state(self) -> LandedState:
        if self._landed:
            return LandedState.ON_GROUND
        g = self._guidance
        if g is Guidance.TAKEOFF and not self._takeoff_complete:
            return LandedState.TAKEOFF
        if g is Guidance.LAND or (g is Guidance.RETURN and self._return_phase is ReturnPhase.LAND):
            return LandedState.LANDING
        return LandedState.IN_AIR

    @property
    def last_touchdown_speed_m_s(self) -> float:
        """Vertical speed at the last ground contact (crash if several m/s)."""
        return self._touchdown_speed

    @property
    def guidance(self) -> Guidance:
        return self._guidance

    @property
    def return_phase(self) -> ReturnPhase:
        return self._return_phase

    @property
    def takeoff_complete(self) -> bool:
        return self._takeoff_complete

    @property
    def hold_target_ned_m(self) -> tuple[float, float, float] | None:
        return self._hold_target

    @property
    def armed(self) -> bool:
        return self._armed

    @property
    def battery_remaining(self) -> float:
        """State of charge, 0..1."""
        return max(0.0, 1.0 - self._consumed_mah / self._p.battery_capacity_mah)

    @property
    def battery_consumed_mah(self) -> float:
        return self._consumed_mah

    @property
    def battery_current_a(self) -> float:
        return self._current_a

    @property
    def battery_voltage_v(self) -> float:
        p = self._p
        v = p.battery_cells * cell_open_circuit_voltage_v(self.battery_remaining)
        return max(0.0, v - self._current_a * p.battery_internal_resistance_ohm - self._batt_sag_v)

    @property
    def battery_cell_voltages_v(self) -> tuple[float, ...]:
        p = self._p
        return (self.battery_voltage_v / p.battery_cells,) * p.battery_cells

    @property
    def gps_glitch_active(self) -> bool:
        return self._glitch != (0.0, 0.0, 0.0)

    @property
    def wind_ned_m_s(self) -> tuple[float, float, float]:
        return self._wind_n, self._wind_e, self._wind_d

    def estimate(self) -> VehicleEstimate:
        """What the autopilot's estimator reports (truth + estimate error + glitch)."""
        g = self._glitch
        return VehicleEstimate(
            time_s=self._t,
            pos_ned_m=(self._pn + self._err_n + g[0], self._pe + self._err_e + g[1], self._pd + self._err_d + g[2]),
            vel_ned_m_s=(self._vn + self._err_vn, self._ve + self._err_ve, self._vd + self._err_vd),
            accel_ned_m_s2=(self._an, self._ae, self._ad),
            roll_rad=self._roll,
            pitch_rad=self._pitch,
            yaw_rad=self._yaw,
            rollspeed_rad_s=self._p_rate,
            pitchspeed_rad_s=self._q_rate,
            yawspeed_rad_s=self._r_rate,
            gps_glitch_active=g != (0.0, 0.0, 0.0),
        )
