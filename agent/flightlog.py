"""Per-flight MCAP recording of control ticks, in a format Foxglove and the `mcap` tools read.

Which ticks is the caller's choice (the agent: one in `logging.mcap_every_ticks` plus every
eventful one); each /timing record carries the tick index and the running miss total, so the
loop's figures survive the sampling.

Why MCAP: it is the robotics log standard (Foxglove, ROS 2 tooling, the `mcap` CLI and
library), self-describing (every channel carries a JSON Schema), and chunked, so a file
cut short by a crash is still readable up to its last complete chunk.

Crash behaviour: messages are collected in small zstd chunks and a chunk is closed and
written at least every `flush_interval_s` (1 s) — `mcap.Writer.flush()` — and fsync'ed
every `fsync_interval_s`, so a kill -9 (or a power cut after the fsync) loses at most about
a second; the file then has no summary/footer, and `read_flight_log` (a sequential
reader) still returns everything before the cut.

Threading: with `background=True` (the default) `log_tick`/`log_event` only put the record
on a bounded queue; a writer thread serialises, compresses and writes, so a slow SD card
can never stall the control loop. When the queue is full the record is dropped and
counted. Records must not be mutated after they are handed over (pass frozen dataclasses
or fresh dicts).

Time: `stamp_ns` is the MCAP log time; use UNIX-epoch nanoseconds (time.time_ns(), or the
runtime clock mapped onto wall time) so logs of several drones line up in `agent report`.

Channels (topic -> JSON-Schema name), each message a JSON object:
  /own_state   swarm.OwnState          own position/velocity (NED, swarm frame), geodetic fix,
                                       mode, armed, reference, formation_error_m
  /location    foxglove.LocationFix    for Foxglove's Map panel (only when lat/lon are known)
  /neighbours  swarm.Neighbours        per neighbour: id, age_s, state (fresh|stale|lost), used
  /command     swarm.Command           requested (MPC) and filtered (safe) velocity, NED m/s
  /safety      swarm.SafetyCertificate the safety filter's certificate
  /solver      swarm.Solver            status, iterations, solve_time_s, source (mpc|shifted|consensus|hold)
  /timing      swarm.Timing            stage times, tick duration, deadline misses
  /events      swarm.Event             mode changes, mission events, faults
A tick record is a mapping or dataclass whose attributes `own_state`, `neighbours`,
`command`, `safety`, `solver`, `timing` (each optional, each a mapping or dataclass) become
one message on the channel of that name. Unknown groups are not logged (and counted), so
nothing unplanned — such as the signing key — can reach a log by accident; event data and
file metadata are scrubbed of secret-looking keys as well.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import os
import queue
import re
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Callable, Iterator, Mapping

from mcap.records import Channel, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from agent.threads import name_os_thread, run_background_thread

__all__ = [
    "FlightLog",
    "FlightLogStats",
    "snapshot_tick",
    "FlightLogData",
    "LoggedMessage",
    "TICK_CHANNELS",
    "read_flight_log",
    "list_flight_logs",
]

PROFILE = ""  # no ROS profile: plain JSON messages with JSON Schemas
LIBRARY = "swarm-agent flightlog"

_NUM_ARRAY3 = {"type": "array", "items": {"type": ["number", "null"]}, "minItems": 3, "maxItems": 3}
_NUM = {"type": ["number", "null"]}


def _obj(title: str, desc: str, props: Mapping[str, Any]) -> dict[str, Any]:
    return {"title": title, "description": desc, "type": "object", "properties": dict(props),
            "additionalProperties": True}


SCHEMAS: dict[str, dict[str, Any]] = {
    "swarm.OwnState": _obj("swarm.OwnState", "Own state in the shared swarm NED frame.", {
        "drone_id": {"type": "integer"},
        "pos_ned_m": _NUM_ARRAY3, "vel_ned_m_s": _NUM_ARRAY3,
        "lat_deg": _NUM, "lon_deg": _NUM, "alt_m": _NUM, "yaw_deg": _NUM,
        "mode": {"type": ["string", "null"]}, "armed": {"type": ["boolean", "null"]},
        "ref_pos_ned_m": _NUM_ARRAY3, "formation_error_m": _NUM,
    }),
    "foxglove.LocationFix": {
        "title": "foxglove.LocationFix", "description": "A navigation satellite fix (Foxglove schema).",
        "type": "object",
        "properties": {
            "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
            "frame_id": {"type": "string"},
            "latitude": {"type": "number"}, "longitude": {"type": "number"}, "altitude": {"type": "number"},
            "position_covariance": {"type": "array", "items": {"type": "number"}, "minItems": 9, "maxItems": 9},
            "position_covariance_type": {"type": "integer"},
        },
    },
    "swarm.Neighbours": _obj("swarm.Neighbours", "Neighbour slots as seen at this tick.", {
        "neighbours": {"type": "array", "items": _obj("swarm.Neighbour", "One neighbour.", {
            "id": {"type": "integer"}, "age_s": _NUM,
            "state": {"type": "string", "enum": ["fresh", "stale", "lost"]},
            "used": {"type": "boolean"}, "pos_ned_m": _NUM_ARRAY3, "separation_m": _NUM,
        })},
        "lambda2": _NUM,
    }),
    "swarm.Command": _obj("swarm.Command", "Velocity command before and after the safety filter (NED, m/s).", {
        "requested_vel_ned_m_s": _NUM_ARRAY3, "filtered_vel_ned_m_s": _NUM_ARRAY3,
        "hold": {"type": "boolean"},
    }),
    "swarm.SafetyCertificate": _obj("swarm.SafetyCertificate", "Safety filter result.", {
        "feasible": {"type": "boolean"}, "min_barrier": _NUM, "active": {"type": "array"},
    }),
    "swarm.Solver": _obj("swarm.Solver", "MPC solve of this tick.", {
        "status": {"type": "string"}, "iterations": {"type": ["integer", "null"]},
        "solve_time_s": _NUM, "source": {"type": "string"},
    }),
    "swarm.Timing": _obj("swarm.Timing", "Loop timing of this tick.", {
        "tick": {"type": "integer"}, "period_s": _NUM, "tick_time_s": _NUM,
        "stage_times_s": {"type": "object", "additionalProperties": _NUM},
        "deadline_missed": {"type": "boolean"}, "deadline_misses_total": {"type": "integer"},
    }),
    "swarm.Event": _obj("swarm.Event", "Mode change, mission step, fault.", {
        "kind": {"type": "string"}, "text": {"type": "string"}, "data": {"type": "object"},
    }),
}

# tick-record group -> (topic, schema name)
TICK_CHANNELS: dict[str, tuple[str, str]] = {
    "own_state": ("/own_state", "swarm.OwnState"),
    "neighbours": ("/neighbours", "swarm.Neighbours"),
    "command": ("/command", "swarm.Command"),
    "safety": ("/safety", "swarm.SafetyCertificate"),
    "solver": ("/solver", "swarm.Solver"),
    "timing": ("/timing", "swarm.Timing"),
}
_EXTRA_CHANNELS = {"location": ("/location", "foxglove.LocationFix"), "events": ("/events", "swarm.Event")}

_SECRET_KEY = re.compile(r"(secret|passw|passphrase|token|private|signing_key|(^|_)key$)", re.I)


def _scrub(value: Any) -> Any:
    """Replace values under secret-looking keys by '<redacted>' (events and metadata only)."""
    if isinstance(value, Mapping):
        return {k: ("<redacted>" if isinstance(k, str) and _SECRET_KEY.search(k) else _scrub(v))
                for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_scrub(v) for v in value]
    return value


def _as_mapping(obj: Any) -> Mapping[str, Any] | None:
    if obj is None:
        return None
    if isinstance(obj, Mapping):
        return obj
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
    raise TypeError(f"expected a mapping or dataclass, got {type(obj).__name__}")


def _json_default(obj: Any) -> Any:
    tolist = getattr(obj, "tolist", None)  # numpy arrays and scalars
    if callable(tolist):
        return tolist()
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
    if isinstance(obj, enum.Enum):
        return obj.name.lower() if isinstance(obj.value, int) else obj.value
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    if isinstance(obj, bytes):
        return f"<{len(obj)} bytes>"  # never dump raw bytes (could be key material)
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON-serialisable: {type(obj).__name__}")


def _finite(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


#: One encoder for every message (json.dumps with options builds a new one per call).
_ENCODER = json.JSONEncoder(default=_json_default, separators=(",", ":"))


def _encode(payload: Any) -> bytes:
    text = _ENCODER.encode(payload)
    if "NaN" in text or "Infinity" in text:  # JSON has no NaN: make them null
        text = json.dumps(_finite(json.loads(text)), separators=(",", ":"))
    return text.encode()


@dataclass(frozen=True, slots=True)
class FlightLogStats:
    files: tuple[str, ...]
    messages_written: int
    ticks_logged: int
    dropped: int
    unknown_groups: int
    errors: int
    last_error: str | None
    bytes_current_file: int


class _McapFile:
    """One open MCAP file with every channel registered."""

    def __init__(self, path: Path, metadata: Mapping[str, str], compression: CompressionType, chunk_size: int) -> None:
        self.path = path
        self.stream: IO[bytes] = open(path, "xb")
        self.writer = Writer(self.stream, chunk_size=chunk_size, compression=compression)
        self.writer.start(profile=PROFILE, library=LIBRARY)
        self.writer.add_metadata("swarm-agent", dict(metadata))
        self.channel_ids: dict[str, int] = {}
        schema_ids = {name: self.writer.register_schema(name=name, encoding="jsonschema",
                                                        data=json.dumps(s).encode())
                      for name, s in SCHEMAS.items()}
        chan_meta = {"drone_id": metadata.get("drone_id", "")}
        for group, (topic, schema) in {**TICK_CHANNELS, **_EXTRA_CHANNELS}.items():
            self.channel_ids[group] = self.writer.register_channel(
                topic=topic, message_encoding="json", schema_id=schema_ids[schema], metadata=chan_meta)
        self.sequence: dict[str, int] = {g: 0 for g in self.channel_ids}
        self.stream.flush()  # header and metadata on disk at once: the file is MCAP from the start

    def add(self, group: str, stamp_ns: int, data: bytes) -> None:
        self.sequence[group] += 1
        self.writer.add_message(channel_id=self.channel_ids[group], log_time=stamp_ns,
                                publish_time=stamp_ns, data=data, sequence=self.sequence[group])

    def size(self) -> int:
        return self.stream.tell()

    def flush(self, fsync: bool) -> None:
        self.writer.flush()
        if fsync:
            os.fsync(self.stream.fileno())

    def close(self) -> None:
        try:
            self.writer.finish()
            self.stream.flush()
            os.fsync(self.stream.fileno())
        finally:
            self.stream.close()


_CLOSE = object()


class FlightLog:
    """Records ticks and events of one drone into size-bounded, rotating MCAP files.

    Files: <dir>/drone<ID>_<UTC start>_<part>.mcap. A new part starts when a file passes
    `max_bytes`; each part is a complete MCAP file with its own schemas and metadata.
    Errors (disk full, permissions) are counted and stop logging; they never raise into
    the control loop after construction.
    """

    def __init__(
        self,
        directory: str | os.PathLike[str],
        drone_id: int,
        *,
        max_bytes: int = 256 * 1024 * 1024,
        chunk_size: int = 64 * 1024,
        flush_interval_s: float = 1.0,
        fsync_interval_s: float = 1.0,
        background: bool = True,
        queue_size: int = 4096,
        compression: str = "zstd",
        metadata: Mapping[str, Any] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if max_bytes < 16 * 1024:
            raise ValueError("max_bytes must be >= 16 KiB")
        if flush_interval_s <= 0:
            raise ValueError("flush_interval_s must be > 0")
        self.directory = Path(directory).expanduser()
        self.directory.mkdir(parents=True, exist_ok=True)
        self.drone_id = int(drone_id)
        self.max_bytes = max_bytes
        self.chunk_size = chunk_size
        self.flush_interval_s = flush_interval_s
        self.fsync_interval_s = fsync_interval_s
        self._compression = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                             "none": CompressionType.NONE}[compression]
        self._clock = clock
        self._start_utc = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        self._metadata = {"drone_id": str(self.drone_id), "started_utc": self._start_utc,
                          **{str(k): str(v) for k, v in _scrub(dict(metadata or {})).items()}}
        self._part = 0
        self._files: list[str] = []
        self._messages = 0
        self._ticks = 0
        self._dropped = 0
        self._unknown = 0
        self._errors = 0
        self._last_error: str | None = None
        self._failed = False
        self._closed = False
        #: Where the writer thread runs (agent.threads.run_background_thread), once started.
        self.writer_priority = "not started"
        self._lock = threading.Lock()  # guards the file between writer thread and flush()/close()
        self._file: _McapFile | None = self._open_part()  # raises here: a bad log dir is a start-up error
        now = clock()
        self._last_flush_s = now
        self._last_fsync_s = now
        self._queue: queue.Queue[Any] | None = None
        self._thread: threading.Thread | None = None
        if background:
            self._queue = queue.Queue(maxsize=queue_size)
            self._thread = threading.Thread(target=self._run, name=f"flightlog-{self.drone_id}", daemon=True)
            self._thread.start()

    # ---- public API (called from the control loop) -------------------------------------------

    def log_tick(self, stamp_ns: int, record: Any) -> None:
        """Queue (or write) one tick record; see the module docstring for its groups."""
        self._submit(("tick", int(stamp_ns), record))

    def log_step(self, stamp_ns: int, own: Any, out: Any = None, view: Any = None, **extra: Any) -> None:
        """The runtime's hook: snapshot its objects now (in the loop thread), log the copy.

        See `snapshot_tick` for what is read from own/out/view and the keyword extras.
        """
        self.log_tick(stamp_ns, snapshot_tick(own, out, view, drone_id=self.drone_id, **extra))

    def log_event(self, stamp_ns: int, kind: str, text: str = "", **data: Any) -> None:
        """A mode change (kind='mode'), mission step (kind='mission'), fault, ... with free data."""
        self._submit(("event", int(stamp_ns), {"kind": kind, "text": text, "data": data}))

    def flush(self) -> None:
        """Write everything queued so far and close the current chunk (blocks until done)."""
        if self._closed or self._failed:
            return
        if self._queue is not None and self._thread is not None and self._thread.is_alive():
            done = threading.Event()
            self._submit(("flush", 0, done), block=True)
            done.wait(timeout=10.0)
        else:
            self._flush_now(force_fsync=False)

    def close(self) -> None:
        """Finish the file (summary + footer). Idempotent."""
        if self._closed:
            return
        self._closed = True
        if self._thread is not None and self._queue is not None:
            self._queue.put(_CLOSE)
            self._thread.join(timeout=30.0)
        with self._lock:
            if self._file is not None:
                try:
                    self._file.close()
                except OSError as exc:
                    self._error(exc)
                self._file = None

    def stats(self) -> FlightLogStats:
        f = self._file
        return FlightLogStats(
            files=tuple(self._files), messages_written=self._messages, ticks_logged=self._ticks,
            dropped=self._dropped, unknown_groups=self._unknown, errors=self._errors,
            last_error=self._last_error, bytes_current_file=f.size() if f is not None else 0)

    @property
    def current_path(self) -> str | None:
        return self._files[-1] if self._files else None

    def __enter__(self) -> "FlightLog":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- internals ---------------------------------------------------------------------------

    def _submit(self, item: tuple[str, int, Any], block: bool = False) -> None:
        if self._closed or self._failed:
            self._dropped += 1
            return
        if self._queue is None:
            self._handle(item)
            return
        try:
            if block:
                self._queue.put(item, timeout=10.0)
            else:
                self._queue.put_nowait(item)
        except queue.Full:
            self._dropped += 1

    def _run(self) -> None:
        assert self._queue is not None
        name_os_thread(f"flightlog-{self.drone_id}")
        self.writer_priority = run_background_thread()
        while True:
            try:
                item = self._queue.get(timeout=self.flush_interval_s / 4)
            except queue.Empty:
                item = None
            if item is _CLOSE:
                return
            if item is not None:
                self._handle(item)
                # Give the GIL back after every record: otherwise a burst of JSON encoding here
                # could hold the control loop off for a whole switch interval (5 ms).
                time.sleep(0)
            else:
                self._maybe_flush()

    def _handle(self, item: tuple[str, int, Any]) -> None:
        kind, stamp_ns, payload = item
        if kind == "flush":
            self._flush_now(force_fsync=False)
            payload.set()
            return
        try:
            with self._lock:
                if self._file is None:
                    return
                if kind == "tick":
                    self._write_tick(stamp_ns, payload)
                else:
                    self._file.add("events", stamp_ns, _encode(_scrub(payload)))
                    self._messages += 1
        except (TypeError, ValueError) as exc:  # a record we cannot serialise: drop it, keep going
            self._dropped += 1
            self._last_error = f"{type(exc).__name__}: {exc}"
            return
        except OSError as exc:
            self._error(exc)
            return
        self._maybe_flush()

    def _write_tick(self, stamp_ns: int, record: Any) -> None:
        assert self._file is not None
        groups = _as_mapping(record) or {}
        encoded: list[tuple[str, bytes]] = []
        for group, value in groups.items():
            if group not in TICK_CHANNELS:
                if value is not None:
                    self._unknown += 1
                continue
            mapping = _as_mapping(value)
            if mapping is None:
                continue
            encoded.append((group, _encode(mapping)))
            if group == "own_state":
                fix = _location_fix(stamp_ns, self.drone_id, mapping)
                if fix is not None:
                    encoded.append(("location", _encode(fix)))
        for group, data in encoded:  # all encoded first: a bad group drops the whole tick, not half of it
            self._file.add(group, stamp_ns, data)
        self._messages += len(encoded)
        self._ticks += 1
        if self._file.size() > self.max_bytes:
            self._rotate()

    def _maybe_flush(self) -> None:
        if self._clock() - self._last_flush_s >= self.flush_interval_s:
            self._flush_now(force_fsync=False)

    def _flush_now(self, force_fsync: bool) -> None:
        now = self._clock()
        with self._lock:
            if self._file is None:
                return
            fsync = force_fsync or (self.fsync_interval_s > 0 and now - self._last_fsync_s >= self.fsync_interval_s)
            try:
                self._file.flush(fsync)
            except OSError as exc:
                self._error(exc)
                return
            self._last_flush_s = now
            if fsync:
                self._last_fsync_s = now

    def _open_part(self) -> _McapFile:
        self._part += 1
        path = self.directory / f"drone{self.drone_id}_{self._start_utc}_{self._part:03d}.mcap"
        n = 0
        while path.exists():  # a restart within the same second: never overwrite a flight
            n += 1
            path = self.directory / f"drone{self.drone_id}_{self._start_utc}_{self._part:03d}.{n}.mcap"
        f = _McapFile(path, {**self._metadata, "part": str(self._part)}, self._compression, self.chunk_size)
        self._files.append(str(path))
        return f

    def _rotate(self) -> None:
        assert self._file is not None
        old, self._file = self._file, None
        old.close()
        self._file = self._open_part()

    def _error(self, exc: BaseException) -> None:
        self._errors += 1
        self._last_error = f"{type(exc).__name__}: {exc}"
        self._failed = True


def _location_fix(stamp_ns: int, drone_id: int, own: Mapping[str, Any]) -> dict[str, Any] | None:
    lat, lon = own.get("lat_deg"), own.get("lon_deg")
    if lat is None or lon is None:
        return None
    alt = own.get("alt_m")
    return {
        "timestamp": {"sec": stamp_ns // 1_000_000_000, "nsec": stamp_ns % 1_000_000_000},
        "frame_id": f"drone{drone_id}",
        "latitude": float(lat), "longitude": float(lon), "altitude": float(alt) if alt is not None else 0.0,
        "position_covariance": [0.0] * 9,
        "position_covariance_type": 0,  # unknown
    }


def _vec(x: Any) -> list[float] | None:
    if x is None:
        return None
    tolist = getattr(x, "tolist", None)  # numpy: one C call instead of a float() per element
    try:
        if tolist is not None:
            v = tolist()
            if isinstance(v, list):
                return v
        return [float(v) for v in x]
    except (TypeError, ValueError):
        return None


def _num(x: Any) -> float | None:
    try:
        return None if x is None else float(x)
    except (TypeError, ValueError):
        return None


def snapshot_tick(
    own: Any,
    out: Any = None,
    view: Any = None,
    *,
    drone_id: int | None = None,
    timing: Any = None,
    neighbours: Any = None,
    origin: Any = None,
    formation_error_m: float | None = None,
    ref_pos_ned_m: Any = None,
    period_s: float | None = None,
    deadline_misses_total: int | None = None,
    stage_names: tuple[str, ...] = ("snapshot", "mpc", "filter", "send", "publish"),
) -> dict[str, Any]:
    """Copy what one tick produced into a plain dict of the channel groups. Pure, duck-typed.

    own: has pos_ned_m, vel_ned_m_s (NED, swarm frame), optional yaw_rad, mode, armed.
    out: has requested_vel_ned_m_s, command_vel_ned_m_s, source, mpc_status,
         mpc_iterations, mpc_s, certificate (min_barrier, active, feasible, braking,
         correction_m_s, clearances_m).
    view: optional phase (.value), mission_step, lambda_2.
    timing: optional index, lateness_s, compute_s, stages_s (per stage_names), deadline_missed.
    neighbours: optional iterable of objects/mappings with id, age_s, state, used.
    origin: optional agent.geo.GeoPoint; with it the /location fix is derived from pos_ned_m.
    Everything is converted to lists/floats here, so later mutation by the caller cannot
    change what is logged.
    """
    rec: dict[str, Any] = {}
    if own is not None:
        pos = _vec(getattr(own, "pos_ned_m", None))
        st: dict[str, Any] = {
            "drone_id": drone_id, "pos_ned_m": pos, "vel_ned_m_s": _vec(getattr(own, "vel_ned_m_s", None)),
            "mode": getattr(own, "mode", None), "armed": getattr(own, "armed", None),
        }
        yaw = _num(getattr(own, "yaw_rad", None))
        if yaw is not None:
            st["yaw_deg"] = math.degrees(yaw)
        if view is not None:
            phase = getattr(view, "phase", None)
            st["phase"] = getattr(phase, "value", phase if phase is None else str(phase))
            st["mission_step"] = getattr(view, "mission_step", None)
        if formation_error_m is not None:
            st["formation_error_m"] = float(formation_error_m)
        if ref_pos_ned_m is not None:
            st["ref_pos_ned_m"] = _vec(ref_pos_ned_m)
        if origin is not None and pos is not None:
            from agent.geo import ned_to_geodetic

            g = ned_to_geodetic(origin, pos)
            st["lat_deg"], st["lon_deg"], st["alt_m"] = g.lat_deg, g.lon_deg, g.alt_m
        rec["own_state"] = st
    if out is not None:
        rec["command"] = {
            "requested_vel_ned_m_s": _vec(getattr(out, "requested_vel_ned_m_s", None)),
            "filtered_vel_ned_m_s": _vec(getattr(out, "command_vel_ned_m_s", None)),
            "hold": getattr(out, "source", None) == "hold",
        }
        rec["solver"] = {
            "status": str(getattr(out, "mpc_status", "")), "iterations": getattr(out, "mpc_iterations", None),
            "solve_time_s": _num(getattr(out, "mpc_s", None)), "source": str(getattr(out, "source", "")),
            "over_budget": bool(getattr(out, "mpc_over_budget", False)),
            "filter_time_s": _num(getattr(out, "filter_s", None)),
        }
        cert = getattr(out, "certificate", None)
        if cert is not None:
            rec["safety"] = {
                "feasible": bool(getattr(cert, "feasible", True)), "braking": bool(getattr(cert, "braking", False)),
                "min_barrier": _num(getattr(cert, "min_barrier", None)),
                "correction_m_s": _num(getattr(cert, "correction_m_s", None)),
                "active": [str(a) for a in getattr(cert, "active", ())],
                "clearances_m": [[int(i), float(c)] for i, c in getattr(cert, "clearances_m", ())],
            }
    if neighbours is not None:
        items = []
        for n in neighbours:
            get = n.get if isinstance(n, dict) else (lambda k, _n=n: getattr(_n, k, None))
            state = get("state")
            items.append({"id": get("id"), "age_s": _num(get("age_s")),
                          "state": getattr(state, "value", state), "used": bool(get("used"))})
        rec["neighbours"] = {"neighbours": items,
                             "lambda2": _num(getattr(view, "lambda_2", None)) if view is not None else None}
    if timing is not None:
        stages = tuple(getattr(timing, "stages_s", ()) or ())
        rec["timing"] = {
            "tick": getattr(timing, "index", None), "period_s": period_s,
            "tick_time_s": _num(getattr(timing, "compute_s", None)),
            "lateness_s": _num(getattr(timing, "lateness_s", None)),
            "stage_times_s": {name: float(v) for name, v in zip(stage_names, stages)},
            "deadline_missed": bool(getattr(timing, "deadline_missed", False)),
            "deadline_misses_total": deadline_misses_total,
        }
    return rec


# ---- reading (used by `agent report` and tests) ---------------------------------------------------

@dataclass(frozen=True, slots=True)
class LoggedMessage:
    topic: str
    log_time_ns: int
    data: dict[str, Any]


@dataclass(frozen=True, slots=True)
class FlightLogData:
    path: str
    metadata: dict[str, str]
    messages: tuple[LoggedMessage, ...]
    complete: bool          # footer present: the writer closed the file
    error: str | None       # why reading stopped early (a truncated tail), or None

    def topic(self, name: str) -> list[LoggedMessage]:
        return [m for m in self.messages if m.topic == name]

    @property
    def drone_id(self) -> int | None:
        try:
            return int(self.metadata["drone_id"])
        except (KeyError, ValueError):
            return None


def read_flight_log(path: str | os.PathLike[str]) -> FlightLogData:
    """Read every message of an MCAP file sequentially; a truncated tail ends reading quietly.

    A file whose writer was killed has no footer and may end inside a record or chunk;
    everything before the last complete chunk is returned, `complete` is False and `error`
    says what stopped reading. Undecodable JSON messages are skipped. Raises ValueError
    when the file is not MCAP at all (no header).
    """
    channels: dict[int, Channel] = {}
    messages: list[LoggedMessage] = []
    metadata: dict[str, str] = {}
    complete = False
    error: str | None = None
    saw_header = False
    with open(path, "rb") as f:
        reader = StreamReader(f, skip_magic=False)
        it: Iterator[Any] = iter(reader.records)
        while True:
            try:
                rec = next(it)
            except StopIteration:
                complete = True
                break
            except Exception as exc:  # noqa: BLE001 - truncated record/chunk, bad zstd frame, short read
                error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
                break
            if isinstance(rec, Header):
                saw_header = True
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Metadata) and rec.name == "swarm-agent":
                metadata.update(rec.metadata)
            elif isinstance(rec, Message):
                ch = channels.get(rec.channel_id)
                if ch is None or ch.message_encoding != "json":
                    continue
                try:
                    data = json.loads(rec.data)
                except ValueError:
                    continue
                messages.append(LoggedMessage(ch.topic, rec.log_time, data))
            elif isinstance(rec, Schema):
                pass
    if not saw_header:
        raise ValueError(f"{path}: not an MCAP file ({error or 'no header'})")
    messages.sort(key=lambda m: m.log_time_ns)
    return FlightLogData(str(path), metadata, tuple(messages), complete, error)


def list_flight_logs(path: str | os.PathLike[str]) -> list[Path]:
    """A file, or every *.mcap under a directory (recursively), sorted by name."""
    p = Path(path)
    if p.is_file():
        return [p]
    return sorted(q for q in p.rglob("*.mcap") if q.is_file())
