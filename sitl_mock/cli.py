"""`sitl-mock`: K mock PX4/ArduPilot vehicles on one physics clock, served over MAVLink/UDP.

    sitl-mock --id 1                       # one PX4-like vehicle, sysid 1, streams to 127.0.0.1:14541
    sitl-mock --count 5 --profile ardupilot --speedup 2 --truth-out runs/truth
    sitl-mock --world config/world.yaml --ready-file /tmp/mock.json

Exit codes: 0 clean stop (SIGINT/SIGTERM or --duration-s), 2 bad arguments or config,
1 could not start (e.g. a port in use).
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import sys
import time
from dataclasses import replace
from typing import Sequence

from agent.fc.profiles import PROFILES, profile_named
from agent.geo import GeoPoint
from sitl_mock.autopilot import Autopilot, AutopilotConfig
from sitl_mock.params import tables_for
from sitl_mock.telemetry import STREAM_IDS
from sitl_mock.server import LinkFaults, ServerConfig, SimServer, install_signal_handlers, write_json_atomic
from sitl_mock.vehicle import VehicleParams
from sitl_mock.world import (
    FaultSpec,
    VehicleStart,
    WorldConfig,
    WorldConfigError,
    default_start_positions,
    load_world_config,
    make_world,
)

log = logging.getLogger("sitl_mock")

DEFAULT_HOME = GeoPoint(47.397742, 8.545594, 488.0)  # PX4 SITL's default (Zurich)


class UsageError(ValueError):
    pass


def _floats(text: str, n: int, what: str) -> tuple[float, ...]:
    try:
        values = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise UsageError(f"{what}: expected {n} comma-separated numbers, got {text!r}") from None
    if len(values) != n or not all(math.isfinite(v) for v in values):
        raise UsageError(f"{what}: expected {n} finite comma-separated numbers, got {text!r}")
    return values


def _split_target(text: str) -> tuple[str, int | None]:
    """'SPEC@ID' -> (SPEC, ID); 'SPEC' -> (SPEC, None) = every vehicle."""
    if "@" in text:
        spec, _, vid = text.rpartition("@")
        try:
            return spec, int(vid)
        except ValueError:
            raise UsageError(f"bad vehicle id in {text!r}") from None
    return text, None


def parse_link_drop(text: str) -> tuple[float, float]:
    start, duration = _floats(text.replace(":", ","), 2, "--fault-link-drop START_S:DURATION_S")
    if start < 0 or duration <= 0:
        raise UsageError(f"--fault-link-drop: start must be >= 0 and duration > 0, got {text!r}")
    return start, duration


def parse_gps_glitch(text: str) -> tuple[FaultSpec, int | None]:
    spec, vid = _split_target(text)
    parts = spec.split(":")
    if len(parts) != 3:
        raise UsageError(f"--fault-gps-glitch AT_S:DURATION_S:DN,DE,DD[@ID], got {text!r}")
    at_s, duration_s = _floats(f"{parts[0]},{parts[1]}", 2, "--fault-gps-glitch AT_S:DURATION_S")
    offset = _floats(parts[2], 3, "--fault-gps-glitch offset DN,DE,DD")
    if at_s < 0 or duration_s <= 0:
        raise UsageError(f"--fault-gps-glitch: at must be >= 0 and duration > 0, got {text!r}")
    return FaultSpec("gps_glitch", at_s, duration_s, offset_ned_m=offset), vid  # type: ignore[arg-type]


def parse_battery(text: str) -> tuple[FaultSpec, int | None]:
    spec, vid = _split_target(text)
    parts = spec.split(":")
    kind = parts[1] if len(parts) > 1 else "drop"
    if kind not in ("drop", "fast_drain") or len(parts) > 2:
        raise UsageError(f"--fault-battery AT_S[:drop|fast_drain][@ID], got {text!r}")
    (at_s,) = _floats(parts[0], 1, "--fault-battery AT_S")
    if at_s < 0:
        raise UsageError(f"--fault-battery: at must be >= 0, got {text!r}")
    return FaultSpec("battery_" + kind, at_s, math.inf), vid


def parse_param(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    if not sep:
        raise UsageError(f"--param NAME=VALUE, got {text!r}")
    try:
        return name.strip().upper(), float(value)
    except ValueError:
        raise UsageError(f"--param {name}: not a number: {value!r}") from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sitl-mock",
        description=(
            "MAVLink 2 mock autopilot (PX4 or ArduPilot behaviour) for K multirotors on one physics "
            "clock. Vehicle N is MAVLink system N, component 1; it streams to REMOTE_HOST:(REMOTE_PORT_BASE+N) "
            "and answers every address that sends to its own port LOCAL_PORT_BASE+N, like PX4 SITL."
        ),
        epilog=(
            "Signals: SIGINT/SIGTERM stop cleanly and write the ground truth (--truth-out); SIGUSR1 writes it "
            "now. Fault times are simulation seconds from start. See docs/sitl_mock.md."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    who = p.add_mutually_exclusive_group()
    who.add_argument("--id", type=int, metavar="N", help="run one vehicle with system id N (1..255)")
    who.add_argument("--count", type=int, metavar="K", help="run vehicles 1..K in this process")
    p.add_argument("--profile", choices=sorted(PROFILES), default="px4", help="autopilot behaviour to mimic")
    p.add_argument("--speedup", type=float, default=1.0, help="simulation seconds per wall second")
    p.add_argument("--home", metavar="LAT,LON,ALT", help=f"world origin (deg, deg, m AMSL); default "
                   f"{DEFAULT_HOME.lat_deg},{DEFAULT_HOME.lon_deg},{DEFAULT_HOME.alt_m}")
    p.add_argument("--world", metavar="FILE.yaml", help="world config: origin, vehicle starts, faults, physics "
                   "(overrides --home; with --id/--count only those vehicles are run)")
    p.add_argument("--spacing-m", type=float, default=3.0, help="default start grid spacing")
    ports = p.add_argument_group("ports")
    ports.add_argument("--remote-host", default="127.0.0.1",
                       help="where the stream goes by default; {id} becomes the vehicle id (one address per vehicle)")
    ports.add_argument("--remote-port-base", type=int, default=14540,
                       help="vehicle N streams to REMOTE_HOST:(B+N); 0 = only to clients that send to it")
    ports.add_argument("--local-host", default="127.0.0.1", help="address to bind; {id} becomes the vehicle id")
    ports.add_argument("--local-port-base", type=int, default=14580,
                       help="vehicle N binds LOCAL_HOST:(L+N); 0 = ephemeral ports (see --ready-file)")
    ports.add_argument("--ready-file", metavar="PATH",
                       help="once listening, write JSON {pid, vehicles:[{id, system_id, local_port, ...}]} here")
    ports.add_argument("--signing-key-file", metavar="PATH",
                       help="MAVLink 2 signing key file (chmod 600): sign everything, refuse unsigned input")
    ap = p.add_argument_group("autopilot")
    ap.add_argument("--startup-delay-s", type=float, default=3.0,
                    help="seconds after start with no position estimate (arming and takeoff refused)")
    ap.add_argument("--first-ack-loss", type=float, metavar="P",
                    help="chance that the first accepted ARM / LAND ACK after boot is lost "
                         "(default: the profile's: PX4 0.25, as seen with several clients; ArduPilot 0)")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                    help="boot value of an autopilot parameter (repeatable), e.g. COM_OF_LOSS_T=0.5")
    ap.add_argument("--stream-rate", action="append", default=[], metavar="MSG=HZ",
                    help="stream rate at boot (repeatable; 0 = off; default: the profile's: PX4 streams "
                         f"unasked, ArduPilot only HEARTBEAT); streams: {', '.join(STREAM_IDS)}")
    phys = p.add_argument_group("physics and ground truth")
    phys.add_argument("--physics-dt-s", type=float, help="physics step (default: world config, else 0.005)")
    phys.add_argument("--seed", type=int, default=0, help="seed for noise, wind and packet loss")
    phys.add_argument("--gps-noise", action="store_true", help="PX4-like GPS estimate noise (0.3 m xy, 0.5 m z)")
    phys.add_argument("--wind", metavar="N,E,D", help="mean wind NED m/s")
    phys.add_argument("--gust-std-m-s", type=float, default=0.0, help="wind gust standard deviation")
    phys.add_argument("--truth-out", metavar="PREFIX",
                      help="write PREFIX.summary.json, PREFIX.truth.npz/.csv at exit and on SIGUSR1")
    phys.add_argument("--truth-rate-hz", type=float, help="ground-truth sample rate (default 20)")
    phys.add_argument("--collision-radius-m", type=float, help="true separation below this is a collision (0.5)")
    faults = p.add_argument_group("faults")
    faults.add_argument("--fault-link-drop", action="append", default=[], metavar="START_S:DURATION_S",
                        help="link down (both directions, every vehicle) for a period; repeatable")
    faults.add_argument("--fault-latency-ms", type=float, default=0.0, help="one-way latency added per direction")
    faults.add_argument("--fault-loss-up", type=float, default=0.0, metavar="FRACTION",
                        help="fraction of client->vehicle datagrams dropped")
    faults.add_argument("--fault-loss-down", type=float, default=0.0, metavar="FRACTION",
                        help="fraction of vehicle->client datagrams dropped")
    faults.add_argument("--fault-gps-glitch", action="append", default=[], metavar="AT_S:DURATION_S:DN,DE,DD[@ID]",
                        help="offset the position estimate for a period (every vehicle, or @ID); repeatable")
    faults.add_argument("--fault-battery", action="append", default=[], metavar="AT_S[:drop|fast_drain][@ID]",
                        help="battery failure from AT_S (a 30%% charge drop with sag, or 10x drain); repeatable")
    run = p.add_argument_group("run")
    run.add_argument("--duration-s", type=float, help="stop after this many wall seconds")
    run.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return p


def build_world_config(args: argparse.Namespace) -> WorldConfig:
    if args.world:
        cfg = load_world_config(args.world)
        if args.id is not None or args.count is not None:
            wanted = {args.id} if args.id is not None else set(range(1, args.count + 1))
            have = {v.id for v in cfg.vehicles}
            missing = sorted(wanted - have)
            if missing:
                raise UsageError(f"{args.world}: no vehicle with id {missing[0]}")
            cfg = replace(cfg, vehicles=tuple(v for v in cfg.vehicles if v.id in wanted))
    else:
        if args.id is None and args.count is None:
            raise UsageError("give --id N, --count K or --world FILE")
        if args.id is not None:
            if not 1 <= args.id <= 255:
                raise UsageError(f"--id must be 1..255, got {args.id}")
            ids = [args.id]
        else:
            if not 1 <= args.count <= 255:
                raise UsageError(f"--count must be 1..255, got {args.count}")
            ids = list(range(1, args.count + 1))
        home = DEFAULT_HOME if args.home is None else GeoPoint(*_floats(args.home, 3, "--home LAT,LON,ALT"))
        starts = default_start_positions(ids, args.spacing_m)
        cfg = WorldConfig(
            origin=home,
            vehicles=tuple(VehicleStart(vid, float(p[0]), float(p[1]), float(p[2])) for vid, p in starts.items()),
        )
    changes = {}
    if args.physics_dt_s is not None:
        changes["physics_dt_s"] = args.physics_dt_s
    if args.truth_rate_hz is not None:
        changes["truth_rate_hz"] = args.truth_rate_hz
    if args.collision_radius_m is not None:
        changes["collision_radius_m"] = args.collision_radius_m
    if changes:
        cfg = replace(cfg, **changes)
    # Command-line faults on top of the config's.
    extra: dict[int | None, list[FaultSpec]] = {}
    for text in args.fault_gps_glitch:
        spec, vid = parse_gps_glitch(text)
        extra.setdefault(vid, []).append(spec)
    for text in args.fault_battery:
        spec, vid = parse_battery(text)
        extra.setdefault(vid, []).append(spec)
    ids = {v.id for v in cfg.vehicles}
    for vid in extra:
        if vid is not None and vid not in ids:
            raise UsageError(f"fault for vehicle {vid}, which is not running")
    if extra:
        cfg = replace(
            cfg,
            vehicles=tuple(
                replace(v, faults=v.faults + tuple(extra.get(None, [])) + tuple(extra.get(v.id, [])))
                for v in cfg.vehicles
            ),
        )
    return cfg


def vehicle_params(args: argparse.Namespace) -> VehicleParams:
    """The vehicle model: the profile's fitted velocity response (sitl_mock.params), then the options."""
    changes: dict = dict(tables_for(profile_named(args.profile)).velocity_response)
    if args.gps_noise:
        changes.update(gps_noise_std_xy_m=0.3, gps_noise_std_z_m=0.5, vel_noise_std_m_s=0.05)
    if args.wind:
        changes["wind_mean_ned_m_s"] = _floats(args.wind, 3, "--wind N,E,D")
    if args.gust_std_m_s:
        changes["wind_gust_std_m_s"] = args.gust_std_m_s
    return VehicleParams(**changes)


