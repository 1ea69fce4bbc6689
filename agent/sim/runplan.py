"""swarm-sim's run plan: options, validation, ports and the generated files, before any process starts.

`prepare_run(SimOptions) -> RunPlan` validates the base config and the mission on their own
(errors name the user's file and key), reserves every port it needs (held bound until the
children start: `agent.sim.ports`), and writes the generated run config (base + mission +
loopback Zenoh endpoints + per-drone FC URLs) and the mock's world file. No process, no
network beyond binding ports.
"""

from __future__ import annotations

import math
import os
import secrets
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping, Sequence

import numpy as np
import yaml

from agent.sim import ports as ports_mod

if TYPE_CHECKING:  # the launcher imports this module
    from agent.sim.launcher import TickContext

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_CONFIG = REPO_ROOT / "config" / "swarm.yaml"
DEFAULT_MISSION = REPO_ROOT / "config" / "missions" / "demo.yaml"
#: The mock's default home when no origin is given (any fixed point works: the frame is local).
DEFAULT_ORIGIN = (47.397742, 8.545594, 488.0)  # PX4 SITL's default home (Zurich)
START_SPACING_M = 3.0


class SimError(Exception):
    """A clear, user-facing failure (bad option, bad config, a child that would not start)."""


# ----------------------------------------------------------------------------- options
@dataclass(frozen=True, slots=True)
class SimOptions:
    drones: int | None = None  # None: as many as the config's swarm.ids (or --fc-urls)
    mission: Path | None = None  # None: config/missions/demo.yaml
    config: Path | None = None  # None: config/swarm.yaml
    headless: bool = False
    summary: Path | None = None  # extra copy of summary.json
    run_dir: Path | None = None  # None: runs/<UTC time>-<K>drones under the current directory
    profile: str = "px4"
    speedup: float = 1.0
    fc_urls: tuple[str, ...] = ()
    #: Passive MAVLink sources of the external autopilots' own position reports (ground truth):
    #: ArduCopter SITL's monitor ports tcp:127.0.0.1:5762+10i, PX4's GCS port udpin:127.0.0.1:14550.
    truth_urls: tuple[str, ...] = ()
    origin: tuple[float, float, float] | None = None  # lat_deg, lon_deg, alt_m
    timeout_s: float = 600.0
    seed: int = 0
    startup_delay_s: float | None = None  # mock's "estimate not ready" period; None: its default
    coordinator: bool = True  # act as the mission coordinator (else the agents fly the config mission alone)
    #: Real-time scheduling where the kernel allows it, as deployed (deploy/systemd/realtime.conf):
    #: the mock above the agents, the agents above everything else (launcher included).
    realtime: bool = True
    landing_timeout_s: float = 60.0
    stop_timeout_s: float = 10.0
    #: Start without the drones not ready by then; None: 60 s with the mock, the autopilot
    #: profile's start-up window with external autopilots (ArduPilot 120 s, PX4 60 s), as the agents.
    ready_timeout_s: float | None = None
    mock_args: tuple[str, ...] = ()
    agent_args: tuple[str, ...] = ()
    python: str = sys.executable
    #: Replaces `python -c "from agent.cli import main ..."` as the agent program (tests: a
    #: stand-in agent); it gets the same arguments (--id N --config FILE --profile P --log-dir DIR).
    agent_command: tuple[str, ...] | None = None
    #: Called on every launcher tick (5 Hz) with a `agent.sim.launcher.TickContext`: lets a test inject faults
    #: (kill an agent, signal the mock) at a chosen phase without parsing output.
    on_tick: Callable[["TickContext"], None] | None = None
    #: "loopback" (every process in this namespace, loopback Zenoh) or "lab": every drone its own
    #: host in a network namespace on a shared air (agent.sim.netlab; needs root).
    net: str = "loopback"
    #: The lab's Zenoh: "peer" (multicast scouting on the air), "client" (one router, mTLS),
    #: "client2" (two routers). See agent.sim.netlab_zenoh.
    net_zenoh: str = "peer"
    #: The lab's impairments over time (agent.sim.netlab_scenario); None: a clean network.
    net_scenario: Path | None = None
    #: What a lab peer listens on, `{addr}` = its air address; () = tcp/{addr}:7447.
    net_listen: tuple[str, ...] = ()

    @property
    def external(self) -> bool:
        return bool(self.fc_urls)

    @property
    def ready_wait_s(self) -> float:
        """How long to wait for the drones to be ready (see ready_timeout_s)."""
        if self.ready_timeout_s is not None:
            return self.ready_timeout_s
        if not self.external:
            return 60.0
        from agent.fc.profiles import PROFILES

        names = [self.profile] if self.profile in PROFILES else list(PROFILES)  # auto: the slowest
        return max(PROFILES[n].startup.startup_window_s for n in names)


