"""Telemetry under load: frames found by header, a backlog read at once, arrival stamps.

A loaded event loop must never work through old samples in order (issue 11): the UDP transport
drains the socket, the link decodes only the newest sample of each state message, skips what
the agent does not read, and stamps each datagram with its kernel arrival time.
"""

from __future__ import annotations

import asyncio
import time

from hypothesis import given, settings
from hypothesis import strategies as st

from _fc_fake_autopilot import FakeAutopilot, async_test, mavlink, until

from agent.fc import profiles as pf
from agent.fc.client import FlightController
from agent.fc.frames import frame_at, next_magic, scan
from agent.fc.link import MavlinkLink


def _codec(sysid: int = 1) -> mavlink.MAVLink:
    return mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)


def _sample_frames(mav: mavlink.MAVLink, kinds: list[int]) -> list[tuple[bytes, int]]:
    makers = [
        lambda: mav.heartbeat_encode(2, 12, 0, 0, 4),
        lambda: mav.global_position_int_encode(1, 473977420, 85455940, 500000, 10000, 1, 2, 3, 0),
        lambda: mav.statustext_encode(6, b"hello"),
        lambda: mav.system_time_encode(123, 456),
        lambda: mav.command_ack_encode(400, 0),
    ]
    out = []
    for k in kinds:
        msg = makers[k]()
        out.append((msg.pack(mav), msg.get_msgId()))
        mav.seq = (mav.seq + 1) % 256
    return out


@settings(max_examples=60, deadline=None)
@given(kinds=st.lists(st.integers(0, 4), min_size=1, max_size=12), cut=st.integers(0, 40))
def test_scan_finds_every_frame_and_stops_at_a_partial_one(kinds: list[int], cut: int) -> None:
    frames = _sample_frames(_codec(3), kinds)
    buf = b"".join(f for f, _ in frames)
    found, end = scan(buf)
    assert [h.msg_id for h in found] == [i for _, i in frames]
    assert end == len(buf) and all(h.system_id == 3 and h.component_id == 1 for h in found)
    assert [h.seq for h in found] == list(range(len(frames)))
    # a frame cut short is not returned: scanning stops where it starts
    short = buf[: max(0, len(buf) - 1 - cut)]
    found_s, end_s = scan(short)
    assert end_s <= len(short) and len(found_s) < len(found)
    assert [h.msg_id for h in found_s] == [i for _, i in frames][: len(found_s)]


def test_scan_stops_at_junk_and_next_magic_resyncs() -> None:
    (hb, _), = _sample_frames(_codec(), [0])
    buf = hb + b"\x01\x02junk" + hb
    found, end = scan(buf)
    assert len(found) == 1 and end == len(hb)
    j = next_magic(buf, end)
    assert j == len(hb) + 6 and frame_at(buf, j) is not None
    assert next_magic(b"no magic here", 0) == len(b"no magic here")


def test_v1_frames_are_found_too() -> None:
    mav = _codec(5)
    v1 = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3)
    v1_frame = v1.pack(mav, force_mavlink1=True)
    found, end = scan(v1_frame)
    assert end == len(v1_frame) and found[0].msg_id == 0 and found[0].system_id == 5


async def _pair() -> tuple[MavlinkLink, FakeAutopilot]:
    link = MavlinkLink("udpin:127.0.0.1:0")
    await link.start()
    ap = FakeAutopilot(pf.PX4, sysid=7)
    await ap.start(link.transport.local_address[1])
    await until(lambda: link.connected, what="connected")
    ap.heartbeats_on = False
    await asyncio.sleep(0.1)
    return link, ap


