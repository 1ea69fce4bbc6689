"""Which vehicle model the controller flies with: the prior (profile or config pin), then what this
drone measured of itself. Pure: fits come in, a model and a record of what happened go out.

Why a separate judge on top of `ResponseIdentifier`: a fit is only as good as its data, and every
model change rebuilds the MPC. The data that can be trusted is a designed experiment: the probe,
a few seconds of velocity steps the agent flies in hover right after take-off (through the safety
filter). Closed-loop formation data is not: the autopilot's acceleration and jerk limits make its
response amplitude-dependent, and on real ArduCopter a formation in a limit cycle fitted tau at
1.1 s (the steps say 0.45 s), a model that fed the cycle. So probe fits are adopted (clamped to
bounds a real multirotor's velocity loop lies in, if they differ enough to matter, and by default
only where they show more lag than the prior: `slower_only`); closed-loop fits are recorded as a
check on the model in flight, and adopted only when `closed_loop_agree` is set and that many agree.
"""

from __future__ import annotations

import logging
import math
import statistics
from dataclasses import dataclass, field, replace
from typing import Mapping

from agent.control.response import AxisFit, VelocityResponse

log = logging.getLogger(__name__)

#: Bounds of a believable velocity loop (s). Outside them the data, not the vehicle, is wrong.
TAU_XY_BOUNDS_S = (0.1, 2.0)
TAU_Z_BOUNDS_S = (0.05, 2.0)
DEAD_TIME_BOUNDS_S = (0.0, 0.6)


@dataclass(frozen=True, slots=True)
class ResponseEvent:
    """A model adopted (or the prior set): for the log, the flight log and the report."""

    stamp_s: float
    response: VelocityResponse
    source: str  # "profile px4", "config", "identified"
    fits_used: int = 0


def _clamp(x: float, bounds: tuple[float, float]) -> float:
    return min(bounds[1], max(bounds[0], x))


def _weighted(fits: list[AxisFit], attr: str) -> float:
    w = [f.excitation_m_s for f in fits]
    return sum(getattr(f, attr) * wi for f, wi in zip(fits, w)) / sum(w)


