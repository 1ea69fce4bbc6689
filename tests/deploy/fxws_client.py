"""A minimal Foxglove WebSocket protocol client for tests (websockets library; test extra).

Connects with the Foxglove subprotocol, waits for the server's `advertise` of the wanted
topics, subscribes, and collects the binary MessageData frames (opcode 0x01: u32
subscription id, u64 log time, payload), decoding JSON channels.
"""

from __future__ import annotations

import asyncio
import json
import struct
import time

import websockets  # a missing test dependency is an error, not a skip


async def collect(port: int, topics: set[str], seconds: float) -> tuple[dict[str, dict], dict[str, list]]:
    """Connect like Foxglove does, subscribe to `topics`, return (advertised channels, messages by topic)."""
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"],
                                  max_size=None) as ws:
        assert ws.subprotocol in ("foxglove.sdk.v1", "foxglove.websocket.v1")
        advertised: dict[str, dict] = {}
        end = time.monotonic() + 10
        while not topics <= set(advertised) and time.monotonic() < end:
            frame = await asyncio.wait_for(ws.recv(), 10)
            if isinstance(frame, str):
                j = json.loads(frame)
                if j.get("op") == "advertise":
                    advertised.update({c["topic"]: c for c in j["channels"]})
        assert topics <= set(advertised), sorted(advertised)
        subs = {k: t for k, t in enumerate(sorted(topics), start=1)}
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": k, "channelId": advertised[t]["id"]} for k, t in subs.items()]}))
        got: dict[str, list] = {t: [] for t in topics}
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                frame = await asyncio.wait_for(ws.recv(), max(0.05, end - time.monotonic()))
            except asyncio.TimeoutError:
                break
            if isinstance(frame, bytes) and frame[0] == 0x01:  # MessageData
                sub_id, _log_time = struct.unpack_from("<IQ", frame, 1)
                topic = subs[sub_id]
                payload = frame[13:]
                enc = advertised[topic]["encoding"]
                got[topic].append(json.loads(payload) if enc == "json" else payload)
        return advertised, got
