"""SET_POSITION_TARGET_LOCAL_NED velocity setpoints packed into one preallocated frame. Pure.

Why: the agent sends one setpoint a tick (100 Hz), always the same message with the same
frame, mask and targets; only the time, the three velocities and the sequence number change.
pymavlink's generic path builds a message object, a header object, several byte strings and a
CRC object for each one (about 9 us warm on this machine; on a cold cache, after a tick's
sleep, several times that). Here the header and constant fields are written once, each send
packs the payload in place (`struct.pack_into`) and computes the CRC with the same fastcrc
routine pymavlink uses; the bytes are identical to pymavlink's (tested), signed or not.

The codec (`pymavlink` `MAVLink`) stays the owner of the link state this shares with every
other frame we send: its sequence number (`seq`), our system/component ids and, when signing is
on, the signing timestamp, link id and key; a setpoint packed here advances them exactly as
`MAVLink.send` would, so an autopilot sees one consistent stream.
"""

from __future__ import annotations

import hashlib
import struct
from typing import Any

try:  # pymavlink's own choice: fastcrc when installed, its pure-Python CRC otherwise
    from fastcrc.crc16 import mcrf4xx as _mcrf4xx
except ImportError:  # pragma: no cover - fastcrc is a dependency of the shipped install
    _mcrf4xx = None

MSG_ID = 84  # SET_POSITION_TARGET_LOCAL_NED
CRC_EXTRA = 143
_PAYLOAD = struct.Struct("<IfffffffffffHBBB")  # pymavlink's field order (size-sorted wire order)
_HEADER_LEN = 10
_PAYLOAD_LEN = _PAYLOAD.size  # 51
_SIGNATURE_LEN = 13
_MAGIC_V2 = 0xFD
_IFLAG_SIGNED = 0x01
_CRC_EXTRA_BYTE = bytes((CRC_EXTRA,))
_LINK_TS = struct.Struct("<BQ")


def _crc(data: bytes | bytearray | memoryview) -> int:
    if _mcrf4xx is not None:
        return _mcrf4xx(bytes(data) + _CRC_EXTRA_BYTE, 0xFFFF)
    from pymavlink.dialects.v20.ardupilotmega import x25crc  # pragma: no cover

    crc = x25crc(bytes(data))  # pragma: no cover
    crc.accumulate(_CRC_EXTRA_BYTE)  # pragma: no cover
    return crc.crc  # pragma: no cover


class VelocitySetpointPacker:
    """Packs velocity-only SET_POSITION_TARGET_LOCAL_NED frames for one codec and target.

    `frame(...)` returns the bytes to send (a fresh `bytes`, safe to hand to a transport that
    keeps it) and advances the codec's sequence number and signing timestamp like a send.
    """

    __slots__ = ("_mav", "_buf", "_target", "_coordinate_frame", "_type_mask")

    def __init__(self, mav: Any, target_system: int, target_component: int, coordinate_frame: int,
                 type_mask: int) -> None:
        self._mav = mav
        self._buf = bytearray(_HEADER_LEN + _PAYLOAD_LEN + 2 + _SIGNATURE_LEN)
        self._target = (target_system, target_component)
        self._coordinate_frame = coordinate_frame
        self._type_mask = type_mask

    def matches(self, target_system: int, target_component: int, coordinate_frame: int, type_mask: int) -> bool:
        """Whether this packer's constants are these (else build a new one)."""
        return (self._target == (target_system, target_component) and self._coordinate_frame == coordinate_frame
                and self._type_mask == type_mask)

    def frame(self, time_boot_ms: int, vx: float, vy: float, vz: float) -> bytes:
        """One setpoint frame: position, acceleration, yaw and yaw rate zero (ignored by the mask)."""
        mav, buf = self._mav, self._buf
        _PAYLOAD.pack_into(buf, _HEADER_LEN, time_boot_ms, 0.0, 0.0, 0.0, vx, vy, vz, 0.0, 0.0, 0.0, 0.0, 0.0,
                           self._type_mask, self._target[0], self._target[1], self._coordinate_frame)
        plen = _PAYLOAD_LEN
        while plen > 1 and buf[_HEADER_LEN + plen - 1] == 0:  # MAVLink 2 trims trailing zero bytes
            plen -= 1
        signing = mav.signing
        signed = bool(signing.sign_outgoing)
        msg_id = MSG_ID
        buf[0] = _MAGIC_V2
        buf[1] = plen
        buf[2] = _IFLAG_SIGNED if signed else 0
        buf[3] = 0
        buf[4] = mav.seq
        buf[5] = mav.srcSystem
        buf[6] = mav.srcComponent
        buf[7] = msg_id & 0xFF
        buf[8] = (msg_id >> 8) & 0xFF
        buf[9] = msg_id >> 16
        end = _HEADER_LEN + plen
        crc = _crc(memoryview(buf)[1:end])
        buf[end] = crc & 0xFF
        buf[end + 1] = crc >> 8
        end += 2
        if signed:
            _LINK_TS.pack_into(buf, end, signing.link_id, signing.timestamp)  # 1 + 6 bytes used
            digest = hashlib.sha256(signing.secret_key + bytes(buf[:end + 7])).digest()
            buf[end + 7:end + 13] = digest[:6]
            end += _SIGNATURE_LEN
            signing.timestamp += 1
        out = bytes(buf[:end])
        mav.seq = (mav.seq + 1) % 256
        mav.total_packets_sent += 1
        mav.total_bytes_sent += end
        return out
