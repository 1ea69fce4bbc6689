"""Identifying the vehicle's velocity response: the probe after take-off, and the closed-loop check.

The probe is a few seconds of velocity steps flown right after take-off (through the safety
filter; the tick asks `probe_command`); its fit is adopted (agent.runtime.vehicle_response).
Once a second in flight the health task feeds what was sent and measured since the last time to
the identifier, whose closed-loop fits are recorded as a check.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np

from agent.control.response import ResponseIdentifier, ResponseProbe
from agent.runtime.mission import Phase
from agent.runtime.vehicle_response import ResponseModel
from agent.runtime.view import EventSink

log = logging.getLogger(__name__)


class Identification:
    def __init__(self, cfg: Any, fc: Any, model: ResponseModel, events: EventSink) -> None:
        r = cfg.response
        self.fc = fc
        self.model = model
        self._events = events
        self.identifier = ResponseIdentifier()
        #: None: no probe (response.identify off, or probe_speed_m_s 0).
        self.probe = ResponseProbe(r.probe_speed_m_s, r.probe_step_s) if r.identify and r.probe_speed_m_s > 0 else None
        self._probe_started_s: float | None = None  # set when offboard flight begins
        self._cmd_s = -math.inf
        self._meas_s = -math.inf

    def start_probe(self, now_s: float) -> None:
        """Offboard flight began: the tick flies the probe from now on, then fits it."""
        if self.probe is not None:
            self._probe_started_s = now_s

    def probe_command(self, now_s: float) -> np.ndarray | None:
        """The probe's velocity while it runs; at its end, fit it and adopt what it shows."""
        if self.probe is None or self._probe_started_s is None:
            return None
        cmd = self.probe.command(now_s - self._probe_started_s)
        if cmd is None:
            self._probe_started_s = None
            self._finish_probe(now_s)
        return cmd

    def _finish_probe(self, now_s: float) -> None:
        self._feed()
        fits = self.identifier.fit(now_s)
        changed = self.model.update(fits, now_s, probe=True)
        text = ", ".join(f"{a}: " + (f"tau {f.tau_s:.2f} s, dead time {f.dead_time_s:.2f} s, gain {f.gain:.2f}"
                                     if f is not None and f.accepted else (f.reason if f is not None else "no data"))
                         for a, f in fits.items())
        log.info("response probe done: %s%s", text, "" if changed else "; model unchanged")
        self._events("response", f"probe: {text}")

    def identify(self, now_s: float, phase: Phase) -> None:
        """Once a second: feed the identifier what was sent and measured since the last time, fit,
        and let the response model record it (closed-loop fits are a check, the probe's are
        adopted). Outside offboard flight the autopilot, not our setpoints, moves the vehicle: no data."""
        fc = self.fc
        profile = fc.profile
        flying = phase is Phase.FLY and profile is not None and fc.mode == profile.offboard_mode
        if not flying:
            self.identifier.reset()
            self._cmd_s = self._meas_s = now_s
            return
        self._feed()
        if self.model.update(self.identifier.fit(now_s), now_s):
            r = self.model.current
            self._events("response", f"identified tau_xy {r.tau_xy_s:.2f} s, dead time {r.dead_time_xy_s:.2f} s, "
                                     f"tau_z {r.tau_z_s:.2f} s")

    def _feed(self) -> None:
        """What was sent and measured since the last feed, into the identifier."""
        fc = self.fc
        cmd_t, cmds = fc.setpoint_log.since(self._cmd_s, include_before=False)
        for t, u in zip(cmd_t, cmds):
            self.identifier.add_command(t, u)
        meas_t, meas = fc.telemetry.velocity_log.since(self._meas_s, include_before=False)
        for t, v in zip(meas_t, meas):
            self.identifier.add_measurement(t, v)
        if cmd_t.size:
            self._cmd_s = float(cmd_t[-1])
        if meas_t.size:
            self._meas_s = float(meas_t[-1])
