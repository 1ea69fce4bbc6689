"""Live view: real Zenoh publishers (wire-encoded drone states) -> agent.liveview -> foxglove-sdk
WebSocket server -> a real WebSocket client speaking the Foxglove protocol (advertise, subscribe,
binary message frames). A spoofed state (key id 2, payload id 3) is dropped, counted, never shown.
"""

from __future__ import annotations

import asyncio
import math
import time

import pytest
import zenoh
from fxws_client import collect as _collect

from agent import wire
from agent.config import ZenohSection
from agent.geo import GeoPoint
from agent.liveview import LiveView, SwarmPicture
from agent.zenoh_config import build_zenoh_config, free_tcp_port

SWARM = "view-test"
IDS = (1, 2, 3)


def _peer(listen: list[str], connect: list[str]) -> zenoh.Config:
    return build_zenoh_config(ZenohSection(mode="peer", listen=tuple(listen), connect=tuple(connect),
                                           multicast_scouting=False))


def _state(i: int, seq: int, pos: tuple[float, float, float], sender: int | None = None) -> bytes:
    msg = wire.StateMsg(sender_id=sender or i, seq=seq, stamp_s=time.monotonic(), pos_ned_m=pos,
                        vel_ned_m_s=(0.5, 0.0, 0.0), plan_dt_s=0.05,
                        phase=int(wire.WirePhase.FLY), mode=int(wire.ControlMode.MPC),
                        flags=int(wire.StateFlag.ARMED), boot_id=1000 + i)
    return wire.encode(msg)


def test_every_drone_reaches_a_foxglove_websocket_client():
    hub_port = free_tcp_port()
    hub = zenoh.open(_peer([f"tcp/127.0.0.1:{hub_port}"], []))  # stands for the drones' swarm
    view = LiveView(SWARM, IDS, _peer(["tcp/127.0.0.1:0"], [f"tcp/127.0.0.1:{hub_port}"]), port=0,
                    origin=GeoPoint(47.0, 8.0, 400.0), rate_hz=20.0,
                    formation={"shape": "line", "spacing_m": 4.0, "heading_deg": 0.0, "altitude_m": 5.0})
    stop = False
    positions = {1: (0.0, 0.0, -5.0), 2: (0.0, 4.0, -5.0), 3: (0.0, 9.0, -5.0)}  # line, drone 3 one metre off

    async def publish() -> None:
        pubs = {i: hub.declare_publisher(f"swarm/{SWARM}/agent/{i}/state") for i in IDS}
        seq = 0
        while not stop:
            seq += 1
            for i in IDS:
                pubs[i].put(_state(i, seq, positions[i]))
            # a spoof: drone 2's key, drone 3's payload -> dropped by wire.decode (id_mismatch)
            pubs[2].put(_state(3, 10_000 + seq, (50.0, 50.0, -5.0)))
            await asyncio.sleep(0.05)

    async def run() -> tuple[dict, dict]:
        nonlocal stop
        task = asyncio.create_task(publish())
        try:
            return await _collect(view.port, {"/drone1/state", "/drone2/state", "/drone3/state", "/drone3/location",
                                              "/swarm/separation", "/swarm/formation", "/swarm/scene"}, seconds=4.0)
        finally:
            stop = True
            await task

    try:
        advertised, got = asyncio.run(run())
    finally:
        drops = dict(view.source.drops)
        view.close()
        hub.close()
    assert advertised["/drone3/location"]["schemaName"] == "foxglove.LocationFix"
    assert advertised["/swarm/scene"]["schemaName"] == "foxglove.SceneUpdate"
    for i in IDS:
        states = [m for m in got[f"/drone{i}/state"] if m["alive"]]
        assert len(states) >= 5, (i, len(got[f"/drone{i}/state"]))
        assert states[-1]["pos_ned_m"] == pytest.approx(list(positions[i]))
        assert states[-1]["phase"] == "fly" and states[-1]["armed"] is True
    # the spoof never shows: drone 3 stays where drone 3 said it was
    assert all(m["pos_ned_m"][0] == 0.0 for m in got["/drone3/state"])
    assert drops.get("id_mismatch", 0) > 0
    sep = got["/swarm/separation"][-1]
    assert sep["pair"] == "1-2" and sep["min_m"] == pytest.approx(4.0, abs=1e-3)
    assert sep["pairs_m"]["1-3"] == pytest.approx(9.0, abs=1e-3)
    # line of 3 at 4 m: slots at -4, 0, 4 east around the centroid; drones at 0, 4, 9 -> residual RMS
    ferr = got["/swarm/formation"][-1]["shape_error_m"]
    e = [0.0, 4.0, 9.0]
    c = sum(e) / 3
    expected = math.sqrt(sum((x - c - s) ** 2 for x, s in zip(e, (-4.0, 0.0, 4.0))) / 3)
    assert ferr == pytest.approx(expected, abs=1e-3)
    assert got["/drone3/location"] and got["/swarm/scene"]


def test_picture_marks_silent_drones_not_alive():
    pic = SwarmPicture(IDS, lost_after_s=1.0)
    msg = wire.decode(1, _state(1, 1, (1.0, 2.0, -3.0)), IDS, expect=wire.MsgType.STATE)
    pic.on_state(msg, rx_s=10.0)
    assert pic.drones(10.5)[1].alive and not pic.drones(11.5)[1].alive
    pic.on_alive(1, False)
    assert not pic.drones(10.5)[1].alive
    assert pic.separations(10.5) == {} and pic.formation_error_m(10.5) is None
