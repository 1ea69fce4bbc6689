"""MAVLink 2 signing: key files, and two real pymavlink codecs exchanging signed frames."""

from __future__ import annotations

import hashlib
import os

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from agent.fc.signing import (
    KEY_LEN,
    SigningError,
    enable_signing,
    load_signing_key,
    mavlink_timestamp_now,
    parse_signing_key,
    setup_signing_message,
)

KEY_A = bytes(range(32))
KEY_B = bytes(range(1, 33))


def _codec(sysid: int, compid: int) -> mavlink2.MAVLink:
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.robust_parsing = True  # refusals come back as BAD_DATA instead of raising
    return mav


def _setpoint(mav: mavlink2.MAVLink) -> bytes:
    msg = mav.set_position_target_local_ned_encode(
        0, 1, 1, mavlink2.MAV_FRAME_LOCAL_NED, 0b0000111111000111, 0, 0, 0, 1.5, -0.5, 0.0, 0, 0, 0, 0, 0)
    return bytes(msg.pack(mav))


def _deliver(rx: mavlink2.MAVLink, frame: bytes) -> list:
    return rx.parse_buffer(frame) or []


def _write_key(path, data: bytes, mode: int = 0o600):
    path.write_bytes(data)
    os.chmod(path, mode)
    return path


# ---- key files ----------------------------------------------------------------------------------

def test_hex_raw_and_passphrase_forms(tmp_path):
    assert load_signing_key(_write_key(tmp_path / "hex", (KEY_A.hex() + "\n").encode())) == KEY_A
    assert load_signing_key(_write_key(tmp_path / "hexsp", " ".join(KEY_A.hex()[i:i + 8] for i in range(0, 64, 8)).encode())) == KEY_A
    assert load_signing_key(_write_key(tmp_path / "raw", KEY_A)) == KEY_A
    pw = load_signing_key(_write_key(tmp_path / "pw", b"correct horse battery staple\n"))
    assert pw == hashlib.sha256(b"correct horse battery staple").digest()
    assert len(pw) == KEY_LEN


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o644, 0o660, 0o606])
def test_group_or_world_accessible_file_is_refused(tmp_path, mode):
    p = _write_key(tmp_path / "k", KEY_A.hex().encode(), mode)
    with pytest.raises(SigningError, match="chmod 600") as exc:
        load_signing_key(p)
    assert KEY_A.hex() not in str(exc.value)


def test_owner_only_modes_accepted(tmp_path):
    for mode in (0o400, 0o600):
        assert load_signing_key(_write_key(tmp_path / f"k{mode:o}", KEY_A.hex().encode(), mode)) == KEY_A


def test_not_a_regular_file_refused(tmp_path):
    d = tmp_path / "dir"
    d.mkdir(mode=0o700)
    with pytest.raises(SigningError, match="not a regular file"):
        load_signing_key(d)
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo, 0o600)
    with pytest.raises(SigningError, match="not a regular file"):
        load_signing_key(fifo)


def test_missing_and_empty_files(tmp_path):
    with pytest.raises(SigningError, match="does not exist"):
        load_signing_key(tmp_path / "nope")
    with pytest.raises(SigningError, match="empty"):
        load_signing_key(_write_key(tmp_path / "empty", b"\n"))


def test_non_utf8_garbage_refused_without_echoing_it(tmp_path):
    blob = b"\xff\xfe" + bytes(50)
    with pytest.raises(SigningError, match="neither") as exc:
        load_signing_key(_write_key(tmp_path / "bad", blob))
    assert "xff" not in str(exc.value)


def test_key_repr_is_redacted():
    key = parse_signing_key(KEY_A.hex().encode())
    assert KEY_A.hex() not in repr(key) and KEY_A.hex() not in str(key) and KEY_A.hex() not in f"{key}"
    assert "redacted" in repr(key)
    assert len(key.fingerprint()) == 8


# ---- two codecs ---------------------------------------------------------------------------------

