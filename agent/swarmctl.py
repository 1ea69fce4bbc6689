"""`swarmctl`: the coordinator's tool. Publishes the slow reference and mission commands on Zenoh.

    swarmctl [--config FILE] [--connect ENDPOINT ...] COMMAND
      takeoff [--altitude-m A]        every drone (or --targets 1,3) takes off
      land | hold | resume
      form --shape S [--spacing-m D] [--heading-deg H]
      move --north-m N --east-m E [--speed-m-s V]      move the formation centre
      reference --north-m N --east-m E --shape S --spacing-m D --heading-deg H --altitude-m A
      status [--duration-s T]          print every drone's state and health
      run MISSION.yaml                 run a mission file as coordinator (same steps as the config)
      view [--port 8765]               live view: bridge the swarm to a Foxglove WebSocket server

Commands are sent a few times (--repeat) because state-carrying Zenoh publishers drop
under congestion; the agents apply a repeated command once. Exit codes: 0 ok, 1 no agent
seen or a bad value refused by the wire format, 2 bad arguments or config.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from pathlib import Path
from typing import Sequence

from agent.cli import EXIT_FAILURE, EXIT_OK, EXIT_USAGE, default_config_path

log = logging.getLogger("swarmctl")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="swarmctl", description="Coordinator for a swarm of agents (Zenoh).")
    p.add_argument("--config", type=Path, default=None, help="swarm config (swarm name, ids, zenoh section)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7451 (repeatable; overrides the config)")
    p.add_argument("--targets", default="", help="comma-separated drone ids (default: every drone)")
    p.add_argument("--repeat", type=int, default=3, help="send each command this many times, 0.2 s apart")
    p.add_argument("--wait-s", type=float, default=5.0, help="how long to wait for agents before sending")
    sub = p.add_subparsers(dest="command", required=True)
    t = sub.add_parser("takeoff")
    t.add_argument("--altitude-m", type=float, default=None)
    for name in ("land", "hold", "resume"):
        sub.add_parser(name)
    f = sub.add_parser("form")
    f.add_argument("--shape", required=True, choices=("polygon", "circle", "line", "wedge", "grid"))
    f.add_argument("--spacing-m", type=float, default=None)
    f.add_argument("--heading-deg", type=float, default=None)
    m = sub.add_parser("move")
    m.add_argument("--north-m", type=float, required=True)
    m.add_argument("--east-m", type=float, required=True)
    m.add_argument("--speed-m-s", type=float, default=None)
    r = sub.add_parser("reference")
    r.add_argument("--north-m", type=float, required=True)
    r.add_argument("--east-m", type=float, required=True)
    r.add_argument("--shape", required=True)
    r.add_argument("--spacing-m", type=float, required=True)
    r.add_argument("--heading-deg", type=float, default=0.0)
    r.add_argument("--altitude-m", type=float, required=True)
    r.add_argument("--speed-m-s", type=float, default=0.0)
    s = sub.add_parser("status")
    s.add_argument("--duration-s", type=float, default=2.0)
    run = sub.add_parser("run")
    run.add_argument("mission", type=Path)
    run.add_argument("--timeout-s", type=float, default=600.0)
    sub.add_parser("view", help="live view in Foxglove (see 'swarmctl view --help')")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if args and args[0] == "view":
        from agent.liveview import main as view_main

        return view_main(args[1:])
    try:
        ns = _parser().parse_args(args)
    except SystemExit as exc:
        return int(exc.code or 0) and EXIT_USAGE
    logging.basicConfig(level=logging.INFO, format="%(asctime)s swarmctl %(levelname)s %(message)s")
    from agent.config import ConfigError, coordinator_zenoh, load_config

    path = ns.config or default_config_path()
    try:
        cfg = load_config(path)
    except (ConfigError, FileNotFoundError) as exc:
        print(f"swarmctl: config error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        targets = tuple(int(x) for x in ns.targets.split(",") if x.strip())
    except ValueError:
        print(f"swarmctl: --targets must be comma-separated drone ids, got {ns.targets!r}", file=sys.stderr)
        return EXIT_USAGE
    from dataclasses import replace

    from agent.swarm_bus import Coordinator
    from agent.wire import WireError

    zenoh_section = coordinator_zenoh(cfg)
    if ns.connect:
        zenoh_section = replace(zenoh_section, connect=tuple(ns.connect), listen=())
    from agent.swarm_bus import load_command_key, load_state_keys

    try:
        key = None if cfg.swarm.command_key_file is None else load_command_key(cfg.swarm.command_key_file)
        keys_dir = cfg.swarm.state_keys_dir
        state_keys = None if keys_dir is None else load_state_keys(keys_dir, cfg.swarm.ids)
    except ValueError as exc:
        print(f"swarmctl: config error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    with Coordinator(zenoh_section, cfg.swarm.name, cfg.swarm.ids, command_key=key, state_keys=state_keys) as coord:
        alive = coord.wait_for_agents(targets or None, timeout_s=ns.wait_s)
        if ns.command == "status":
            return _status(coord, ns.duration_s)
        if not alive:
            print(f"swarmctl: no agent of swarm {cfg.swarm.name!r} seen in {ns.wait_s:.0f} s", file=sys.stderr)
            return EXIT_FAILURE
        try:
            if ns.command == "run":
                return _run_mission(coord, cfg, ns.mission, ns.timeout_s)
            for _ in range(max(1, ns.repeat)):
                _send(coord, ns, targets)
                time.sleep(0.2)
        except WireError as exc:
            print(f"swarmctl: refused: {exc}", file=sys.stderr)
            return EXIT_FAILURE
    return EXIT_OK


def _send(coord, ns: argparse.Namespace, targets: tuple[int, ...]) -> None:
    c = ns.command
    if c == "takeoff":
        coord.publish_mission_cmd("takeoff", targets=targets, altitude_m=ns.altitude_m)
    elif c in ("land", "hold", "resume"):
        coord.publish_mission_cmd(c, targets=targets)
    elif c == "form":
        coord.publish_mission_cmd("form", targets=targets, shape=ns.shape, spacing_m=ns.spacing_m,
                                  heading_deg=ns.heading_deg)
    elif c == "move":
        coord.publish_mission_cmd("move", targets=targets, centre_ned_m=(ns.north_m, ns.east_m),
                                  speed_m_s=ns.speed_m_s)
    elif c == "reference":
        coord.publish_reference((ns.north_m, ns.east_m), ns.altitude_m, ns.heading_deg, ns.shape, ns.spacing_m,
                                ns.speed_m_s)


def _status(coord, duration_s: float) -> int:
    time.sleep(duration_s)
    states, health = coord.states(), coord.health()
    if not states:
        print("no agent state received")
        return EXIT_FAILURE
    from agent.wire import WirePhase

    for drone_id in sorted(states):
        st = states[drone_id].msg
        h = health.get(drone_id)
        phase = WirePhase(st.phase).name.lower() if st.phase in iter(WirePhase) else st.phase
        line = (f"drone {drone_id}: {phase:10s} pos N {st.pos_ned_m[0]:7.2f} E {st.pos_ned_m[1]:7.2f} "
                f"alt {-st.pos_ned_m[2]:6.2f} m  speed {math.hypot(*st.vel_ned_m_s[:2]):4.1f} m/s")
        if h is not None:
            m = h.msg
            line += (f"  | miss {m.deadline_miss_ratio:.2%} p99 {m.tick_p99_ms:.1f} ms, lambda_2 {m.lambda_2:.3f}, "
                     f"fc {'up' if m.fc_link_up else 'DOWN'}")
        print(line)
    return EXIT_OK


def _run_mission(coord, cfg, mission_path: Path, timeout_s: float) -> int:
    """Run a mission file as the coordinator, judging progress from the agents' published states."""
    import numpy as np

    from agent.config import ConfigError, load_mission
    from agent.coordinator import DroneView, MissionCoordinator
    from agent.runtime.mission import initial_reference, mission_steps
    from agent.wire import StateFlag, WirePhase

    try:
        steps = mission_steps(load_mission(mission_path).steps, cfg.formation.altitude_m)
    except (ConfigError, FileNotFoundError) as exc:
        print(f"swarmctl: mission error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    mission = MissionCoordinator(steps, cfg.swarm.ids, initial_reference(cfg.formation),
                                 settle_error_m=cfg.mission.step_settle_error_m,
                                 step_timeout_s=cfg.mission.step_timeout_s)
    airborne = {int(WirePhase.FLY), int(WirePhase.HOLD)}
    deadline = time.monotonic() + timeout_s
    last_step, last_version = -1, -1
    while time.monotonic() < deadline:
        views = {
            i: DroneView(np.asarray(r.msg.pos_ned_m), r.msg.phase in airborne, bool(r.msg.flags & StateFlag.LANDED))
            for i, r in coord.states().items()
        }
        status = mission.update(time.monotonic(), views)
        if status.step_index != last_step:
            last_step = status.step_index
            print(f"step {status.step_index + 1}/{len(steps)}: {status.step.kind}")
        ref = status.reference
        if ref.version != last_version:
            last_version = ref.version
            goal = ref.centre_goal_ne_m or ref.centre_ne_m
            speed = math.hypot(*ref.centre_vel_ne_m_s)
            coord.publish_reference(goal, ref.altitude_m, math.degrees(ref.heading_rad), ref.shape, ref.spacing_m,
                                    speed, ref.points_ned_m, ref.slot_of)
        coord.publish_mission_cmd({"takeoff": "takeoff", "land": "land"}.get(status.command, "resume"))
        if status.finished:
            print("mission complete: every drone landed")
            return EXIT_OK
        time.sleep(0.2)
    print("swarmctl: mission timed out", file=sys.stderr)
    return EXIT_FAILURE


if __name__ == "__main__":
    sys.exit(main())
