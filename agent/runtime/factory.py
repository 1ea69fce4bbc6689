"""Builds a real agent from a drone's config: the one place that picks concrete adapters."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Callable

from agent.runtime.app import Agent
from agent.runtime.clock import MonotonicClock

log = logging.getLogger(__name__)


def resolve_fc_url(cfg: Any, override: str | None) -> str:
    if override:
        return override
    if cfg.fc.url:
        return cfg.fc.url
    return f"udpin:127.0.0.1:{cfg.fc.port_base + cfg.drone_id}"


def _origin(cfg: Any):
    from agent.geo import GeoPoint

    o = cfg.swarm.origin
    return None if o is None else GeoPoint(o.lat_deg, o.lon_deg, o.alt_m)


async def build_agent(
    cfg: Any, *, fc_url: str | None = None, profile: str | None = None, log_dir: Path | None = None
) -> tuple[Agent, list[Callable[[], Any]]]:
    """The agent and its closers (called in reverse order at exit)."""
    from agent.fc.client import FlightController
    from agent.sd_notify import Notifier, SystemdWatchdog
    from agent.swarm_bus import SwarmBus

    closers: list[Callable[[], Any]] = []
    clock = MonotonicClock()
    signing_key = None
    if cfg.fc.signing_key_file:
        from agent.fc.signing import load_signing_key

        signing_key = load_signing_key(cfg.fc.signing_key_file)
    url = resolve_fc_url(cfg, fc_url)
    fc = FlightController(
        url,
        profile=profile or cfg.fc.profile,
        origin=_origin(cfg),
        heartbeat_timeout_s=cfg.fc.heartbeat_timeout_s,
        command_timeout_s=cfg.fc.command_timeout_s,
        command_retries=cfg.fc.command_retries,
        telemetry_rate_hz=cfg.fc.telemetry_rate_hz,
        ready_hold_s=cfg.fc.ready_hold_s,
        signing_key=signing_key,
        clock=clock.now,
    )
    closers.append(fc.close)
    bus = SwarmBus.for_drone(cfg, clock.now, watch_health=True)
    closers.append(bus.close)
    base_dir = Path(log_dir) if log_dir is not None else Path(cfg.logging.dir).expanduser()
    drone_dir = base_dir / f"agent-{cfg.drone_id}"
    flightlog = None
    if cfg.logging.mcap:
        from agent.flightlog import FlightLog

        try:
            flightlog = FlightLog(drone_dir, cfg.drone_id, max_bytes=cfg.logging.mcap_max_bytes,
                                  metadata={"fc_url": url, "swarm": cfg.swarm.name,
                                            "safety_distance_m": cfg.safety.safety_distance_m})
            closers.append(flightlog.close)
        except OSError as exc:
            log.error("flight log disabled: cannot write %s: %s", drone_dir, exc)
    notifier = Notifier()
    watchdog = SystemdWatchdog.from_env(notifier, clock.now, 1.0 / cfg.control.rate_hz)
    agent = Agent(
        cfg,
        fc,
        bus,
        clock,
        notifier=notifier if notifier.enabled else None,
        flightlog=flightlog,
        stats_path=drone_dir / "loop_stats.json",
        watchdog=watchdog,
        origin=_origin(cfg),
    )
    return agent, closers
