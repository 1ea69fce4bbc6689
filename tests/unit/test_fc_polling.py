"""Reception riding on the tick: a polled UDP transport leaves the event loop's reader while
polls keep coming and gets it back when they stop (agent.fc.transport, MavlinkLink.poll)."""

from __future__ import annotations

import asyncio
import socket
import time

import numpy as np
from _fc_fake_autopilot import FakeAutopilot, async_test, until

from agent.fc import profiles as pf
from agent.fc.client import FlightController
from agent.fc.transport import make_transport


async def _udpin() -> tuple[object, list, socket.socket]:
    batches: list = []
    t = make_transport("udpin:127.0.0.1:0")
    t.on_batch = batches.append
    await t.open(lambda d, b: None)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sender.bind(("127.0.0.1", 0))
    return t, batches, sender


async def _polled_udpin() -> tuple[object, list, socket.socket]:
    """A transport that two polls 10 ms apart have taken off the event loop's reader."""
    t, batches, sender = await _udpin()
    t.poll(0.0)
    t.poll(0.01)
    assert t.polling
    return t, batches, sender


@async_test
async def test_polls_take_the_socket_off_the_reader_and_the_watch_gives_it_back() -> None:
    t, batches, sender = await _udpin()
    addr = t.local_address
    fallback = t.poll_fallback_s
    t.poll(100.0)  # a single poll (e.g. the 1 Hz health read) keeps the reader
    assert not t.polling
    t.poll(100.0 + fallback / 2)  # a second one soon after: a tick is reading
    assert t.polling
    sender.sendto(b"one", addr)
    await asyncio.sleep(0.05)  # the loop runs, but nothing reads the socket but a poll
    assert batches == []
    t.poll(100.0 + fallback)
    assert [d for d, _age, _addr in batches[0]] == [b"one"]
    assert t.polled_drains == 1
    # no poll for longer than the fallback: the watch hands reading back to the event loop, and
    # what arrived meanwhile is delivered at once
    sender.sendto(b"two", addr)
    t.check_polling(100.0 + fallback + fallback / 2)  # not yet
    assert t.polling and len(batches) == 1
    t.check_polling(100.0 + 2.5 * fallback)
    assert not t.polling and t.reader_restores == 1
    assert [d for d, _a, _s in batches[1]] == [b"two"]
    sender.sendto(b"three", addr)
    await until(lambda: len(batches) == 3, what="reader delivery")
    assert batches[2][0][0] == b"three"
    sender.close()
    await t.close()


@async_test
async def test_a_polled_datagram_keeps_its_kernel_arrival_age() -> None:
    t, batches, sender = await _polled_udpin()
    # The kernel turns receive stamping on through a deferred work item the first time a socket
    # asks for it (net_enable_timestamp); a datagram that arrives before then is stamped when
    # read. Wait until probes carry their arrival time (a fresh-clone run read one at 46 us).
    for _ in range(100):
        sender.sendto(b"probe", t.local_address)
        await asyncio.sleep(0.02)
        t.poll(0.011)
        if batches and batches[-1][-1][1] >= 0.015:
            break
    else:
        raise AssertionError("no datagram kept its arrival time in 2 s of probes")
    batches.clear()
    sender.sendto(b"x", t.local_address)
    await asyncio.sleep(0.12)
    t.poll(0.02)
    (_data, age_s, _addr), = batches[0]
    assert 0.1 <= age_s < 5.0  # when it arrived, not when the poll read it
    sender.close()
    await t.close()


@async_test
async def test_a_poll_from_another_thread_leaves_the_socket_alone() -> None:
    t, batches, sender = await _polled_udpin()
    sender.sendto(b"x", t.local_address)
    await asyncio.to_thread(t.poll, 0.02)  # e.g. a compute worker reading the state
    assert batches == [] and t.polling
    t.poll(0.03)
    assert len(batches) == 1
    sender.close()
    await t.close()


async def _connect(**kw) -> tuple[FlightController, FakeAutopilot]:
    fc = FlightController("udpin:127.0.0.1:0", command_timeout_s=0.1, command_retries=3, ready_hold_s=0.0, **kw)
    await fc.start()
    ap = FakeAutopilot(pf.PX4, sysid=4, hb_period_s=0.03)
    await ap.start(fc.link.transport.local_address[1])
    await fc.wait_connected(timeout_s=2.0)
    return fc, ap


def _tick_reads(fc: FlightController) -> None:
    """Two state reads a tick apart, as the control loop makes them: the link is polled from now on."""
    fc.state()
    time.sleep(0.002)
    fc.state()


@async_test
async def test_the_state_a_tick_reads_includes_what_just_arrived() -> None:
    fc, ap = await _connect()
    ap.send_telemetry(rel_alt_m=5.0, vel=(1.0, 0.0, 0.0))
    await until(lambda: fc.state() is not None, what="first state")
    _tick_reads(fc)
    assert fc.link.transport.polling
    ap.send_telemetry(rel_alt_m=6.0, vel=(0.0, 2.0, 0.0))  # on loopback: in our socket on return
    time.sleep(0.002)
    s = fc.state()  # no await in between: the event loop did not run, the poll read it
    assert np.allclose(s.vel_ned_m_s, [0.0, 2.0, 0.0])
    assert np.allclose(s.pos_ned_m[2], -6.0, atol=0.02)
    assert fc.link.transport.polled_drains >= 1
    assert 0.0 < fc.link.rx_polled_cost_s <= fc.link.rx_cost_s  # the reception inside the reader's stage
    await _done(fc, ap)


@async_test
async def test_a_command_is_acked_while_the_tick_polls() -> None:
    fc, ap = await _connect()
    stop = asyncio.Event()

    async def tick() -> None:
        while not stop.is_set():
            fc.state()
            await asyncio.sleep(0.01)

    task = asyncio.get_running_loop().create_task(tick())
    await until(lambda: fc.link.transport.polling, what="polling")
    from _fc_fake_autopilot import mavlink

    assert await fc.command_long(mavlink.MAV_CMD_DO_SET_HOME, (1,)) == mavlink.MAV_RESULT_ACCEPTED
    assert fc.link.transport.polling and fc.link.transport.reader_restores == 0
    stop.set()
    await task
    await _done(fc, ap)


@async_test
async def test_link_loss_and_recovery_when_the_tick_stops_reading() -> None:
    """The tick reads the state only while the link is up (agent.runtime.tick): once heartbeats
    stop, the polls stop, the watch gives the socket back to the reader, and the returning
    heartbeats bring the link back."""
    fc, ap = await _connect(heartbeat_timeout_s=0.3)
    stop = asyncio.Event()

    async def tick() -> None:
        while not stop.is_set():
            if fc.link_up:
                fc.state()
            await asyncio.sleep(0.01)

    task = asyncio.get_running_loop().create_task(tick())
    await until(lambda: fc.link.transport.polling, what="polling")
    ap.heartbeats_on = False
    await until(lambda: not fc.link_up, what="link loss")
    assert fc.counters["link_losses"] == 1
    await until(lambda: not fc.link.transport.polling, what="reader back")
    ap.heartbeats_on = True
    await until(lambda: fc.link_up, what="recovery")
    await until(lambda: fc.link.transport.polling, what="polling again")
    assert fc.link.transport.reader_restores >= 1
    stop.set()
    await task
    await _done(fc, ap)


async def _done(fc: FlightController, ap: FakeAutopilot) -> None:
    ap.close()
    await fc.close()