def build_server(args: argparse.Namespace) -> SimServer:
    """Everything from the parsed arguments; raises UsageError/ValueError on bad input."""
    profile = profile_named(args.profile)
    cfg = build_world_config(args)
    world = make_world(cfg, vehicle_params(args), seed=args.seed)
    overrides = dict(parse_param(t) for t in args.param)
    tables = tables_for(profile)
    for name, value in overrides.items():
        spec = tables.param_spec(name)
        if spec is None:
            raise UsageError(f"--param {name}: {profile.name} has no such parameter "
                             f"(known: {', '.join(s.name for s in tables.params)})")
        if not spec.accepts(value):
            raise UsageError(f"--param {name}={value}: outside [{spec.min_value}, {spec.max_value}] or wrong type")
    rates = dict(tables.default_stream_rates_hz)
    for text in args.stream_rate:
        name, sep, hz = text.partition("=")
        name = name.strip().upper()
        if not sep or name not in STREAM_IDS:
            raise UsageError(f"--stream-rate MSG=HZ with MSG one of {', '.join(STREAM_IDS)}, got {text!r}")
        rates[name] = _floats(hz, 1, f"--stream-rate {name}")[0]
        if rates[name] < 0:
            raise UsageError(f"--stream-rate {name}: must be >= 0")
    if args.startup_delay_s < 0 or not math.isfinite(args.startup_delay_s):
        raise UsageError("--startup-delay-s must be >= 0")
    if args.first_ack_loss is not None and not 0.0 <= args.first_ack_loss <= 1.0:
        raise UsageError("--first-ack-loss must be in [0, 1]")
    unix0 = time.time()
    autopilots = {}
    for vid, vehicle in world.vehicles.items():
        sys_overrides = {k: v for k, v in overrides.items() if k != profile.params.system_id}
        autopilots[vid] = Autopilot(
            AutopilotConfig(
                system_id=vid, profile=profile, world_origin=cfg.origin, startup_delay_s=args.startup_delay_s,
                unix_time_at_zero_s=unix0, stream_rates_hz=rates, param_overrides=sys_overrides,
                seed=args.seed, first_ack_loss_probability=args.first_ack_loss,
            ),
            vehicle,
        )
    signing_key = None
    if args.signing_key_file:
        from agent.fc.signing import load_signing_key

        signing_key = load_signing_key(args.signing_key_file)
    faults = LinkFaults(
        drops=tuple(parse_link_drop(t) for t in args.fault_link_drop),
        latency_s=args.fault_latency_ms / 1000.0,
        loss_up=args.fault_loss_up,
        loss_down=args.fault_loss_down,
    )
    for port_arg in ("remote_port_base", "local_port_base"):
        base = getattr(args, port_arg)
        top = base + max(world.ids)
        if base < 0 or (base and top > 65535):
            raise UsageError(f"--{port_arg.replace('_', '-')} {base}: ports out of range")
    for host_arg in ("remote_host", "local_host"):
        template = getattr(args, host_arg)
        if template.replace("{id}", "").count("{") or template.replace("{id}", "").count("}"):
            raise UsageError(f"--{host_arg.replace('_', '-')} {template!r}: only {{id}} may be substituted")
    server_cfg = ServerConfig(
        remote_host=args.remote_host,
        remote_port_base=args.remote_port_base,
        local_host=args.local_host,
        local_port_base=args.local_port_base,
        speedup=args.speedup,
        faults=faults,
        seed=args.seed,
        signing_key=signing_key,
    )
    return SimServer(world, autopilots, server_cfg)


