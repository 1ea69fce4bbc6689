"""What every receiver of drones' states and health does with a payload, in this order.

1. the tag (with state keys, `swarm.state_keys_dir`): verified with the key of the sender id in
   the header, then the wall-clock window (agent.msg_auth): `unauthenticated`, `stale_state`;
2. the frame and the body (agent.wire.decode): the sender id must be the key expression's;
3. the sequence guard: with keys, wire.SequenceGuard (only the drone can make a valid tag, so
   a new boot id is a restart); without keys, agent.stream_guard.StreamGuard (a second stream
   for one id cannot take it over; it is `contested` and untrusted meanwhile).

A forged seq or boot id is refused at step 1 (with keys) or held at step 3 (without): it can
never lock the real drone out. One per receiving endpoint (a drone's bus, a coordinator, the
lab's ground station). Thread-safe. Logs `SPOOFING: drone N ...` once per contest episode.
"""

from __future__ import annotations

import logging
import threading
from typing import Any, Callable, Collection, Mapping

from agent import wire
from agent.msg_auth import STATE_MAX_SKEW_S, TRAILER_BYTES, state_stamp_ms, verify_state
from agent.stream_guard import StreamGuard, Verdict
from agent.wire import MsgType, WireError

__all__ = ["StateIntake"]

log = logging.getLogger("agent.state_intake")
_decode_state = wire.decode_state


class StateIntake:
    def __init__(self, swarm: str, keys: Mapping[int, bytes] | None, wall_clock_ms: Callable[[], int]) -> None:
        self.swarm = swarm
        #: Drone id -> its state key; None: no authentication.
        self.keys = None if keys is None else dict(keys)
        self._wall_ms = wall_clock_ms
        self._lock = threading.Lock()
        self._seq = wire.SequenceGuard()
        self._contest = StreamGuard()

    @property
    def authenticated(self) -> bool:
        return self.keys is not None

    def open(self, payload: bytes, window: bool = True) -> bytes:
        """Step 1: the encoded message inside the payload (itself, without keys). WireError."""
        if self.keys is None:
            return payload
        return verify_state(payload, self.keys, self.swarm, self._wall_ms(), STATE_MAX_SKEW_S if window else None)

    def signed_age_s(self, payload: bytes) -> float:
        """How long ago a verified payload was signed, on the wall clock (>= 0)."""
        return max(0.0, (self._wall_ms() - state_stamp_ms(payload)) / 1000.0)

    def message(self, payload: bytes) -> bytes:
        """The message of a payload step 1 already passed (a datagram verified on arrival)."""
        return payload if self.keys is None else payload[:-TRAILER_BYTES]

    def check(self, key_id: int | None, payload: bytes, allowed: Collection[int], expect: MsgType,
              max_plan_len: int, verified: bool = False) -> None:
        """Steps 1 and 2's frame only (the cheap check of a sample a newer one supersedes)."""
        message = self.message(payload) if verified else self.open(payload)
        wire.check_frame(key_id, message, allowed, expect, max_plan_len)

    def accept(self, key_id: int | None, payload: bytes, allowed: Collection[int], *, expect: MsgType,
               now_s: float, max_plan_len: int = 200, verified: bool = False) -> Any:
        """Steps 1-3: the decoded message, or WireError(reason)."""
        if expect is MsgType.STATE:
            return self.accept_state(key_id, payload, allowed, now_s, max_plan_len, verified)
        message = self.message(payload) if verified else self.open(payload)
        return self._guard(wire.decode(key_id, message, allowed, max_plan_len=max_plan_len, expect=expect), expect,
                           now_s)

    def accept_state(self, key_id: int | None, payload: bytes, allowed: Collection[int], now_s: float,
                     max_plan_len: int = 200, verified: bool = False) -> Any:
        """`accept(..., expect=MsgType.STATE)`, positional: what a tick runs on every state it takes."""
        if self.keys is None:
            message = payload
        else:
            message = payload[:-TRAILER_BYTES] if verified else self.open(payload)
        return self._guard(_decode_state(key_id, message, allowed, max_plan_len), MsgType.STATE, now_s)

    def _guard(self, msg: Any, expect: MsgType, now_s: float) -> Any:
        """Step 3 on a decoded message: itself, or WireError(replayed, old_boot, contested)."""
        stream = (msg.sender_id, expect)
        with self._lock:
            if self.keys is not None:
                reason = self._seq.admit(stream, msg.boot_id, msg.seq)
                verdict = None
            else:
                verdict = self._contest.admit(stream, msg.boot_id, msg.seq, now_s)
                reason = verdict.reason
        if verdict is not None and verdict.episode:
            self._spoofing(msg.sender_id, expect, verdict)
        if reason is not None:
            raise WireError(reason, f"sender {msg.sender_id} boot {msg.boot_id:#x} seq {msg.seq}")
        return msg

    def decode(self, key_id: int | None, payload: bytes, allowed: Collection[int], *, expect: MsgType,
               max_plan_len: int = 200) -> Any:
        """Steps 1 (no window) and 2, no guard: a state retold from another drone's memory."""
        return wire.decode(key_id, self.open(payload, window=False), allowed, max_plan_len=max_plan_len,
                           expect=expect)

    def contest(self, drone_id: int, now_s: float, detail: str) -> None:
        """Mark a drone's streams contested from outside (a second source address on the group)."""
        with self._lock:
            began = [self._contest.challenge((drone_id, t), now_s) for t in (MsgType.STATE, MsgType.HEALTH)]
        if any(began):
            self._spoofing(drone_id, MsgType.STATE, Verdict("contested", True, detail))

    def _spoofing(self, drone_id: int, expect: MsgType, verdict: Verdict) -> None:
        log.warning("SPOOFING: drone %d %s: %s; a second source for this id: its %s are untrusted (dropped as "
                    "`contested`, it looks silent to this drone) until one source is left for %.1f s",
                    drone_id, expect.name.lower(), verdict.detail, "states and health" if expect == MsgType.STATE
                    else "health", self._contest.clear_s)
