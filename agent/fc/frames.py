"""MAVLink frame boundaries and identities from the header alone. Pure.

Why: pymavlink decodes every frame in Python (its byte-by-byte parser and decoder: about 9 us
a GLOBAL_POSITION_INT with fastcrc on this machine, warm, 2026-12-25; more on a cold cache), and an autopilot sends
many messages the agent never reads (PX4's onboard link streams dozens).
The header says a frame's length and message id in a few bytes, so the link can skip what it
does not use and, when a backlog of samples arrives at once, decode only the newest of each.
CRC and signature checks stay with pymavlink, for every frame that is decoded.
"""

from __future__ import annotations

from typing import NamedTuple

MAGIC_V2 = 0xFD
MAGIC_V1 = 0xFE
_V2_HEADER = 10
_V1_HEADER = 6
_CRC = 2
_SIGNATURE = 13
_INCOMPAT_SIGNED = 0x01


class FrameHeader(NamedTuple):
    start: int  # offset of the magic byte in the scanned buffer
    size: int  # whole frame in bytes: header, payload, CRC and signature
    msg_id: int
    system_id: int
    component_id: int
    seq: int


def frame_at(buf: bytes | bytearray, i: int) -> FrameHeader | None:
    """The frame whose magic byte is at `i`, if all of it is in `buf`; None if it runs past the
    end (or `buf[i]` is not a magic byte)."""
    n = len(buf)
    magic = buf[i]
    if magic == MAGIC_V2:
        if i + _V2_HEADER > n:
            return None
        size = _V2_HEADER + buf[i + 1] + _CRC + (_SIGNATURE if buf[i + 2] & _INCOMPAT_SIGNED else 0)
        if i + size > n:
            return None
        msg_id = buf[i + 7] | (buf[i + 8] << 8) | (buf[i + 9] << 16)
        return FrameHeader(i, size, msg_id, buf[i + 5], buf[i + 6], buf[i + 4])
    if magic == MAGIC_V1:
        if i + _V1_HEADER > n:
            return None
        size = _V1_HEADER + buf[i + 1] + _CRC
        if i + size > n:
            return None
        return FrameHeader(i, size, buf[i + 5], buf[i + 3], buf[i + 4], buf[i + 2])
    return None


def scan(buf: bytes | bytearray, start: int = 0) -> tuple[list[FrameHeader], int]:
    """The frames laid end to end in `buf` from `start`, and the offset where they stop: at the
    end, at a frame that is not complete yet, or at a byte that is not a magic byte (junk)."""
    frames: list[FrameHeader] = []
    i, n = start, len(buf)
    while i < n:
        h = frame_at(buf, i)
        if h is None:
            break
        frames.append(h)
        i += h.size
    return frames, i


def next_magic(buf: bytes | bytearray, start: int) -> int:
    """Offset of the next magic byte at or after `start`, or len(buf)."""
    hits = [j for j in (buf.find(MAGIC_V2, start), buf.find(MAGIC_V1, start)) if j >= 0]
    return min(hits) if hits else len(buf)
