"""Many vehicles on one physics clock, with ground truth and a separation monitor.

Why: tests and the demo judge safety from what really happened, never from what
the agents believe. So the world, not the vehicles' estimates, records every
vehicle's true position at a fixed rate and checks the minimum pairwise true
separation at every physics step (with closest-point-of-approach interpolation
between steps, so a fast crossing cannot slip between two samples). A collision
(true separation below ``collision_radius_m``) is logged at ERROR level and
passed to a callback.

Pure apart from ``World.write`` (file output) and ``load_world_config``
(reads one YAML file). No clock: ``step()`` advances ``time_s`` by exactly
``physics_dt_s``; the caller (the server) paces it against wall time.

Truth file formats (``World.write``):
  * ``<prefix>.truth.npz``: ``times_s`` (T,), ``pos_ned_m`` (T, K, 3), ``vel_ned_m_s``
    (T, K, 3), ``armed`` (T, K) and ``meta`` (a JSON string: ids, min separation, pair,
    time, collisions, collision_radius_m, source) - the same layout as
    ``agent.sim.runreport.read_truth_npz`` reads;
  * ``<prefix>.truth.csv``: one row per (sample, vehicle), long format;
  * ``<prefix>.summary.json``: :meth:`World.summary`.
"""

from __future__ import annotations

import itertools
import json
import logging
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence, TextIO

import numpy as np

from agent.geo import GeoPoint, ned_to_geodetic_many
from sitl_mock.vehicle import Vehicle, VehicleParams

log = logging.getLogger(__name__)


# ----------------------------------------------------------------- monitor
@dataclass(slots=True)
class CollisionEvent:
    """One episode of a pair closer than the collision radius (mutable until it ends)."""

    pair: tuple[int, int]
    start_s: float
    min_separation_m: float
    min_time_s: float
    end_s: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "pair": list(self.pair),
            "start_s": self.start_s,
            "end_s": self.end_s,
            "min_separation_m": self.min_separation_m,
            "min_time_s": self.min_time_s,
        }