@dataclass(frozen=True, slots=True)
class RunPlan:
    """Everything decided before a process starts: folder, ids, ports, generated files."""

    run_dir: Path
    ids: tuple[int, ...]
    config_path: Path  # the generated run config the agents read
    world_path: Path | None  # the mock's world file (None with external autopilots)
    mavlink_port_base: int | None  # vehicle N streams to 127.0.0.1:(base+N)
    agent_endpoints: Mapping[int, str]  # drone id -> its Zenoh listen endpoint
    launcher_endpoint: str
    fc_urls: Mapping[int, str]
    swarm_name: str
    safety_distance_m: float
    rate_hz: float
    origin: tuple[float, float, float] | None
    start_ne_m: Mapping[int, tuple[float, float]]
    truth_prefix: Path
    ready_file: Path
    agent_log_dir: Path
    reservation: ports_mod.PortReservation = field(repr=False)
    launcher_reservation: ports_mod.PortReservation = field(repr=False)
    #: The network lab's layout and Zenoh (agent.sim.netlab, netlab_zenoh); None on loopback.
    lab_layout: Any = None
    lab_zenoh: Any = None
    #: The swarm's command key file (swarm.command_key_file): the launcher signs its commands.
    command_key_file: str | None = None
    #: The drones' state keys (swarm.state_keys_dir): the launcher verifies states with them.
    state_keys_dir: str | None = None


