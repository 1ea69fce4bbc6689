"""ZenohSection -> zenoh.Config (zenoh 1.x key paths), or a user's json5 file.

Why the defaults: on a multi-homed machine multicast scouting picks a non-loopback interface
and sends traffic off the machine, so SITL and tests run with it OFF and explicit
`tcp/127.0.0.1:PORT` endpoints, and gossip scouting lets peers find each other through the
ones they connected to. The link lease (`transport/link/tx/lease`, default 10 s in zenoh) is
cut to `lease_s` (1 s) with `keep_alive_per_lease` keep-alives per lease, so a hung-but-not-dead
peer (SIGSTOP, a frozen process, a radio that went quiet) is dropped after about a second; its
liveliness token goes with it, which marks it lost on every neighbour.
"""

from __future__ import annotations

import json
import socket
from pathlib import Path

import zenoh

from agent.config import ZenohSection

__all__ = ["build_zenoh_config", "loopback_section", "free_tcp_port", "LOOPBACK_ANY_PORT"]

#: Where a session listens when nothing is configured and multicast is off: loopback, any port.
LOOPBACK_ANY_PORT = "tcp/127.0.0.1:0"
#: Reconnect quickly to peers that start later (zenoh's default starts at 1 s, up to 4 s).
_CONNECT_RETRY = "{period_init_ms: 100, period_max_ms: 1000, period_increase_factor: 2}"


def build_zenoh_config(section: ZenohSection) -> zenoh.Config:
    """A zenoh.Config for this section. With `config_file` set, that file is used as-is.

    Raises ValueError with a readable message if zenoh refuses the file or a value.
    """
    if section.config_file is not None:
        path = Path(section.config_file)
        try:
            return zenoh.Config.from_file(str(path))
        except Exception as exc:  # zenoh raises ZError with a Rust message
            raise ValueError(f"{path}: zenoh refused the config: {exc}") from None
    listen = list(section.listen)
    if not listen and not section.multicast_scouting:
        listen = [LOOPBACK_ANY_PORT]  # never listen on every interface implicitly
    items: list[tuple[str, object]] = [
        ("mode", section.mode),
        ("connect/endpoints", list(section.connect)),
        ("scouting/multicast/enabled", section.multicast_scouting),
        ("scouting/gossip/enabled", section.gossip_scouting),
        ("transport/link/tx/lease", int(round(section.lease_s * 1000.0))),
        ("transport/link/tx/keep_alive", section.keep_alive_per_lease),
    ]
    if section.mode == "peer" or section.listen:
        items.append(("listen/endpoints", listen))
    if section.multicast_interface is not None:
        items.append(("scouting/multicast/interface", section.multicast_interface))
    cfg = zenoh.Config()
    for key, value in items:
        try:
            cfg.insert_json5(key, json.dumps(value))
        except Exception as exc:
            raise ValueError(f"zenoh refused {key}={value!r}: {exc}") from None
    cfg.insert_json5("connect/retry", _CONNECT_RETRY)
    return cfg


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (bind port 0 and read it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def loopback_section(listen_port: int, connect_ports: list[int] | tuple[int, ...] = (), *,
                     lease_s: float = 1.0) -> ZenohSection:
    """The SITL/test section: multicast off, gossip on, explicit loopback endpoints."""
    return ZenohSection(
        mode="peer",
        listen=(f"tcp/127.0.0.1:{listen_port}",),
        connect=tuple(f"tcp/127.0.0.1:{p}" for p in connect_ports if p != listen_port),
        multicast_scouting=False,
        gossip_scouting=True,
        lease_s=lease_s,
    )