class SeparationMonitor:
    """Minimum pairwise true separation over a run, per pair and overall, and collisions.

    ``update(t, pos)`` is fed positions (K, 3) in id order. Between consecutive updates
    the motion is taken as linear and each pair's closest point of approach inside the
    interval is used, so the minimum is not limited by the update rate.
    """

    def __init__(
        self,
        ids: Sequence[int],
        collision_radius_m: float = 0.5,
        on_collision: Callable[[CollisionEvent], None] | None = None,
    ) -> None:
        if not (math.isfinite(collision_radius_m) and collision_radius_m >= 0):
            raise ValueError(f"collision_radius_m must be a finite number >= 0, got {collision_radius_m!r}")
        self.ids = tuple(int(i) for i in ids)
        if len(set(self.ids)) != len(self.ids):
            raise ValueError(f"duplicate vehicle ids: {self.ids}")
        self.collision_radius_m = float(collision_radius_m)
        self.on_collision = on_collision
        self._iu, self._ju = np.triu_indices(len(self.ids), k=1)
        n_pairs = self._iu.size
        self.pair_min_m = np.full(n_pairs, np.inf)
        self.pair_min_time_s = np.full(n_pairs, np.nan)
        self._in_collision = np.zeros(n_pairs, dtype=bool)
        self._open: dict[int, CollisionEvent] = {}
        self.collisions: list[CollisionEvent] = []
        self.min_separation_m = math.inf
        self.min_pair: tuple[int, int] | None = None
        self.min_time_s: float | None = None
        self._prev_t: float | None = None
        self._prev_rel: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    @property
    def collision_count(self) -> int:
        return len(self.collisions)

    def update(self, time_s: float, pos_ned_m: np.ndarray) -> None:
        """Feed the true positions (K, 3), id order, at ``time_s`` (coordinate-major maths:
        three length-P vectors are ~2x faster than (P, 3) arrays for P ~ 1000 pairs)."""
        if self._iu.size == 0:
            return
        pos = np.asarray(pos_ned_m, dtype=float)
        iu, ju = self._iu, self._ju
        x, y, z = pos[:, 0], pos[:, 1], pos[:, 2]
        rx, ry, rz = x[iu] - x[ju], y[iu] - y[ju], z[iu] - z[ju]
        t1 = float(time_s)
        if self._prev_rel is None or self._prev_t is None:
            d = np.sqrt(rx * rx + ry * ry + rz * rz)
            t_at = np.full(d.shape, t1)
        else:
            ax, ay, az = self._prev_rel
            dx, dy, dz = rx - ax, ry - ay, rz - az
            dr2 = dx * dx + dy * dy + dz * dz
            s = -(ax * dx + ay * dy + az * dz)
            np.maximum(dr2, 1e-18, out=dr2)
            s /= dr2
            np.clip(s, 0.0, 1.0, out=s)
            cx, cy, cz = ax + s * dx, ay + s * dy, az + s * dz
            d = np.sqrt(cx * cx + cy * cy + cz * cz)
            t_at = self._prev_t + s * (t1 - self._prev_t)
        self._prev_t = t1
        self._prev_rel = (rx, ry, rz)

        better = d < self.pair_min_m
        if better.any():
            self.pair_min_m[better] = d[better]
            self.pair_min_time_s[better] = t_at[better]
            k = int(np.argmin(d))
            if d[k] < self.min_separation_m:
                self.min_separation_m = float(d[k])
                self.min_pair = (self.ids[iu[k]], self.ids[ju[k]])
                self.min_time_s = float(t_at[k])

        inside = d < self.collision_radius_m
        if self._open or inside.any():
            self._track_collisions(inside, d, t_at, t1)

    def _track_collisions(self, inside: np.ndarray, d: np.ndarray, t_at: np.ndarray, time_s: float) -> None:
        for k in np.nonzero(inside & ~self._in_collision)[0]:
            k = int(k)
            pair = (self.ids[self._iu[k]], self.ids[self._ju[k]])
            ev = CollisionEvent(pair, float(t_at[k]), float(d[k]), float(t_at[k]))
            self._open[k] = ev
            self.collisions.append(ev)
            log.error(
                "COLLISION: vehicles %d and %d are %.3f m apart at t=%.3f s (radius %.2f m)",
                pair[0], pair[1], d[k], t_at[k], self.collision_radius_m,
            )  # fmt: skip
            if self.on_collision is not None:
                try:
                    self.on_collision(ev)
                except Exception:  # a broken observer must not stop the physics
                    log.exception("on_collision callback failed for %s", pair)
        for k, ev in list(self._open.items()):
            if d[k] < ev.min_separation_m:
                ev.min_separation_m = float(d[k])
                ev.min_time_s = float(t_at[k])
            if not inside[k]:
                ev.end_s = time_s
                del self._open[k]
                log.warning("collision of %d and %d ended at t=%.3f s (closest %.3f m)", *ev.pair, time_s, ev.min_separation_m)
        self._in_collision = inside.copy()

    def closest_pairs(self, n: int = 5) -> list[dict[str, Any]]:
        order = np.argsort(self.pair_min_m)[:n]
        return [
            {
                "pair": [self.ids[self._iu[k]], self.ids[self._ju[k]]],
                "min_separation_m": float(self.pair_min_m[k]),
                "time_s": float(self.pair_min_time_s[k]),
            }
            for k in order
            if math.isfinite(self.pair_min_m[k])
        ]


