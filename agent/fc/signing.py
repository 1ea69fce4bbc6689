"""MAVLink 2 message signing on the flight-controller link: key loading and codec setup.

Why: without signing, anything that can write to the FC link (a UDP port on the
companion's network, a telemetry radio) can steer the vehicle. With signing on, every
frame carries a 48-bit SHA-256 based signature over a secret shared by the agent and the
autopilot, and frames without a valid one are refused.

Key file (`fc.signing_key_file`), one of, decided in this order:
  * 64 hexadecimal digits (whitespace/newlines ignored)        -> those 32 bytes;
  * exactly 32 bytes that are not all printable text          -> used raw;
  * any other UTF-8 text (trailing newline/whitespace stripped) -> SHA-256(passphrase),
    the same derivation MAVProxy's `signing setup <passphrase>` uses, so a key set up
    with MAVProxy or QGroundControl from a passphrase matches.
The file must be a regular file with no group or other permission bits (chmod 600 or 400),
otherwise it is refused: a key anybody on the machine can read is no secret. Under
systemd, `LoadCredential=` puts it at $CREDENTIALS_DIRECTORY/<name> with mode 0400.

The key is never logged: `SigningKey` is bytes whose repr and str are redacted, and no
error message here contains key material.

pymavlink's own behaviour (dialects/v20 MAVLink.decode) that this builds on: with
`signing.secret_key` set, a signed frame with a bad signature (or a replayed, older
timestamp) increments `signing.badsig_count`; then, for bad and for unsigned frames alike,
`allow_unsigned_callback(mav, msg_id)` decides; a refusal raises MAVError("Invalid
signature") — or, with `robust_parsing`, yields a BAD_DATA message with that reason.
We install our own callback so both kinds of refusal are counted separately and a
badly-signed frame is never let through as if it were merely unsigned.

We also replace the codec's `check_signature`: pymavlink 2.4.50's records a frame's timestamp
as its stream's latest *before* it checks the signature (its fix for pymavlink#961, PR #1087),
so one forged frame claiming a real sender's (link id, system, component) with a far-future
timestamp made every later genuine frame of that sender "old": a lock-out by anyone who can
write to the link. Ours is the MAVLink C library's order (what ArduPilot and PX4 run): the
signature first, then the timestamp rules, and only an authentic frame moves a stream on.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import stat
import string
import time
from dataclasses import dataclass
from typing import Any, Iterable

__all__ = [
    "SigningError",
    "SigningKey",
    "SigningCounters",
    "SigningGuard",
    "load_signing_key",
    "parse_signing_key",
    "enable_signing",
    "disable_signing",
    "mavlink_timestamp_now",
    "setup_signing_message",
    "check_signature",
    "UNSIGNED_ACCEPTED_BY_AUTOPILOT",
    "KEY_LEN",
]

KEY_LEN = 32
MAX_KEY_FILE_BYTES = 4096
# MAVLink epoch for signing timestamps: 2015-01-01T00:00:00Z, in units of 10 microseconds.
_MAVLINK_SIGNING_EPOCH_UNIX_S = 1420070400
# Per the MAVLink signing spec, RADIO_STATUS (109) may be accepted unsigned: radios inject it.
RADIO_STATUS_MSG_ID = 109
#: What each autopilot accepts unsigned on a signed link (any other message needs a good
#: signature): ArduPilot GCS_Signing.cpp accept_unsigned_callback: RADIO_STATUS, RADIO (166)
#: (and everything on channel 0, SERIAL0 = USB); PX4 mavlink_sign_control.cpp: RADIO_STATUS,
#: ADSB_VEHICLE (246), COLLISION (247). sitl-mock refuses and accepts the same per profile.
UNSIGNED_ACCEPTED_BY_AUTOPILOT: dict[str, tuple[int, ...]] = {
    "ardupilot": (RADIO_STATUS_MSG_ID, 166),
    "px4": (RADIO_STATUS_MSG_ID, 246, 247),
}
#: A new stream's first timestamp may be at most this far behind ours (MAVLink spec: 1 minute).
NEW_STREAM_MAX_AGE = 6000 * 1000  # 10 us units


class SigningError(ValueError):
    """A signing key could not be used. The message never contains key material."""


class SigningKey(bytes):
    """32 secret bytes. Redacted in repr/str so a stray log line cannot leak it."""

    def __repr__(self) -> str:  # pragma: no cover - trivial
        return "SigningKey(<redacted>)"

    __str__ = __repr__

    def fingerprint(self) -> str:
        """A short, non-reversible id to tell keys apart in logs (first 8 hex of SHA-256(key))."""
        return hashlib.sha256(b"swarm-agent key id" + bytes(self)).hexdigest()[:8]


_HEX = set(string.hexdigits)
_PRINTABLE = set(string.printable.encode())


def parse_signing_key(data: bytes) -> SigningKey:
    """Key file contents -> 32-byte key (hex, raw, or passphrase; see module docstring)."""
    stripped = b"".join(data.split())
    if len(stripped) == 2 * KEY_LEN and all(chr(c) in _HEX for c in stripped):
        return SigningKey(bytes.fromhex(stripped.decode()))
    if len(data) == KEY_LEN and not all(c in _PRINTABLE for c in data):
        return SigningKey(data)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise SigningError(
            f"signing key file is neither 64 hex digits, 32 raw bytes, nor UTF-8 passphrase text "
            f"({len(data)} bytes)"
        ) from None
    passphrase = text.rstrip("\r\n \t")
    if not passphrase.strip():
        raise SigningError("signing key file is empty")
    return SigningKey(hashlib.sha256(passphrase.encode("utf-8")).digest())


def load_signing_key(path: str | os.PathLike[str]) -> SigningKey:
    """Read and check a key file. Refuses non-regular files and group/world-accessible ones."""
    p = os.fspath(path)
    try:
        fd = os.open(p, os.O_RDONLY | os.O_CLOEXEC | getattr(os, "O_NOCTTY", 0) | getattr(os, "O_NONBLOCK", 0))
    except FileNotFoundError:
        raise SigningError(f"signing key file {p!r} does not exist") from None
    except PermissionError:
        raise SigningError(f"signing key file {p!r} is not readable by this user (uid {os.getuid()})") from None
    except OSError as exc:
        raise SigningError(f"signing key file {p!r} cannot be opened: {exc.strerror}") from None
    try:
        st = os.fstat(fd)  # of what we opened, not of a name that could be swapped meanwhile
        if not stat.S_ISREG(st.st_mode):
            raise SigningError(f"signing key file {p!r} is not a regular file")
        loose = st.st_mode & 0o077
        if loose:
            raise SigningError(
                f"signing key file {p!r} has mode {stat.S_IMODE(st.st_mode):04o}: it must not be "
                f"accessible by group or others; run: chmod 600 {p}"
            )
        if st.st_size > MAX_KEY_FILE_BYTES:
            raise SigningError(f"signing key file {p!r} is too large ({st.st_size} bytes)")
        chunks = []
        while True:
            chunk = os.read(fd, MAX_KEY_FILE_BYTES + 1)
            if not chunk:
                break
            chunks.append(chunk)
        data = b"".join(chunks)
    finally:
        os.close(fd)
    try:
        return parse_signing_key(data)
    except SigningError as exc:
        raise SigningError(f"{p!r}: {exc}") from None


def mavlink_timestamp_now(unix_s: float | None = None) -> int:
    """Signing timestamp: 10 us units since 2015-01-01 (MAVLink spec)."""
    now = time.time() if unix_s is None else unix_s
    return int(max(0.0, now - _MAVLINK_SIGNING_EPOCH_UNIX_S) * 100_000)


@dataclass(frozen=True, slots=True)
class SigningCounters:
    """Snapshot of what signing accepted and refused on one codec."""

    good_signed: int
    bad_signature_rejected: int   # wrong key, corrupted, or replayed (old timestamp)
    unsigned_rejected: int
    unsigned_accepted: int        # only when allow_unsigned or an allow-listed message id
    replay_rejected: int = 0      # of bad_signature_rejected: authentic signature, old timestamp

    @property
    def rejected(self) -> int:
        return self.bad_signature_rejected + self.unsigned_rejected


class SigningGuard:
    """Our allow_unsigned_callback for pymavlink; tells bad signatures from missing ones.

    pymavlink calls the callback for both; a bad signature has just bumped
    `signing.badsig_count`, so a changed count means this call is about a badly-signed
    frame, which is always refused (allow_unsigned never excuses a forged signature).
    """

    def __init__(self, allow_unsigned: bool, allowed_unsigned_ids: Iterable[int]) -> None:
        self.allow_unsigned = allow_unsigned
        self.allowed_unsigned_ids = frozenset(allowed_unsigned_ids)
        self._seen_badsig = 0
        self.bad_signature_rejected = 0
        self.replay_rejected = 0
        self.unsigned_rejected = 0
        self.unsigned_accepted = 0
        #: Refusals by kind and message: {"unsigned": {"COMMAND_LONG": 3}, "bad_signature": ...,
        #: "replayed": ...}; accepted unsigned frames under "unsigned_accepted". Bounded by the
        #: dialect's message names (an unknown id never reaches the callback).
        self.by_kind: dict[str, dict[str, int]] = {}

    def _count(self, kind: str, msg_id: int) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as mavlink2

        cls = mavlink2.mavlink_map.get(msg_id)
        name = cls.msgname if cls is not None else str(msg_id)
        per = self.by_kind.setdefault(kind, {})
        per[name] = per.get(name, 0) + 1

    def __call__(self, mav: Any, msg_id: int) -> bool:
        badsig = mav.signing.badsig_count
        if badsig != self._seen_badsig:
            self._seen_badsig = badsig
            self.bad_signature_rejected += 1
            if getattr(mav.signing, "last_refusal", None) == "replayed":
                self.replay_rejected += 1
                self._count("replayed", msg_id)
            else:
                self._count("bad_signature", msg_id)
            return False
        if self.allow_unsigned or msg_id in self.allowed_unsigned_ids:
            self.unsigned_accepted += 1
            self._count("unsigned_accepted", msg_id)
            return True
        self.unsigned_rejected += 1
        self._count("unsigned", msg_id)
        return False

    def counters(self, mav: Any) -> SigningCounters:
        return SigningCounters(
            good_signed=mav.signing.goodsig_count,
            bad_signature_rejected=self.bad_signature_rejected,
            unsigned_rejected=self.unsigned_rejected,
            unsigned_accepted=self.unsigned_accepted,
            replay_rejected=self.replay_rejected,
        )


def check_signature(mav: Any, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
    """A signed frame's verdict, in the MAVLink C library's order: signature, then timestamp.

    Sets `mav.signing.last_refusal` to "bad_signature" (wrong key, corrupted) or "replayed"
    (authentic, but not newer than its stream's last frame, or a new stream more than a minute
    behind our clock). Only an authentic, fresh frame moves its stream and our own timestamp.
    """
    signing = mav.signing
    expected = hashlib.sha256(signing.secret_key + bytes(msgbuf[:-6])).digest()[:6]
    if not hmac.compare_digest(expected, bytes(msgbuf[-6:])):
        signing.last_refusal = "bad_signature"
        return False
    timestamp = int.from_bytes(bytes(msgbuf[-12:-6]), "little")
    stream = (msgbuf[-13], src_system, src_component)
    last = signing.stream_timestamps.get(stream)
    if (timestamp <= last) if last is not None else (timestamp + NEW_STREAM_MAX_AGE < signing.timestamp):
        signing.last_refusal = "replayed"
        return False
    signing.stream_timestamps[stream] = timestamp
    signing.timestamp = max(signing.timestamp, timestamp)
    signing.last_refusal = None
    return True


def enable_signing(
    mav: Any,
    key: bytes,
    link_id: int,
    allow_unsigned: bool = False,
    *,
    allowed_unsigned_ids: Iterable[int] = (RADIO_STATUS_MSG_ID,),
    initial_timestamp: int | None = None,
) -> SigningGuard:
    """Turn on signing for a pymavlink v2 `MAVLink` codec: sign outgoing, check incoming.

    link_id (0..255) tells this link's stream apart at the receiver (use a distinct id per
    link that shares a key). Returns the guard whose `.counters(mav)` reports refusals.
    """
    if len(key) != KEY_LEN:
        raise SigningError(f"signing key must be {KEY_LEN} bytes, got {len(key)}")
    if not 0 <= link_id <= 255:
        raise SigningError(f"link_id must be 0..255, got {link_id}")
    if getattr(mav, "WIRE_PROTOCOL_VERSION", "2.0") != "2.0":
        raise SigningError("MAVLink signing needs a MAVLink 2 codec (pymavlink.dialects.v20)")
    guard = SigningGuard(allow_unsigned, allowed_unsigned_ids)
    guard._seen_badsig = mav.signing.badsig_count  # a re-key keeps the codec's running count
    mav.signing.secret_key = bytes(key)
    mav.signing.link_id = link_id
    ts = mavlink_timestamp_now() if initial_timestamp is None else initial_timestamp
    mav.signing.timestamp = max(mav.signing.timestamp, ts)
    mav.signing.sign_outgoing = True
    mav.signing.allow_unsigned_callback = guard
    mav.signing.last_refusal = None
    # an instance attribute: pymavlink's decode calls self.check_signature(msgbuf, sys, comp)
    mav.check_signature = lambda msgbuf, sys_id, comp_id: check_signature(mav, msgbuf, sys_id, comp_id)
    return guard


def disable_signing(mav: Any) -> None:
    """Back to unsigned (an all-zero SETUP_SIGNING, as ArduPilot and PX4 treat it)."""
    mav.signing.secret_key = None
    mav.signing.sign_outgoing = False
    mav.signing.allow_unsigned_callback = None
    mav.signing.stream_timestamps = {}


def setup_signing_message(mav: Any, target_system: int, target_component: int, key: bytes,
                          initial_timestamp: int | None = None) -> Any:
    """A SETUP_SIGNING message that provisions `key` on an autopilot.

    Send it only over a trusted link (USB), never over the air: it carries the key itself.
    """
    if len(key) != KEY_LEN:
        raise SigningError(f"signing key must be {KEY_LEN} bytes, got {len(key)}")
    ts = mavlink_timestamp_now() if initial_timestamp is None else initial_timestamp
    return mav.setup_signing_encode(target_system, target_component, list(bytes(key)), ts)