def test_signed_round_trip_is_accepted():
    agent, fc = _codec(3, 191), _codec(3, 1)
    enable_signing(agent, KEY_A, link_id=1)
    guard = enable_signing(fc, KEY_A, link_id=2)
    frames = [_setpoint(agent) for _ in range(5)]
    assert all(f[2] & mavlink2.MAVLINK_IFLAG_SIGNED for f in frames)  # incompat flag set
    got = [m for f in frames for m in _deliver(fc, f)]
    assert [m.get_type() for m in got] == ["SET_POSITION_TARGET_LOCAL_NED"] * 5
    assert got[0].vx == pytest.approx(1.5)
    c = guard.counters(fc)
    assert c.good_signed == 5 and c.rejected == 0


def test_unsigned_refused_and_counted():
    sender, fc = _codec(3, 191), _codec(3, 1)
    guard = enable_signing(fc, KEY_A, link_id=0)
    got = [m for _ in range(4) for m in _deliver(fc, _setpoint(sender))]
    assert [m.get_type() for m in got] == ["BAD_DATA"] * 4
    assert all("Invalid signature" in m.reason for m in got)
    c = guard.counters(fc)
    assert c.unsigned_rejected == 4 and c.bad_signature_rejected == 0 and c.good_signed == 0


def test_unsigned_refused_raises_without_robust_parsing():
    sender, fc = _codec(3, 191), mavlink2.MAVLink(None, srcSystem=3, srcComponent=1)
    guard = enable_signing(fc, KEY_A, link_id=0)
    with pytest.raises(mavlink2.MAVError, match="Invalid signature"):
        fc.parse_buffer(_setpoint(sender))
    assert guard.counters(fc).unsigned_rejected == 1


def test_wrong_key_refused_even_when_unsigned_allowed():
    attacker, fc = _codec(3, 191), _codec(3, 1)
    enable_signing(attacker, KEY_B, link_id=1)
    guard = enable_signing(fc, KEY_A, link_id=0, allow_unsigned=True)
    got = [m for _ in range(3) for m in _deliver(fc, _setpoint(attacker))]
    assert [m.get_type() for m in got] == ["BAD_DATA"] * 3
    c = guard.counters(fc)
    assert c.bad_signature_rejected == 3 and c.unsigned_accepted == 0
    # while a genuinely unsigned frame is let through in that mode
    assert [m.get_type() for m in _deliver(fc, _setpoint(_codec(3, 191)))] == ["SET_POSITION_TARGET_LOCAL_NED"]
    assert guard.counters(fc).unsigned_accepted == 1


def test_replayed_frame_refused():
    agent, fc = _codec(3, 191), _codec(3, 1)
    enable_signing(agent, KEY_A, link_id=1)
    guard = enable_signing(fc, KEY_A, link_id=0)
    frame = _setpoint(agent)
    assert _deliver(fc, frame)[0].get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    assert _deliver(fc, frame)[0].get_type() == "BAD_DATA"
    assert guard.counters(fc).bad_signature_rejected == 1


def test_tampered_payload_refused():
    agent, fc = _codec(3, 191), _codec(3, 1)
    enable_signing(agent, KEY_A, link_id=1)
    guard = enable_signing(fc, KEY_A, link_id=0)
    frame = bytearray(_setpoint(agent))
    # Re-sign nothing, just flip a payload byte and fix the CRC so only the signature can catch it.
    frame[20] ^= 0x40
    msg_len = frame[1]
    crcbuf = frame[1:10 + msg_len]
    crcbuf.append(mavlink2.MAVLink_set_position_target_local_ned_message.crc_extra)
    crc = mavlink2.x25crc(crcbuf).crc
    frame[10 + msg_len:12 + msg_len] = crc.to_bytes(2, "little")
    assert _deliver(fc, bytes(frame))[0].get_type() == "BAD_DATA"
    assert guard.counters(fc).bad_signature_rejected == 1


def test_radio_status_may_arrive_unsigned():
    radio, fc = _codec(51, 68), _codec(3, 1)
    guard = enable_signing(fc, KEY_A, link_id=0)
    frame = bytes(radio.radio_status_encode(200, 180, 100, 10, 10, 0, 0).pack(radio))
    assert _deliver(fc, frame)[0].get_type() == "RADIO_STATUS"
    assert guard.counters(fc).unsigned_accepted == 1


