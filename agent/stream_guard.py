"""A sequence guard that a second source for one drone id cannot take over. Pure, time injected.

Without state keys (`swarm.state_keys_dir` unset) anybody on the air can send a well-formed
state with a live drone's id. wire.SequenceGuard alone then hands the stream to whoever sends
the higher seq or a new boot id, and the real drone's messages are refused as `replayed` or
`old_boot`: the swarm flies around a phantom. The rule here (docs/swarm_bus.md, "A contested
id without keys"), per stream (sender id, message type):

* The **incumbent** is the stream accepted so far: its boot id, last seq and when a message of
  it was last accepted (the receiver's clock).
* A message **continues** it when it has the incumbent's boot id and a seq greater than the
  last, by at most what the sender could have published meanwhile
  (`seq_slack + elapsed x max_rate_hz`): a radio that lost messages is a continuation.
* Any other message (a new boot id, a seq that jumps further, even an older seq) **takes over**
  only once the incumbent has been silent for `takeover_s`: a real restart (an agent's start
  takes seconds) is accepted at its first message. While the incumbent still speaks, a new boot
  or a jump is a **challenger**: two sources.
* A challenger, or `replays_to_contest` refusals as `replayed`/`old_boot` within `clear_s`
  (one source sends in order; two interleaved streams refuse each other), make the id
  **contested**: every message of it is refused as `contested`, whoever sent it, until
  `clear_s` passes with no challenger and no replay. Its neighbours meanwhile see it go
  silent (stale, then lost: its disc grows, agent.control.silence), never a phantom, and the
  stream that is left afterwards is the one trusted.

So a forged seq or boot id can never lock the real drone out while a phantom is flown around:
at worst, while the rogue keeps sending, nobody's data for that id is trusted. A rogue that
sends alone, with nobody else on the id, cannot be told apart without keys.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Hashable

__all__ = ["StreamGuard", "Verdict"]


@dataclass(frozen=True, slots=True)
class Verdict:
    """What became of one message: `reason` None (accepted) or the drop reason; `episode`:
    this message began a contest (log it once, `SPOOFING: ...`); `detail` for that log."""

    reason: str | None
    episode: bool = False
    detail: str = ""


_OK = Verdict(None)


@dataclass(slots=True)
class _Stream:
    boot_id: int
    last_seq: int
    last_ok_s: float
    retired: deque[int]
    #: Contested until then (receiver's clock); -inf: not contested.
    contested_until_s: float = -float("inf")
    #: When the latest refusals as replayed/old_boot came (the newest few).
    refusals: deque[float] = field(default_factory=lambda: deque(maxlen=8))


class StreamGuard:
    """Per stream: continue, take over after silence, or contest (module docstring)."""

    def __init__(self, *, takeover_s: float = 0.3, clear_s: float = 1.0, max_rate_hz: float = 250.0,
                 seq_slack: int = 64, replays_to_contest: int = 2, remember_boots: int = 8) -> None:
        if not (takeover_s > 0.0 and clear_s > 0.0 and max_rate_hz > 0.0 and seq_slack >= 1
                and replays_to_contest >= 1):
            raise ValueError("takeover_s, clear_s, max_rate_hz > 0; seq_slack, replays_to_contest >= 1")
        self.takeover_s, self.clear_s, self.max_rate_hz = takeover_s, clear_s, max_rate_hz
        self.seq_slack, self.replays_to_contest = seq_slack, replays_to_contest
        self._remember = remember_boots
        self._streams: dict[Hashable, _Stream] = {}

    def admit(self, stream: Hashable, boot_id: int, seq: int, now_s: float) -> Verdict:
        """Accept (and record) or refuse one message of `stream` that arrived at now_s."""
        s = self._streams.get(stream)
        if s is None:
            self._streams[stream] = _Stream(boot_id, seq, now_s, deque(maxlen=self._remember))
            return _OK
        contested = now_s < s.contested_until_s
        silent_s = now_s - s.last_ok_s
        if silent_s >= self.takeover_s:  # the stream went quiet: whatever comes next is what is left
            if boot_id != s.boot_id:
                if boot_id in s.retired:
                    s.retired.remove(boot_id)
                s.retired.append(s.boot_id)
            return self._continued(s, boot_id, seq, now_s, contested)
        if boot_id == s.boot_id:
            if seq <= s.last_seq:
                return self._refused(s, "replayed", now_s, contested, f"seq {seq} <= {s.last_seq}")
            if seq - s.last_seq <= self.seq_slack + max(silent_s, 0.0) * self.max_rate_hz:
                return self._continued(s, boot_id, seq, now_s, contested)
            return self._challenged(s, now_s, contested, f"seq jumps {s.last_seq} -> {seq} within {silent_s:.2f} s")
        if boot_id in s.retired:
            return self._refused(s, "old_boot", now_s, contested, f"boot {boot_id:#x} is retired")
        return self._challenged(s, now_s, contested,
                                f"new boot {boot_id:#x} while boot {s.boot_id:#x} spoke {silent_s:.2f} s ago")

    def contested(self, stream: Hashable, now_s: float) -> bool:
        s = self._streams.get(stream)
        return s is not None and now_s < s.contested_until_s

    def challenge(self, stream: Hashable, now_s: float) -> bool:
        """A second source seen by other means (another address on the multicast group): the
        stream is contested from now on, as after a challenger. True if that began an episode."""
        s = self._streams.get(stream)
        if s is None:
            return False
        began = not now_s < s.contested_until_s
        s.contested_until_s = now_s + self.clear_s
        return began

    def forget(self, stream: Hashable) -> None:
        self._streams.pop(stream, None)

    # ------------------------------------------------------------------ outcomes

    def _continued(self, s: _Stream, boot_id: int, seq: int, now_s: float, contested: bool) -> Verdict:
        s.boot_id, s.last_seq, s.last_ok_s = boot_id, seq, now_s
        return Verdict("contested") if contested else _OK  # followed, but not trusted until it clears

    def _challenged(self, s: _Stream, now_s: float, contested: bool, detail: str) -> Verdict:
        s.contested_until_s = now_s + self.clear_s
        return Verdict("contested", not contested, detail)

    def _refused(self, s: _Stream, reason: str, now_s: float, contested: bool, detail: str) -> Verdict:
        s.refusals.append(now_s)
        recent = sum(1 for t in s.refusals if now_s - t < self.clear_s)
        if contested or recent >= self.replays_to_contest:
            s.contested_until_s = now_s + self.clear_s
            return Verdict(reason, not contested, f"{recent} refused as replayed/old boot within {self.clear_s:g} s")
        return Verdict(reason)