@dataclass
class ResponseModel:
    """The model in use (`current`), starting from `prior`; `identify` False pins it."""

    prior: VelocityResponse
    identify: bool = True
    source: str = "prior"
    #: Closed-loop fits adopted once this many agree (None: recorded only), and how big a
    #: change is worth a rebuild.
    closed_loop_agree: int | None = None
    min_tau_change: float = 0.10  # relative
    #: Adopt a measured time constant or dead time only where it is larger than the prior's: the
    #: prior is fitted conservatively (ArduCopter: to 2 m/s steps, where its shaped input answers
    #: latest), and a smaller measured lag (a 0.7 m/s probe on ArduCopter: dead time 0.27 s against
    #: 0.38 s) turned the formation into a limit cycle on the real vehicle and in the mock fitted to
    #: it. A slower vehicle than its profile (heavier airframe, other tuning) is always adopted.
    slower_only: bool = True
    min_dead_time_change_s: float = 0.03
    current: VelocityResponse = field(init=False)
    events: list[ResponseEvent] = field(default_factory=list)
    _candidates_xy: list[tuple[float, float]] = field(default_factory=list)
    _candidates_z: list[tuple[float, float]] = field(default_factory=list)
    last_fits: Mapping[str, AxisFit | None] = field(default_factory=dict)
    probe_fits: Mapping[str, AxisFit | None] = field(default_factory=dict)
    fits_accepted: int = 0
    fits_seen: int = 0

    def __post_init__(self) -> None:
        self.current = self.prior
        self.events.append(ResponseEvent(0.0, self.prior, self.source))

    def set_prior(self, prior: VelocityResponse, source: str, now_s: float) -> None:
        """A better prior became known (the autopilot's profile, once its heartbeat said which)."""
        if self.events and self.events[-1].source == "identified":
            return  # what was measured beats any prior
        self.prior = prior
        self.source = source
        if prior != self.current:
            self.current = prior
            self.events.append(ResponseEvent(now_s, prior, source))

    def update(self, fits: Mapping[str, AxisFit | None], now_s: float, probe: bool = False) -> bool:
        """Take one round of fits (`probe`: from the designed experiment); True when the model in
        use changed."""
        agree = 1 if probe else self.closed_loop_agree
        if probe:
            self.probe_fits = dict(fits)
        else:
            self.last_fits = dict(fits)
        horizontal = [f for a in ("north", "east") if (f := fits.get(a)) is not None and f.accepted]
        vertical = fits.get("down")
        self.fits_seen += 1
        keep = agree or 1
        if probe:  # a designed experiment starts the evidence afresh
            self._candidates_xy.clear()
            self._candidates_z.clear()
        if horizontal:
            self.fits_accepted += 1
            self._candidates_xy.append((_weighted(horizontal, "tau_s"), _weighted(horizontal, "dead_time_s")))
            del self._candidates_xy[:-keep]
        if vertical is not None and vertical.accepted:
            self._candidates_z.append((vertical.tau_s, vertical.dead_time_s))
            del self._candidates_z[:-keep]
        if not self.identify or agree is None:
            return False
        return self._adopt(agree, now_s, "probe" if probe else "closed loop")

    def _adopt(self, agree: int, now_s: float, what: str) -> bool:
        new = self.current
        floor = self.prior if self.slower_only else None
        if len(self._candidates_xy) >= agree:
            tau = _clamp(statistics.median(c[0] for c in self._candidates_xy), TAU_XY_BOUNDS_S)
            dead = _clamp(statistics.median(c[1] for c in self._candidates_xy), DEAD_TIME_BOUNDS_S)
            if floor is not None:
                tau, dead = max(tau, floor.tau_xy_s), max(dead, floor.dead_time_xy_s)
            if self._differs(self.current.tau_xy_s, tau, self.current.dead_time_xy_s, dead):
                new = replace(new, tau_xy_s=tau, dead_time_xy_s=dead)
        if len(self._candidates_z) >= agree:
            tau = _clamp(statistics.median(c[0] for c in self._candidates_z), TAU_Z_BOUNDS_S)
            dead = _clamp(statistics.median(c[1] for c in self._candidates_z), DEAD_TIME_BOUNDS_S)
            if floor is not None:
                tau, dead = max(tau, floor.tau_z_s), max(dead, floor.dead_time_z_s)
            if self._differs(self.current.tau_z_s, tau, self.current.dead_time_z_s, dead):
                new = replace(new, tau_z_s=tau, dead_time_z_s=dead)
        if new == self.current:
            return False
        log.info("vehicle response identified (%s): tau_xy %.2f s, dead time %.2f s, tau_z %.2f s "
                 "(was %.2f / %.2f / %.2f, %s)", what, new.tau_xy_s, new.dead_time_xy_s, new.tau_z_s,
                 self.current.tau_xy_s, self.current.dead_time_xy_s, self.current.tau_z_s, self.source)
        self.current = new
        self.source = "identified"
        self.events.append(ResponseEvent(now_s, new, "identified", agree))
        return True

    def _differs(self, tau0: float, tau1: float, d0: float, d1: float) -> bool:
        return abs(tau1 - tau0) > self.min_tau_change * tau0 or abs(d1 - d0) > self.min_dead_time_change_s

    def summary(self) -> dict:
        """For loop_stats.json and the report."""
        def fit_dict(f: AxisFit | None) -> dict | None:
            if f is None:
                return None
            return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                    for k, v in (("tau_s", f.tau_s), ("dead_time_s", f.dead_time_s), ("gain", f.gain),
                                 ("nrmse", f.nrmse), ("excitation_m_s", f.excitation_m_s),
                                 ("accepted", f.accepted), ("reason", f.reason))}

        def resp(r: VelocityResponse) -> dict:
            return {"tau_xy_s": r.tau_xy_s, "dead_time_xy_s": r.dead_time_xy_s, "tau_z_s": r.tau_z_s,
                    "dead_time_z_s": r.dead_time_z_s}

        return {
            "identify": self.identify,
            "source": self.source,
            "current": resp(self.current),
            "prior": resp(self.prior),
            "fits_seen": self.fits_seen,
            "fits_accepted": self.fits_accepted,
            "probe_fits": {a: fit_dict(f) for a, f in self.probe_fits.items()},
            "last_fits": {a: fit_dict(f) for a, f in self.last_fits.items()},
            "events": [{"t_s": e.stamp_s, "source": e.source, **resp(e.response)} for e in self.events],
        }
