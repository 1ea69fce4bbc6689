"""Swarm configuration: one YAML file -> frozen, validated dataclasses.

Why this shape: configuration is data, not code. Every default lives in exactly one place
(the dataclass field below), every key is checked (unknown keys, duplicate keys, wrong types,
out-of-range values and cross-field inconsistencies are errors), and every error names the
file and the key path, so an operator can fix a config without reading a traceback:

    config/swarm.yaml: control.rate_hz: must be <= 200 (got 500)

`load_config(path)` returns a `SwarmConfig` (the file as written, plus every drone's resolved
`DroneConfig`); `config_for_drone(cfg, id)` returns one drone's view, with `drones: {id: {...}}`
overrides deep-merged over the top level and the FC URL / Zenoh endpoints resolved.
Pure apart from reading the file: no clock, no network.
"""

from __future__ import annotations

import ipaddress
import math
import os
import string
import types
import typing
from dataclasses import MISSING, dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from types import MappingProxyType
from typing import Any, ClassVar, Mapping, Union

import yaml

__all__ = [
    "ConfigError",
    "Origin",
    "SwarmSection",
    "GraphSection",
    "FormationSection",
    "StageBudget",
    "ControlSection",
    "SafetySection",
    "NeighboursSection",
    "FcSection",
    "ZenohSection",
    "StateMulticastSection",
    "TakeoffStep",
    "FormStep",
    "MoveStep",
    "HoldStep",
    "LandStep",
    "MissionStep",
    "MissionSection",
    "LoggingSection",
    "DroneConfig",
    "SwarmConfig",
    "GRAPH_KINDS",
    "FORMATION_SHAPES",
    "load_config",
    "load_config_text",
    "load_mission",
    "config_for_drone",
    "coordinator_zenoh",
    "default_config",
]

GRAPH_KINDS = ("ring", "path", "complete", "k_nearest", "edges", "proximity")
FORMATION_SHAPES = ("polygon", "circle", "line", "wedge", "grid", "points")
#: Sections that must be identical on every drone (they define the swarm, not one agent).
SWARM_WIDE_SECTIONS = frozenset({"swarm", "graph", "formation", "mission"})


class ConfigError(Exception):
    """A config problem, located: str(err) == "FILE: key.path: message"."""

    def __init__(self, path: str | os.PathLike[str], key_path: str, message: str) -> None:
        self.path = str(path)
        self.key_path = key_path
        self.message = message
        super().__init__(str(self))

    def __str__(self) -> str:
        if self.key_path:
            return f"{self.path}: {self.key_path}: {self.message}"
        return f"{self.path}: {self.message}"


class _KeyError(Exception):
    """Internal: a problem at a key path; turned into ConfigError once the file is known."""

    def __init__(self, key_path: str, message: str) -> None:
        super().__init__(message)
        self.key_path = key_path
        self.message = message


def _f(default: Any = MISSING, *, factory: Any = MISSING, lo: float | None = None, hi: float | None = None,
       gt: float | None = None, choices: tuple[str, ...] | None = None) -> Any:
    """A dataclass field with its range rule next to its default (the ONE place for both)."""
    meta = {"lo": lo, "hi": hi, "gt": gt, "choices": choices}
    if factory is not MISSING:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


# ----------------------------------------------------------------------------- sections


@dataclass(frozen=True, slots=True)
class Origin:
    """Shared frame origin (WGS84). Every drone's NED position is relative to this point."""

    lat_deg: float = _f(lo=-90.0, hi=90.0)
    lon_deg: float = _f(lo=-180.0, hi=180.0)
    alt_m: float = _f(0.0, lo=-500.0, hi=10000.0)


@dataclass(frozen=True, slots=True)
class SwarmSection:
    name: str = "demo"
    ids: tuple[int, ...] = (1, 2, 3, 4, 5)
    #: None: the first drone's home position is the shared origin.
    origin: Origin | None = None
    #: The swarm's command key (32 bytes: the format of fc.signing_key_file): coordinator commands
    #: count only with its tag, and then also from the state multicast group (agent.msg_auth).
    command_key_file: str | None = None
    #: A directory of one key per drone, drone-<id>.key (the format of fc.signing_key_file): each
    #: drone tags its states and health with its own and verifies each neighbour's (agent.msg_auth).
    state_keys_dir: str | None = None


@dataclass(frozen=True, slots=True)
class GraphSection:
    kind: str = _f("ring", choices=GRAPH_KINDS)
    k: int = _f(2, lo=1)
    #: Undirected edges as pairs of drone ids (kind: edges).
    edges: tuple[tuple[int, int], ...] = ()
    radius_m: float = _f(10.0, gt=0.0)


@dataclass(frozen=True, slots=True)
class FormationSection:
    shape: str = _f("polygon", choices=FORMATION_SHAPES)
    #: polygon: side length; circle: radius; line/wedge/grid: neighbour distance.
    spacing_m: float = _f(4.0, gt=0.0, hi=1000.0)
    heading_deg: float = _f(0.0, lo=-360.0, hi=360.0)
    altitude_m: float = _f(5.0, gt=0.0, hi=10000.0)
    #: shape: points -> one [north, east, down] offset (m) per drone, in swarm.ids order.
    points: tuple[tuple[float, float, float], ...] = ()
    #: Formation centre, [north, east] in the shared NED frame (m).
    centre_ned_m: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True, slots=True)
class StageBudget:
    """Per-stage time budget inside one tick (s). Their sum must fit in the tick period."""

    snapshot: float = _f(0.0003, gt=0.0, hi=0.1)
    mpc: float = _f(0.0035, gt=0.0, hi=0.1)
    filter: float = _f(0.0005, gt=0.0, hi=0.1)
    send: float = _f(0.0003, gt=0.0, hi=0.1)
    publish: float = _f(0.0003, gt=0.0, hi=0.1)

    def total_s(self) -> float:
        return self.snapshot + self.mpc + self.filter + self.send + self.publish


