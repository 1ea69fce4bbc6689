"""MavlinkLink: bad frames, target latching, own heartbeat, link loss/recovery, signing."""

from __future__ import annotations

import asyncio

from _fc_fake_autopilot import FakeAutopilot, async_test, mavlink, until

from agent.fc import profiles as pf
from agent.fc.link import MavlinkLink


class FakeClock:
    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


async def _pair(**kw) -> tuple[MavlinkLink, FakeAutopilot]:
    link = MavlinkLink("udpin:127.0.0.1:0", **kw)
    await link.start()
    ap = FakeAutopilot(pf.PX4, sysid=7)
    await ap.start(link.transport.local_address[1])
    return link, ap


@async_test
async def test_latches_the_autopilot_not_a_gcs_and_adopts_its_system_id() -> None:
    link, ap = await _pair()
    ap.heartbeats_on = False
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    ap.send_raw(gcs.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(gcs))
    await asyncio.sleep(0.05)
    assert link.target_system is None and not link.connected
    ap.heartbeats_on = True
    await asyncio.wait_for(link.wait_connected(), 2.0)
    assert link.target_system == 7
    assert link.link_up
    assert link.mav.srcSystem == 7  # an onboard computer speaks with its vehicle's id
    assert link.counters["rx_foreign"] >= 1  # the GCS heartbeat
    ap.close()
    await link.close()


@async_test
async def test_malformed_frames_are_counted_and_do_not_stop_reception() -> None:
    link, ap = await _pair()
    seen: list[str] = []
    link.subscribe(lambda m, t: seen.append(m.get_type()))
    await asyncio.wait_for(link.wait_connected(), 2.0)
    good = ap.mav.system_time_encode(1, 2).pack(ap.mav)
    corrupt = bytearray(good)
    corrupt[-1] ^= 0xFF  # bad CRC
    bad0 = link.counters["rx_bad"]
    ap.send_raw(b"\x00\x01garbage\xffnot mavlink")
    ap.send_raw(bytes(corrupt))
    ap.send_raw(good[:7])  # truncated datagram
    ap.send_raw(good + good)  # two frames in one datagram: both must come out
    await until(lambda: seen.count("SYSTEM_TIME") >= 2, what="valid frames after garbage")
    assert link.counters["rx_bad"] - bad0 >= 3
    assert link.link_up
    ap.close()
    await link.close()


@async_test
async def test_own_heartbeat_keeps_its_rate_while_the_autopilot_never_answers() -> None:
    # The autopilot is silent: nothing we await ever completes, the heartbeat must not care.
    link = MavlinkLink("udpin:127.0.0.1:0", heartbeat_period_s=0.05, own_system_id=3)
    await link.start()
    ap = FakeAutopilot(pf.PX4, sysid=3)
    ap.heartbeats_on = False
    await ap.start(link.transport.local_address[1])
    ap.send(ap.mav.system_time_encode(0, 0))  # lets udpin learn the peer address
    await until(lambda: link.transport.peer is not None)
    blocked = asyncio.get_running_loop().create_future()  # a "command" that never completes

    def n_hbs() -> int:
        return sum(1 for m in ap.received if m.get_type() == "HEARTBEAT")

    # Judged against what this event loop could do meanwhile, not against the wall clock: a
    # reference ticker on the heartbeat's own schedule counts the 50 ms slots the loop got to run
    # (a 2-core machine running real-time SITL beside the tests can stall a process for a second).
    n0, slots = n_hbs(), 0
    loop = asyncio.get_running_loop()
    next_s, give_up_s = loop.time(), loop.time() + 15.0
    while slots < 20 and loop.time() < give_up_s:
        next_s = max(next_s + 0.05, loop.time())
        await asyncio.sleep(next_s - loop.time())
        slots += 1
    assert not blocked.done()
    assert slots == 20
    assert n_hbs() - n0 >= 0.75 * slots - 1, (n_hbs() - n0, slots)  # a steady stream, not a trickle
    hbs = [m for m in ap.received if m.get_type() == "HEARTBEAT"]
    hb = hbs[-1]
    assert hb.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_INVALID
    assert hb.get_srcComponent() == 191 and hb.get_srcSystem() == 3
    ap.close()
    await link.close()