# ------------------------------------------------------------ ground truth
class GroundTruth:
    """Every vehicle's true position, velocity and armed flag at a fixed rate (growable arrays)."""

    _CHUNK = 1024

    def __init__(self, ids: Sequence[int]) -> None:
        self.ids = tuple(int(i) for i in ids)
        k = len(self.ids)
        self._t = np.empty(self._CHUNK)
        self._x = np.empty((self._CHUNK, k, 6))
        self._armed = np.empty((self._CHUNK, k), dtype=bool)
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def record(self, time_s: float, state: np.ndarray, armed: np.ndarray) -> None:
        if self._n == self._t.shape[0]:
            grow = self._t.shape[0]
            self._t = np.concatenate([self._t, np.empty(grow)])
            self._x = np.concatenate([self._x, np.empty((grow,) + self._x.shape[1:])])
            self._armed = np.concatenate([self._armed, np.empty((grow,) + self._armed.shape[1:], dtype=bool)])
        self._t[self._n] = time_s
        self._x[self._n] = state
        self._armed[self._n] = armed
        self._n += 1

    @property
    def times_s(self) -> np.ndarray:
        return self._t[: self._n].copy()

    @property
    def pos_ned_m(self) -> np.ndarray:
        """(T, K, 3) true positions, world NED."""
        return self._x[: self._n, :, 0:3].copy()

    @property
    def vel_ned_m_s(self) -> np.ndarray:
        return self._x[: self._n, :, 3:6].copy()

    @property
    def armed(self) -> np.ndarray:
        return self._armed[: self._n].copy()


