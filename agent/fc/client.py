"""`FlightController`: the high-level, asyncio flight-controller API the agent flies with.

Why it is shaped like this:

* Everything PX4/ArduPilot-specific comes from an `AutopilotProfile` (mode numbers, how
  DO_SET_MODE carries them, the takeoff procedure, type masks); this module has no
  ``if px4`` branches, only profile fields.
* Link-keeping (heartbeat, reception, link-loss) is in `MavlinkLink` tasks; nothing here can
  stop them. Commands await their ACKs on futures fed from the receive callback.
* Commands are retried with an incrementing ``confirmation`` field; MAV_RESULT_IN_PROGRESS
  means "keep waiting, do not resend". A mode change or an arm counts as done only once
  the autopilot's own HEARTBEATs show it (ArduPilot may ACK GUIDED and silently revert).
* Setpoints are fire-and-forget. After offboard starts, a keep-alive sends *zero* velocity
  whenever the caller has been silent for a moment (never the last, stale command), for a
  bounded time, after which the autopilot's own offboard-loss failsafe takes over.
* Telemetry streams are kept, not requested once (`agent.fc.streams`): asked for as soon as the
  autopilot is known (ArduCopter streams nothing until asked), asked for again after every
  reconnect and whenever a message stops arriving or comes far too slowly.
* Ready means every check has held for `ready_hold_s` (ArduCopter's checks flap while its EKF
  settles); during start-up a refused arm, mode change or takeoff is retried until the
  profile's start-up window closes (`takeoff(retry_until_s=)`).
* Waits use `asyncio.timeout`, never `asyncio.wait_for`: on Python 3.11, wait_for returns the
  result when the awaited future completes in the same step as a cancel (CPython gh-86296), so
  a task cancelled while an ACK arrived ran on, and `close()` (an agent's shutdown) hung.
"""

from __future__ import annotations

import asyncio
import logging
import math
import struct
import time
from typing import Callable, Iterable, Sequence

import numpy as np

from agent.fc import profiles as pf
from agent.fc.link import MavlinkLink, mavlink
from agent.fc.setpoint import VelocitySetpointPacker
from agent.fc.streams import METHOD_DATA_STREAM, StreamKeeper, check_rate_hz
from agent.fc.telemetry import OwnState, Readiness, ReadinessGate, TelemetryTracker, TimedVectors, predict
from agent.fc.transport import Transport
from agent.geo import GeoPoint

log = logging.getLogger(__name__)

MAV_RESULT_NAMES = {
    mavlink.MAV_RESULT_ACCEPTED: "ACCEPTED",
    mavlink.MAV_RESULT_TEMPORARILY_REJECTED: "TEMPORARILY_REJECTED",
    mavlink.MAV_RESULT_DENIED: "DENIED",
    mavlink.MAV_RESULT_UNSUPPORTED: "UNSUPPORTED",
    mavlink.MAV_RESULT_FAILED: "FAILED",
    mavlink.MAV_RESULT_IN_PROGRESS: "IN_PROGRESS",
    6: "CANCELLED",
}
_FORCE_ARM_MAGIC = 21196.0


def _msg_id(name: str) -> int:
    return getattr(mavlink, f"MAVLINK_MSG_ID_{name}")


def result_name(result: int) -> str:
    return MAV_RESULT_NAMES.get(result, f"MAV_RESULT({result})")


class FlightControllerError(RuntimeError):
    """A flight-controller operation failed; the message says which and why."""


class CommandError(FlightControllerError):
    def __init__(self, message: str, command: int, result: int | None) -> None:
        super().__init__(message)
        self.command = command
        self.result = result


class CommandTimeout(CommandError, TimeoutError):
    pass


class NotReadyError(FlightControllerError):
    pass


#: Results that mean "not now" during start-up (ArduPilot answers FAILED to an early arm).
_STARTUP_REFUSALS = frozenset(
    {mavlink.MAV_RESULT_TEMPORARILY_REJECTED, mavlink.MAV_RESULT_FAILED, mavlink.MAV_RESULT_DENIED}
)
#: Pause between two start-up attempts of a refused takeoff.
STARTUP_RETRY_PERIOD_S = 2.0
#: How often the stream keeper looks at what arrives.
STREAM_CHECK_PERIOD_S = 0.5


