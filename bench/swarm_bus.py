"""Swarm bus benchmark: wire encode/decode cost and state delivery latency over real Zenoh on loopback.

Prints one JSON object. Latency = receipt time in the subscriber's callback (after decode and
validation) minus the time just before `publish_state`, both on this process's monotonic clock,
for two sessions connected over tcp/127.0.0.1 (multicast off). Run:

    .venv/bin/python bench/swarm_bus.py [--rate-hz 100] [--seconds 5] [--neighbours 4]

Figures on the shared 2-core development machine are pessimistic (other jobs compete for the CPU).
"""

from __future__ import annotations

import argparse
import json
import threading
import time

import numpy as np

from agent import wire
from agent.swarm_bus import SwarmBus
from agent.wire import ControlMode, StateMsg, WirePhase
from agent.zenoh_config import free_tcp_port, loopback_section


def _pct(values: list[float]) -> dict[str, float]:
    if not values:
        return {"n": 0}
    a = np.asarray(values)
    return {"n": int(a.size), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max())}


def _cost_us(fn, n: int, repeat: int = 3) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    """(wall, cpu) microseconds per call, best of `repeat`: CPU time shows the cost when the
    shared machine is loaded (wall time then mostly measures waiting for a core)."""
    best_wall, best_cpu = float("inf"), float("inf")
    for _ in range(repeat):
        w, c = time.perf_counter(), time.process_time()
        for _ in range(n):
            fn()
        best_wall = min(best_wall, (time.perf_counter() - w) / n * 1e6)
        best_cpu = min(best_cpu, (time.process_time() - c) / n * 1e6)
    return best_wall, best_cpu


def bench_codec(horizon: int, n: int = 5000) -> dict[str, float]:
    msg = StateMsg(1, 1, 1.0, (1.0, 2.0, -5.0), (0.1, 0.2, 0.0), 0.05, np.zeros((horizon, 3)), WirePhase.FLY,
                   ControlMode.MPC, 3, 7)
    payload = wire.encode(msg)
    ids = frozenset(range(1, 6))
    enc_wall, enc_cpu = _cost_us(lambda: wire.encode(msg, seq=5), n)
    dec_wall, dec_cpu = _cost_us(lambda: wire.decode(1, payload, ids), n)
    return {"state_bytes": len(payload), "encode_us": enc_wall, "encode_cpu_us": enc_cpu,
            "decode_us": dec_wall, "decode_cpu_us": dec_cpu}


def bench_latency(rate_hz: float, seconds: float, neighbours: int) -> dict[str, object]:
    ids = tuple(range(1, neighbours + 2))
    ports = [free_tcp_port() for _ in ids]
    buses = [SwarmBus(loopback_section(p, ports[:1]), "bench", i, ids, time.monotonic)
             for i, p in zip(ids, ports)]
    receiver, senders = buses[0], buses[1:]
    sent_at: dict[tuple[int, int], float] = {}
    lat_ms: list[float] = []
    lock = threading.Lock()
    # Wrap the receiver's slot write to timestamp arrivals (the bus's own callback path is unchanged).
    original = receiver._state_callback

    def timed(drone_id: int):  # type: ignore[no-untyped-def]
        inner = original(drone_id)

        def cb(sample):  # type: ignore[no-untyped-def]
            inner(sample)
            now = time.monotonic()
            st = receiver._slots.get(drone_id)
            if st is not None:
                with lock:
                    t0 = sent_at.pop((drone_id, st.msg.seq), None)
                if t0 is not None:
                    lat_ms.append((now - t0) * 1e3)
        return cb

    receiver._state_callback = timed  # type: ignore[method-assign]
    try:
        deadline = time.monotonic() + 10
        while not set(ids[1:]) <= receiver.alive_ids() and time.monotonic() < deadline:
            time.sleep(0.01)
        receiver.subscribe_neighbours(ids[1:])
        time.sleep(0.5)
        msg = StateMsg(0, 0, 0.0, (1.0, 2.0, -5.0), (0.0, 0.0, 0.0), 0.05, np.zeros((20, 3)))
        period = 1.0 / rate_hz
        t_next = time.monotonic()
        end = t_next + seconds
        published = 0
        publish_us: list[float] = []
        snapshot_us: list[float] = []
        while t_next < end:
            for s in senders:
                seq = s._seq[wire.MsgType.STATE] + 1
                t0 = time.monotonic()
                with lock:
                    sent_at[(s.own_id, seq)] = t0
                s.publish_state(msg)
                publish_us.append((time.monotonic() - t0) * 1e6)
                published += 1
            t0 = time.perf_counter()
            receiver.snapshot()
            snapshot_us.append((time.perf_counter() - t0) * 1e6)
            t_next += period
            time.sleep(max(0.0, t_next - time.monotonic()))
        time.sleep(0.2)
        snap = receiver.snapshot()
        ages = [v.age_s * 1e3 for v in snap.neighbours.values()]
        return {"rate_hz": rate_hz, "senders": len(senders), "published": published, "received": len(lat_ms),
                "latency_ms": _pct(lat_ms), "publish_state_us": _pct(publish_us),
                "snapshot_us": _pct(snapshot_us), "dropped": dict(snap.dropped), "final_age_ms_max": max(ages)}
    finally:
        for b in buses:
            b.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate-hz", type=float, default=100.0)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--neighbours", type=int, default=4)
    ap.add_argument("--horizon", type=int, default=20)
    args = ap.parse_args()
    out = {"codec": bench_codec(args.horizon), "delivery": bench_latency(args.rate_hz, args.seconds, args.neighbours)}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