# ------------------------------------------------------------------- world
class World:
    """K vehicles advanced together on one physics clock (``time_s = steps * physics_dt_s``)."""

    def __init__(
        self,
        vehicles: Mapping[int, Vehicle],
        physics_dt_s: float = 0.005,
        collision_radius_m: float = 0.5,
        truth_rate_hz: float = 20.0,
        on_collision: Callable[[CollisionEvent], None] | None = None,
        origin: GeoPoint | None = None,
        separation_every_steps: int = 1,
    ) -> None:
        if not vehicles:
            raise ValueError("World needs at least one vehicle")
        if not (math.isfinite(physics_dt_s) and 0 < physics_dt_s <= 0.05):
            raise ValueError(f"physics_dt_s must be in (0, 0.05], got {physics_dt_s!r}")
        if not (math.isfinite(truth_rate_hz) and 0 < truth_rate_hz <= 1.0 / physics_dt_s):
            raise ValueError(f"truth_rate_hz must be in (0, 1/physics_dt_s], got {truth_rate_hz!r}")
        if int(separation_every_steps) < 1:
            raise ValueError(f"separation_every_steps must be >= 1, got {separation_every_steps!r}")
        self.ids = tuple(sorted(int(i) for i in vehicles))
        self.vehicles: dict[int, Vehicle] = {i: vehicles[i] for i in self.ids}
        self._list = [self.vehicles[i] for i in self.ids]
        self.physics_dt_s = float(physics_dt_s)
        self.truth_rate_hz = float(truth_rate_hz)
        self._truth_every = max(1, round(1.0 / (truth_rate_hz * physics_dt_s)))
        self._sep_every = int(separation_every_steps)
        self.origin = origin
        times = {v.time_s for v in self._list}
        if len(times) != 1:
            raise ValueError(f"vehicles must share one clock to join a World, got times {sorted(times)}")
        #: World time of step 0 (the vehicles' own time: their faults are scheduled on it).
        self.start_time_s = times.pop()
        self.steps = 0
        self.monitor = SeparationMonitor(self.ids, collision_radius_m, on_collision)
        self.truth = GroundTruth(self.ids)
        self._observe(record=True)

    @property
    def time_s(self) -> float:
        return self.start_time_s + self.steps * self.physics_dt_s

    @property
    def collision_radius_m(self) -> float:
        return self.monitor.collision_radius_m

    def _state(self) -> np.ndarray:
        k = len(self._list)
        flat = np.fromiter(itertools.chain.from_iterable(v.truth_tuple() for v in self._list), float, count=6 * k)
        return flat.reshape(k, 6)

    def _observe(self, record: bool) -> None:
        state = self._state()
        t = self.time_s
        self.monitor.update(t, state[:, 0:3])
        if record:
            self.truth.record(t, state, np.array([v.armed for v in self._list]))

    def step(self) -> None:
        """Advance every vehicle by one physics step, then check separation (and record truth)."""
        dt = self.physics_dt_s
        for v in self._list:
            v.step(dt)
        self.steps += 1
        record = self.steps % self._truth_every == 0
        if record or self.steps % self._sep_every == 0:
            self._observe(record)

    def run_until(self, t_s: float) -> None:
        """Step until ``time_s`` reaches ``t_s`` (to the nearest step)."""
        target = round((t_s - self.start_time_s) / self.physics_dt_s)
        while self.steps < target:
            self.step()

    def summary(self) -> dict[str, Any]:
        m = self.monitor
        per_vehicle = {}
        for i, v in self.vehicles.items():
            per_vehicle[str(i)] = {
                "final_pos_ned_m": [float(x) for x in v.truth_tuple()[0:3]],
                "armed": v.armed,
                "landed": v.landed,
                "guidance": v.guidance.value,
                "battery_remaining": v.battery_remaining,
                "last_touchdown_speed_m_s": v.last_touchdown_speed_m_s,
            }
        return {
            "source": "sitl-mock",
            "duration_s": self.time_s - self.start_time_s,
            "time_s": self.time_s,
            "physics_dt_s": self.physics_dt_s,
            "truth_rate_hz": self.truth_rate_hz,
            "truth_samples": len(self.truth),
            "ids": list(self.ids),
            "origin": None
            if self.origin is None
            else {"lat_deg": self.origin.lat_deg, "lon_deg": self.origin.lon_deg, "alt_m": self.origin.alt_m},
            "collision_radius_m": m.collision_radius_m,
            "min_separation_m": m.min_separation_m if math.isfinite(m.min_separation_m) else None,
            "min_separation_pair": list(m.min_pair) if m.min_pair else None,
            "min_separation_time_s": m.min_time_s,
            "collision_count": m.collision_count,
            "collisions": [ev.to_dict() for ev in m.collisions],
            "closest_pairs": m.closest_pairs(5),
            "vehicles": per_vehicle,
        }

    def write(self, path_prefix: str | os.PathLike[str], csv: bool = True) -> dict[str, Path]:
        """Write ``<prefix>.summary.json``, ``<prefix>.truth.npz`` and (optionally) ``<prefix>.truth.csv``.

        Each file is written to a temporary name and renamed, so a reader (or a write on
        demand during the run) never sees half a file. Returns the paths written.
        """
        prefix = Path(path_prefix)
        prefix.parent.mkdir(parents=True, exist_ok=True)
        summary = self.summary()
        paths = {
            "summary": prefix.with_name(prefix.name + ".summary.json"),
            "npz": prefix.with_name(prefix.name + ".truth.npz"),
        }
        _atomic_write_text(paths["summary"], json.dumps(summary, indent=2, allow_nan=False) + "\n")
        meta = {
            "source": "sitl-mock",
            "ids": list(self.ids),
            "min_separation_m": summary["min_separation_m"],
            "min_separation_pair": summary["min_separation_pair"],
            "min_separation_time_s": summary["min_separation_time_s"],
            "collisions": summary["collision_count"],
            "collision_radius_m": summary["collision_radius_m"],
            "physics_dt_s": self.physics_dt_s,
            "origin": summary["origin"],
        }
        tr = self.truth
        _atomic_write_npz(
            paths["npz"],
            times_s=tr.times_s,
            pos_ned_m=tr.pos_ned_m,
            vel_ned_m_s=tr.vel_ned_m_s,
            armed=tr.armed,
            meta=np.array(json.dumps(meta)),
        )
        if csv:
            paths["csv"] = prefix.with_name(prefix.name + ".truth.csv")
            fd, tmp = tempfile.mkstemp(dir=paths["csv"].parent, prefix=paths["csv"].name + ".", suffix=".tmp")
            try:
                with os.fdopen(fd, "w") as f:
                    self._write_truth_csv(f)
                os.replace(tmp, paths["csv"])
            except BaseException:
                Path(tmp).unlink(missing_ok=True)
                raise
        return paths

    def _write_truth_csv(self, f: TextIO, chunk_samples: int = 2000) -> None:
        """Long format, streamed in chunks so an hour-long run never builds one huge string."""
        tr = self.truth
        times = tr.times_s
        k = len(self.ids)
        header = "time_s,id,north_m,east_m,down_m,vn_m_s,ve_m_s,vd_m_s,armed"
        fmts = ["%.4f", "%d", "%.4f", "%.4f", "%.4f", "%.4f", "%.4f", "%.4f", "%d"]
        if self.origin is not None:
            header += ",lat_deg,lon_deg,alt_m"
            fmts += ["%.8f", "%.8f", "%.3f"]
        f.write(header + "\n")
        ids = np.array(self.ids, dtype=float)
        for a in range(0, times.size, chunk_samples):
            b = min(times.size, a + chunk_samples)
            t = times[a:b]
            x = tr._x[a:b]
            pos = x[:, :, 0:3].reshape(-1, 3)
            cols = [
                np.repeat(t, k),
                np.tile(ids, t.size),
                *(pos[:, j] for j in range(3)),
                *(x[:, :, 3 + j].ravel() for j in range(3)),
                tr._armed[a:b].ravel().astype(float),
            ]
            if self.origin is not None:
                cols += list(ned_to_geodetic_many(self.origin, pos))
            np.savetxt(f, np.column_stack(cols), fmt=fmts, delimiter=",")