@dataclass(frozen=True, slots=True)
class ControlSection:
    rate_hz: float = _f(100.0, lo=50.0, hi=200.0)
    horizon_steps: int = _f(20, lo=1, hi=200)
    mpc_dt_s: float = _f(0.05, gt=0.0, hi=1.0)
    consensus_gain: float = _f(1.0, gt=0.0, hi=100.0)
    formation_weight_rho: float = _f(1.0, lo=0.0, hi=1e6)
    tracking_weight: float = _f(1.0, lo=0.0, hi=1e6)
    smoothness_weight: float = _f(0.1, lo=0.0, hi=1e6)
    max_speed_xy_m_s: float = _f(3.0, gt=0.0, hi=30.0)
    max_speed_z_m_s: float = _f(1.5, gt=0.0, hi=10.0)
    max_accel_m_s2: float = _f(3.0, gt=0.0, hi=30.0)
    mpc_time_limit_s: float = _f(0.003, gt=0.0, hi=0.1)
    mpc_max_iter: int = _f(400, lo=1, hi=100000)
    stage_budget_s: StageBudget = _f(factory=StageBudget)
    #: Publish own state+plan every N ticks.
    publish_divisor: int = _f(1, lo=1, hi=1000)
    #: Solve the MPC every N ticks (None: every mpc_dt_s), every tick in traffic
    #: (agent.control.traffic_rate); the ticks between fly the latest plan (docs/control.md "Multi-rate").
    #: 1 (a solve every tick) until the whole traffic battery has passed with null (docs/control.md).
    mpc_every_ticks: int | None = _f(1, lo=1, hi=1000)

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def solve_every_ticks(self) -> int:
        """How many ticks one MPC solve serves: `mpc_every_ticks`, else one MPC step's worth."""
        if self.mpc_every_ticks is not None:
            return self.mpc_every_ticks
        return max(1, int(self.mpc_dt_s * self.rate_hz + 1e-9))


@dataclass(frozen=True, slots=True)
class SafetySection:
    filter: str = _f("cbf", choices=("cbf", "orca"))
    safety_distance_m: float = _f(1.5, gt=0.0, hi=100.0)
    cbf_rate_1_s: float = _f(2.0, gt=0.0, hi=100.0)
    min_altitude_m: float = _f(1.0, lo=0.0, hi=10000.0)
    max_altitude_m: float = _f(60.0, gt=0.0, hi=10000.0)
    #: None or [[n_min, n_max], [e_min, e_max], [d_min, d_max]] in the shared NED frame (m).
    geofence_ned_m: tuple[tuple[float, float], tuple[float, float], tuple[float, float]] | None = None
    #: Assumed worst-case neighbour speed, grows a stale neighbour's safety radius (m/s).
    neighbour_max_speed_m_s: float = _f(3.0, gt=0.0, hi=100.0)
    #: Overload: the farthest a drone may fly on stale information (own-state age plus the time
    #: its command stays in force); its requested speed is capped to keep within it (m).
    blind_travel_m: float = _f(0.4, gt=0.0, hi=100.0)
    #: Overload: own state older than this, or ticks this late, and the drone holds (s).
    overload_hold_s: float = _f(0.3, gt=0.0, hi=10.0)


@dataclass(frozen=True, slots=True)
class TrafficSection:
    """Other drones in the way (docs/control.md "Traffic"): the MPC plans around them, and a
    drone that stays jammed is given way by the drones it outranks."""

    #: Drones the MPC keeps clear of in its plan, the nearest first (0: only the safety filter avoids).
    avoid_max_drones: int = _f(10, lo=0, hi=64)
    #: Planned clearance beyond the safety filter's radius at rest (m).
    avoid_margin_m: float = _f(0.3, lo=0.0, hi=10.0)
    #: Keep right: the MPC plans to swerve right of a drone in its way (that drone passes on its
    #: left); how far a plan row's normal turns for a drone straight ahead (deg; 0: the plain
    #: tangent plane).
    keep_right_deg: float = _f(30.0, lo=0.0, hi=60.0)
    #: Climb over: the MPC plans to pass over a drone of higher id in its way (that drone keeps
    #: level), raising a plan row's normal by up to this angle (deg; 0: off).
    climb_over_deg: float = _f(30.0, lo=0.0, hi=60.0)
    #: Jammed: farther than jam_distance_m from a goal that stands still, and not jam_progress_m
    #: nearer to it than jam_after_s ago. 3 s, not 2: a crowd that is still sorting itself out
    #: is not stopped to give way one drone at a time (docs/control.md "Traffic").
    jam_after_s: float = _f(3.0, gt=0.0, hi=60.0)
    jam_distance_m: float = _f(0.5, gt=0.0, hi=1000.0)
    jam_progress_m: float = _f(0.2, gt=0.0, hi=1000.0)
    #: Giving way: how far beyond the avoidance radius a drone climbs, sinks or steps aside
    #: clear of a jammed drone's path (m).
    give_way_clearance_m: float = _f(0.7, lo=0.0, hi=100.0)


@dataclass(frozen=True, slots=True)
class ResponsePin:
    """A vehicle's velocity response: first order plus dead time, horizontal and vertical (s)."""

    tau_xy_s: float = _f(gt=0.0, hi=10.0)
    dead_time_xy_s: float = _f(lo=0.0, hi=2.0)
    tau_z_s: float = _f(gt=0.0, hi=10.0)
    dead_time_z_s: float = _f(lo=0.0, hi=2.0)
    #: The fastest setpoint change the model holds for (m/s^2); None: the profile's.
    command_accel_m_s2: float | None = _f(None, gt=0.0, hi=30.0)


@dataclass(frozen=True, slots=True)
class ResponseSection:
    """The model of the autopilot's velocity loop the MPC and the safety filter use.

    Starting values per autopilot profile (null: the profile's own, fitted to the real SITL
    binaries); `identify` fits this drone's own vehicle in flight and uses what it measures.
    """

    identify: bool = True
    #: Also adopt a measured model with less lag than the starting values (default: only more lag;
    #: a smaller dead time than ArduCopter's conservative prior made its formation ring).
    adopt_faster: bool = False
    #: The identification probe flown right after take-off: diagonal velocity steps of this speed
    #: (m/s; 0: no probe, the starting values are flown), each this long (s).
    probe_speed_m_s: float = _f(0.7, lo=0.0, hi=3.0)
    probe_step_s: float = _f(2.0, gt=0.3, hi=10.0)
    px4: ResponsePin | None = None
    ardupilot: ResponsePin | None = None


