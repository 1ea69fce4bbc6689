"""Who may move the swarm: coordinator commands authenticated with the swarm's command key.

In peer mode (and on the multicast state group) any host on the air can publish on
`cmd/reference` and `cmd/mission`; Zenoh's access control only exists in client mode, through
a router. With `swarm.command_key_file` set, a command counts only if it carries a tag made
with that key: the coordinator appends

    u64 wall-clock ms | 16 bytes HMAC-SHA256(key, "swarm-agent cmd v1" | swarm | message | ms)

to the encoded message (docs/swarm_bus.md, "Authenticated commands"). A drone refuses a command
without a valid tag (`unauthenticated`) and one stamped more than MAX_SKEW_S from its own wall
clock (`stale_command`: a recorded command replayed later); within the window the sequence guard
refuses a repeat of one it took (`replayed`). Pure: no I/O, no clock of its own.
"""

from __future__ import annotations

import hashlib
import hmac
import struct

from agent.wire import WireError

__all__ = ["MAX_SKEW_S", "TRAILER_BYTES", "sign_command", "verify_command"]

_CONTEXT = b"swarm-agent cmd v1"
_STAMP = struct.Struct("<Q")
TAG_BYTES = 16
TRAILER_BYTES = _STAMP.size + TAG_BYTES
#: A command's wall-clock stamp may differ from the receiver's by this much (GPS-disciplined
#: clocks agree to well under a second; a replay from a recording is minutes or more old).
MAX_SKEW_S = 30.0


def _tag(key: bytes, swarm: str, message: bytes, stamp: bytes) -> bytes:
    return hmac.new(key, b"".join((_CONTEXT, swarm.encode(), b"\0", message, stamp)), hashlib.sha256).digest()[
        :TAG_BYTES]


def sign_command(message: bytes, key: bytes, swarm: str, wall_ms: int) -> bytes:
    """The encoded command with its trailer: what the coordinator publishes."""
    stamp = _STAMP.pack(wall_ms)
    return message + stamp + _tag(key, swarm, message, stamp)


def verify_command(payload: bytes, key: bytes, swarm: str, now_wall_ms: int,
                   max_skew_s: float = MAX_SKEW_S) -> bytes:
    """The encoded command inside an authenticated payload; WireError `unauthenticated` (no
    trailer, a wrong tag: another key, a changed byte) or `stale_command` (outside the window)."""
    if len(payload) <= TRAILER_BYTES:
        raise WireError("unauthenticated", f"{len(payload)} bytes: no room for a tag")
    message, stamp, tag = payload[:-TRAILER_BYTES], payload[-TRAILER_BYTES:-TAG_BYTES], payload[-TAG_BYTES:]
    if not hmac.compare_digest(tag, _tag(key, swarm, message, stamp)):
        raise WireError("unauthenticated", "the tag does not match the swarm's command key")
    (wall_ms,) = _STAMP.unpack(stamp)
    skew_s = (wall_ms - now_wall_ms) / 1000.0
    if abs(skew_s) > max_skew_s:
        raise WireError("stale_command", f"stamped {skew_s:+.1f} s from this drone's clock")
    return message
