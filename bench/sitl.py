"""How many vehicles one sitl-mock process serves in real time, and the CPU each costs.

For each vehicle count K: one in-process SimServer (the code `sitl-mock --count K` runs) on
one asyncio loop, default telemetry rates, and a separate *client* process that plays one
agent per vehicle: it registers with a heartbeat, keeps beating at 1 Hz, streams velocity
setpoints at `--setpoint-hz` to every vehicle, and drains everything the mock sends (so the
client's CPU is not counted against the mock). After a warm-up, the mock runs `--seconds`
and we report, as JSON:

* realtime_factor: simulated seconds per wall second (1.0 = keeping up), overrun_steps;
* physics-step lateness (wall time past each step's scheduled instant), median and p99;
* cpu_fraction: the mock process's CPU time / wall time (1.0 = one core), and per vehicle;
* cpu_s_per_sim_s: CPU seconds per simulated second (the cost, independent of contention),
  and from it the vehicles one uncontended core would carry;
* datagrams received by the client per second (what was really sent; frames due together share one).

"served in real time" = realtime_factor >= 0.99 and no overrun steps. The floor is 50
vehicles on one core. The machine this runs on may be shared: figures are pessimistic then.

    python bench/sitl.py                    # K in 10 25 50 75 100
    python bench/sitl.py --counts 50 --seconds 20
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import resource
import socket
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def _client_main(ports: list[int], seconds: float, setpoint_hz: float, out_path: str) -> None:
    """The agent stand-in: one socket per vehicle; heartbeat, setpoints, drain."""
    import selectors

    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    from agent.fc.profiles import TYPEMASK_VELOCITY_ONLY

    sel = selectors.DefaultSelector()
    socks = []
    for vid, port in enumerate(ports, start=1):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        sel.register(s, selectors.EVENT_READ)
        socks.append((vid, s, ("127.0.0.1", port), mavlink2.MAVLink(None, srcSystem=200 + (vid % 50), srcComponent=191)))
    received = 0
    hb_next = sp_next = time.monotonic()
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        now = time.monotonic()
        if now >= hb_next:
            for vid, s, addr, mav in socks:
                s.sendto(mavlink2.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3).pack(mav), addr)
            hb_next += 1.0
        if setpoint_hz > 0 and now >= sp_next:
            for vid, s, addr, mav in socks:
                msg = mavlink2.MAVLink_set_position_target_local_ned_message(
                    0, vid, 1, 1, TYPEMASK_VELOCITY_ONLY, 0, 0, 0, 0.5, 0, 0, 0, 0, 0, 0, 0)
                s.sendto(msg.pack(mav), addr)
            sp_next += 1.0 / setpoint_hz
        timeout = max(0.0, min(hb_next, sp_next if setpoint_hz > 0 else hb_next) - time.monotonic())
        for key, _ in sel.select(timeout=min(timeout, 0.01)):
            sock = key.fileobj
            while True:
                try:
                    sock.recv(65535)
                    received += 1
                except BlockingIOError:
                    break
    Path(out_path).write_text(json.dumps({"received": received}))


async def _measure(count: int, seconds: float, warmup_s: float, setpoint_hz: float, physics_dt_s: float) -> dict:
    from sitl_mock.cli import build_parser, build_server

    args = build_parser().parse_args([
        "--count", str(count), "--remote-port-base", "0", "--local-port-base", "0", "--startup-delay-s", "0",
        "--physics-dt-s", str(physics_dt_s), "--log-level", "WARNING",
    ])
    server = build_server(args)
    ports = await server.start()
    out_path = f"/tmp/sitl-bench-client-{os.getpid()}-{count}.json"
    port_list = [ports[vid][1] for vid in sorted(ports)]
    client = subprocess.Popen([sys.executable, __file__, "--client", json.dumps(port_list),
                               "--seconds", str(warmup_s + seconds + 1.0), "--setpoint-hz", str(setpoint_hz),
                               "--client-out", out_path])
    run_task = asyncio.create_task(server.run())
    await asyncio.sleep(warmup_s)
    # Measure from here: reset the lateness record and the schedule statistics.
    server._lateness_s.clear()
    steps0, overrun0, sim0 = server._steps, server._overrun_steps, server.sim_time_s
    cpu0, wall0 = time.process_time(), time.monotonic()
    await asyncio.sleep(seconds)
    cpu1, wall1 = time.process_time(), time.monotonic()
    steps1, overrun1, sim1 = server._steps, server._overrun_steps, server.sim_time_s
    stats = server.clock_stats()
    server.stop()
    await run_task
    server.close()
    client.wait(30)
    received = json.loads(Path(out_path).read_text())["received"]
    Path(out_path).unlink(missing_ok=True)
    wall = wall1 - wall0
    cpu = cpu1 - cpu0
    counters = server.counters()
    setpoints_in = sum(c["setpoints_in"] for c in counters.values())
    rtf = (sim1 - sim0) / wall
    return {
        "vehicles": count,
        "wall_s": round(wall, 3),
        "realtime_factor": round(rtf, 4),
        "overrun_steps": overrun1 - overrun0,
        "physics_steps": steps1 - steps0,
        "physics_dt_s": physics_dt_s,
        "step_lateness_median_ms": round(stats.lateness_median_ms, 3),
        "step_lateness_p99_ms": round(stats.lateness_p99_ms, 3),
        "cpu_fraction": round(cpu / wall, 4),
        "cpu_per_vehicle_fraction": round(cpu / wall / count, 5),
        # The intrinsic cost, independent of how much CPU the machine gave us: core-seconds per
        # simulated second. Below 1.0, one core can run these K vehicles in real time.
        "cpu_s_per_sim_s": round(cpu / max(1e-9, sim1 - sim0), 4),
        "projected_vehicles_per_core": int(count / max(1e-9, cpu / max(1e-9, sim1 - sim0))),
        "client_received_datagrams_per_s": round(received / (warmup_s + seconds), 1),
        "setpoints_received_total": setpoints_in,
        "real_time": rtf >= 0.99 and overrun1 == overrun0,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--counts", type=int, nargs="+", default=[10, 25, 50, 75, 100])
    p.add_argument("--seconds", type=float, default=8.0)
    p.add_argument("--warmup-s", type=float, default=2.0)
    p.add_argument("--setpoint-hz", type=float, default=20.0, help="velocity setpoints per vehicle from the client")
    p.add_argument("--physics-dt-s", type=float, default=0.005)
    p.add_argument("--client", help=argparse.SUPPRESS)
    p.add_argument("--client-out", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.client:
        _client_main(json.loads(args.client), args.seconds, args.setpoint_hz, args.client_out)
        return
    results = []
    for count in args.counts:
        results.append(asyncio.run(_measure(count, args.seconds, args.warmup_s, args.setpoint_hz, args.physics_dt_s)))
        print(json.dumps(results[-1]), file=sys.stderr)
    served = [r["vehicles"] for r in results if r["real_time"]]
    projected = min(r["projected_vehicles_per_core"] for r in results if r["vehicles"] >= min(50, max(args.counts)))
    load1, load5, _ = os.getloadavg()
    print(json.dumps({
        "bench": "sitl_mock",
        "max_vehicles_real_time": max(served) if served else 0,
        "floor_vehicles": 50,
        "floor_met": any(v >= 50 for v in served),
        # From CPU cost per simulated second at the largest counts (linear in K): what one
        # uncontended core would carry. Quoted next to the measured real-time verdict, not instead.
        "projected_vehicles_per_core": projected,
        "machine": {"cpus": os.cpu_count(), "loadavg_1m": round(load1, 2), "loadavg_5m": round(load5, 2),
                    "note": "shared machine: figures are pessimistic when the load average is high"},
        "max_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "results": results,
    }, indent=1))


if __name__ == "__main__":
    main()