def _new_command_key(path: Path) -> Path:
    """A fresh random swarm command key (64 hex digits), readable by its owner only."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(secrets.token_hex(32) + "\n")
    return path


def _load_yaml_mapping(path: Path, what: str) -> dict[str, Any]:
    try:
        raw = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise SimError(f"{path}: cannot read {what}: {e.strerror}") from None
    except yaml.YAMLError as e:
        raise SimError(f"{path}: not valid YAML: {e}") from None
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        raise SimError(f"{path}: the top level of the {what} must be a mapping")
    return raw


START_SCALE = 1.5


def start_positions_ne_m(
    ids: Sequence[int],
    min_spacing_m: float,
    centre_ne_m: Sequence[float] = (0.0, 0.0),
    slots_ne_m: np.ndarray | None = None,
) -> dict[int, tuple[float, float]]:
    """Ground start positions, at least `min_spacing_m` apart.

    With the initial formation's slots (id order, which is how the agents fill them): each
    drone starts on its own slot's ray from the centre, the pattern scaled by
    max(1.5, what the spacing needs). Every drone then flies radially inwards to its slot, so
    the paths never cross and every pairwise distance only shrinks towards the slot spacing:
    the first formation is a real convergence, not a tangle. Without slots (or for a shape
    whose slots coincide): a grid (ceil(sqrt K) columns along east) centred on the centre.
    """
    ids = sorted(ids)
    k = len(ids)
    c = np.asarray(centre_ne_m, dtype=float)
    if slots_ne_m is not None and k >= 2:
        rel = np.asarray(slots_ne_m, dtype=float)[:, :2] - c
        d = np.linalg.norm(rel[:, None] - rel[None], axis=2)[np.triu_indices(k, 1)]
        if d.min() > 1e-6:
            scale = max(START_SCALE, min_spacing_m / float(d.min()))
            pts = c + scale * rel
            return {i: (round(float(p[0]), 6), round(float(p[1]), 6)) for i, p in zip(ids, pts)}
    cols = max(1, math.ceil(math.sqrt(k)))
    rows = math.ceil(k / cols)
    out = {}
    for idx, drone_id in enumerate(ids):
        r, col = divmod(idx, cols)
        north = float(c[0]) - (r - (rows - 1) / 2.0) * min_spacing_m
        east = float(c[1]) + (col - (cols - 1) / 2.0) * min_spacing_m
        out[drone_id] = (round(north, 6), round(east, 6))  # plain floats: yaml.safe_dump refuses numpy
    return out


def probe_home(url: str, profile: str = "auto", timeout_s: float = 60.0) -> tuple[float, float, float]:
    """The home position (lat, lon, alt AMSL) of the autopilot at `url`, read once with the
    agent's own flight-controller link, then the link is closed so drone 1's agent can open it.

    Why: the agents need one shared frame origin for a swarm; with external autopilots and no
    --origin, the issue's default is the first drone's home.
    """
    import asyncio

    from agent.fc.client import FlightController, FlightControllerError

    async def probe() -> tuple[float, float, float]:
        fc = FlightController(url, profile=profile)
        try:
            await fc.start()
            await fc.wait_connected(timeout_s)
            await fc.wait_ready(timeout_s)
            home = fc.telemetry.home
            if home is None:
                raise FlightControllerError(f"{url}: ready but no home position")
            return (home.lat_deg, home.lon_deg, home.alt_m)
        finally:
            await fc.close()

    try:
        return asyncio.run(probe())
    except (FlightControllerError, OSError, ValueError) as e:
        raise SimError(f"cannot read the first drone's home from {url} ({e}); pass --origin LAT,LON,ALT") from None


def _default_run_dir(k: int) -> Path:
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    base = Path.cwd() / "runs" / f"{stamp}-{k}drones"
    path, n = base, 1
    while path.exists():
        n += 1
        path = base.with_name(f"{base.name}-{n}")
    return path


def prepare_run(options: SimOptions, lab_layout: Any = None) -> RunPlan:
    """Validate the inputs, pick ports, and write the generated run config (+ the mock's world).

    Errors name the user's file and key (the base config and the mission are validated on
    their own first, so a mistake is never reported against the generated file).
    """
    from agent.config import ConfigError, load_config, load_mission

    config_path = (options.config or DEFAULT_CONFIG).resolve()
    mission_path = (options.mission or DEFAULT_MISSION).resolve()
    try:
        base_cfg = load_config(config_path)
    except ConfigError as e:
        raise SimError(str(e)) from None
    raw = _load_yaml_mapping(config_path, "swarm config")

    k = options.drones or (len(options.fc_urls) if options.fc_urls else len(base_cfg.swarm.ids))
    if options.profile not in ("px4", "ardupilot", "auto") or (options.profile == "auto" and not options.external):
        raise SimError(f"profile {options.profile!r}: use px4 or ardupilot (auto only with external autopilots)")
    if options.fc_urls and len(options.fc_urls) != k:
        raise SimError(f"--drones {k} but {len(options.fc_urls)} --fc-urls")
    ids = tuple(range(1, k + 1))

    # The swarm-wide part: ids, origin, mission. Validate the mission against it on its own.
    raw.setdefault("swarm", {})
    raw["swarm"] = dict(raw["swarm"] or {})
    raw["swarm"]["ids"] = list(ids)
    origin: tuple[float, float, float] | None
    if options.origin is not None:
        origin = options.origin
    elif options.external:
        origin = probe_home(options.fc_urls[0], options.profile, options.ready_wait_s)  # the first drone's home
    elif raw["swarm"].get("origin"):
        o = raw["swarm"]["origin"]
        origin = (float(o["lat_deg"]), float(o["lon_deg"]), float(o.get("alt_m", 0.0)))
    else:
        origin = DEFAULT_ORIGIN
    raw["swarm"]["origin"] = (
        None if origin is None else {"lat_deg": origin[0], "lon_deg": origin[1], "alt_m": origin[2]}
    )
    # Per-drone overrides of ids no longer in the swarm would be errors: drop them.
    overrides = {int(i): dict(v or {}) for i, v in (raw.get("drones") or {}).items() if int(i) in ids}
    try:
        swarm_cfg = load_config_text_checked(raw, config_path, overrides)
        load_mission(mission_path, swarm_cfg)  # validated here; the run config carries it
    except ConfigError as e:
        hint = ""
        if options.drones is not None and len(ids) != len(base_cfg.swarm.ids):
            hint = (f" (with --drones {len(ids)}: pass a --config/--mission whose graph and shapes fit "
                    f"{len(ids)} drones)")
        raise SimError(str(e) + hint) from None
    raw["mission"] = _load_yaml_mapping(mission_path, "mission")

    run_dir = (options.run_dir or _default_run_dir(k)).resolve()
    run_dir.mkdir(parents=True, exist_ok=True)
    agent_log_dir = run_dir / "agents"
    agent_log_dir.mkdir(exist_ok=True)
    (run_dir / "truth").mkdir(exist_ok=True)

    # Ports: MAVLink UDP block (mock only) + one Zenoh TCP port per agent + one for us.
    mav_base: int | None = None
    if lab_layout is not None:
        return _prepare_lab_run(options, raw, overrides, ids, origin, config_path, mission_path, run_dir,
                                agent_log_dir, lab_layout, swarm_cfg.swarm.name)
    if options.external:
        res = ports_mod.reserve_tcp_ports(k)
        fc_urls = {i: options.fc_urls[n] for n, i in enumerate(ids)}
    else:
        mav_base, res = ports_mod.reserve_udp_block(k)
        zres = ports_mod.reserve_tcp_ports(k)
        res.tcp.extend(zres.tcp)
        res._socks.extend(zres._socks)
        fc_urls = {i: f"udpin:127.0.0.1:{mav_base + i}" for i in ids}
    launcher_res = ports_mod.reserve_tcp_ports(1)
    launcher_ep = f"tcp/127.0.0.1:{launcher_res.tcp[0]}"
    endpoints = {i: f"tcp/127.0.0.1:{p}" for i, p in zip(ids, res.tcp[-k:])}

    # Generated config: base + mission + loopback Zenoh + per-drone FC URL and endpoints.
    zen = dict(raw.get("zenoh") or {})
    for key in ("port_base", "config_file", "multicast_interface", "listen", "connect"):
        zen.pop(key, None)
    zen.update({"mode": "peer", "multicast_scouting": False, "gossip_scouting": True})
    raw["zenoh"] = zen
    fc = dict(raw.get("fc") or {})
    fc["profile"] = options.profile
    fc.pop("url", None)
    raw["fc"] = fc
    logging_section = dict(raw.get("logging") or {})
    logging_section["dir"] = str(agent_log_dir)
    raw["logging"] = logging_section
    for i in ids:
        over = overrides.setdefault(i, {})
        over["fc"] = {**dict(over.get("fc") or {}), "url": fc_urls[i]}
        over["zenoh"] = {
            **dict(over.get("zenoh") or {}),
            "listen": [endpoints[i]],
            # One connector per pair (the higher id dials the lower, every agent dials the
            # launcher): when both peers of a pair dial each other, zenoh resolves the duplicate
            # link, and once in seven SITL runs the launcher's commands then never reached one
            # agent, which flew the config's mission on its own.
            "connect": [endpoints[j] for j in ids if j < i] + [launcher_ep],
        }
    raw["drones"] = {i: overrides[i] for i in ids}
    header = (
        f"# GENERATED by swarm-sim for this run from {config_path} + {mission_path}.\n"
        "# Loopback Zenoh on free ports (multicast scouting off); fc.url per drone.\n"
    )
    try:
        run_config, final_cfg, starts, world_path = _write_run_files(raw, header, run_dir, config_path, ids, origin,
                                                                     options.external)
    except SimError:
        res.release()
        launcher_res.release()
        raise
    return _run_plan(final_cfg, run_dir, ids, run_config, world_path, origin, starts, agent_log_dir,
                     mavlink_port_base=mav_base, agent_endpoints=endpoints, launcher_endpoint=launcher_ep,
                     fc_urls=fc_urls, reservation=res, launcher_reservation=launcher_res)


def _prepare_lab_run(options: SimOptions, raw: dict[str, Any], overrides: dict[int, dict[str, Any]],
                     ids: tuple[int, ...], origin: tuple[float, float, float] | None, config_path: Path,
                     mission_path: Path, run_dir: Path, agent_log_dir: Path, layout: Any, name: str) -> RunPlan:
    """The network lab's run config: every drone's FC link on its own clean link to the mock,
    its Zenoh on the air as deployed (agent.sim.netlab_zenoh). Addresses and ports are fixed:
    the lab's namespaces are private, nobody else can hold them."""
    from agent.sim import netlab, netlab_zenoh

    zen_base = dict(raw.get("zenoh") or {})
    sm = zen_base.get("state_multicast")
    if sm is None and options.net_zenoh == "radio":
        sm = {}  # the radio deployment's state group, at its defaults
    if sm is not None:  # the state stream on a multicast group of its own: a transport choice, kept
        if options.net_zenoh not in ("peer", "radio"):
            raise SimError(f"{config_path}: zenoh.state_multicast: refused with --net-zenoh {options.net_zenoh} "
                           "(client mode keeps everything on Zenoh, through the router)")
        sm = {**dict(sm), "interface": netlab.AIR_IF}
    try:
        lz = netlab_zenoh.lab_zenoh(layout, options.net_zenoh, run_dir, name,
                                    listen=options.net_listen or netlab_zenoh.DEFAULT_LISTEN,
                                    lease_s=float(zen_base.get("lease_s", 1.0)),
                                    keep_alive=int(zen_base.get("keep_alive_per_lease", 4)),
                                    state_multicast=sm)
    except netlab_zenoh.LabConfigError as e:
        raise SimError(str(e)) from None
    raw["zenoh"] = {"mode": "peer", "multicast_scouting": False, "gossip_scouting": True,
                    **{k: zen_base[k] for k in ("lease_s", "keep_alive_per_lease") if k in zen_base}}
    if sm is not None:
        raw["zenoh"]["state_multicast"] = sm
    swarm_section = dict(raw.get("swarm") or {})
    if options.net_zenoh == "radio" and swarm_section.get("command_key_file") is None:
        # as deployed on a shared radio: the swarm's command key, so commands also go on the group
        swarm_section["command_key_file"] = str(_new_command_key(run_dir / "keys" / "command.key"))
        raw["swarm"] = swarm_section
    if options.net_zenoh == "radio" and swarm_section.get("state_keys_dir") is None:
        # and each drone's own state key (docs/swarm_bus.md, "Authenticated states")
        swarm_section["state_keys_dir"] = str(netlab_zenoh.write_drone_keys(run_dir / "keys", ids))
        raw["swarm"] = swarm_section
    fc = dict(raw.get("fc") or {})
    fc["profile"] = options.profile
    fc.pop("url", None)
    raw["fc"] = fc
    logging_section = dict(raw.get("logging") or {})
    logging_section["dir"] = str(agent_log_dir)
    raw["logging"] = logging_section
    fc_urls = {i: layout.fc_url(i) for i in ids}
    for i in ids:
        over = overrides.setdefault(i, {})
        over["fc"] = {**dict(over.get("fc") or {}), "url": fc_urls[i]}
        over["zenoh"] = dict(lz.drones[i])
    raw["drones"] = {i: overrides[i] for i in ids}
    header = (
        f"# GENERATED by swarm-sim --net lab for this run from {config_path} + {mission_path}.\n"
        f"# Every drone its own host (network namespace) on the air; Zenoh {options.net_zenoh}; fc.url per drone\n"
        "# on its own clean link to the mock.\n"
    )
    run_config, final_cfg, starts, world_path = _write_run_files(raw, header, run_dir, config_path, ids, origin,
                                                                 False)
    return _run_plan(final_cfg, run_dir, ids, run_config, world_path, origin, starts, agent_log_dir,
                     mavlink_port_base=netlab.MAV_REMOTE_PORT_BASE,
                     agent_endpoints={i: (lz.drones[i].get("listen") or [""])[0] for i in ids},
                     launcher_endpoint=(lz.coordinator.get("listen") or [""])[0], fc_urls=fc_urls,
                     reservation=ports_mod.PortReservation(), launcher_reservation=ports_mod.PortReservation(),
                     lab_layout=layout, lab_zenoh=lz)