async def _amain(args: argparse.Namespace, server: SimServer) -> int:
    loop = asyncio.get_running_loop()
    try:
        ports = await server.start()
    except OSError as exc:
        log.error("cannot bind: %s", exc)
        return 1

    def dump_truth() -> None:
        if args.truth_out:
            paths = server.world.write(args.truth_out)
            log.info("ground truth written: %s", ", ".join(str(p) for p in paths.values()))

    install_signal_handlers(loop, server.stop, dump_truth)
    for vid, (host, port) in sorted(ports.items()):
        link = server.links[vid]
        log.info("vehicle %d (%s, sysid %d) listening on %s:%d, streaming to %s", vid, args.profile,
                 link.ap.system_id, host, port, "%s:%d" % link.remote if link.remote else "clients only")
    if args.ready_file:
        write_json_atomic(args.ready_file, server.ready_info())
    try:
        stats = await server.run(duration_s=args.duration_s)
    finally:
        server.close()
        dump_truth()
    summary = server.world.summary()
    log.info(
        "stopped: sim %.1f s in %.1f s wall (real-time factor %.3f, step lateness p99 %.2f ms); "
        "min separation %s m (pair %s at %s s), collisions %d",
        stats.sim_time_s, stats.wall_time_s, stats.realtime_factor, stats.lateness_p99_ms,
        "n/a" if summary["min_separation_m"] is None else f"{summary['min_separation_m']:.2f}",
        summary["min_separation_pair"], summary["min_separation_time_s"], summary["collision_count"],
    )
    for vid, counters in server.counters().items():
        refused = {k: v for k, v in counters.items() if v and k not in ("datagrams_in", "datagrams_out", "bytes_in",
                                                                         "messages_in", "commands_in", "setpoints_in")}
        log.info("vehicle %d counters: in %d msgs, %d cmds, %d setpoints; refusals/drops %s", vid,
                 counters["messages_in"], counters["commands_in"], counters["setpoints_in"], refused or "none")
    for vid, kinds in server.signing_refusals().items():
        log.info("vehicle %d signing: %s", vid, kinds or "nothing refused")
    if summary["collision_count"]:
        log.error("COLLISIONS: %d (true separation below %.2f m) - see the truth summary",
                  summary["collision_count"], summary["collision_radius_m"])
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level), stream=sys.stderr,
                        format="%(asctime)s sitl-mock %(levelname)s %(name)s: %(message)s")
    try:
        server = build_server(args)
    except (UsageError, WorldConfigError, ValueError) as exc:
        parser.print_usage(sys.stderr)
        print(f"sitl-mock: error: {exc}", file=sys.stderr)
        return 2
    try:
        return asyncio.run(_amain(args, server))
    except KeyboardInterrupt:  # a second Ctrl-C before the handlers were installed
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
