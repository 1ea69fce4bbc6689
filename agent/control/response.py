"""How the autopilot's velocity loop answers a setpoint, and where the vehicle will be. Pure numpy.

Model, per axis (NED): the velocity follows the setpoint sent `dead_time_s` earlier through a
first-order lag, ``dv/dt = (u(t - d) - v) / tau``, ``dp/dt = v``. The dead time is what the agent
sees end to end: setpoint sent -> telemetry received (ArduCopter GUIDED: 0.38 s, PX4 OFFBOARD
0.08 s on their SITL). A controller that ignores it drives a loop whose phase it does not know:
on ArduCopter the formation turned into a limit cycle.

Dead-time compensation (a Smith-predictor style prediction): the last telemetry sample plus
every setpoint already sent determine the vehicle's path up to ``now + dead_time`` exactly (in
the model), since nothing sent from now on can act before then. `predict_path` integrates that
(zero-order hold, exact per segment), and the controller plans from the state at
``now + dead_time``: the first command it sends is the first one that can still change anything.

The values are identified, not assumed (`ResponseIdentifier`): each agent fits its own vehicle
from what it sent and what it measured. Pure: numpy and scipy, no I/O, no clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.signal import lfilter

__all__ = ["AxisFit", "ResponseIdentifier", "ResponseProbe", "VelocityResponse", "predict_path"]


@dataclass(frozen=True, slots=True)
class VelocityResponse:
    """First order plus dead time per axis group (horizontal, vertical); seconds.

    One dead time is used for the whole state (`dead_time_s`, the horizontal one: the swarm's
    geometry is horizontal); the vertical dead time is kept for the record and the mock.
    """

    tau_xy_s: float
    dead_time_xy_s: float
    tau_z_s: float
    dead_time_z_s: float
    #: The fastest change of the setpoint (m/s^2) for which this linear model holds: a stack that
    #: shapes its input (ArduCopter GUIDED: jerk-limited) answers faster changes with an
    #: amplitude-dependent lag. The MPC plans no faster commands (MpcConfig.max_command_accel_m_s2).
    command_accel_m_s2: float = 3.0

    def __post_init__(self) -> None:
        for name in ("tau_xy_s", "tau_z_s", "command_accel_m_s2"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"VelocityResponse.{name} must be finite and > 0, got {v!r}")
        for name in ("dead_time_xy_s", "dead_time_z_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"VelocityResponse.{name} must be finite and >= 0, got {v!r}")

    @property
    def dead_time_s(self) -> float:
        return self.dead_time_xy_s

    @property
    def tau_ned_s(self) -> NDArray[np.float64]:
        return np.array([self.tau_xy_s, self.tau_xy_s, self.tau_z_s])


def predict_path(
    pos_ned_m: NDArray,
    vel_ned_m_s: NDArray,
    sample_s: float,
    query_s: NDArray,
    dead_time_s: float,
    tau_ned_s: NDArray,
    command_s: NDArray,
    commands_ned_m_s: NDArray,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Positions and velocities (Q, 3) at the times `query_s` (Q,), all >= `sample_s`.

    The vehicle was at (pos, vel) at `sample_s`; setpoint k was sent at `command_s[k]` (sorted)
    and acts from `command_s[k] + dead_time_s` until the next one acts. Before the first known
    command acts, the velocity the sample shows is held as the input (the vehicle was tracking
    something close to it). Exact zero-order-hold integration of the first-order model per
    segment, vectorised over segments (no Python loop on the hot path).
    """
    query = np.asarray(query_s, dtype=np.float64).reshape(-1)
    if query.size == 0:
        return np.empty((0, 3)), np.empty((0, 3))
    tau = np.asarray(tau_ned_s, dtype=np.float64).reshape(1, 3)
    acts = np.asarray(command_s, dtype=np.float64).reshape(-1) + dead_time_s
    cmds = np.asarray(commands_ned_m_s, dtype=np.float64).reshape(-1, 3)
    t_end = float(query.max())
    if t_end <= sample_s:
        n = query.size
        return (np.repeat(np.asarray(pos_ned_m, dtype=np.float64).reshape(1, 3), n, axis=0),
                np.repeat(np.asarray(vel_ned_m_s, dtype=np.float64).reshape(1, 3), n, axis=0))
    # Segment boundaries: the sample, every command's acting time inside the span, every query;
    # sorted and without repeats (np.unique's steps, spelled out: this runs every tick).
    inside = acts[(acts > sample_s) & (acts < t_end)]
    bounds = np.concatenate(([sample_s], inside, query))
    bounds.sort()
    bounds = bounds[np.concatenate(([True], bounds[1:] != bounds[:-1]))]
    starts = bounds[:-1]
    durations = (bounds[1:] - starts)[:, None]  # (n, 1)
    # The input in effect on each segment: the last command acting at or before its start.
    idx = acts.searchsorted(starts, side="right") - 1
    held = np.asarray(vel_ned_m_s, dtype=np.float64).reshape(1, 3)
    if idx[0] >= 0:  # a command acts from the sample on (idx is sorted): no segment holds
        u = cmds[idx]
    else:
        u = np.where((idx >= 0)[:, None], cmds[np.maximum(idx, 0)] if cmds.size else held, held)
    a = np.exp(-durations / tau)  # (n, 3)
    one_minus_a = 1.0 - a
    # v_i = a_i v_{i-1} + (1 - a_i) u_i  with cumulative products A_i = prod_{k<=i} a_k.
    big_a = a.cumprod(axis=0)
    vel = big_a * (held + (one_minus_a * u / big_a).cumsum(axis=0))
    vel_prev = np.concatenate((held, vel[:-1]))
    step = tau * one_minus_a
    pos = np.asarray(pos_ned_m, dtype=np.float64).reshape(1, 3) + (
        step * vel_prev + (durations - step) * u).cumsum(axis=0)
    # Rows of the boundaries after the sample; pick the queries.
    at = np.minimum(bounds[1:].searchsorted(query), len(pos) - 1)
    early = query <= sample_s
    if not early.any():
        return pos[at], vel[at]
    return (np.where(early[:, None], pos_ned_m, pos[at]), np.where(early[:, None], vel_ned_m_s, vel[at]))


