"""Transport URLs and the byte paths over real loopback sockets."""

from __future__ import annotations

import asyncio
import importlib.util
import socket

import pytest

from _fc_fake_autopilot import async_test
from agent.fc.transport import (
    Endpoint,
    TcpTransport,
    TransportUrlError,
    UdpInTransport,
    make_transport,
    parse_url,
)


@pytest.mark.parametrize(
    "url, expected",
    [
        ("udpin:0.0.0.0:14541", Endpoint("udpin", host="0.0.0.0", port=14541)),
        ("udpin://127.0.0.1:14540", Endpoint("udpin", host="127.0.0.1", port=14540)),
        ("UDPOUT:10.0.0.2:14550", Endpoint("udpout", host="10.0.0.2", port=14550)),
        ("tcp:127.0.0.1:5760", Endpoint("tcp", host="127.0.0.1", port=5760)),
        ("serial:/dev/ttyAMA0:921600", Endpoint("serial", device="/dev/ttyAMA0", baud=921600)),
        ("udpin:[::1]:14540", Endpoint("udpin", host="::1", port=14540)),
    ],
)
def test_good_urls_parse(url: str, expected: Endpoint) -> None:
    assert parse_url(url) == expected


@pytest.mark.parametrize(
    "url, fragment",
    [
        ("", "empty"),
        ("14540", "unknown scheme"),
        ("udp:127.0.0.1:14540", "unknown scheme"),
        ("udpin:127.0.0.1", "expected udpin:HOST:PORT"),
        ("udpin::14540", "expected udpin:HOST:PORT"),
        ("tcp:localhost:http", "not a number"),
        ("tcp:127.0.0.1:70000", "outside 1..65535"),
        ("udpout:127.0.0.1:0", "outside 1..65535"),
        ("serial:/dev/ttyUSB0", "expected serial:DEVICE:BAUD"),
        ("serial:/dev/ttyUSB0:0", "baud rate"),
    ],
)
def test_bad_urls_are_clear_errors(url: str, fragment: str) -> None:
    with pytest.raises(TransportUrlError, match=fragment):
        parse_url(url)


@pytest.mark.skipif(importlib.util.find_spec("serial") is not None, reason="pyserial is installed here")
def test_serial_without_pyserial_is_a_clear_error() -> None:
    with pytest.raises(TransportUrlError, match="pyserial"):
        make_transport("serial:/dev/ttyUSB0:57600")


@async_test
async def test_udpin_answers_the_last_sender_and_udpout_reaches_it() -> None:
    got_in: list[bytes] = []
    got_out: list[bytes] = []
    server = make_transport("udpin:127.0.0.1:0")
    assert isinstance(server, UdpInTransport)
    await server.open(lambda d, b: got_in.append(d))
    port = server.local_address[1]
    assert not server.send(b"nobody yet")  # no peer: dropped and counted, not queued
    assert server.tx_dropped == 1
    client = make_transport(f"udpout:127.0.0.1:{port}")
    await client.open(lambda d, b: got_out.append(d))
    assert client.send(b"ping")
    for _ in range(100):
        if got_in:
            break
        await asyncio.sleep(0.01)
    assert got_in == [b"ping"]
    assert server.send(b"pong")
    for _ in range(100):
        if got_out:
            break
        await asyncio.sleep(0.01)
    assert got_out == [b"pong"]
    await client.close()
    await server.close()


@async_test
async def test_tcp_connects_and_reconnects_after_the_peer_drops() -> None:
    connections: list[asyncio.StreamWriter] = []
    received: list[bytes] = []

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        connections.append(writer)
        writer.write(b"hello")
        await writer.drain()
        received.append(await reader.read(100))

    server = await asyncio.start_server(handle, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    got: list[bytes] = []
    t = make_transport(f"tcp:127.0.0.1:{port}")
    assert isinstance(t, TcpTransport)
    t._retry_min_s = 0.02
    await t.open(lambda d, b: got.append(d))

    async def until(cond) -> None:
        for _ in range(300):
            if cond():
                return
            await asyncio.sleep(0.01)
        raise AssertionError("condition not reached")

    await until(lambda: t.connected and got)
    assert got[0] == b"hello"
    assert t.send(b"one")
    await until(lambda: received)
    connections[0].close()  # the autopilot drops us
    await until(lambda: t.connects == 2 and t.connected)
    assert t.send(b"two")
    await until(lambda: len(received) == 2)
    assert received[1] == b"two"
    await t.close()
    server.close()
    await server.wait_closed()


@async_test
async def test_tcp_send_while_disconnected_is_dropped_not_blocking() -> None:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    t = make_transport(f"tcp:127.0.0.1:{port}")
    await t.open(lambda d, b: None)
    assert not t.send(b"x")
    assert t.tx_dropped == 1
    await t.close()


@async_test
async def test_udpin_bind_failure_names_the_endpoint() -> None:
    first = make_transport("udpin:127.0.0.1:0")
    await first.open(lambda d, b: None)
    port = first.local_address[1]
    second = make_transport(f"udpin:127.0.0.1:{port}")
    with pytest.raises(OSError, match=f"udpin:127.0.0.1:{port}"):
        await second.open(lambda d, b: None)
    await first.close()