@dataclass(frozen=True, slots=True)
class NeighboursSection:
    stale_after_s: float = _f(0.15, gt=0.0, hi=60.0)
    lost_after_s: float = _f(1.0, gt=0.0, hi=600.0)
    #: Also subscribe to the states of drones within this distance (m).
    proximity_radius_m: float = _f(15.0, lo=0.0, hi=100000.0)
    #: Neighbours that fell silent this close together are a partition, not a death (s).
    silence_group_window_s: float = _f(1.0, lo=0.0, hi=60.0)
    #: A neighbour that fell silent alone stops within this (s): its autopilot's offboard-loss
    #: failsafe (PX4 COM_OF_LOSS_T, ArduPilot GUID_TIMEOUT) or its own agent, alone, holds.
    silent_run_on_s: float = _f(1.0, lo=0.0, hi=60.0)
    #: The plan a drone sends is decimated to knots this far apart (s; never finer than the
    #: MPC's steps); receivers interpolate linearly (agent.wire, docs/swarm_bus.md).
    plan_knot_spacing_s: float = _f(0.1, gt=0.0, hi=10.0)


@dataclass(frozen=True, slots=True)
class FcSection:
    #: MAVLink URL; None -> "udpin:127.0.0.1:{port}". May use {id} and {port} (= port_base + id).
    url: str | None = None
    port_base: int = _f(14540, lo=0, hi=65000)
    profile: str = _f("auto", choices=("auto", "px4", "ardupilot"))
    heartbeat_timeout_s: float = _f(3.0, gt=0.0, hi=60.0)
    command_timeout_s: float = _f(1.0, gt=0.0, hi=60.0)
    command_retries: int = _f(5, lo=0, hi=100)
    #: Position telemetry rate (Hz). At least 1: the control loop flies on it (and the stream keeper
    #: refuses anything below 1/60 Hz, whose SET_MESSAGE_INTERVAL could crash ArduCopter).
    telemetry_rate_hz: float = _f(50.0, lo=1.0, hi=1000.0)
    #: Ready only once every readiness check has held this long without a break (s).
    ready_hold_s: float = _f(2.0, lo=0.0, hi=600.0)
    #: Refused arm / mode / takeoff commands are retried this long after the link came up (s);
    #: None: the autopilot profile's start-up window (ArduPilot 120 s, PX4 60 s).
    startup_window_s: float | None = _f(None, gt=0.0, hi=3600.0)
    #: MAVLink 2 signing key file (must not be world-readable); None: signing off.
    signing_key_file: str | None = None
    #: At start-up, set the autopilot's setpoint-loss timeout (PX4 COM_OF_LOSS_T, ArduPilot
    #: GUID_TIMEOUT) to at most neighbours.silent_run_on_s, and do not fly if it refuses; false:
    #: only read it and warn (the neighbours' silence rule then under-estimates a dead agent's drone).
    limit_setpoint_loss_timeout: bool = True


@dataclass(frozen=True, slots=True)
class StateMulticastSection:
    """The state stream (and health) on a UDP multicast group of our own (agent.mcast_channel).

    Why: on a shared radio Zenoh's TCP peer mesh sends one copy per neighbour (docs/swarm_bus.md,
    "The state stream on a shared radio"); this group puts one copy on the air. Zenoh keeps
    liveliness, the `seen` queryable and the coordinator's commands.
    """

    #: The one interface the group is joined and sent on, e.g. "wlan0" (never loopback).
    interface: str
    #: 224.0.0.x is link-local: routers never forward it, whatever the TTL.
    group: str = "224.0.0.225"
    port: int = _f(7449, lo=1, hi=65535)
    #: 1: never routed off the link.
    ttl: int = _f(1, lo=1, hi=255)


@dataclass(frozen=True, slots=True)
class ZenohSection:
    mode: str = _f("peer", choices=("peer", "client"))
    #: Endpoints like "tcp/127.0.0.1:7451"; may use {id} and {port} (= port_base + id).
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    #: Loopback convention: if set and listen/connect are empty, drone N listens on
    #: tcp/127.0.0.1:(port_base+N) and connects to the ports of the drones with lower ids.
    port_base: int | None = _f(None, lo=1, hi=65000)
    multicast_scouting: bool = False
    #: Interface for multicast scouting (field use only), e.g. "wlan0"; None: zenoh's "auto".
    multicast_interface: str | None = None
    gossip_scouting: bool = True
    #: Link lease: a hung (not dead) peer is declared lost after about this long.
    lease_s: float = _f(1.0, lo=0.1, hi=60.0)
    #: Keep-alive messages sent per lease period.
    keep_alive_per_lease: int = _f(4, lo=1, hi=100)
    #: A full zenoh json5 config file used INSTEAD of the keys above (relative to this file).
    config_file: str | None = None
    #: The state stream on a multicast group of our own (field radio only); None: all on Zenoh.
    state_multicast: StateMulticastSection | None = None


@dataclass(frozen=True, slots=True)
class TakeoffStep:
    kind: ClassVar[str] = "takeoff"
    #: None: formation.altitude_m.
    altitude_m: float | None = _f(None, gt=0.0, hi=10000.0)


@dataclass(frozen=True, slots=True)
class FormStep:
    kind: ClassVar[str] = "form"
    #: Fields left out keep the current value.
    shape: str | None = _f(None, choices=FORMATION_SHAPES)
    spacing_m: float | None = _f(None, gt=0.0, hi=1000.0)
    heading_deg: float | None = _f(None, lo=-360.0, hi=360.0)
    points: tuple[tuple[float, float, float], ...] = ()


@dataclass(frozen=True, slots=True)
class MoveStep:
    """Move the formation centre by a relative offset (m) at a speed (m/s)."""

    kind: ClassVar[str] = "move"
    north_m: float = _f(0.0, lo=-100000.0, hi=100000.0)
    east_m: float = _f(0.0, lo=-100000.0, hi=100000.0)
    speed_m_s: float = _f(2.0, gt=0.0, hi=30.0)


@dataclass(frozen=True, slots=True)
class HoldStep:
    kind: ClassVar[str] = "hold"
    duration_s: float = _f(3.0, lo=0.0, hi=86400.0)


@dataclass(frozen=True, slots=True)
class LandStep:
    kind: ClassVar[str] = "land"


MissionStep = Union[TakeoffStep, FormStep, MoveStep, HoldStep, LandStep]
STEP_TYPES: Mapping[str, type] = MappingProxyType(
    {c.kind: c for c in (TakeoffStep, FormStep, MoveStep, HoldStep, LandStep)}
)