def _atomic_write_text(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _atomic_write_npz(path: Path, **arrays: np.ndarray) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez_compressed(f, **arrays)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


# ------------------------------------------------------------ start grid
def default_start_positions(ids: Iterable[int], spacing_m: float = 3.0) -> dict[int, np.ndarray]:
    """Start positions (NED, on the ground at down 0) on a square grid ``spacing_m`` apart,
    filled row by row in id order; any two are at least ``spacing_m`` apart."""
    if not (math.isfinite(spacing_m) and spacing_m > 0):
        raise ValueError(f"spacing_m must be a positive finite number, got {spacing_m!r}")
    order = sorted(int(i) for i in ids)
    if len(set(order)) != len(order):
        raise ValueError(f"duplicate vehicle ids: {order}")
    cols = max(1, math.ceil(math.sqrt(len(order))))
    return {
        vid: np.array([float(k // cols) * spacing_m, float(k % cols) * spacing_m, 0.0]) for k, vid in enumerate(order)
    }


# ---------------------------------------------------------- world config
#: Closest two vehicles may start in a world config (m); the default grid uses 3 m.
MIN_START_SPACING_M = 1.0
#: Why positions are bounded: GLOBAL_POSITION_INT.alt/relative_alt, GPS_RAW_INT.alt and
#: HOME_POSITION.altitude are int32 millimetres (+-2147 km); an origin 3000 km up made every one of
#: them unencodable (dropped, an exception logged per message). Within these bounds they fit 10x over.
ORIGIN_ALT_RANGE_M = (-500.0, 10000.0)  # as the agent's own config (agent.config.Origin)
MAX_ABS_OFFSET_M = 100_000.0  # vehicle starts and GPS glitch offsets, per axis


class WorldConfigError(ValueError):
    """A bad world config; the message names the file and the key path."""


@dataclass(frozen=True, slots=True)
class FaultSpec:
    """A fault scheduled on one vehicle at ``at_s`` of world time."""

    kind: str  # "gps_glitch" | "battery_drop" | "battery_fast_drain"
    at_s: float
    duration_s: float
    offset_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    remaining_drop: float = 0.3
    voltage_sag_v: float = 1.0
    drain_factor: float = 10.0

    def apply(self, vehicle: Vehicle) -> None:
        """Schedule this fault on ``vehicle`` (times are vehicle time = world time)."""
        if self.kind == "gps_glitch":
            vehicle.inject_gps_glitch(self.offset_ned_m, self.duration_s, start_s=self.at_s)
        elif self.kind == "battery_drop":
            vehicle.inject_battery_failure(
                "drop", remaining_drop=self.remaining_drop, voltage_sag_v=self.voltage_sag_v,
                duration_s=self.duration_s, start_s=self.at_s,
            )  # fmt: skip
        else:
            vehicle.inject_battery_failure(
                "fast_drain", drain_factor=self.drain_factor, duration_s=self.duration_s, start_s=self.at_s
            )


@dataclass(frozen=True, slots=True)
class VehicleStart:
    id: int
    north_m: float
    east_m: float
    down_m: float = 0.0
    yaw_rad: float = 0.0
    faults: tuple[FaultSpec, ...] = ()

    @property
    def pos_ned_m(self) -> np.ndarray:
        return np.array([self.north_m, self.east_m, self.down_m])


@dataclass(frozen=True, slots=True)
class WorldConfig:
    origin: GeoPoint
    vehicles: tuple[VehicleStart, ...] = field(default_factory=tuple)
    physics_dt_s: float = 0.005
    collision_radius_m: float = 0.5
    truth_rate_hz: float = 20.0

    def __post_init__(self) -> None:
        lo, hi = ORIGIN_ALT_RANGE_M
        if not lo <= self.origin.alt_m <= hi:
            raise WorldConfigError(f"origin.alt_m: must be in [{lo:g}, {hi:g}] m, got {self.origin.alt_m}")
        for k, v in enumerate(self.vehicles):
            for axis, value in (("north_m", v.north_m), ("east_m", v.east_m), ("down_m", v.down_m)):
                if not abs(value) <= MAX_ABS_OFFSET_M:
                    raise WorldConfigError(f"vehicles[{k}].{axis}: must be within +-{MAX_ABS_OFFSET_M:g} m, got {value}")
            for j, f in enumerate(v.faults):
                if not all(abs(x) <= MAX_ABS_OFFSET_M for x in f.offset_ned_m):
                    raise WorldConfigError(f"vehicles[{k}].faults[{j}].offset_ned_m: must be within "
                                           f"+-{MAX_ABS_OFFSET_M:g} m per axis, got {f.offset_ned_m}")

    def start_positions(self) -> dict[int, np.ndarray]:
        return {v.id: v.pos_ned_m for v in self.vehicles}


_FAULT_KEYS = {
    "gps_glitch": {"kind", "at_s", "duration_s", "offset_ned_m"},
    "battery_drop": {"kind", "at_s", "duration_s", "remaining_drop", "voltage_sag_v"},
    "battery_fast_drain": {"kind", "at_s", "duration_s", "drain_factor"},
}


def _num(where: str, value: Any, *, minimum: float | None = None, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise WorldConfigError(f"{where}: must be a finite number, got {value!r}")
    if positive and value <= 0:
        raise WorldConfigError(f"{where}: must be > 0, got {value!r}")
    if minimum is not None and value < minimum:
        raise WorldConfigError(f"{where}: must be >= {minimum}, got {value!r}")
    return float(value)


def _mapping(where: str, value: Any, allowed: set[str], required: set[str]) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise WorldConfigError(f"{where}: must be a mapping, got {type(value).__name__}")
    unknown = sorted(str(k) for k in value if k not in allowed)
    if unknown:
        raise WorldConfigError(f"{where}.{unknown[0]}: unknown key (allowed: {', '.join(sorted(allowed))})")
    missing = sorted(required - set(value))
    if missing:
        raise WorldConfigError(f"{where}.{missing[0]}: required key missing")
    return value


def grid_world_config(
    ids: Iterable[int], origin: GeoPoint, spacing_m: float = 3.0, **world_settings: float
) -> WorldConfig:
    """A WorldConfig with ``ids`` on the default start grid (``sitl-mock --count K --home ...``)."""
    starts = default_start_positions(ids, spacing_m)
    return WorldConfig(
        origin=origin,
        vehicles=tuple(VehicleStart(i, float(p[0]), float(p[1])) for i, p in starts.items()),
        **world_settings,  # type: ignore[arg-type]
    )


def make_world(
    config: WorldConfig,
    params: VehicleParams | Mapping[int, VehicleParams] | None = None,
    seed: int = 0,
    on_collision: Callable[[CollisionEvent], None] | None = None,
) -> World:
    """Vehicles at the configured starts (each seeded ``seed + id``), faults scheduled, in one World."""
    vehicles: dict[int, Vehicle] = {}
    for s in config.vehicles:
        p = params.get(s.id) if isinstance(params, Mapping) else params
        v = Vehicle(p, s.pos_ned_m, seed=seed + s.id, yaw_rad=s.yaw_rad)
        for f in s.faults:
            f.apply(v)
        vehicles[s.id] = v
    return World(
        vehicles,
        physics_dt_s=config.physics_dt_s,
        collision_radius_m=config.collision_radius_m,
        truth_rate_hz=config.truth_rate_hz,
        on_collision=on_collision,
        origin=config.origin,
    )


def parse_world_config(data: Any, source: str = "<world config>") -> WorldConfig:
    """Validate a parsed YAML document (see docs/sitl_vehicle_model.md for the schema)."""
    top = _mapping(source, data, {"origin", "vehicles", "physics_dt_s", "collision_radius_m", "truth_rate_hz"}, {"origin", "vehicles"})
    o = _mapping(f"{source}: origin", top["origin"], {"lat_deg", "lon_deg", "alt_m"}, {"lat_deg", "lon_deg", "alt_m"})
    lat = _num(f"{source}: origin.lat_deg", o["lat_deg"])
    lon = _num(f"{source}: origin.lon_deg", o["lon_deg"])
    if not -90 <= lat <= 90:
        raise WorldConfigError(f"{source}: origin.lat_deg: must be in [-90, 90], got {lat}")
    if not -180 <= lon <= 180:
        raise WorldConfigError(f"{source}: origin.lon_deg: must be in [-180, 180], got {lon}")
    origin = GeoPoint(lat, lon, _num(f"{source}: origin.alt_m", o["alt_m"]))
    vlist = top["vehicles"]
    if not isinstance(vlist, list) or not vlist:
        raise WorldConfigError(f"{source}: vehicles: must be a non-empty list")
    starts: list[VehicleStart] = []
    seen: set[int] = set()
    for k, item in enumerate(vlist):
        where = f"{source}: vehicles[{k}]"
        v = _mapping(where, item, {"id", "north_m", "east_m", "down_m", "yaw_deg", "faults"}, {"id", "north_m", "east_m"})
        vid = v["id"]
        if isinstance(vid, bool) or not isinstance(vid, int) or not 1 <= vid <= 255:
            raise WorldConfigError(f"{where}.id: must be an integer MAVLink system id in 1..255, got {vid!r}")
        if vid in seen:
            raise WorldConfigError(f"{where}.id: duplicate vehicle id {vid}")
        seen.add(vid)
        faults = []
        flist = v.get("faults", [])
        if not isinstance(flist, list):
            raise WorldConfigError(f"{where}.faults: must be a list")
        for j, fitem in enumerate(flist):
            fw = f"{where}.faults[{j}]"
            if not isinstance(fitem, Mapping) or fitem.get("kind") not in _FAULT_KEYS:
                kind = fitem.get("kind") if isinstance(fitem, Mapping) else None
                raise WorldConfigError(f"{fw}.kind: must be one of {', '.join(sorted(_FAULT_KEYS))}, got {kind!r}")
            kind = fitem["kind"]
            f = _mapping(fw, fitem, _FAULT_KEYS[kind], {"kind", "at_s"} | ({"offset_ned_m", "duration_s"} if kind == "gps_glitch" else set()))
            args: dict[str, Any] = {
                "kind": kind,
                "at_s": _num(f"{fw}.at_s", f["at_s"], minimum=0.0),
                "duration_s": _num(f"{fw}.duration_s", f["duration_s"], positive=True) if "duration_s" in f else math.inf,
            }
            if kind == "gps_glitch":
                off = f["offset_ned_m"]
                if not isinstance(off, list) or len(off) != 3:
                    raise WorldConfigError(f"{fw}.offset_ned_m: must be a list of 3 numbers")
                args["offset_ned_m"] = tuple(_num(f"{fw}.offset_ned_m[{i}]", x) for i, x in enumerate(off))
            if "remaining_drop" in f:
                args["remaining_drop"] = _num(f"{fw}.remaining_drop", f["remaining_drop"], minimum=0.0)
                if args["remaining_drop"] > 1:
                    raise WorldConfigError(f"{fw}.remaining_drop: must be in [0, 1]")
            if "voltage_sag_v" in f:
                args["voltage_sag_v"] = _num(f"{fw}.voltage_sag_v", f["voltage_sag_v"], minimum=0.0)
            if "drain_factor" in f:
                args["drain_factor"] = _num(f"{fw}.drain_factor", f["drain_factor"], minimum=1.0)
            faults.append(FaultSpec(**args))
        starts.append(
            VehicleStart(
                id=vid,
                north_m=_num(f"{where}.north_m", v["north_m"]),
                east_m=_num(f"{where}.east_m", v["east_m"]),
                down_m=_num(f"{where}.down_m", v.get("down_m", 0.0)),
                yaw_rad=math.radians(_num(f"{where}.yaw_deg", v.get("yaw_deg", 0.0))),
                faults=tuple(faults),
            )
        )
    for a in range(len(starts)):
        for b in range(a + 1, len(starts)):
            sa, sb = starts[a], starts[b]
            gap = math.dist((sa.north_m, sa.east_m, sa.down_m), (sb.north_m, sb.east_m, sb.down_m))
            if gap < MIN_START_SPACING_M:
                raise WorldConfigError(
                    f"{source}: vehicles[{b}]: starts {gap:.2f} m from vehicle {sa.id} "
                    f"(vehicles must start at least {MIN_START_SPACING_M} m apart)"
                )
    kwargs: dict[str, float] = {}
    if "physics_dt_s" in top:
        kwargs["physics_dt_s"] = _num(f"{source}: physics_dt_s", top["physics_dt_s"], positive=True)
        if kwargs["physics_dt_s"] > 0.05:
            raise WorldConfigError(f"{source}: physics_dt_s: must be <= 0.05")
    if "collision_radius_m" in top:
        kwargs["collision_radius_m"] = _num(f"{source}: collision_radius_m", top["collision_radius_m"], minimum=0.0)
    if "truth_rate_hz" in top:
        kwargs["truth_rate_hz"] = _num(f"{source}: truth_rate_hz", top["truth_rate_hz"], positive=True)
    try:
        return WorldConfig(origin=origin, vehicles=tuple(starts), **kwargs)  # type: ignore[arg-type]
    except WorldConfigError as e:
        raise WorldConfigError(f"{source}: {e}") from None


def load_world_config(path: str | os.PathLike[str]) -> WorldConfig:
    """Read and validate a world config YAML file; errors name the file and the key."""
    import yaml

    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise WorldConfigError(f"{p}: cannot read ({e.strerror or e})") from e
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise WorldConfigError(f"{p}: not valid YAML ({e})") from e
    return parse_world_config(data, str(p))