# ----------------------------------------------------------------------------- identification
@dataclass(frozen=True, slots=True)
class AxisFit:
    """One axis's identified first order plus dead time: v+ = a v + c u(t - d) on a fixed grid.

    gain = c / (1 - a) (1 for a velocity loop without steady-state error); nrmse: the fitted model
    simulated over the window against the measured velocity, RMS error / measured spread;
    excitation_m_s: the spread (standard deviation) of the commands over the window.
    """

    tau_s: float
    dead_time_s: float
    gain: float
    nrmse: float
    excitation_m_s: float
    samples: int
    accepted: bool
    reason: str = ""


class ResponseIdentifier:
    """Identifies each axis's velocity response online from the setpoints sent and the velocities
    measured (pure: times come in with the data; `fit` is called about once a second).

    Per axis, over the last `window_s`: the measured velocity is resampled on a `grid_dt_s` grid;
    for every candidate dead time d (grid steps up to `max_dead_time_s`) the command in effect at
    t - d gives a two-parameter least-squares fit of v[k+1] = a v[k] + c u[k]; the dead time with
    the least residual wins, refined between grid steps. A fit is accepted only if the commands
    moved enough (`min_excitation_m_s`), the model simulated over the window follows the measured
    velocity (`max_nrmse`), the gain is near 1 and tau and the dead time are inside their bounds
    and not on them: hover gives no information and is never mistaken for any.
    """

    AXES = ("north", "east", "down")

    def __init__(
        self,
        window_s: float = 15.0,
        grid_dt_s: float = 0.02,
        max_dead_time_s: float = 0.8,
        tau_bounds_s: tuple[float, float] = (0.05, 3.0),
        min_excitation_m_s: float = 0.15,
        max_nrmse: float = 0.3,
        gain_tolerance: float = 0.3,
    ) -> None:
        if not (window_s > 2.0 * max_dead_time_s and grid_dt_s > 0.0 and max_dead_time_s >= 0.0):
            raise ValueError("need window_s > 2 max_dead_time_s, grid_dt_s > 0, max_dead_time_s >= 0")
        self.window_s = window_s
        self.grid_dt_s = grid_dt_s
        self.max_dead_time_s = max_dead_time_s
        self.tau_bounds_s = tau_bounds_s
        self.min_excitation_m_s = min_excitation_m_s
        self.max_nrmse = max_nrmse
        self.gain_tolerance = gain_tolerance
        self._cmd_t: list[float] = []
        self._cmd: list[tuple[float, float, float]] = []
        self._meas_t: list[float] = []
        self._meas: list[tuple[float, float, float]] = []

    def reset(self) -> None:
        """Forget the data (e.g. the vehicle left the mode in which setpoints act)."""
        self._cmd_t.clear(); self._cmd.clear(); self._meas_t.clear(); self._meas.clear()  # noqa: E702

    def add_command(self, t_s: float, vel_ned_m_s: NDArray) -> None:
        self._cmd_t.append(float(t_s))
        self._cmd.append((float(vel_ned_m_s[0]), float(vel_ned_m_s[1]), float(vel_ned_m_s[2])))

    def add_measurement(self, t_s: float, vel_ned_m_s: NDArray) -> None:
        if self._meas_t and t_s <= self._meas_t[-1]:
            return  # the same sample again
        self._meas_t.append(float(t_s))
        self._meas.append((float(vel_ned_m_s[0]), float(vel_ned_m_s[1]), float(vel_ned_m_s[2])))
        if len(self._meas_t) % 256 == 0:
            self._trim(t_s)  # bounded memory even if nobody calls fit

    def _trim(self, now_s: float) -> None:
        keep_from = now_s - self.window_s - self.max_dead_time_s - 1.0
        for times, values in ((self._cmd_t, self._cmd), (self._meas_t, self._meas)):
            n = int(np.searchsorted(times, keep_from))
            if n > 0 and n < len(times):
                n -= 1  # keep one older sample: the command in effect at the window's start
            if n > 0:
                del times[:n]
                del values[:n]

    def fit(self, now_s: float) -> dict[str, AxisFit | None]:
        """Each axis's fit over the window ending now (None: not enough data yet)."""
        self._trim(now_s)
        out: dict[str, AxisFit | None] = {a: None for a in self.AXES}
        if len(self._meas_t) < 20 or len(self._cmd_t) < 2:
            return out
        mt = np.asarray(self._meas_t)
        mv = np.asarray(self._meas)
        ct = np.asarray(self._cmd_t)
        cv = np.asarray(self._cmd)
        h = self.grid_dt_s
        start = max(mt[0], ct[0] + self.max_dead_time_s, now_s - self.window_s)
        grid = np.arange(start, mt[-1], h)
        if grid.size < 3 * max(1, round(self.max_dead_time_s / h)) + 10:
            return out
        delays = np.arange(0.0, self.max_dead_time_s + 0.5 * h, h)
        # Command in effect at grid - d for every candidate d: (n_delays, n_grid) indices.
        idx = np.searchsorted(ct, grid[None, :] - delays[:, None], side="right") - 1
        for k, axis in enumerate(self.AXES):
            v = np.interp(grid, mt, mv[:, k])
            u_all = cv[np.maximum(idx, 0), k]
            out[axis] = self._fit_axis(v, u_all, delays, float(np.std(u_all[0])))
        return out

    def _fit_axis(self, v: NDArray, u_all: NDArray, delays: NDArray, excitation: float) -> AxisFit:
        h = self.grid_dt_s
        n = v.size - 1
        y = v[1:]
        x1 = v[:-1]
        x2 = u_all[:, :-1]  # (n_delays, n)
        s11 = float(x1 @ x1)
        s12 = x2 @ x1
        s22 = np.einsum("ij,ij->i", x2, x2)
        s1y = float(x1 @ y)
        s2y = x2 @ y
        det = s11 * s22 - s12 * s12
        ok = det > 1e-12 * max(1.0, s11 * float(s22.max()))
        a = np.where(ok, (s22 * s1y - s12 * s2y) / np.where(ok, det, 1.0), np.nan)
        c = np.where(ok, (s11 * s2y - s12 * s1y) / np.where(ok, det, 1.0), np.nan)
        sse = float(y @ y) - a * s1y - c * s2y
        sse = np.where(ok, sse, np.inf)
        if excitation < self.min_excitation_m_s:
            return AxisFit(math.nan, math.nan, math.nan, math.nan, excitation, n, False, "not excited")
        j = int(np.argmin(sse))
        if not np.isfinite(sse[j]):
            return AxisFit(math.nan, math.nan, math.nan, math.nan, excitation, n, False, "degenerate")
        aj, cj = float(a[j]), float(c[j])
        d = float(delays[j])
        if 0 < j < len(delays) - 1:  # parabola through the three residuals around the minimum
            y0, y1, y2 = float(sse[j - 1]), float(sse[j]), float(sse[j + 1])
            den = y0 - 2.0 * y1 + y2
            if den > 0:
                d += 0.5 * h * (y0 - y2) / den
        if not 0.0 < aj < 1.0:
            return AxisFit(math.nan, d, math.nan, math.nan, excitation, n, False, "no first-order fit")
        tau = -h / math.log(aj)
        gain = cj / (1.0 - aj)
        # Output error: the model run over the window from the first measurement.
        sim = np.empty_like(v)
        sim[0] = v[0]
        sim[1:] = lfilter([cj], [1.0, -aj], u_all[j, :-1], zi=[aj * v[0]])[0]
        spread = float(np.std(v))
        nrmse = float(np.sqrt(np.mean((sim - v) ** 2)) / spread) if spread > 1e-9 else math.inf
        lo, hi = self.tau_bounds_s
        reason = ""
        if nrmse > self.max_nrmse:
            reason = f"poor fit (nrmse {nrmse:.2f})"
        elif abs(gain - 1.0) > self.gain_tolerance:
            reason = f"gain {gain:.2f} is not near 1"
        elif not lo < tau < hi:
            reason = f"tau {tau:.2f} s outside ({lo}, {hi})"
        elif j == len(delays) - 1:
            reason = f"dead time at its bound {self.max_dead_time_s} s"
        return AxisFit(tau, max(0.0, d), gain, nrmse, excitation, n, not reason, reason)


@dataclass(frozen=True, slots=True)
class ResponseProbe:
    """The identification manoeuvre: a designed experiment, flown in hover right after take-off.

    A moment of hover (the baseline), then a diagonal velocity step of `speed_m_s` (north and east
    at once, so both horizontal axes are identified in one go), the opposite step for as long (so
    the drone ends about where it began), and hover again while the response settles. Every
    command still goes through the safety filter.
    """

    speed_m_s: float = 0.7
    step_s: float = 2.0
    hover_s: float = 1.0
    settle_s: float = 1.5

    @property
    def duration_s(self) -> float:
        return self.hover_s + 2.0 * self.step_s + self.settle_s

    def command(self, elapsed_s: float) -> NDArray[np.float64] | None:
        """The velocity to request `elapsed_s` into the probe (NED m/s), None once it is over."""
        if elapsed_s >= self.duration_s:
            return None
        a = self.speed_m_s / math.sqrt(2.0)
        t = elapsed_s - self.hover_s
        if t < 0.0 or t >= 2.0 * self.step_s:
            return np.zeros(3)
        return np.array([a, a, 0.0]) if t < self.step_s else np.array([-a, -a, 0.0])