@async_test
async def test_link_lost_after_3_s_of_silence_and_recovers() -> None:
    clock = FakeClock()
    link, ap = await _pair(clock=clock, heartbeat_timeout_s=3.0)
    await asyncio.wait_for(link.wait_connected(), 2.0)
    ap.heartbeats_on = False
    await asyncio.sleep(0.1)  # drain in-flight heartbeats (stamped at clock.t minus their real arrival age)
    last = link.last_heartbeat_s
    assert clock.t - 0.5 < last <= clock.t
    clock.t = last + 2.9
    assert link.check_link(clock.t) is True
    clock.t = last + 3.01
    assert link.check_link(clock.t) is False
    assert link.counters["link_losses"] == 1
    assert link.check_link(clock.t + 10) is False
    assert link.counters["link_losses"] == 1  # one loss, not one per check
    ap.heartbeats_on = True
    await until(lambda: link.link_up, what="link recovery")
    assert link.counters["link_losses"] == 1
    ap.close()
    await link.close()


@async_test
async def test_signed_link_refuses_unsigned_frames_and_accepts_signed_ones() -> None:
    key = bytes(range(32))
    link = MavlinkLink("udpin:127.0.0.1:0", signing_key=key)
    await link.start()
    ap = FakeAutopilot(pf.PX4, sysid=2)
    await ap.start(link.transport.local_address[1])  # unsigned heartbeats
    await asyncio.sleep(0.3)
    assert not link.connected
    assert link.counters["rx_unsigned_rejected"] > 0
    from agent.fc.signing import enable_signing

    enable_signing(ap.mav, key, link_id=1)
    await asyncio.wait_for(link.wait_connected(), 2.0)
    assert link.target_system == 2
    # and our own frames are signed
    await until(lambda: any(m.get_type() == "HEARTBEAT" for m in ap.received), what="own heartbeat")
    assert ap.received[-1]._header.incompat_flags & mavlink.MAVLINK_IFLAG_SIGNED
    ap.close()
    await link.close()


@async_test
async def test_tcp_stream_frames_split_across_reads_are_reassembled() -> None:
    ap_mav = mavlink.MAVLink(None, srcSystem=9, srcComponent=1)
    hb = ap_mav.heartbeat_encode(2, pf.ARDUPILOT.mav_autopilot, 0, 0, 3).pack(ap_mav)
    received: list[bytes] = []

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        writer.write(b"\x01\x02junk" + hb[:5])
        await writer.drain()
        await asyncio.sleep(0.05)
        writer.write(hb[5:] + hb)
        await writer.drain()
        received.append(await reader.read(1000))

    server = await asyncio.start_server(handle, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    link = MavlinkLink(f"tcp:127.0.0.1:{port}")
    await link.start()
    await asyncio.wait_for(link.wait_connected(), 3.0)
    await until(lambda: link.counters["autopilot_heartbeats"] == 2, what="both heartbeats")
    assert link.target_system == 9
    assert link.counters["rx_bad"] >= 1  # the junk prefix
    await until(lambda: received, what="our heartbeat over tcp")
    await link.close()
    server.close()
    await server.wait_closed()


@async_test
async def test_bad_frame_logging_is_rate_limited(caplog) -> None:
    import logging

    clock = FakeClock()
    link, ap = await _pair(clock=clock)
    await asyncio.wait_for(link.wait_connected(), 2.0)
    bad0 = link.counters["rx_bad"]
    with caplog.at_level(logging.WARNING, logger="agent.fc.link"):
        for _ in range(50):
            ap.send_raw(b"\x01\x02\x03 not mavlink")
        await until(lambda: link.counters["rx_bad"] - bad0 >= 50, what="50 bad datagrams counted")
        first = [r for r in caplog.records if "malformed" in r.getMessage()]
        assert len(first) == 1  # one line for 50 bad datagrams within the period
        clock.t += 10.0
        ap.send_raw(b"\x01\x02\x03 not mavlink")
        await until(lambda: link.counters["rx_bad"] - bad0 >= 51)
    msgs = [r.getMessage() for r in caplog.records if "malformed" in r.getMessage()]
    assert len(msgs) == 2 and "49 more since last report" in msgs[1]
    ap.close()
    await link.close()


@async_test
async def test_lost_frames_estimated_from_sequence_gaps() -> None:
    link, ap = await _pair()
    await until(lambda: link.connected)
    ap.heartbeats_on = False
    await asyncio.sleep(0.1)
    seen: list[int] = []
    link.subscribe(lambda m, t: seen.append(m.get_seq()))
    lost0 = link.counters["rx_lost"]
    for i in range(20):
        msg = ap.mav.system_time_encode(i, 0)
        if i % 4 == 0:  # "lost": packed (sequence advances) but never sent
            msg.pack(ap.mav)
            ap.mav.seq = (ap.mav.seq + 1) % 256
        else:
            ap.send(msg)
    await until(lambda: len(seen) >= 15, what="15 frames")
    assert link.counters["rx_lost"] - lost0 == 5  # i = 0, 4, 8, 12, 16 (heartbeats set the sequence before)
    ap.close()
    await link.close()