def _run_plan(final_cfg: Any, run_dir: Path, ids: tuple[int, ...], run_config: Path, world_path: Path | None,
              origin: tuple[float, float, float] | None, starts: Mapping[int, tuple[float, float]],
              agent_log_dir: Path, **where: Any) -> RunPlan:
    """A RunPlan: what every run takes from its written config and folder, plus `where` its
    processes talk (ports, endpoints, FC URLs, the lab)."""
    return RunPlan(
        run_dir=run_dir,
        ids=ids,
        config_path=run_config,
        world_path=world_path,
        swarm_name=final_cfg.swarm.name,
        safety_distance_m=final_cfg.safety.safety_distance_m,
        command_key_file=final_cfg.swarm.command_key_file,
        state_keys_dir=final_cfg.swarm.state_keys_dir,
        rate_hz=final_cfg.control.rate_hz,
        origin=origin,
        start_ne_m=starts,
        truth_prefix=run_dir / "truth" / "truth",
        ready_file=run_dir / "mock.ready.json",
        agent_log_dir=agent_log_dir,
        **where,
    )


def _write_run_files(raw: dict[str, Any], header: str, run_dir: Path, config_path: Path, ids: tuple[int, ...],
                     origin: tuple[float, float, float] | None, external: bool) -> tuple[Path, Any, Any, Path | None]:
    """Write the run config (and the mock's world file): (config path, loaded config, starts, world path)."""
    from agent.config import ConfigError, load_config

    k = len(ids)
    run_config = run_dir / "swarm.yaml"
    run_config.write_text(header + yaml.safe_dump(raw, sort_keys=False), encoding="utf-8")
    try:
        final_cfg = load_config(run_config)
    except ConfigError as e:  # should not happen after the checks above; say where it came from
        raise SimError(f"generated run config is invalid (from {config_path}): {e}") from None

    f = final_cfg.formation
    try:
        from agent.control.formation import formation_slots

        first_slots = formation_slots(f.shape, k, f.spacing_m, math.radians(f.heading_deg), f.altitude_m,
                                      points=np.array(f.points) if f.points else None, center_ne_m=f.centre_ned_m)
    except ValueError:
        first_slots = None
    starts = start_positions_ne_m(ids, max(START_SPACING_M, 2.0 * final_cfg.safety.safety_distance_m),
                                  f.centre_ned_m, first_slots)
    world_path: Path | None = None
    if not external:
        assert origin is not None
        world_path = run_dir / "world.yaml"
        world = {
            "origin": {"lat_deg": origin[0], "lon_deg": origin[1], "alt_m": origin[2]},
            "vehicles": [{"id": i, "north_m": starts[i][0], "east_m": starts[i][1]} for i in ids],
        }
        world_path.write_text(yaml.safe_dump(world, sort_keys=False), encoding="utf-8")
    return run_config, final_cfg, starts, world_path


def load_config_text_checked(raw: Mapping[str, Any], source: Path, overrides: Mapping[int, Any]) -> Any:
    """Validate the swarm-wide edits (ids, origin) before the mission is checked against them."""
    from agent.config import load_config_text

    text = yaml.safe_dump({**raw, "drones": dict(overrides)}, sort_keys=False)
    return load_config_text(text, str(source), base_dir=source.parent)
