"""`agent`: run one drone's agent, check a config, or turn flight logs into a report.

    agent --id N [--config FILE] [--fc URL] [--profile px4|ardupilot|auto] [--log-dir DIR]
    agent check-config FILE
    agent report LOGDIR [LOGDIR ...] [--out DIR]
    agent setup-signing --fc URL (--key-file FILE | --config FILE)   # once, on the bench

Exit codes: 0 ok, 1 runtime failure, 2 bad arguments or config (the message names the
file and the key path; no traceback).
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import os
import signal
import sys
from pathlib import Path
from typing import Sequence

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2

REPO_CONFIG = Path(__file__).resolve().parents[1] / "config" / "swarm.yaml"
CONFIG_SEARCH = (Path("/etc/swarm-agent/swarm.yaml"), REPO_CONFIG)

log = logging.getLogger("agent")


def default_config_path() -> Path:
    env = os.environ.get("SWARM_AGENT_CONFIG")
    if env:
        return Path(env)
    for candidate in CONFIG_SEARCH:
        if candidate.is_file():
            return candidate
    return REPO_CONFIG


def _run_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="agent",
        description="Fly one drone of the swarm: MAVLink to its flight controller, Zenoh to its neighbours, "
        "distributed MPC + CBF safety filter at a fixed rate. Subcommands: 'agent check-config FILE', "
        "'agent report LOGDIR...'.",
    )
    p.add_argument("--id", type=int, required=True, help="drone id (= MAVLink system id of its autopilot)")
    p.add_argument("--config", type=Path, default=None, help=f"swarm config YAML (default: $SWARM_AGENT_CONFIG, "
                   f"/etc/swarm-agent/swarm.yaml, else the shipped {REPO_CONFIG.name})")
    p.add_argument("--fc", dest="fc_url", default=None,
                   help="flight-controller URL: udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, serial:DEV:BAUD "
                   "(default: fc.url from the config, else udpin:127.0.0.1:(14540+id))")
    p.add_argument("--profile", choices=("auto", "px4", "ardupilot"), default=None,
                   help="autopilot profile (default: fc.profile from the config; auto = from its HEARTBEAT)")
    p.add_argument("--log-dir", type=Path, default=None, help="where loop stats and the flight log go "
                   "(default: logging.dir from the config)")
    p.add_argument("--log-level", choices=("debug", "info", "warning", "error"), default=None)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if args and args[0] == "check-config":
        return _check_config(args[1:])
    if args and args[0] == "report":
        return _report(args[1:])
    if args and args[0] == "setup-signing":
        return _setup_signing(args[1:])
    try:
        ns = _run_parser().parse_args(args)
    except SystemExit as exc:
        return int(exc.code or 0) and EXIT_USAGE
    return _run_agent(ns)


def _setup_logging(level: str, drone_id: int | None) -> None:
    prefix = f"drone {drone_id} " if drone_id is not None else ""
    logging.basicConfig(
        level=getattr(logging, level.upper()),
        format=f"%(asctime)s {prefix}%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


def _load(path: Path, drone_id: int | None = None):
    from agent.config import ConfigError, config_for_drone, load_config

    try:
        cfg = load_config(path)
        return cfg if drone_id is None else config_for_drone(cfg, drone_id)
    except ConfigError as exc:
        print(f"agent: config error: {exc}", file=sys.stderr)
        return None
    except FileNotFoundError:
        print(f"agent: config file not found: {path}", file=sys.stderr)
        return None


def _setup_signing(args: list[str]) -> int:
    p = argparse.ArgumentParser(
        prog="agent setup-signing",
        description="Give the autopilot the MAVLink signing key (SETUP_SIGNING) and check that it signs with it. "
        "The message carries the key in clear: use a trusted link (USB / the FC's SERIAL0, or the companion's own "
        "wire), never a radio. The vehicle must be disarmed.")
    p.add_argument("--fc", required=True, metavar="URL", help="the trusted link, e.g. serial:/dev/ttyACM0:115200")
    p.add_argument("--key-file", type=Path, help="the key (format of fc.signing_key_file); default: the config's")
    p.add_argument("--config", type=Path, help="take the key file from this config's fc.signing_key_file")
    p.add_argument("--timeout-s", type=float, default=15.0)
    try:
        ns = p.parse_args(args)
    except SystemExit as exc:
        return int(exc.code or 0) and EXIT_USAGE
    _setup_logging("warning", None)
    key_file = ns.key_file
    if key_file is None:
        cfg = _load(ns.config or default_config_path())
        if cfg is None:
            return EXIT_USAGE
        if not cfg.fc.signing_key_file:
            print("agent setup-signing: no --key-file and the config has no fc.signing_key_file", file=sys.stderr)
            return EXIT_USAGE
        key_file = Path(cfg.fc.signing_key_file)
    from agent.fc.signing import SigningError, load_signing_key
    from agent.fc.signing_setup import SigningSetupError, setup_signing
    from agent.fc.transport import TransportUrlError

    try:
        key = load_signing_key(key_file)
        result = asyncio.run(setup_signing(ns.fc, key, timeout_s=ns.timeout_s))
    except (SigningError, TransportUrlError) as exc:
        print(f"agent setup-signing: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except (SigningSetupError, OSError) as exc:
        print(f"agent setup-signing: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    print(f"signing set up: system {result.system_id} signs with key {result.fingerprint} "
          f"({result.seconds:.1f} s)")
    return EXIT_OK


def _check_config(args: list[str]) -> int:
    p = argparse.ArgumentParser(prog="agent check-config", description="Validate a swarm config; print lambda_2 and the formation.")
    p.add_argument("config", type=Path)
    try:
        ns = p.parse_args(args)
    except SystemExit as exc:
        return int(exc.code or 0) and EXIT_USAGE
    cfg = _load(ns.config)
    if cfg is None:
        return EXIT_USAGE
    from agent.control import graph as graphs
    from agent.control.formation import formation_slots
    from agent.runtime.app import build_adjacency

    first = next(iter(cfg.drones.values())) if hasattr(cfg, "drones") and cfg.drones else None
    drone_cfg = first if first is not None else _load(ns.config, sorted(cfg.swarm.ids)[0])
    adjacency = build_adjacency(drone_cfg)
    cert = graphs.certify(adjacency, drone_cfg.control.consensus_gain)
    ids = sorted(drone_cfg.swarm.ids)
    f = drone_cfg.formation
    slots = formation_slots(f.shape, len(ids), f.spacing_m, math.radians(f.heading_deg), f.altitude_m,
                            f.points if f.points else None)
    print(f"{ns.config}: OK")
    print(f"swarm {drone_cfg.swarm.name!r}: {len(ids)} drones {ids}")
    print(f"graph {drone_cfg.graph.kind}: lambda_2 = {cert.lambda_2:.4f} "
          f"({'connected' if cert.connected else 'SPLIT: ' + str(cert.components)}), "
          f"consensus rate {cert.rate_1_s:.3f} 1/s")
    print(f"formation {f.shape}, spacing {f.spacing_m} m, heading {f.heading_deg} deg, altitude {f.altitude_m} m:")
    for drone_id, slot in zip(ids, slots):
        print(f"  drone {drone_id}: N {slot[0]:8.2f}  E {slot[1]:8.2f}  D {slot[2]:7.2f}")
    if not cert.connected:
        print("error: the neighbour graph is split; the formation cannot be certified", file=sys.stderr)
        return EXIT_USAGE
    return EXIT_OK


def _report(args: list[str]) -> int:
    p = argparse.ArgumentParser(prog="agent report", description="Plots and a text summary from flight logs (MCAP).")
    p.add_argument("logdirs", nargs="+", type=Path, help="log folders or .mcap files (one or many drones)")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default: report/ in the first LOGDIR, or beside the first file)")
    try:
        ns = p.parse_args(args)
    except SystemExit as exc:
        return int(exc.code or 0) and EXIT_USAGE
    from agent.report import run_report

    first = ns.logdirs[0]
    out = ns.out or ((first if first.is_dir() else first.parent) / "report")  # a file: beside it
    return run_report(ns.logdirs, out)


def _run_agent(ns: argparse.Namespace) -> int:
    config_path = ns.config or default_config_path()
    cfg = _load(config_path, ns.id)
    if cfg is None:
        return EXIT_USAGE
    if cfg.swarm.origin is None and len(cfg.swarm.ids) > 1:
        print(f"agent: config error: {config_path}: swarm.origin: must be set for a swarm of "
              f"{len(cfg.swarm.ids)} drones (each autopilot's home differs; the shared frame needs one origin)",
              file=sys.stderr)
        return EXIT_USAGE
    _setup_logging(ns.log_level or cfg.logging.level, ns.id)
    try:
        return asyncio.run(_fly(cfg, ns, config_path))
    except KeyboardInterrupt:
        return EXIT_FAILURE


async def _fly(cfg, ns: argparse.Namespace, config_path: Path) -> int:
    from agent.runtime.factory import build_agent
    from agent.runtime.interpreter import tune_for_control_loop

    try:
        agent, closers = await build_agent(cfg, fc_url=ns.fc_url, profile=ns.profile, log_dir=ns.log_dir)
    except ValueError as exc:  # e.g. a malformed FC URL: a usage error, said plainly
        print(f"agent: {exc}", file=sys.stderr)
        return EXIT_USAGE
    tune_for_control_loop()
    loop = asyncio.get_running_loop()
    signals_seen = 0

    def on_signal(signum: int) -> None:
        nonlocal signals_seen
        signals_seen += 1
        if signals_seen == 1:
            log.warning("%s: %s, then exit", signal.Signals(signum).name, cfg.mission.on_signal)
            agent.request_stop()
        else:
            log.error("second signal: exiting now; the autopilot's failsafe takes over")
            os._exit(EXIT_FAILURE)

    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, on_signal, sig)
    log.info("agent %d starting with %s", cfg.drone_id, config_path)
    try:
        return await agent.run()
    finally:
        for close in reversed(closers):
            try:
                result = close()
                if asyncio.iscoroutine(result):
                    await result
            except Exception:
                log.exception("error while shutting down")


if __name__ == "__main__":
    sys.exit(main())