@async_test
async def test_a_backlog_decodes_only_the_newest_state_sample_and_every_event() -> None:
    link, ap = await _pair()
    gpi = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
    link.latest_only_ids = frozenset({gpi})
    seen: list[tuple[str, object]] = []
    superseded: list[int] = []
    link.subscribe(lambda m, t: seen.append((m.get_type(), getattr(m, "time_boot_ms", getattr(m, "text", None)))))
    link.on_superseded = lambda msg_id, stamp_s: superseded.append(msg_id)
    # The loop is busy while 30 position samples and 3 status texts arrive: one backlog.
    for i in range(30):
        ap.send(ap.mav.global_position_int_encode(1000 + i, 473977420, 85455940, 500000, 10000, 0, 0, 0, 0))
        if i % 10 == 0:
            ap.send(ap.mav.statustext_encode(6, f"note {i}".encode()))
    time.sleep(0.2)  # blocks the event loop: everything above waits in the socket
    await until(lambda: any(k == "GLOBAL_POSITION_INT" for k, _ in seen), what="a position sample")
    await asyncio.sleep(0.05)
    positions = [v for k, v in seen if k == "GLOBAL_POSITION_INT"]
    texts = [v for k, v in seen if k == "STATUSTEXT"]
    assert positions == [1029]  # only the newest sample of the backlog
    assert len(texts) == 3  # events are never coalesced
    assert link.counters["rx_superseded"] == 29 and superseded == [gpi] * 29
    assert link.counters["rx_lost"] == 0  # skipped frames still count in the sequence
    ap.close()
    await link.close()


@async_test
async def test_a_bad_newest_state_sample_does_not_hide_the_good_one_before_it() -> None:
    """A forged or corrupted frame that arrives last in a backlog is refused, and the newest
    sample that decodes is taken instead: an injector cannot starve the agent of positions."""
    link, ap = await _pair()
    gpi = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
    link.latest_only_ids = frozenset({gpi})
    seen: list[int] = []
    link.subscribe(lambda m, t: seen.append(m.time_boot_ms) if m.get_type() == "GLOBAL_POSITION_INT" else None)
    for i in range(5):
        ap.send(ap.mav.global_position_int_encode(2000 + i, 473977420, 85455940, 500000, 10000, 0, 0, 0, 0))
    forged = bytearray(ap.mav.global_position_int_encode(9999, 0, 0, 0, 0, 0, 0, 0, 0).pack(ap.mav))
    forged[-1] ^= 0xFF  # its CRC no longer matches
    ap.send_raw(bytes(forged))
    time.sleep(0.2)  # one backlog
    await until(lambda: bool(seen), what="a position sample")
    await asyncio.sleep(0.05)
    assert seen == [2004]  # the newest good one, not the forged one, and not the older ones
    assert link.counters["rx_superseded"] == 4
    ap.close()
    await link.close()


@async_test
async def test_messages_the_agent_does_not_read_are_skipped_by_header() -> None:
    link, ap = await _pair()
    link.decode_ids = frozenset({mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_STATUSTEXT})
    seen: list[str] = []
    link.subscribe(lambda m, t: seen.append(m.get_type()))
    skipped0 = link.counters["rx_skipped"]
    for _ in range(5):
        ap.send(ap.mav.system_time_encode(1, 2))
    ap.send(ap.mav.statustext_encode(6, b"kept"))
    await until(lambda: "STATUSTEXT" in seen, what="the status text")
    assert "SYSTEM_TIME" not in seen
    assert link.counters["rx_skipped"] - skipped0 == 5
    ap.close()
    await link.close()


@async_test
async def test_samples_are_stamped_when_they_arrived_not_when_the_loop_got_to_them() -> None:
    link, ap = await _pair()
    stamps: list[float] = []
    link.subscribe(lambda m, t: stamps.append(t))
    sent_s = time.monotonic()
    ap.send(ap.mav.system_time_encode(1, 2))
    time.sleep(0.25)  # the loop is late by 250 ms
    await until(lambda: stamps, what="the sample")
    handled_s = time.monotonic()
    assert handled_s - stamps[0] > 0.2  # its age shows the wait in the socket
    assert stamps[0] >= sent_s - 0.01
    ap.close()
    await link.close()


@async_test
async def test_flight_controller_decodes_only_what_it_reads() -> None:
    fc = FlightController("udpin:127.0.0.1:0", profile="px4")
    ids = fc.link.decode_ids
    assert ids is not None and mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT in ids
    assert mavlink.MAVLINK_MSG_ID_COMMAND_ACK in ids and mavlink.MAVLINK_MSG_ID_SYSTEM_TIME not in ids
    assert mavlink.MAVLINK_MSG_ID_COMMAND_ACK not in fc.link.latest_only_ids
    fc.set_stream_rates({"SYSTEM_TIME": 1.0})  # asked for: decoded from now on
    assert mavlink.MAVLINK_MSG_ID_SYSTEM_TIME in fc.link.decode_ids