def _default_steps() -> tuple[MissionStep, ...]:
    return (
        TakeoffStep(),
        FormStep(shape="polygon", spacing_m=4.0),
        MoveStep(north_m=30.0, east_m=0.0, speed_m_s=2.0),
        FormStep(shape="line"),
        HoldStep(duration_s=3.0),
        LandStep(),
    )


@dataclass(frozen=True, slots=True)
class MissionSection:
    steps: tuple[MissionStep, ...] = _f(factory=_default_steps)
    coordinated_start_timeout_s: float = _f(20.0, lo=0.0, hi=3600.0)
    coordinator_wait_s: float = _f(3.0, lo=0.0, hi=600.0)
    on_signal: str = _f("land", choices=("land", "hold"))
    step_settle_error_m: float = _f(0.3, gt=0.0, hi=100.0)
    step_timeout_s: float = _f(60.0, gt=0.0, hi=86400.0)


@dataclass(frozen=True, slots=True)
class LoggingSection:
    dir: str = "~/.local/state/swarm-agent"
    level: str = _f("info", choices=("debug", "info", "warning", "error"))
    mcap: bool = True
    mcap_max_bytes: int = _f(256 * 1024 * 1024, lo=1024 * 1024)
    mcap_every_ticks: int = _f(5, lo=1, hi=1000)


SECTION_TYPES: Mapping[str, type] = MappingProxyType(
    {
        "swarm": SwarmSection,
        "graph": GraphSection,
        "formation": FormationSection,
        "control": ControlSection,
        "safety": SafetySection,
        "neighbours": NeighboursSection,
        "traffic": TrafficSection,
        "response": ResponseSection,
        "fc": FcSection,
        "zenoh": ZenohSection,
        "mission": MissionSection,
        "logging": LoggingSection,
    }
)


@dataclass(frozen=True, slots=True)
class DroneConfig:
    """One drone's resolved view: overrides applied, fc.url and zenoh endpoints filled in."""

    drone_id: int
    swarm: SwarmSection
    graph: GraphSection
    formation: FormationSection
    control: ControlSection
    safety: SafetySection
    neighbours: NeighboursSection
    traffic: TrafficSection
    response: ResponseSection
    fc: FcSection
    zenoh: ZenohSection
    mission: MissionSection
    logging: LoggingSection
    source: str = "<defaults>"


@dataclass(frozen=True, slots=True)
class SwarmConfig:
    """The file as written (top level), plus every drone's resolved config."""

    swarm: SwarmSection = _f(factory=SwarmSection)
    graph: GraphSection = _f(factory=GraphSection)
    formation: FormationSection = _f(factory=FormationSection)
    control: ControlSection = _f(factory=ControlSection)
    safety: SafetySection = _f(factory=SafetySection)
    neighbours: NeighboursSection = _f(factory=NeighboursSection)
    traffic: TrafficSection = _f(factory=TrafficSection)
    response: ResponseSection = _f(factory=ResponseSection)
    fc: FcSection = _f(factory=FcSection)
    zenoh: ZenohSection = _f(factory=ZenohSection)
    mission: MissionSection = _f(factory=MissionSection)
    logging: LoggingSection = _f(factory=LoggingSection)
    #: Raw per-drone overrides as written under `drones:` (read-only).
    drones: Mapping[int, Mapping[str, Any]] = _f(factory=lambda: MappingProxyType({}))
    source: str = "<defaults>"
    #: Resolved per-drone configs (filled by the loader).
    resolved: Mapping[int, DroneConfig] = _f(factory=lambda: MappingProxyType({}))

    @property
    def drone_ids(self) -> tuple[int, ...]:
        return self.swarm.ids


# ----------------------------------------------------------------------------- YAML


class _UniqueKeyLoader(yaml.SafeLoader):
    """SafeLoader that refuses duplicate keys (pyyaml silently keeps the last one)."""


