"""Ground truth for external autopilots: their own position reports, read passively.

Why not the agents' reports: a run is judged on what the vehicles did, and a bug in the agent's
telemetry handling must not judge itself. So swarm-sim reads each autopilot's GLOBAL_POSITION_INT
on a link of its own, one the agents do not use, and never sends a byte on it: ArduCopter SITL's
passive monitor port (SERIAL2, TCP 5762+10i, streams unasked), PX4's GCS port (UDP 14550, every
instance sends there). Positions are converted to the swarm's shared NED frame and resampled,
interpolated between reports (PX4 sends them at about 5 Hz on that link), onto one clock.
"""

from __future__ import annotations

import asyncio
import logging
import os
import threading
import time
from typing import Sequence

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from agent.fc.transport import make_transport  # noqa: E402
from agent.geo import GeoPoint, geodetic_to_ned  # noqa: E402
from agent.sim import runreport as rr  # noqa: E402

log = logging.getLogger(__name__)

MAV_MODE_FLAG_SAFETY_ARMED = 128
#: A vehicle whose last report is older than this is unknown (NaN), not frozen in place.
MAX_GAP_S = 1.0


class AutopilotTap:
    """Passive readers of the autopilots at `urls` (one thread, its own event loop); never sends."""

    def __init__(self, urls: Sequence[str], origin: GeoPoint, ids: Sequence[int]) -> None:
        self.urls = tuple(urls)
        self.origin = origin
        self.ids = tuple(sorted(ids))
        self._lock = threading.Lock()
        self._samples: list[tuple[float, int, float, float, float]] = []
        self._armed: list[tuple[float, int, bool]] = []
        self._landed: list[tuple[float, int, bool]] = []  # EXTENDED_SYS_STATE: on the ground?
        self._counts: dict[int, int] = {}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._stop: asyncio.Event | None = None
        self._started = threading.Event()
        self.errors: list[str] = []

    # --- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="autopilot tap", daemon=True)
        self._thread.start()
        self._started.wait(5.0)

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(5.0)

    def _run(self) -> None:
        self._loop = asyncio.new_event_loop()
        try:
            self._loop.run_until_complete(self._main())
        finally:
            self._loop.close()

    async def _main(self) -> None:
        self._stop = asyncio.Event()
        transports = []
        for url in self.urls:
            parser = mavlink.MAVLink(None)
            parser.robust_parsing = True
            t = make_transport(url)
            try:
                await t.open(lambda data, _boundary, p=parser: self._on_data(p, data))
            except OSError as e:
                self.errors.append(f"{url}: {e}")
                log.warning("autopilot tap cannot open %s: %s", url, e)
                continue
            transports.append(t)
        self._started.set()
        await self._stop.wait()
        for t in transports:
            await t.close()

    # --- reception -----------------------------------------------------------------------------
    def _on_data(self, parser: mavlink.MAVLink, data: bytes) -> None:
        now = time.monotonic()
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception:  # garbage on a monitor link must not end the tap
            return
        for m in msgs:
            kind = m.get_type()
            if m.get_srcComponent() != 1:
                continue
            sysid = m.get_srcSystem()
            if kind == "GLOBAL_POSITION_INT":
                if m.lat == 0 and m.lon == 0:
                    continue  # no position yet (ArduCopter before its GPS)
                try:
                    n, e, d = geodetic_to_ned(self.origin, GeoPoint(m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3))
                except ValueError:
                    continue
                with self._lock:
                    self._samples.append((now, sysid, float(n), float(e), float(d)))
                    self._counts[sysid] = self._counts.get(sysid, 0) + 1
            elif kind == "HEARTBEAT" and m.autopilot != mavlink.MAV_AUTOPILOT_INVALID:
                with self._lock:
                    self._armed.append((now, sysid, bool(m.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)))
            elif kind == "EXTENDED_SYS_STATE" and m.landed_state != mavlink.MAV_LANDED_STATE_UNDEFINED:
                with self._lock:
                    self._landed.append((now, sysid, m.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND))

    def wait_disarmed(self, timeout_s: float) -> bool:
        """Wait (bounded) until every vehicle's latest HEARTBEAT says disarmed: the run ends when
        the agents say so, and the monitor links' 1 Hz heartbeats may not have shown it yet."""
        deadline = time.monotonic() + timeout_s
        while True:
            with self._lock:
                last = {sysid: armed for _t, sysid, armed in self._armed}
            if all(last.get(i) is False for i in self.ids):
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.1)

    def counts(self) -> dict[int, int]:
        with self._lock:
            return dict(self._counts)

    # --- the result ------------------------------------------------------------------------------
    def truth(self, t0_s: float, period_s: float = 0.05) -> rr.Truth:
        """Every vehicle on one clock (seconds since `t0_s`), interpolated between its reports."""
        with self._lock:
            samples = list(self._samples)
            armed = list(self._armed)
            landed = list(self._landed)
        return truth_from_reports(samples, armed, self.ids, t0_s, period_s, landed)