class FlightController:
    """One autopilot, driven over MAVLink (see module docstring)."""

    #: Messages the agent needs and the rate asked for each (None: telemetry_rate_hz), plus the
    #: profile's `extra_streams_hz`. Only GLOBAL_POSITION_INT (position in the shared frame,
    #: velocity in cm/s) is needed at the control rate; LOCAL_POSITION_NED adds float velocity
    #: and ATTITUDE the yaw for the log, so they come slower. A decoded GLOBAL_POSITION_INT costs
    #: the reception path about 10 us (fastcrc installed; 2026-12-25), far less than the syscalls
    #: and event-loop work around it: the reason for the rates is those, not the codec.
    TELEMETRY_RATES_HZ: dict[str, float | None] = {
        "GLOBAL_POSITION_INT": None,
        "LOCAL_POSITION_NED": 10.0,
        "ATTITUDE": 5.0,
        "EXTENDED_SYS_STATE": 5.0,
        "SYS_STATUS": 2.0,
        "GPS_RAW_INT": 5.0,
        "HOME_POSITION": 1.0,
    }

    #: What the agent reads besides the streams it asks for; the link skips every other message
    #: by its header, undecoded.
    EVENT_MESSAGES = ("HEARTBEAT", "COMMAND_ACK", "STATUSTEXT", "HOME_POSITION", "PARAM_VALUE")
    #: Samples of a state: of a backlog read at once only the newest one is decoded.
    STATE_MESSAGES = ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "ATTITUDE", "EXTENDED_SYS_STATE",
                      "SYS_STATUS", "GPS_RAW_INT", "EKF_STATUS_REPORT")

    def __init__(
        self,
        url: str,
        profile: str = "auto",
        origin: GeoPoint | None = None,
        heartbeat_timeout_s: float = 3.0,
        command_timeout_s: float = 1.0,
        command_retries: int = 5,
        telemetry_rate_hz: float = 50.0,
        own_system_id: int | None = None,
        signing_key: bytes | None = None,
        clock: Callable[[], float] = time.monotonic,
        *,
        heartbeat_period_s: float = 1.0,
        in_progress_timeout_s: float = 10.0,
        mode_confirm_heartbeats: int = 2,
        max_prediction_s: float = 0.5,
        offboard_prime_s: float = 0.5,
        keepalive_rate_hz: float = 20.0,
        keepalive_gap_s: float = 0.1,
        keepalive_max_s: float | None = 5.0,
        takeoff_timeout_s: float = 60.0,
        wait_log_period_s: float = 5.0,
        ready_hold_s: float = 2.0,
        transport: Transport | None = None,
        signing_link_id: int = 0,
    ) -> None:
        if command_retries < 0 or command_timeout_s <= 0:
            raise ValueError("command_retries >= 0 and command_timeout_s > 0 required")
        check_rate_hz("telemetry_rate_hz", telemetry_rate_hz)  # here, not in the stream task's retry loop
        if mode_confirm_heartbeats < 1:
            raise ValueError("mode_confirm_heartbeats must be at least 1")
        self.url = url
        self._profile_request = profile
        self.profile: pf.AutopilotProfile | None = None if profile == "auto" else pf.profile_named(profile)
        self._clock = clock
        self.link = MavlinkLink(
            transport if transport is not None else url,
            own_system_id=own_system_id,
            heartbeat_period_s=heartbeat_period_s,
            heartbeat_timeout_s=heartbeat_timeout_s,
            signing_key=signing_key,
            signing_link_id=signing_link_id,
            clock=clock,
        )
        self.telemetry = TelemetryTracker(origin=origin, profile=self.profile)
        self.command_timeout_s = command_timeout_s
        self.command_retries = command_retries
        self.in_progress_timeout_s = in_progress_timeout_s
        self.telemetry_rate_hz = telemetry_rate_hz
        self.mode_confirm_heartbeats = mode_confirm_heartbeats
        self.max_prediction_s = max_prediction_s
        self.offboard_prime_s = offboard_prime_s
        self.keepalive_period_s = 1.0 / keepalive_rate_hz
        self.keepalive_gap_s = keepalive_gap_s
        self.keepalive_max_s = keepalive_max_s
        self.takeoff_timeout_s = takeoff_timeout_s
        self.wait_log_period_s = wait_log_period_s
        self.ready_gate = ReadinessGate(ready_hold_s)
        self._counters: dict[str, int] = {
            "cmd_sent": 0,
            "cmd_retries": 0,
            "cmd_timeouts": 0,
            "cmd_in_progress": 0,
            "acks_unexpected": 0,
            "mode_retries": 0,
            "setpoints_sent": 0,
            "setpoints_keepalive": 0,
            "setpoints_dropped": 0,
            "stream_requests": 0,
            "startup_retries": 0,
        }
        self._ack_queues: dict[int, asyncio.Queue] = {}
        self._cmd_locks: dict[int, asyncio.Lock] = {}
        self._heartbeat_queues: set[asyncio.Queue] = set()
        #: PARAM_VALUE waiters by parameter name.
        self._param_waiters: dict[str, list[asyncio.Future]] = {}
        self._profile_error: str | None = None
        self._t0_s = clock()
        self._last_setpoint_s: float | None = None
        #: Every velocity setpoint sent (the agent's and the keep-alive's zeros), with its send time.
        self.setpoint_log = TimedVectors()
        self._setpoint_packer: VelocitySetpointPacker | None = None
        self._keepalive_task: asyncio.Task | None = None
        self._keepalive_since_s = 0.0
        self._mode_change_pending = False
        self._rate_overrides: dict[str, float] = {}
        self.streams: StreamKeeper | None = None  # built once the profile is known
        self._streams_task: asyncio.Task | None = None
        self.link.subscribe(self._on_message)
        self.link.latest_only_ids = frozenset(_msg_id(n) for n in self.STATE_MESSAGES)
        self.link.on_superseded = self._on_superseded
        self._update_decode_ids()

    # --- properties ----------------------------------------------------------------------
    @property
    def link_up(self) -> bool:
        return self.link.link_up

    @property
    def connected(self) -> bool:
        return self.link.connected and self.profile is not None

    @property
    def counters(self) -> dict[str, int]:
        merged = dict(self.link.counters)
        merged.update(self._counters)
        return merged

    def readiness(self) -> Readiness:
        return self.telemetry.readiness(self._clock())

    @property
    def ready(self) -> bool:
        """Link up and every readiness check good for `ready_hold_s` (see `wait_ready`)."""
        return self.link_up and self.ready_gate.update(self._clock(), self.readiness().ready)

    @property
    def armed(self) -> bool:
        return self.telemetry.armed

    @property
    def mode(self) -> str | None:
        return self.telemetry.mode

    def state(self) -> OwnState | None:
        """The latest measured sample (shared NED frame), or None before the first one. Reads
        what has arrived first (`MavlinkLink.poll`): a tick calling this every period is what
        lets reception ride on the tick's wake-up."""
        self.link.poll()
        return self.telemetry.state()

    def predicted_state(self, now_s: float) -> OwnState | None:
        """The latest sample moved forward to `now_s` (constant velocity, bounded horizon)."""
        self.link.poll()
        s = self.telemetry.state()
        return None if s is None else predict(s, now_s, self.max_prediction_s)

    # --- lifecycle -----------------------------------------------------------------------
    async def start(self) -> None:
        """Open the link; heartbeat, reception and stream keeping run from now on. Returns at once."""
        await self.link.start()
        self._streams_task = asyncio.get_running_loop().create_task(
            self._keep_streams(), name=f"telemetry streams {self.url}"
        )

    async def close(self) -> None:
        await self._stop_keepalive()
        if self._streams_task is not None:
            self._streams_task.cancel()
            await asyncio.gather(self._streams_task, return_exceptions=True)
            self._streams_task = None
        await self.link.close()

    async def wait_connected(self, timeout_s: float | None = None) -> None:
        """Wait for the autopilot's first HEARTBEAT and resolve the profile; logs while waiting."""
        loop = asyncio.get_running_loop()
        start = loop.time()
        while not self.link.connected:
            waited = loop.time() - start
            step = self.wait_log_period_s
            if timeout_s is not None:
                if waited >= timeout_s:
                    raise FlightControllerError(
                        f"no heartbeat from a flight controller at {self.url} within {timeout_s:.1f} s"
                    )
                step = min(step, timeout_s - waited)
            try:
                async with asyncio.timeout(step):
                    await self.link.wait_connected()
            except TimeoutError:
                log.warning(
                    "waiting for flight controller at %s (%.0f s so far; still retrying)",
                    self.url,
                    loop.time() - start,
                )
        if self._profile_error is not None:
            raise FlightControllerError(self._profile_error)

    async def wait_ready(self, timeout_s: float | None = None) -> None:
        """Wait until a position estimate, a 3D GPS fix, a home position, pre-arm health and (where
        the profile has one) a good estimator report have all held for `ready_hold_s`."""
        loop = asyncio.get_running_loop()
        start = loop.time()
        last_log = start
        last_home_request = -math.inf
        while True:
            r = self.readiness()
            if self.ready_gate.update(self._clock(), r.ready and self.link_up):
                log.info("flight controller at %s is ready (checks held %.1f s, %d flaps before)", self.url,
                         self.ready_gate.held_s(self._clock()), self.ready_gate.flaps)
                return
            now = loop.time()
            if not r.home and now - last_home_request >= 2.0:
                last_home_request = now
                self._send_command_nowait(mavlink.MAV_CMD_REQUEST_MESSAGE, (mavlink.MAVLINK_MSG_ID_HOME_POSITION,))
            waiting_for = ", ".join(r.missing() or ([] if self.link_up else ["link"])) or "the checks to hold"
            if timeout_s is not None and now - start >= timeout_s:
                raise NotReadyError(f"flight controller at {self.url} not ready after {timeout_s:.1f} s: waiting for "
                                    + waiting_for)
            if now - last_log >= self.wait_log_period_s:
                last_log = now
                log.info("flight controller at %s not ready yet (%.0f s): %s", self.url, now - start, waiting_for)
            await asyncio.sleep(0.05)

    # --- commands ------------------------------------------------------------------------
    def _require_target(self) -> int:
        if self.link.target_system is None:
            raise FlightControllerError(f"no flight controller at {self.url} yet (call wait_connected)")
        return self.link.target_system

    def _require_profile(self) -> pf.AutopilotProfile:
        self._require_target()
        if self.profile is None:
            raise FlightControllerError(self._profile_error or "autopilot profile not resolved yet")
        return self.profile

    def _send_command_nowait(self, command: int, params: Sequence[float], confirmation: int = 0) -> None:
        target = self.link.target_system
        if target is None:
            return
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self.link.send(
            self.link.mav.command_long_encode(target, self.link.target_component, command, confirmation, *p)
        )
        self._counters["cmd_sent"] += 1

    async def command_long(
        self,
        command: int,
        params: Sequence[float] = (),
        *,
        timeout_s: float | None = None,
        retries: int | None = None,
    ) -> int:
        """Send COMMAND_LONG until ACKed; returns the final MAV_RESULT.

        Retries (``confirmation`` 1, 2, ...) after `timeout_s` without any ACK; an IN_PROGRESS
        ACK stops the resending and extends the wait by `in_progress_timeout_s` per update.
        Raises CommandTimeout when no final ACK arrives.
        """
        if len(params) > 7:
            raise ValueError("COMMAND_LONG has at most 7 params")
        self._require_target()
        timeout_s = self.command_timeout_s if timeout_s is None else timeout_s
        retries = self.command_retries if retries is None else retries
        lock = self._cmd_locks.setdefault(command, asyncio.Lock())
        loop = asyncio.get_running_loop()
        async with lock:  # ACKs carry only the command id: one outstanding per id
            queue: asyncio.Queue = asyncio.Queue()
            self._ack_queues[command] = queue
            try:
                in_progress = False
                for confirmation in range(retries + 1):
                    if confirmation:
                        self._counters["cmd_retries"] += 1
                        log.debug("command %d: no ACK, retry %d", command, confirmation)
                    self._send_command_nowait(command, params, confirmation)
                    deadline = loop.time() + timeout_s
                    while True:
                        remaining = deadline - loop.time()
                        if remaining <= 0:
                            break
                        try:
                            async with asyncio.timeout(remaining):  # not wait_for (module docstring)
                                ack = await queue.get()
                        except TimeoutError:
                            break
                        if ack.result == mavlink.MAV_RESULT_IN_PROGRESS:
                            in_progress = True
                            self._counters["cmd_in_progress"] += 1
                            deadline = loop.time() + self.in_progress_timeout_s
                            continue
                        return int(ack.result)
                    if in_progress:
                        break  # resending would restart a running command
                self._counters["cmd_timeouts"] += 1
                what = "no final ACK after IN_PROGRESS" if in_progress else f"no ACK after {retries + 1} tries"
                raise CommandTimeout(f"command {command} to {self.url}: {what}", command, None)
            finally:
                self._ack_queues.pop(command, None)

    async def _watch_heartbeats(
        self, predicate: Callable[[bool, str | None], bool], needed: int, max_beats: int, timeout_s: float
    ) -> bool:
        """True once `needed` consecutive autopilot HEARTBEATs satisfy predicate(armed, mode)."""
        queue: asyncio.Queue = asyncio.Queue()
        self._heartbeat_queues.add(queue)
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        run = beats = 0
        try:
            while beats < max_beats:
                remaining = deadline - loop.time()
                if remaining <= 0:
                    return False
                try:
                    async with asyncio.timeout(remaining):
                        armed, mode = await queue.get()
                except TimeoutError:
                    return False
                beats += 1
                run = run + 1 if predicate(armed, mode) else 0
                if run >= needed:
                    return True
            return False
        finally:
            self._heartbeat_queues.discard(queue)

    def _confirm_timeout_s(self, beats: int) -> float:
        return self.link.heartbeat_timeout_s * (beats + 1)

    async def set_mode(self, mode: str) -> None:
        """DO_SET_MODE for `mode`, confirmed by the next HEARTBEATs, retried if not.

        A stack that silently reverts modes set just after boot (the profile's
        `startup.early_mode_revert_s`, ArduCopter) is left alone until it is past that.
        """
        profile = self._require_profile()
        params = profile.set_mode_params(mode)  # ValueError for a mode this stack lacks
        uptime = self.telemetry.uptime_s(self._clock())
        settle = profile.startup.early_mode_revert_s
        if uptime is not None and uptime < settle:
            log.info("%s: autopilot up %.1f s; waiting until %.0f s before setting %s (early modes revert)",
                     self.url, uptime, settle, mode)
            await asyncio.sleep(settle - uptime)
        needed = self.mode_confirm_heartbeats
        for attempt in range(self.command_retries + 1):
            if attempt:
                self._counters["mode_retries"] += 1
            result = await self.command_long(mavlink.MAV_CMD_DO_SET_MODE, params)
            if result == mavlink.MAV_RESULT_ACCEPTED:
                ok = await self._watch_heartbeats(
                    lambda _armed, m: m == mode, needed, needed + 2, self._confirm_timeout_s(needed + 2)
                )
                if ok:
                    log.info("%s: mode %s confirmed", self.url, mode)
                    return
                log.warning("%s: mode %s ACCEPTED but heartbeats show %s; retrying", self.url, mode, self.mode)
            elif result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED:
                log.info("%s: mode %s temporarily rejected; retrying", self.url, mode)
                await asyncio.sleep(self.command_timeout_s)
            else:
                raise CommandError(
                    f"{self.url}: mode {mode} refused ({result_name(result)})", mavlink.MAV_CMD_DO_SET_MODE, result
                )
        raise FlightControllerError(f"{self.url}: mode {mode} not confirmed after {self.command_retries + 1} tries")

    async def _arm_disarm(self, arm: bool, force: bool) -> None:
        what = "arm" if arm else "disarm"
        params = (1.0 if arm else 0.0, _FORCE_ARM_MAGIC if force else 0.0)
        for attempt in range(self.command_retries + 1):
            result = await self.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, params)
            if result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED:
                await asyncio.sleep(self.command_timeout_s)
                continue
            if result != mavlink.MAV_RESULT_ACCEPTED:
                raise CommandError(
                    f"{self.url}: {what} refused ({result_name(result)})", mavlink.MAV_CMD_COMPONENT_ARM_DISARM, result
                )
            ok = await self._watch_heartbeats(lambda a, _m: a == arm, 1, 3, self._confirm_timeout_s(3))
            if ok:
                log.info("%s: %sed", self.url, what)
                return
            log.warning("%s: %s ACCEPTED but heartbeats disagree; retrying", self.url, what)
        raise FlightControllerError(f"{self.url}: {what} not confirmed after {self.command_retries + 1} tries")

    async def arm(self, force: bool = False) -> None:
        """Arm, refusing (unless `force`) while the vehicle is not ready; confirmed by HEARTBEAT."""
        self._require_profile()
        if not force:
            r = self.readiness()
            if not r.ready:
                raise NotReadyError(f"{self.url}: not arming, vehicle not ready: {', '.join(r.missing())}")
        await self._arm_disarm(True, force)

    async def disarm(self, force: bool = False) -> None:
        self._require_profile()
        await self._arm_disarm(False, force)

    async def takeoff(
        self,
        altitude_rel_m: float,
        *,
        retry_until_s: float | None = None,
        on_retry: Callable[[str], None] | None = None,
    ) -> None:
        """Arm and climb to `altitude_rel_m` above home, each profile's way; returns near altitude.

        Until `retry_until_s` (the injected clock; the end of the start-up window) a refusal
        (not ready, arm / mode / takeoff refused or unconfirmed) is logged, reported through
        `on_retry(text)` and retried every STARTUP_RETRY_PERIOD_S; after it, it is raised.
        """
        if not (math.isfinite(altitude_rel_m) and altitude_rel_m > 0):
            raise ValueError(f"takeoff altitude must be a positive number of metres, got {altitude_rel_m!r}")
        while True:
            try:
                await self._takeoff_once(altitude_rel_m)
                return
            except (NotReadyError, CommandError, FlightControllerError) as exc:
                refusal = not isinstance(exc, CommandError) or exc.result is None or exc.result in _STARTUP_REFUSALS
                left_s = math.inf if retry_until_s is None else retry_until_s - self._clock()
                if retry_until_s is None or not refusal or left_s <= STARTUP_RETRY_PERIOD_S or self._in_air():
                    raise
                self._counters["startup_retries"] += 1
                text = f"take-off refused ({exc}); retrying, start-up window closes in {left_s:.0f} s"
                log.warning("%s: %s", self.url, text)
                if on_retry is not None:
                    on_retry(text)
                await asyncio.sleep(STARTUP_RETRY_PERIOD_S)

    def _in_air(self) -> bool:
        s = self.state()
        return s is not None and s.in_air and self.telemetry.armed

    async def _takeoff_once(self, altitude_rel_m: float) -> None:
        profile = self._require_profile()
        home = self.telemetry.latest_home or self.telemetry.home
        if home is None:
            raise NotReadyError(f"{self.url}: no home position yet; cannot take off")
        if profile.takeoff_in_offboard_mode:
            await self.set_mode(profile.offboard_mode)
        if not self.telemetry.armed:
            await self.arm()
        params = profile.takeoff_command_params(altitude_rel_m, home.alt_m)
        try:
            result = await self.command_long(mavlink.MAV_CMD_NAV_TAKEOFF, params)
        except CommandTimeout:
            result = None
        if result != mavlink.MAV_RESULT_ACCEPTED and self._taking_off(profile):
            # On a lossy link the ACCEPTED can be lost and a late retry refused ("already
            # flying"): what the vehicle does is the answer that counts.
            log.warning("%s: takeoff answered %s but the vehicle is climbing; continuing", self.url,
                        "nothing" if result is None else result_name(result))
            result = mavlink.MAV_RESULT_ACCEPTED
        if result is None:
            raise CommandTimeout(f"{self.url}: takeoff not acknowledged", mavlink.MAV_CMD_NAV_TAKEOFF, None)
        if result != mavlink.MAV_RESULT_ACCEPTED:
            log.error("%s: takeoff refused (%s); disarming", self.url, result_name(result))
            try:
                await self.disarm()
            except FlightControllerError:
                log.exception("%s: disarm after refused takeoff failed", self.url)
            raise CommandError(f"{self.url}: takeoff refused ({result_name(result)})", mavlink.MAV_CMD_NAV_TAKEOFF, result)
        tolerance_m = min(0.5, 0.2 * altitude_rel_m)
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.takeoff_timeout_s
        while True:
            s = self.state()
            if s is not None and s.relative_alt_m >= altitude_rel_m - tolerance_m:
                log.info("%s: airborne at %.1f m", self.url, s.relative_alt_m)
                return
            if not self.telemetry.armed:
                raise FlightControllerError(f"{self.url}: disarmed during takeoff")
            if loop.time() > deadline:
                alt = "unknown" if s is None else f"{s.relative_alt_m:.1f} m"
                raise FlightControllerError(
                    f"{self.url}: takeoff to {altitude_rel_m:.1f} m not reached in {self.takeoff_timeout_s:.0f} s (at {alt})"
                )
            await asyncio.sleep(0.05)

    def _taking_off(self, profile: pf.AutopilotProfile) -> bool:
        """The vehicle shows it is executing a takeoff: armed and in its takeoff mode, or in the air."""
        state = self.state()
        in_air = state is not None and state.in_air
        return self.telemetry.armed and (in_air or (self.mode == profile.takeoff_mode and not profile.takeoff_in_offboard_mode))

    # --- parameters ----------------------------------------------------------------------
    async def _param_exchange(self, name: str, send: Callable[[], None], timeout_s: float | None,
                              retries: int | None) -> tuple[float | int, int]:
        """Send (PARAM_REQUEST_READ or PARAM_SET) until a PARAM_VALUE for `name` answers; (value, type)."""
        profile = self._require_profile()
        timeout_s = self.command_timeout_s if timeout_s is None else timeout_s
        retries = self.command_retries if retries is None else retries
        loop = asyncio.get_running_loop()
        for attempt in range(retries + 1):
            fut: asyncio.Future = loop.create_future()
            self._param_waiters.setdefault(name, []).append(fut)
            try:
                send()
                async with asyncio.timeout(timeout_s):  # not wait_for (module docstring)
                    msg = await fut
                return profile.decode_param_value(msg.param_value, msg.param_type), int(msg.param_type)
            except TimeoutError:
                log.debug("parameter %s: no PARAM_VALUE, try %d", name, attempt + 1)
            finally:
                waiters = self._param_waiters.get(name, [])
                if fut in waiters:
                    waiters.remove(fut)
        raise FlightControllerError(f"parameter {name} at {self.url}: no PARAM_VALUE after {retries + 1} tries")

    async def read_param(self, name: str, *, timeout_s: float | None = None,
                         retries: int | None = None) -> tuple[float | int, int]:
        """A parameter's value and MAVLink type (PARAM_REQUEST_READ by name)."""
        target = self._require_target()
        pid = name.encode()
        return await self._param_exchange(name, lambda: self.link.send(self.link.mav.param_request_read_encode(
            target, self.link.target_component, pid, -1)), timeout_s, retries)

    async def set_param(self, name: str, value: float, param_type: int, *, timeout_s: float | None = None,
                        retries: int | None = None) -> float | int:
        """PARAM_SET; returns the value the autopilot answers with (its own, unchanged, if it
        refused: both stacks answer a refused set with the current value)."""
        target, profile = self._require_target(), self._require_profile()
        wire_value = profile.encode_param_value(value, param_type)
        pid = name.encode()
        got, _ = await self._param_exchange(name, lambda: self.link.send(self.link.mav.param_set_encode(
            target, self.link.target_component, pid, wire_value, param_type)), timeout_s, retries)
        return got

    async def limit_setpoint_loss_timeout(self, max_s: float, *, enforce: bool = True) -> tuple[str, float, float] | None:
        """How long the autopilot flies on at the last setpoint once the companion goes silent
        (PX4 COM_OF_LOSS_T, ArduPilot GUID_TIMEOUT), made at most `max_s`: the neighbours' silence
        rule assumes a drone whose agent died stops within that (docs/control.md, "Silent
        neighbours"). Read; if longer and `enforce`, set and read back. Returns (name, before,
        after), None where the profile has no such parameter; FlightControllerError if the
        autopilot does not answer or keeps a longer timeout."""
        names = self._require_profile().params
        name = names.offboard_loss_timeout_s or names.guided_timeout_s
        if name is None:
            return None
        before, param_type = await self.read_param(name)
        if before <= max_s + 1e-6 or not enforce:
            return name, float(before), float(before)
        after = await self.set_param(name, max_s, param_type)
        if after > max_s + 1e-6:
            raise FlightControllerError(
                f"{self.url}: {name} is {after:g} s and the autopilot refused {max_s:g} s: a drone whose agent died "
                f"would fly on longer than its neighbours assume (neighbours.silent_run_on_s)")
        return name, float(before), float(after)

    async def start_offboard(self) -> None:
        """Enter the mode in which velocity setpoints act (PX4 OFFBOARD after priming; ArduPilot GUIDED)."""
        profile = self._require_profile()
        self._start_keepalive()
        if profile.offboard_needs_stream:
            await asyncio.sleep(self.offboard_prime_s)  # the keep-alive streams zero velocity meanwhile
        # The zero-velocity stream must not time out while the mode change is still being
        # retried (a lossy link can take longer than keepalive_max_s to confirm OFFBOARD).
        self._mode_change_pending = True
        try:
            await self.set_mode(profile.offboard_mode)
        except BaseException:
            await self._stop_keepalive()
            raise
        finally:
            self._mode_change_pending = False
            self._keepalive_since_s = self._clock()

    def send_velocity_ned(self, vel_ned_m_s: Iterable[float]) -> None:
        """Send one velocity setpoint (NED, m/s, LOCAL_NED frame). Never blocks; raises on NaN/inf."""
        v = vel_ned_m_s
        if isinstance(v, np.ndarray):
            v = v.reshape(-1).tolist()  # plain floats from here: cheaper than numpy checks every tick
        try:
            vx, vy, vz = v
            vx, vy, vz = float(vx), float(vy), float(vz)
        except (TypeError, ValueError):
            try:  # any other shape numpy flattens to 3 numbers, as before
                vx, vy, vz = np.asarray(vel_ned_m_s, dtype=float).reshape(3).tolist()
            except (TypeError, ValueError):
                vx = vy = vz = math.nan
        if not (math.isfinite(vx) and math.isfinite(vy) and math.isfinite(vz)):
            raise ValueError(f"velocity setpoint must be 3 finite numbers (NED m/s), got {vel_ned_m_s!r}")
        self._last_setpoint_s = self._clock()
        self._send_velocity(vx, vy, vz)
        self._counters["setpoints_sent"] += 1

    def _send_velocity(self, vx: float, vy: float, vz: float) -> None:
        """Pack into the preallocated frame (`agent.fc.setpoint`) and send; logged when sent."""
        target = self.link.target_system
        profile = self.profile
        if target is None or profile is None:
            self._counters["setpoints_dropped"] += 1
            return
        packer = self._setpoint_packer
        frame_kind, mask = mavlink.MAV_FRAME_LOCAL_NED, profile.velocity_type_mask
        if packer is None or not packer.matches(target, self.link.target_component, frame_kind, mask):
            packer = self._setpoint_packer = VelocitySetpointPacker(
                self.link.mav, target, self.link.target_component, frame_kind, mask)
        now_s = self._clock()
        time_boot_ms = int((now_s - self._t0_s) * 1000.0) & 0xFFFFFFFF
        try:
            frame = packer.frame(time_boot_ms, vx, vy, vz)
        except (struct.error, OverflowError):  # finite but beyond float32 (as pymavlink's pack refuses it)
            log.exception("cannot pack a velocity setpoint (%g, %g, %g)", vx, vy, vz)
            self._counters["setpoints_dropped"] += 1
            return
        if self.link.send_frame(frame):
            self.setpoint_log.append(now_s, (vx, vy, vz))
        else:
            self._counters["setpoints_dropped"] += 1

    def _start_keepalive(self) -> None:
        # (Re)starting offboard opens a fresh keep-alive window even if an earlier one ran out.
        self._keepalive_since_s = self._clock()
        if self._keepalive_task is None or self._keepalive_task.done():
            self._keepalive_task = asyncio.get_running_loop().create_task(
                self._keepalive_loop(), name=f"setpoint keep-alive {self.url}"
            )

    async def _stop_keepalive(self) -> None:
        task, self._keepalive_task = self._keepalive_task, None
        if task is not None:
            task.cancel()
            try:
                await task
            except asyncio.CancelledError:
                pass

    async def _keepalive_loop(self) -> None:
        warned = False
        while True:
            now = self._clock()
            last = self._last_setpoint_s
            quiet_since = self._keepalive_since_s if last is None or last < self._keepalive_since_s else last
            silent_s = now - quiet_since
            if silent_s >= self.keepalive_gap_s:
                if self.keepalive_max_s is None or silent_s <= self.keepalive_max_s or self._mode_change_pending:
                    self._send_velocity(0.0, 0.0, 0.0)
                    self._counters["setpoints_keepalive"] += 1
                    warned = False
                elif not warned:
                    warned = True
                    log.error(
                        "%s: no setpoint from the agent for %.1f s; stopped zero-velocity keep-alive, "
                        "the autopilot's offboard-loss failsafe takes over",
                        self.url,
                        silent_s,
                    )
                await asyncio.sleep(self.keepalive_period_s)
            else:  # the caller is sending: look again when its silence could first reach the gap
                await asyncio.sleep(min(max(self.keepalive_gap_s - silent_s, 1e-3), self.keepalive_gap_s))

    async def land(self) -> None:
        """Switch to the profile's land mode (confirmed). Use wait_landed() to wait for touchdown."""
        profile = self._require_profile()
        await self._stop_keepalive()
        await self.set_mode(profile.land_mode)

    async def return_to_launch(self) -> None:
        profile = self._require_profile()
        await self._stop_keepalive()
        await self.set_mode(profile.rtl_mode)

    async def hold(self) -> None:
        """Position hold by the autopilot itself (no companion input needed)."""
        profile = self._require_profile()
        await self._stop_keepalive()
        await self.set_mode(profile.hold_mode)

    async def wait_landed(self, timeout_s: float, disarmed: bool = True) -> None:
        """Wait until on the ground (and, by default, disarmed); raises FlightControllerError on timeout."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while True:
            s = self.state()
            if s is not None and s.landed and (not disarmed or not s.armed):
                return
            if loop.time() > deadline:
                raise FlightControllerError(f"{self.url}: not landed{' and disarmed' if disarmed else ''} after {timeout_s:.0f} s")
            await asyncio.sleep(0.05)

    def telemetry_rates_hz(self) -> dict[str, float]:
        """Every message the agent asks the autopilot for and its rate (Hz): the common set, the
        profile's extras, then any `set_stream_rates` overrides."""
        wanted = {name: (self.telemetry_rate_hz if hz is None else hz) for name, hz in self.TELEMETRY_RATES_HZ.items()}
        if self.profile is not None:
            wanted.update(self.profile.extra_streams_hz)
        wanted.update(self._rate_overrides)
        return wanted

    def set_stream_rates(self, rates_hz: dict[str, float]) -> None:
        """Ask for these messages at these rates (Hz) from now on; kept like the others."""
        for name, hz in rates_hz.items():
            if getattr(mavlink, f"MAVLINK_MSG_ID_{name}", None) is None:
                raise ValueError(f"unknown MAVLink message {name!r}")
            check_rate_hz(name, hz)
        self._rate_overrides.update(rates_hz)
        self._update_decode_ids()
        if self.streams is not None:
            self.streams = self._new_stream_keeper()

    def _new_stream_keeper(self) -> StreamKeeper:
        groups = self.profile.data_stream_groups if self.profile is not None else {}
        return StreamKeeper(self.telemetry_rates_hz(), groups)

    async def _keep_streams(self) -> None:
        """Ask for the streams as soon as the autopilot is known, and again after a reconnect or
        whenever one goes missing or comes far too slowly (`agent.fc.streams`)."""
        was_up = False
        while True:
            try:
                up = self.link_up and self.profile is not None
                if up and self.streams is None:
                    self.streams = self._new_stream_keeper()
                if up and not was_up and self.streams is not None:
                    self.streams.link_up()
                was_up = up
                if up and self.streams is not None:
                    await self._send_stream_requests(self.streams)
            except asyncio.CancelledError:
                raise
            except Exception:  # the keeper must outlive any single failure
                log.exception("%s: keeping telemetry streams failed; trying again", self.url)
            await asyncio.sleep(STREAM_CHECK_PERIOD_S)

    async def _send_stream_requests(self, keeper: StreamKeeper) -> None:
        t = self.telemetry
        for req in keeper.due(self._clock(), t.counts, t.last_stamp_s):
            self._counters["stream_requests"] += 1
            if req.method == METHOD_DATA_STREAM:
                log.info("%s: REQUEST_DATA_STREAM %d at %.0f Hz (for %s)", self.url, req.group, req.rate_hz, req.name)
                target = self.link.target_system
                if target is not None:
                    self.link.send(self.link.mav.request_data_stream_encode(
                        target, self.link.target_component, req.group, max(1, round(req.rate_hz)), 1))
                continue
            msg_id = _msg_id(req.name)
            try:
                result = await self.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, req.interval_us),
                                                 retries=0)
            except CommandTimeout:
                result = None  # judged by what arrives
            refused = result in (mavlink.MAV_RESULT_UNSUPPORTED, mavlink.MAV_RESULT_DENIED, mavlink.MAV_RESULT_FAILED)
            keeper.on_interval_answer(req.name, answered=result is not None, refused=refused)
            level = logging.WARNING if refused else logging.DEBUG
            log.log(level, "%s: SET_MESSAGE_INTERVAL %s at %.1f Hz: %s", self.url, req.name, req.rate_hz,
                    "no ACK" if result is None else result_name(result))

    # --- reception (runs in the transport callback: keep it short) -----------------------------
    def _update_decode_ids(self) -> None:
        """Decode what telemetry, commands and the stream requests use; skip the rest unread."""
        names = set(self.EVENT_MESSAGES) | set(self.STATE_MESSAGES) | set(self.telemetry_rates_hz())
        names |= {n.removeprefix("_on_") for n in dir(TelemetryTracker) if n.startswith("_on_")}
        self.link.decode_ids = frozenset(_msg_id(n) for n in names)

    def _on_superseded(self, msg_id: int, stamp_s: float) -> None:
        entry = mavlink.mavlink_map.get(msg_id)
        if entry is not None:
            self.telemetry.note_superseded(entry.msgname)

    def _on_message(self, msg: object, stamp_s: float) -> None:
        if msg.get_srcComponent() != self.link.target_component:
            return  # another component of the vehicle (gimbal, camera): not the autopilot's state
        mtype = msg.get_type()
        if mtype == "HEARTBEAT" and self.telemetry.heartbeat_count == 0:
            self._resolve_profile(msg.autopilot)
        self.telemetry.update(msg, stamp_s)
        if mtype == "HEARTBEAT":
            item = (self.telemetry.armed, self.telemetry.mode)
            for q in self._heartbeat_queues:
                q.put_nowait(item)
        elif mtype == "STATUSTEXT":
            # The autopilot's own words (e.g. "PreArm: GPS not healthy"): what an operator needs.
            text = msg.text.decode("utf-8", "replace") if isinstance(msg.text, bytes) else str(msg.text)
            level = logging.ERROR if msg.severity <= 3 else logging.WARNING if msg.severity == 4 else logging.INFO
            log.log(level, "%s says: %s", self.url, text.rstrip("\x00"))
        elif mtype == "PARAM_VALUE":
            for fut in self._param_waiters.pop(str(msg.param_id), []):
                if not fut.done():
                    fut.set_result(msg)
        elif mtype == "COMMAND_ACK":
            own = self.link.mav.srcSystem
            if msg.target_system not in (0, own):
                return  # an ACK for another GCS
            q = self._ack_queues.get(msg.command)
            if q is None:
                self._counters["acks_unexpected"] += 1
            else:
                q.put_nowait(msg)

    def _resolve_profile(self, mav_autopilot: int) -> None:
        found = pf.profile_for_autopilot(mav_autopilot)
        if self.profile is not None:
            if found is not self.profile:
                log.warning(
                    "%s: profile %s was requested but the autopilot reports type %d; using %s as asked",
                    self.url, self.profile.name, mav_autopilot, self.profile.name,
                )
            return
        if found is None:
            self._profile_error = (
                f"flight controller at {self.url} reports autopilot type {mav_autopilot}, which has no profile; "
                f"pass --profile {'|'.join(sorted(pf.PROFILES))}"
            )
            log.error(self._profile_error)
            return
        self.profile = found
        self.telemetry.profile = found
        self._update_decode_ids()
        log.info("%s: autopilot profile %s", self.url, found.name)
