"""Flight-controller link figures, printed as JSON (median, p99, max).

* rx_parse_us: one received datagram (a GLOBAL_POSITION_INT) through parse_buffer, the link
  and the telemetry tracker, called directly (no socket), per datagram;
* tx_setpoint_us: one send_velocity_ned() (encode + pack + sendto on a real UDP socket);
* command_rtt_ms: COMMAND_LONG (SET_MESSAGE_INTERVAL) -> COMMAND_ACK against a real
  `sitl-mock` process over loopback UDP;
* position_age_ms: age of the latest position sample when sampled at random times (what the
  control loop sees before prediction), with the mock streaming GLOBAL_POSITION_INT at 50 Hz;
  `state()` reads what has arrived first, and sampled this often it polls the socket instead of
  the event loop's reader (`reception`: drains, of them by polls, reader restores; docs/fc.md);
* own_heartbeat_interval_s: our heartbeat period as the mock would see it.

Run: .venv/bin/python bench/fc_link.py [--n 2000]
Figures on the shared 2-core development machine are pessimistic.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agent.fc.client import FlightController  # noqa: E402
from agent.fc.link import mavlink  # noqa: E402


def stats(samples: list[float]) -> dict[str, float]:
    a = np.asarray(samples, dtype=float)
    return {
        "n": int(a.size),
        "median": float(np.median(a)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
    }


async def offline(n: int) -> dict[str, dict[str, float]]:
    fc = FlightController("udpin:127.0.0.1:0", profile="px4")
    await fc.start()
    ap = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    hb = ap.heartbeat_encode(2, 12, 0, 0, 3).pack(ap)
    fc.link._on_data(hb, True)
    home = ap.home_position_encode(473977420, 85455940, 488000, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0).pack(ap)
    fc.link._on_data(home, True)
    frames = [
        ap.global_position_int_encode(i, 473977420 + i, 85455940, 498000, 10000, 100, 0, 0, 0).pack(ap)
        for i in range(n)
    ]
    rx = []
    for f in frames:
        t0 = time.perf_counter()
        fc.link._on_data(f, True)
        fc.state()
        rx.append((time.perf_counter() - t0) * 1e6)
    # A sink so sendto really goes somewhere.
    sink = await asyncio.get_running_loop().create_datagram_endpoint(asyncio.DatagramProtocol, local_addr=("127.0.0.1", 0))
    fc.link.transport.pin_peer(sink[0].get_extra_info("sockname"))
    tx = []
    for i in range(n):
        t0 = time.perf_counter()
        fc.send_velocity_ned((0.1 * (i % 10), 0.0, 0.0))
        tx.append((time.perf_counter() - t0) * 1e6)
        if i % 100 == 0:
            await asyncio.sleep(0)
    sink[0].close()
    await fc.close()
    return {"rx_parse_us": stats(rx), "tx_setpoint_us": stats(tx)}


def start_mock_vehicle(fc_port: int) -> subprocess.Popen:
    """One `sitl-mock` vehicle (own process group) streaming to 127.0.0.1:fc_port, where a
    FlightController listens."""
    tmp = tempfile.mkdtemp(prefix="bench-fc-")
    exe = Path(sys.executable).parent / "sitl-mock"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "sitl_mock.cli"]
    cmd += ["--id", "1", "--remote-port-base", str(fc_port - 1), "--local-port-base", "0",
            "--startup-delay-s", "0.5", "--ready-file", os.path.join(tmp, "ready.json"), "--log-level", "WARNING"]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)


async def online(n_commands: int, seconds: float) -> dict[str, dict[str, float]]:
    fc = FlightController("udpin:127.0.0.1:0", command_timeout_s=1.0, telemetry_rate_hz=50.0)
    await fc.start()
    proc = start_mock_vehicle(fc.link.transport.local_address[1])
    try:
        await fc.wait_connected(20.0)
        await fc.wait_ready(30.0)  # the streams were asked for at connect
        rtt = []
        for _ in range(n_commands):
            t0 = time.perf_counter()
            await fc.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 20000))
            rtt.append((time.perf_counter() - t0) * 1e3)
        ages = []
        hb_times = []
        last_hb = fc.counters["heartbeats_sent"]
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            await asyncio.sleep(random.uniform(0.001, 0.02))
            s = fc.state()
            now = time.monotonic()
            ages.append((now - s.stamp_s) * 1e3)
            hb = fc.counters["heartbeats_sent"]
            if hb != last_hb:
                hb_times.append(now)
                last_hb = hb
        result = {"command_rtt_ms": stats(rtt), "position_age_ms": stats(ages)}
        if len(hb_times) > 2:
            result["own_heartbeat_interval_s"] = stats(list(np.diff(hb_times)))
        result["counters"] = {k: v for k, v in fc.counters.items() if v}
        t = fc.link.transport  # how reception was driven: the event loop's reader or state() polls
        result["reception"] = {k: getattr(t, k) for k in ("drains", "polled_drains", "reader_restores", "max_batch")}
        return result
    finally:
        await fc.close()
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(5.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2000, help="datagrams / setpoints for the offline figures")
    ap.add_argument("--commands", type=int, default=100)
    ap.add_argument("--seconds", type=float, default=5.0)
    args = ap.parse_args()
    out = asyncio.run(offline(args.n))
    out.update(asyncio.run(online(args.commands, args.seconds)))
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