def _construct_mapping(loader: _UniqueKeyLoader, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
    loader.flatten_mapping(node)
    out: dict[Any, Any] = {}
    for key_node, value_node in node.value:
        key = loader.construct_object(key_node, deep=True)
        try:
            hash(key)
        except TypeError:
            raise yaml.constructor.ConstructorError(
                None, None, "mapping key is not hashable", key_node.start_mark) from None
        if key in out:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r}", key_node.start_mark)
        out[key] = loader.construct_object(value_node, deep=deep)
    return out


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def _parse_yaml(text: str, source: str) -> Any:
    try:
        return yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 - SafeLoader subclass
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        raise ConfigError(source, "", f"invalid YAML: {where}{exc.problem or exc}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(source, "", f"invalid YAML: {exc}") from None


# ----------------------------------------------------------------------------- conversion


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _type_name(tp: Any) -> str:
    if tp is float:
        return "a number"
    if tp is int:
        return "an integer"
    if tp is str:
        return "a string"
    if tp is bool:
        return "true or false"
    if is_dataclass(tp):
        return "a mapping"
    return "a list" if typing.get_origin(tp) is tuple else str(tp)


def _got(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


_HINTS: dict[type, dict[str, Any]] = {}


def _hints(cls: type) -> dict[str, Any]:
    if cls not in _HINTS:
        _HINTS[cls] = typing.get_type_hints(cls)
    return _HINTS[cls]


def _convert(value: Any, tp: Any, path: str) -> Any:
    origin = typing.get_origin(tp)
    if origin in (Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        non_none = [a for a in args if a is not type(None)]
        if len(non_none) == 1:
            return _convert(value, non_none[0], path)
        raise _KeyError(path, "internal: ambiguous union")  # pragma: no cover
    if tp is bool:
        if not isinstance(value, bool):
            raise _KeyError(path, f"must be true or false (got {_got(value)})")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise _KeyError(path, f"must be an integer (got {_got(value)})")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise _KeyError(path, f"must be a number (got {_got(value)})")
        if not math.isfinite(value):
            raise _KeyError(path, f"must be finite (got {_got(value)})")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise _KeyError(path, f"must be a string (got {_got(value)})")
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise _KeyError(path, f"must be a list (got {_got(value)})")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{path}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise _KeyError(path, f"must be a list of {len(args)} items (got {len(value)})")
        return tuple(_convert(v, a, f"{path}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if is_dataclass(tp):
        return _build(tp, value, path)
    raise _KeyError(path, f"internal: unsupported type {tp}")  # pragma: no cover


def _check_range(value: Any, meta: Mapping[str, Any], path: str) -> None:
    if value is None:
        return
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        raise _KeyError(path, f"must be one of {', '.join(choices)} (got {_got(value)})")
    lo, hi, gt = meta.get("lo"), meta.get("hi"), meta.get("gt")
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if lo is not None and value < lo:
            raise _KeyError(path, f"must be >= {lo:g} (got {value:g})")
        if gt is not None and value <= gt:
            raise _KeyError(path, f"must be > {gt:g} (got {value:g})")
        if hi is not None and value > hi:
            raise _KeyError(path, f"must be <= {hi:g} (got {value:g})")


def _convert_steps(value: Any, path: str) -> tuple[MissionStep, ...]:
    if not isinstance(value, (list, tuple)):
        raise _KeyError(path, f"must be a list of steps (got {_got(value)})")
    steps: list[MissionStep] = []
    for i, item in enumerate(value):
        p = f"{path}[{i}]"
        if isinstance(item, str):  # "- land" is allowed as shorthand for "- land: {}"
            item = {item: {}}
        if not isinstance(item, dict) or len(item) != 1:
            raise _KeyError(p, f"a step is a mapping with one key, one of {', '.join(STEP_TYPES)}")
        ((kind, params),) = item.items()
        if kind not in STEP_TYPES:
            raise _KeyError(p, f"unknown step {_got(kind)}; expected one of {', '.join(STEP_TYPES)}")
        steps.append(_build(STEP_TYPES[kind], {} if params is None else params, f"{p}.{kind}"))
    return tuple(steps)


def _build(cls: type, raw: Any, path: str, partial: bool = False) -> Any:
    """Build dataclass `cls` from a mapping; partial=True only validates the keys present."""
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise _KeyError(path, f"must be a mapping (got {_got(raw)})")
    hints = _hints(cls)
    known = {f.name: f for f in fields(cls) if f.name not in _INTERNAL_FIELDS}
    kwargs: dict[str, Any] = {}
    for key, value in raw.items():
        p = _join(path, str(key))
        if key not in known:
            raise _KeyError(p, f"unknown key (known keys here: {', '.join(known) or 'none'})")
        f = known[key]
        if cls is MissionSection and key == "steps":
            kwargs[key] = _convert_steps(value, p)
            continue
        if is_dataclass(_strip_optional(hints[key])) and partial and value is not None:
            _build(_strip_optional(hints[key]), value, p, partial=True)
            continue
        converted = _convert(value, hints[key], p)
        _check_range(converted, f.metadata, p)
        kwargs[key] = converted
    for name, f in known.items():
        if name not in kwargs and f.default is MISSING and f.default_factory is MISSING and not partial:
            raise _KeyError(_join(path, name), "required key is missing")
    if partial:
        return None
    return cls(**kwargs)


_INTERNAL_FIELDS = frozenset({"resolved", "source", "drone_id"})


def _strip_optional(tp: Any) -> Any:
    if typing.get_origin(tp) in (Union, types.UnionType):
        non_none = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(non_none) == 1:
            return non_none[0]
    return tp


def _deep_merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = value
    return out


# ----------------------------------------------------------------------------- validation


def _format_placeholders(template: str, path: str, values: Mapping[str, Any]) -> str:
    names = [n for _, n, _, _ in string.Formatter().parse(template) if n is not None]
    for name in names:
        if name not in values:
            raise _KeyError(path, f"unknown placeholder {{{name}}} (allowed: {', '.join(sorted(values))})")
        if values[name] is None:
            raise _KeyError(path, f"placeholder {{{name}}} needs port_base to be set")
    try:
        return template.format(**values)
    except (ValueError, IndexError) as exc:
        raise _KeyError(path, f"bad placeholder syntax: {exc}") from None


def _check_endpoint(ep: str, path: str) -> None:
    proto, sep, addr = ep.partition("/")
    if not sep or not proto or not addr:
        raise _KeyError(path, f"must look like 'tcp/127.0.0.1:7447' (got {_got(ep)})")


def _connected_components(ids: tuple[int, ...], edges: set[tuple[int, int]]) -> list[list[int]]:
    adj: dict[int, set[int]] = {i: set() for i in ids}
    for a, b in edges:
        adj[a].add(b)
        adj[b].add(a)
    seen: set[int] = set()
    comps: list[list[int]] = []
    for start in ids:
        if start in seen:
            continue
        stack, comp = [start], []
        seen.add(start)
        while stack:
            node = stack.pop()
            comp.append(node)
            for nxt in adj[node] - seen:
                seen.add(nxt)
                stack.append(nxt)
        comps.append(sorted(comp))
    return comps


def _min_slot_distance_m(shape: str, n: int, spacing_m: float, points: tuple[tuple[float, float, float], ...]) -> float:
    """Smallest distance between two formation slots, from the control core's own geometry."""
    if n < 2:
        return math.inf
    from agent.control.formation import formation_slots  # pure numpy; imported late to keep loading light

    slots = formation_slots(shape, n, spacing_m, points=points if shape == "points" else None)
    return min(math.dist(slots[i], slots[j]) for i in range(n) for j in range(i + 1, n))


def _validate_shape(shape: str, spacing_m: float, points: tuple[tuple[float, float, float], ...],
                    n: int, safety_distance_m: float, path: str) -> None:
    if shape == "points":
        if len(points) != n:
            raise _KeyError(_join(path, "points"), f"shape points needs one point per drone ({n}), got {len(points)}")
    elif points:
        raise _KeyError(_join(path, "points"), f"points are only used with shape: points (shape is {shape})")
    if shape == "polygon" and n < 3:
        raise _KeyError(_join(path, "shape"), f"a polygon needs at least 3 drones (have {n}); use line")
    dmin = _min_slot_distance_m(shape, n, spacing_m, points)
    if dmin <= safety_distance_m:
        key = "points" if shape == "points" else "spacing_m"
        raise _KeyError(_join(path, key), f"slots would be {dmin:.3g} m apart, not more than "
                        f"safety.safety_distance_m ({safety_distance_m:g} m)")


def _validate_swarm_wide(cfg: SwarmConfig) -> None:
    ids = cfg.swarm.ids
    if not ids:
        raise _KeyError("swarm.ids", "needs at least one drone id")
    for i, drone_id in enumerate(ids):
        if not 1 <= drone_id <= 255:
            raise _KeyError(f"swarm.ids[{i}]", f"drone ids are MAVLink system ids, 1..255 (got {drone_id})")
    if len(set(ids)) != len(ids):
        dups = sorted({i for i in ids if ids.count(i) > 1})
        raise _KeyError("swarm.ids", f"ids must be unique (repeated: {dups})")
    if not cfg.swarm.name or "/" in cfg.swarm.name or any(c in cfg.swarm.name for c in "*$?#"):
        raise _KeyError("swarm.name", "must be a non-empty key-expression chunk (no '/', '*', '$', '?', '#')")
    n = len(ids)
    g = cfg.graph
    if g.kind == "edges":
        if not g.edges:
            raise _KeyError("graph.edges", "kind: edges needs at least one edge")
        seen: set[tuple[int, int]] = set()
        for i, (a, b) in enumerate(g.edges):
            for end in (a, b):
                if end not in ids:
                    raise _KeyError(f"graph.edges[{i}]", f"{end} is not in swarm.ids {list(ids)}")
            if a == b:
                raise _KeyError(f"graph.edges[{i}]", f"self-loop {a}-{b}")
            e = (min(a, b), max(a, b))
            if e in seen:
                raise _KeyError(f"graph.edges[{i}]", f"duplicate edge {a}-{b}")
            seen.add(e)
        comps = _connected_components(ids, seen)
        if len(comps) > 1:
            raise _KeyError("graph.edges", f"graph is not connected, components: {comps}")
    elif g.edges:
        raise _KeyError("graph.edges", f"edges are only used with kind: edges (kind is {g.kind})")
    if g.kind == "ring" and n < 3 and n != 1:
        raise _KeyError("graph.kind", f"a ring needs at least 3 drones (have {n}); use path or complete")
    if g.kind == "k_nearest" and n > 1 and not 1 <= g.k <= n - 1:
        raise _KeyError("graph.k", f"must be between 1 and {n - 1} for {n} drones (got {g.k})")
    f = cfg.formation
    _validate_shape(f.shape, f.spacing_m, f.points, n, cfg.safety.safety_distance_m, "formation")
    if g.kind in ("k_nearest", "proximity") and n > 1:
        # Both are built from the formation slots: a split graph here means consensus can never converge.
        from agent.control import graph as graphs
        from agent.control.formation import formation_slots

        slots = formation_slots(f.shape, n, f.spacing_m, points=f.points if f.shape == "points" else None)
        adj = graphs.k_nearest(slots, g.k) if g.kind == "k_nearest" else graphs.proximity(slots, g.radius_m)
        comps = graphs.components(adj)
        if len(comps) > 1:
            key = "graph.k" if g.kind == "k_nearest" else "graph.radius_m"
            groups = [[ids[i] for i in comp] for comp in comps]
            raise _KeyError(key, f"the {g.kind} graph over the {f.shape} formation is split: {groups}")
    if not cfg.safety.min_altitude_m <= f.altitude_m <= cfg.safety.max_altitude_m:
        raise _KeyError("formation.altitude_m", f"must be within safety.min_altitude_m..max_altitude_m "
                        f"({cfg.safety.min_altitude_m:g}..{cfg.safety.max_altitude_m:g}), got {f.altitude_m:g}")
    # Mission steps, simulated forward so each form step is checked against the shape it produces.
    shape, spacing, points = f.shape, f.spacing_m, f.points
    for i, step in enumerate(cfg.mission.steps):
        p = f"mission.steps[{i}].{step.kind}"
        if isinstance(step, FormStep):
            shape = step.shape if step.shape is not None else shape
            spacing = step.spacing_m if step.spacing_m is not None else spacing
            points = step.points if shape == "points" else ()
            _validate_shape(shape, spacing, points, n, cfg.safety.safety_distance_m, p)
        if isinstance(step, TakeoffStep) and step.altitude_m is not None:
            if not cfg.safety.min_altitude_m <= step.altitude_m <= cfg.safety.max_altitude_m:
                raise _KeyError(f"{p}.altitude_m", "must be within safety.min_altitude_m..max_altitude_m")


def _validate_drone(d: DroneConfig) -> None:
    c = d.control
    if c.mpc_time_limit_s > c.stage_budget_s.mpc:
        raise _KeyError("control.mpc_time_limit_s", f"must be <= control.stage_budget_s.mpc "
                        f"({c.stage_budget_s.mpc:g} s), got {c.mpc_time_limit_s:g}")
    if c.stage_budget_s.total_s() > c.period_s + 1e-12:
        raise _KeyError("control.stage_budget_s", f"stage budgets sum to {c.stage_budget_s.total_s() * 1e3:.3g} ms, "
                        f"more than the tick period {c.period_s * 1e3:.3g} ms at rate_hz {c.rate_hz:g}")
    s = d.safety
    if s.min_altitude_m >= s.max_altitude_m:
        raise _KeyError("safety.min_altitude_m", "must be below safety.max_altitude_m")
    if s.geofence_ned_m is not None:
        for axis, (lo, hi) in zip("ned", s.geofence_ned_m):
            if lo >= hi:
                raise _KeyError("safety.geofence_ned_m", f"{axis}: min must be below max (got [{lo:g}, {hi:g}])")
    nb = d.neighbours
    if nb.stale_after_s >= nb.lost_after_s:
        raise _KeyError("neighbours.stale_after_s", f"must be below neighbours.lost_after_s ({nb.lost_after_s:g})")
    if nb.plan_knot_spacing_s > c.horizon_steps * c.mpc_dt_s + 1e-9:
        raise _KeyError("neighbours.plan_knot_spacing_s", "must not exceed the plan's horizon "
                        f"(control.horizon_steps x control.mpc_dt_s = {c.horizon_steps * c.mpc_dt_s:g} s): "
                        "no plan would travel")
    if nb.stale_after_s < 1.0 / c.rate_hz * c.publish_divisor:
        raise _KeyError("neighbours.stale_after_s", "must be at least one publish period "
                        f"(publish_divisor / rate_hz = {c.publish_divisor / c.rate_hz:g} s)")
    z = d.zenoh
    for key in ("listen", "connect"):
        for i, ep in enumerate(getattr(z, key)):
            _check_endpoint(ep, f"zenoh.{key}[{i}]")
    if z.multicast_interface is not None and not z.multicast_interface:
        raise _KeyError("zenoh.multicast_interface", "must be an interface name or null")
    if z.mode == "client" and z.config_file is None and not z.connect and not z.multicast_scouting:
        raise _KeyError("zenoh.connect", "mode client needs a router to connect to (or multicast scouting)")
    sm = z.state_multicast
    if sm is not None:
        try:
            is_multicast = ipaddress.IPv4Address(sm.group).is_multicast
        except ValueError:
            is_multicast = False
        if not is_multicast:
            raise _KeyError("zenoh.state_multicast.group", f"must be an IPv4 multicast address, 224.0.0.0/4 "
                            f"(got {_got(sm.group)})")
        if not sm.interface or sm.interface == "lo":
            raise _KeyError("zenoh.state_multicast.interface", "must name the radio's interface (loopback runs, "
                            "SITL and tests keep everything on Zenoh)")
        if z.mode == "client":
            raise _KeyError("zenoh.state_multicast", "mode client keeps everything on Zenoh (through the router)")


def _resolve_drone(cfg: SwarmConfig, sections: Mapping[str, Any], drone_id: int, base_dir: Path) -> DroneConfig:
    fc: FcSection = sections["fc"]
    values = {"id": drone_id, "port": fc.port_base + drone_id}
    url = fc.url if fc.url is not None else "udpin:127.0.0.1:{port}"
    fc = replace(fc, url=_format_placeholders(url, "fc.url", values))
    if fc.signing_key_file is not None:
        fc = replace(fc, signing_key_file=str(_resolve_path(base_dir, fc.signing_key_file)))
    z: ZenohSection = sections["zenoh"]
    zport = None if z.port_base is None else z.port_base + drone_id
    zvalues = {"id": drone_id, "port": zport}
    listen = tuple(_format_placeholders(ep, f"zenoh.listen[{i}]", zvalues) for i, ep in enumerate(z.listen))
    connect = tuple(_format_placeholders(ep, f"zenoh.connect[{i}]", zvalues) for i, ep in enumerate(z.connect))
    if z.port_base is not None:
        if not listen:
            listen = (f"tcp/127.0.0.1:{zport}",)
        if not connect:
            # one connector per pair: drone N dials the lower ids, the higher ones dial N
            # (both dialling each other once left a zenoh path dead for a whole flight)
            connect = tuple(f"tcp/127.0.0.1:{z.port_base + j}" for j in cfg.swarm.ids if j < drone_id)
    # Connecting to one's own listen endpoint is pointless (and makes zenoh log errors).
    connect = tuple(ep for ep in connect if ep not in listen)
    config_file = z.config_file
    if config_file is not None:
        resolved = _resolve_path(base_dir, config_file)
        if not resolved.is_file():
            raise _KeyError("zenoh.config_file", f"no such file: {resolved}")
        config_file = str(resolved)
    z = replace(z, listen=listen, connect=connect, config_file=config_file)
    return DroneConfig(
        drone_id=drone_id,
        swarm=cfg.swarm,
        graph=cfg.graph,
        formation=cfg.formation,
        control=sections["control"],
        safety=sections["safety"],
        neighbours=sections["neighbours"],
        traffic=sections["traffic"],
        response=sections["response"],
        fc=fc,
        zenoh=z,
        mission=cfg.mission,
        logging=sections["logging"],
        source=cfg.source,
    )


def _check_same_state_group(d: DroneConfig, resolved: Mapping[int, DroneConfig]) -> None:
    """Every drone on the same state group, or none: a drone elsewhere would hear no one's state."""
    first = next(iter(resolved.values()), None)
    if first is None:
        return
    def where(sm: StateMulticastSection | None) -> str:
        return "off" if sm is None else f"{sm.group}:{sm.port}"

    mine, theirs = where(d.zenoh.state_multicast), where(first.zenoh.state_multicast)
    if mine != theirs:
        raise _KeyError("zenoh.state_multicast", f"every drone must use the same group and port, or none "
                        f"(drone {d.drone_id}: {mine}, drone {first.drone_id}: {theirs})")


def _is_fixed_loopback(ep: str) -> bool:
    """A loopback endpoint with a fixed port: two drones on one machine cannot both listen there."""
    locator = ep.split("#", 1)[0].split("?", 1)[0]
    host, _, port = locator.partition("/")[2].rpartition(":")
    return port not in ("", "0") and (host.startswith("127.") or host in ("localhost", "[::1]"))


def _resolve_path(base_dir: Path, p: str) -> Path:
    path = Path(os.path.expanduser(p))
    return path if path.is_absolute() else (base_dir / path)


# ----------------------------------------------------------------------------- public API


def _from_raw(raw: Any, source: str, base_dir: Path) -> SwarmConfig:
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise ConfigError(source, "", "the top level must be a mapping of sections")
    prefix = ""
    try:
        top = {k: v for k, v in raw.items() if k != "drones"}
        for key in top:
            if key not in SECTION_TYPES:
                raise _KeyError(str(key), f"unknown section (known: {', '.join(SECTION_TYPES)}, drones)")
        sections = {name: _build(cls, top.get(name), name) for name, cls in SECTION_TYPES.items()}
        key_file = sections["swarm"].command_key_file
        if key_file is not None:
            sections["swarm"] = replace(sections["swarm"], command_key_file=str(_resolve_path(base_dir, key_file)))
        keys_dir = sections["swarm"].state_keys_dir
        if keys_dir is not None:
            sections["swarm"] = replace(sections["swarm"], state_keys_dir=str(_resolve_path(base_dir, keys_dir)))
        overrides_raw = raw.get("drones") or {}
        if not isinstance(overrides_raw, dict):
            raise _KeyError("drones", "must be a mapping of drone id -> overrides")
        ids = sections["swarm"].ids
        overrides: dict[int, Mapping[str, Any]] = {}
        for key, over in overrides_raw.items():
            p = f"drones.{key}"
            drone_id = int(key) if isinstance(key, str) and key.isdigit() else key
            if isinstance(drone_id, bool) or not isinstance(drone_id, int):
                raise _KeyError(p, "drone ids under drones: must be integers")
            if drone_id not in ids:
                raise _KeyError(p, f"drone {drone_id} is not in swarm.ids {list(ids)}")
            if drone_id in overrides:
                raise _KeyError(p, "duplicate drone id")
            if over is None:
                over = {}
            if not isinstance(over, dict):
                raise _KeyError(p, "must be a mapping of sections")
            for section, value in over.items():
                sp = f"{p}.{section}"
                if section not in SECTION_TYPES:
                    raise _KeyError(sp, f"unknown section (known: {', '.join(SECTION_TYPES)})")
                if section in SWARM_WIDE_SECTIONS:
                    raise _KeyError(sp, "swarm-wide section, cannot be overridden per drone")
                _build(SECTION_TYPES[section], value, sp, partial=True)
            overrides[drone_id] = MappingProxyType(dict(over))
        cfg = SwarmConfig(**sections, drones=MappingProxyType(overrides), source=source)
        _validate_swarm_wide(cfg)
        resolved: dict[int, DroneConfig] = {}
        for drone_id in ids:
            prefix = f"drones.{drone_id}." if drone_id in overrides else ""
            over = overrides.get(drone_id, {})
            merged = {
                name: (_build(SECTION_TYPES[name], _deep_merge(top.get(name) or {}, over[name] or {}), name)
                       if name in over else sections[name])
                for name in SECTION_TYPES
            }
            d = _resolve_drone(cfg, merged, drone_id, base_dir)
            _validate_drone(d)
            for i, ep in enumerate(d.zenoh.listen):
                other = next((o for o, od in resolved.items() if ep in od.zenoh.listen), None)
                if other is not None and _is_fixed_loopback(ep):
                    raise _KeyError(f"zenoh.listen[{i}]", f"{ep} is also drone {other}'s listen endpoint")
            _check_same_state_group(d, resolved)
            resolved[drone_id] = d
            prefix = ""
    except _KeyError as err:
        raise ConfigError(source, prefix + err.key_path, err.message) from None
    return replace(cfg, resolved=MappingProxyType(resolved))


def load_config_text(text: str, source: str = "<string>", base_dir: str | os.PathLike[str] | None = None) -> SwarmConfig:
    """Parse and validate YAML text; `source` names it in errors, relative paths resolve from base_dir."""
    return _from_raw(_parse_yaml(text, source), source, Path(base_dir) if base_dir is not None else Path.cwd())


def load_config(path: str | os.PathLike[str]) -> SwarmConfig:
    """Read, parse and validate a swarm config file. Raises ConfigError (never a traceback-worthy error)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(path, "", f"cannot read: {exc.strerror if isinstance(exc, OSError) else exc}") from None
    return load_config_text(text, str(path), base_dir=p.parent)


def default_config() -> SwarmConfig:
    """The built-in defaults (a 5-drone pentagon on a ring), validated like a file."""
    return load_config_text("", "<defaults>")


def load_mission(path: str | os.PathLike[str], cfg: SwarmConfig | None = None) -> MissionSection:
    """Read a mission file (the keys of the `mission:` section) and, given a config, validate it against it.

    Use `dataclasses.replace(cfg, mission=...)` is NOT enough on its own (resolved per-drone
    configs keep the old mission); use `with_mission(cfg, mission)`.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(path, "", f"cannot read: {exc.strerror if isinstance(exc, OSError) else exc}") from None
    raw = _parse_yaml(text, str(path))
    try:
        mission = _build(MissionSection, raw, "")
        if cfg is not None:
            _validate_swarm_wide(replace(cfg, mission=mission))
    except _KeyError as err:
        raise ConfigError(path, err.key_path, err.message) from None
    return mission


def with_mission(cfg: SwarmConfig, mission: MissionSection) -> SwarmConfig:
    """A copy of cfg flying `mission` (top level and every resolved drone)."""
    resolved = {i: replace(d, mission=mission) for i, d in cfg.resolved.items()}
    return replace(cfg, mission=mission, resolved=MappingProxyType(resolved))


def config_for_drone(cfg: SwarmConfig, drone_id: int) -> DroneConfig:
    """One drone's resolved config (overrides applied). ConfigError if the id is not in the swarm."""
    try:
        return cfg.resolved[drone_id]
    except KeyError:
        raise ConfigError(cfg.source, "swarm.ids",
                          f"drone id {drone_id} is not in the swarm (ids: {list(cfg.swarm.ids)})") from None


def coordinator_zenoh(cfg: SwarmConfig) -> ZenohSection:
    """The Zenoh section for a participant that is not a drone (swarmctl, monitors, the launcher).

    The top-level `zenoh:` section is unresolved (with `port_base` it names no endpoint at all),
    so a coordinator built from it would connect to nobody. This one listens on loopback (any
    port) and connects to every drone's resolved listen endpoints (wildcard hosts and port 0
    skipped; gossip / multicast find the rest). With `config_file` set, that file is used as-is.
    """
    z = cfg.zenoh
    if z.config_file is not None:
        first = next(iter(cfg.resolved.values()), None)
        return z if first is None else replace(z, config_file=first.zenoh.config_file)
    connect: list[str] = list(z.connect)
    for d in cfg.resolved.values():
        for ep in d.zenoh.listen:
            locator = ep.split("#", 1)[0].split("?", 1)[0]
            host, _, port = locator.partition("/")[2].rpartition(":")
            if port in ("", "0") or host in ("0.0.0.0", "[::]", "::", ""):
                continue
            if ep not in connect:
                connect.append(ep)
    return replace(z, listen=("tcp/127.0.0.1:0",) if not z.multicast_scouting else (), connect=tuple(connect),
                   port_base=None)


def documented_key_paths() -> list[str]:
    """Every key path a config file may contain (used by the docs test and `agent check-config`)."""
    out: list[str] = []

    def walk(cls: type, prefix: str) -> None:
        hints = _hints(cls)
        for f in fields(cls):
            if f.name in _INTERNAL_FIELDS:
                continue
            path = _join(prefix, f.name)
            out.append(path)
            if cls is MissionSection and f.name == "steps":
                for kind, step_cls in STEP_TYPES.items():
                    out.append(f"{path}[].{kind}")
                    walk(step_cls, f"{path}[].{kind}")
                continue
            tp = _strip_optional(hints[f.name])
            if is_dataclass(tp):
                walk(tp, path)

    for name, cls in SECTION_TYPES.items():
        out.append(name)
        walk(cls, name)
    out.append("drones")
    return out