def truth_from_reports(
    samples: Sequence[tuple[float, int, float, float, float]],
    armed: Sequence[tuple[float, int, bool]],
    ids: Sequence[int],
    t0_s: float,
    period_s: float = 0.05,
    landed: Sequence[tuple[float, int, bool]] = (),
) -> rr.Truth:
    """(t, id, n, e, d) reports -> Truth on a `period_s` grid from the first to the last report,
    times relative to `t0_s`; linear between two reports at most MAX_GAP_S apart, NaN elsewhere.
    `armed` and `landed` (t, id, flag) are held from one report to the next."""
    ids = tuple(sorted(ids))
    if not samples:
        return rr.Truth(np.zeros(0), ids, np.zeros((0, len(ids), 3)), source="autopilot-monitor")
    t_first = min(s[0] for s in samples)
    t_last = max(s[0] for s in samples)
    # A disarm or landed report just after the last position (the run ends on the agents' word,
    # and a 1 Hz heartbeat may be the last thing heard) still counts: the grid runs on to it,
    # the last position held, as any position is held across a gap up to MAX_GAP_S.
    t_flags = [f[0] for f in (*armed, *landed) if t_last < f[0] <= t_last + MAX_GAP_S]
    t_last = max([t_last, *t_flags])
    grid = np.arange(t_first, t_last + period_s, period_s)  # the last point at or after every report
    pos = np.full((grid.size, len(ids), 3), np.nan)
    arm = np.zeros((grid.size, len(ids)), dtype=bool)
    on_ground = np.full((grid.size, len(ids)), -1, dtype=np.int8)
    for k, vid in enumerate(ids):
        rows = np.array(sorted((s[0], s[2], s[3], s[4]) for s in samples if s[1] == vid)).reshape(-1, 4)
        if rows.shape[0]:
            j = np.clip(np.searchsorted(rows[:, 0], grid, side="right") - 1, 0, rows.shape[0] - 1)
            j1 = np.minimum(j + 1, rows.shape[0] - 1)
            t_a, t_b = rows[j, 0], rows[j1, 0]
            w = np.where(t_b > t_a, (grid - t_a) / np.where(t_b > t_a, t_b - t_a, 1.0), 0.0)
            w = np.clip(w, 0.0, 1.0)[:, None]
            p = rows[j, 1:] + w * (rows[j1, 1:] - rows[j, 1:])
            gap = np.where(t_b > t_a, t_b - t_a, grid - t_a)
            ok = (grid >= rows[0, 0]) & (grid <= rows[-1, 0] + MAX_GAP_S) & (gap <= MAX_GAP_S)
            pos[ok, k] = p[ok]
        for flags, out, default in ((armed, arm, False), (landed, on_ground, -1)):
            rows_f = sorted((a[0], a[2]) for a in flags if a[1] == vid)
            if rows_f:
                ft = np.array([r[0] for r in rows_f])
                fv = np.array([r[1] for r in rows_f]).astype(out.dtype)
                j = np.searchsorted(ft, grid, side="right") - 1
                out[:, k] = np.where(j >= 0, fv[np.clip(j, 0, None)], default)
    return rr.Truth(grid - t0_s, ids, pos, armed=arm, source="autopilot-monitor", on_ground=on_ground)
