"""Who may speak on the swarm bus: tags of a shared key on commands, of a drone's own key on states.

In peer mode (and on the multicast state group) any host on the air can publish anything;
Zenoh's access control only exists in client mode, through a router. So a message can carry a
trailer appended to its encoded bytes (agent.wire), the same layout for both kinds:

    u64 wall-clock ms | 16 bytes HMAC-SHA256(key, context | swarm | 0 | message | ms)[:16]

* Commands (`swarm.command_key_file`, context "swarm-agent cmd v1"): one key for the swarm;
  only the coordinator signs. Window MAX_SKEW_S (`stale_command` outside it).
* States and health (`swarm.state_keys_dir`, context "swarm-agent state v1"): one key per drone,
  `drone-<id>.key`; a drone signs its own with its key, and a receiver verifies each with the
  key of the sender id in the message's header, so a forged sender id, seq or boot id fails
  here and never reaches the sequence guard. Window STATE_MAX_SKEW_S (`stale_state`).

A receiver refuses a payload without a valid tag (`unauthenticated`: none, another key, another
swarm, any byte changed) and one stamped outside the window from its own wall clock (a
recording replayed later); within the window the sequence guard refuses repeats (`replayed`).
Pure: no I/O, no clock of its own (docs/swarm_bus.md, "Authenticated states").
"""

from __future__ import annotations

import functools
import hashlib
import hmac
import struct
from typing import Mapping

from agent.wire import WireError

__all__ = [
    "MAX_SKEW_S", "STATE_MAX_SKEW_S", "TAG_BYTES", "TRAILER_BYTES",
    "sign_command", "verify_command", "sign_state", "verify_state", "state_stamp_ms",
]

_CMD_CONTEXT = b"swarm-agent cmd v1"
_STATE_CONTEXT = b"swarm-agent state v1"
_STAMP = struct.Struct("<Q")
TAG_BYTES = 16
TRAILER_BYTES = _STAMP.size + TAG_BYTES
#: A command's wall-clock stamp may differ from the receiver's by this much (GPS-disciplined
#: clocks agree to well under a second; a replay from a recording is minutes or more old).
MAX_SKEW_S = 30.0
#: A state's (or health's) wall-clock stamp may differ from the receiver's by this much. The
#: lab's namespaces share one clock; field clocks are GPS/NTP disciplined to milliseconds, and
#: a state takes tens of ms on the radio. A neighbour is lost after neighbours.lost_after_s
#: (1 s): a state older than 2 s would only ever be a still obstacle's last position, which the
#: receiver already holds. So 2 s refuses a recording replayed later at no cost to the real one.
STATE_MAX_SKEW_S = 2.0
#: Header bytes of the sender id (agent.wire: magic 2, version 1, type 1, sender u16 LE).
_SENDER_AT = 4


@functools.lru_cache(maxsize=1024)
def _keyed(key: bytes, context: bytes, swarm: bytes) -> "hmac.HMAC":
    """The HMAC of one key with the context and swarm already fed: each tag copies it and feeds
    only the message and stamp (the same digest as one pass over the whole, without the key's
    schedule and the prefix per message). One per key, context and swarm: a few per drone."""
    h = hmac.new(key, context, hashlib.sha256)
    h.update(swarm)
    h.update(b"\0")
    return h


def _tag(key: bytes, context: bytes, swarm: bytes, message: bytes, stamp: bytes) -> bytes:
    h = _keyed(key, context, swarm).copy()
    h.update(message)
    h.update(stamp)
    return h.digest()[:TAG_BYTES]


def _sign(context: bytes, message: bytes, key: bytes, swarm: str, wall_ms: int) -> bytes:
    stamp = _STAMP.pack(wall_ms)
    return message + stamp + _tag(key, context, swarm.encode(), message, stamp)


def _verify(context: bytes, payload: bytes, key: bytes, swarm: str, now_wall_ms: int, max_skew_s: float | None,
            stale: str) -> bytes:
    if len(payload) <= TRAILER_BYTES:
        raise WireError("unauthenticated", f"{len(payload)} bytes: no room for a tag")
    message, stamp, tag = payload[:-TRAILER_BYTES], payload[-TRAILER_BYTES:-TAG_BYTES], payload[-TAG_BYTES:]
    if not hmac.compare_digest(tag, _tag(key, context, swarm.encode(), message, stamp)):
        raise WireError("unauthenticated", "the tag does not match the key")
    if max_skew_s is not None:
        skew_s = (_STAMP.unpack(stamp)[0] - now_wall_ms) / 1000.0
        if abs(skew_s) > max_skew_s:
            raise WireError(stale, f"stamped {skew_s:+.1f} s from this drone's clock")
    return message


def sign_command(message: bytes, key: bytes, swarm: str, wall_ms: int) -> bytes:
    """The encoded command with its trailer: what the coordinator publishes."""
    return _sign(_CMD_CONTEXT, message, key, swarm, wall_ms)


def verify_command(payload: bytes, key: bytes, swarm: str, now_wall_ms: int,
                   max_skew_s: float = MAX_SKEW_S) -> bytes:
    """The encoded command inside an authenticated payload; WireError `unauthenticated` (no
    trailer, a wrong tag: another key, a changed byte) or `stale_command` (outside the window)."""
    return _verify(_CMD_CONTEXT, payload, key, swarm, now_wall_ms, max_skew_s, "stale_command")


def sign_state(message: bytes, key: bytes, swarm: str, wall_ms: int) -> bytes:
    """An encoded StateMsg or HealthMsg with its trailer, made with the sender's own key."""
    return _sign(_STATE_CONTEXT, message, key, swarm, wall_ms)


def verify_state(payload: bytes, keys: Mapping[int, bytes], swarm: str, now_wall_ms: int,
                 max_skew_s: float | None = STATE_MAX_SKEW_S) -> bytes:
    """The encoded state (or health) inside an authenticated payload, verified with the key of
    the sender id in its header. WireError `unauthenticated` (too short, no key for that id,
    a wrong tag) or `stale_state` (outside the window; max_skew_s None: no window, for a state
    retold from another drone's memory, whose age `state_stamp_ms` bounds instead)."""
    if len(payload) < _SENDER_AT + 2 + TRAILER_BYTES:
        raise WireError("unauthenticated", f"{len(payload)} bytes: no room for a header and a tag")
    sender = payload[_SENDER_AT] | payload[_SENDER_AT + 1] << 8
    key = keys.get(sender)
    if key is None:
        raise WireError("unauthenticated", f"no key for sender {sender}")
    return _verify(_STATE_CONTEXT, payload, key, swarm, now_wall_ms, max_skew_s, "stale_state")


def state_stamp_ms(payload: bytes) -> int:
    """The wall-clock ms in a (verified) payload's trailer: when its sender signed it."""
    return _STAMP.unpack_from(payload, len(payload) - TRAILER_BYTES)[0]