def test_bad_arguments():
    mav = _codec(1, 1)
    with pytest.raises(SigningError):
        enable_signing(mav, b"short", link_id=0)
    with pytest.raises(SigningError):
        enable_signing(mav, KEY_A, link_id=300)


def test_timestamp_and_setup_signing_message():
    # 2015-01-01 + 1 s -> 100000 units of 10 us
    assert mavlink_timestamp_now(1420070401.0) == 100_000
    mav = _codec(255, 190)
    msg = setup_signing_message(mav, 3, 1, KEY_A, initial_timestamp=42)
    assert msg.get_type() == "SETUP_SIGNING" and bytes(msg.secret_key) == KEY_A and msg.initial_timestamp == 42


# ---- the order of the checks: a forged frame can never move a stream ---------------------------

def test_a_forged_future_timestamp_cannot_lock_the_real_sender_out():
    # pymavlink 2.4.50 stored the stream's timestamp before checking the signature: one forged
    # frame claiming the agent's (link, system, component) at the end of time made every genuine
    # frame after it "old". The check is now signature first (the MAVLink C library's order).
    agent, fc = _codec(3, 191), _codec(3, 1)
    enable_signing(agent, KEY_A, link_id=0)
    guard = enable_signing(fc, KEY_A, link_id=0)
    forger = _codec(3, 191)
    enable_signing(forger, KEY_B, link_id=0, initial_timestamp=2**48 - 2)
    assert _deliver(fc, _setpoint(agent))[0].get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    assert _deliver(fc, _setpoint(forger))[0].get_type() == "BAD_DATA"
    assert [_deliver(fc, _setpoint(agent))[0].get_type() for _ in range(3)] == ["SET_POSITION_TARGET_LOCAL_NED"] * 3
    c = guard.counters(fc)
    assert c.bad_signature_rejected == 1 and c.replay_rejected == 0 and c.good_signed == 4
    assert fc.signing.timestamp < 2**48 - 2  # our own clock did not jump to the forger's either
    assert len(fc.signing.stream_timestamps) == 1  # forged streams are not remembered


def test_replays_are_told_from_wrong_keys_and_counted_by_message():
    agent, fc = _codec(3, 191), _codec(3, 1)
    enable_signing(agent, KEY_A, link_id=0)
    guard = enable_signing(fc, KEY_A, link_id=0)
    now = fc.signing.timestamp
    assert _deliver(fc, _setpoint(agent))[0].get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    old = _codec(3, 191)  # the right key, a timestamp 20 s older than the stream's last frame
    enable_signing(old, KEY_A, link_id=0, initial_timestamp=now - 2_000_000)
    old.signing.timestamp = now - 2_000_000
    assert _deliver(fc, _setpoint(old))[0].get_type() == "BAD_DATA"
    stale = _codec(3, 190)  # a stream never seen, its first frame 90 s behind our clock
    enable_signing(stale, KEY_A, link_id=0, initial_timestamp=now - 9_000_000)
    stale.signing.timestamp = now - 9_000_000
    assert _deliver(fc, _setpoint(stale))[0].get_type() == "BAD_DATA"
    fresh = _codec(3, 190)  # the same new stream, 30 s behind: inside the minute, accepted
    enable_signing(fresh, KEY_A, link_id=0, initial_timestamp=now - 3_000_000)
    fresh.signing.timestamp = now - 3_000_000
    assert _deliver(fc, _setpoint(fresh))[0].get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    wrong = _codec(3, 191)
    enable_signing(wrong, KEY_B, link_id=0)
    assert _deliver(fc, _setpoint(wrong))[0].get_type() == "BAD_DATA"
    assert _deliver(fc, _setpoint(_codec(3, 191)))[0].get_type() == "BAD_DATA"
    c = guard.counters(fc)
    assert (c.bad_signature_rejected, c.replay_rejected, c.unsigned_rejected) == (3, 2, 1)
    assert guard.by_kind == {"replayed": {"SET_POSITION_TARGET_LOCAL_NED": 2},
                             "bad_signature": {"SET_POSITION_TARGET_LOCAL_NED": 1},
                             "unsigned": {"SET_POSITION_TARGET_LOCAL_NED": 1}}
