"""Swarm bus benchmark: what a drone's bus costs it, and what it puts on the bus; one JSON object.

* ``codec``: wire encode / decode of a StateMsg with the MPC's 20-step plan (its size on the bus).
* ``tick``: CPU microseconds per tick on the loop's side with k neighbours (4: the demo, 10),
  one new state from each per tick (a tick rate equal to the publish rate) and none (a faster
  tick), and each piece of that work timed alone (Zenoh's ring, payload copy, frame check,
  decode, replay guard, clock offset, the views). Real Zenoh samples, captured from a session.
* ``cpu``: the receiving process's CPU (all its threads, Zenoh's included) as a share of one
  core, with k publishers at 50 Hz in another process over loopback TCP, a 100 Hz tick: the
  bus (`SwarmBus`, snapshot every tick) against Zenoh alone (a subscriber per publisher whose
  Python callback only counts: what zenoh-python itself costs), and a session with no
  subscriber. Also the payload bytes per second per kind the bus counted (`SwarmBus.traffic`)
  and the ages of the states it took, on arrival (one host: the raw age is the true age).

Runs against whatever `agent` is importable, so the bus before a change is measured the same
way (`PYTHONPATH=/path/to/old/checkout`): a bus whose states arrive through a Python callback
(`_state_callback`) is timed per message through it, then its snapshot.

    .venv/bin/python bench/swarm_bus.py [--neighbours 4,10] [--seconds 10] [--skip-cpu]

CPU figures on the shared 2-core development machine are noisy: run it paired with a baseline
and report the load (printed).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

# `agent` as installed in the venv (editable: this checkout), or from PYTHONPATH (another one)
from agent import wire
from agent.swarm_bus import SwarmBus
from agent.wire import ControlMode, StateMsg, WirePhase
from agent.zenoh_config import build_zenoh_config, free_tcp_port, loopback_section

SWARM = "bench"
PUBLISH_HZ = 50.0
TICK_HZ = 100.0


def _plan() -> np.ndarray:
    """An MPC-like 20-step plan of 0.05 s (a curve at ~2 m/s)."""
    t = 0.05 * np.arange(1, 21)
    return np.column_stack((1.0 + 2.0 * t, 2.0 + 0.5 * t * t, -5.0 + 0.1 * t))


def _state(stamp_s: float, x: float = 1.0) -> StateMsg:
    return StateMsg(0, 0, stamp_s, (x, 2.0, -5.0), (2.0, 0.1, 0.0), 0.05, _plan() + (x - 1.0, 0.0, 0.0),
                    WirePhase.FLY, ControlMode.MPC, 3)


def _cpu_us(fn: Callable[[], object], n: int, repeat: int = 5) -> dict[str, float]:
    """CPU microseconds per call (this thread's process time): min and median of `repeat` runs."""
    runs = []
    for _ in range(repeat):
        c = time.process_time()
        for _ in range(n):
            fn()
        runs.append((time.process_time() - c) / n * 1e6)
    runs.sort()
    return {"min": round(runs[0], 2), "median": round(runs[len(runs) // 2], 2)}


def bench_codec(n: int = 5000) -> dict[str, Any]:
    msg = _state(1.0)
    payload = wire.encode(msg, sender_id=1, boot_id=7, seq=5)
    ids = frozenset(range(1, 12))
    return {"wire_version": wire.WIRE_VERSION, "state_bytes": len(payload),
            "encode_us": _cpu_us(lambda: wire.encode(msg, sender_id=1, boot_id=7, seq=5), n),
            "decode_us": _cpu_us(lambda: wire.decode(1, payload, ids), n)}


class _Ring:
    """Replays captured Zenoh samples into the bus as its RingChannel would hand them out."""

    def __init__(self) -> None:
        self.queue: list[Any] = []

    def try_recv(self) -> Any:
        return self.queue.pop(0) if self.queue else None


def _capture(k: int, per_sender: int) -> dict[int, list[Any]]:
    """Real zenoh Samples of k senders' states (distinct sequence numbers), captured over loopback."""
    import zenoh

    ids = tuple(range(1, k + 2))
    rx_port = free_tcp_port()
    rx = zenoh.open(build_zenoh_config(loopback_section(rx_port)))
    got: dict[int, list[Any]] = {i: [] for i in ids[1:]}
    subs = [rx.declare_subscriber(f"swarm/{SWARM}/agent/{i}/state", got[i].append) for i in ids[1:]]
    tx = [SwarmBus(loopback_section(free_tcp_port(), [rx_port]), SWARM, i, ids, time.monotonic) for i in ids[1:]]
    try:
        deadline = time.monotonic() + 10.0
        while not all(p._state_pub.matching_status.matching for p in tx) and time.monotonic() < deadline:
            time.sleep(0.01)
        for n in range(per_sender):
            for b in tx:
                b.publish_state(_state(time.monotonic(), float(b.own_id)))
            if n % 20 == 0:
                time.sleep(0.005)
        deadline = time.monotonic() + 10.0
        while min(len(v) for v in got.values()) < per_sender and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        for b in tx:
            b.close()
        for s in subs:
            s.undeclare()
        rx.close()
    return got


def bench_tick(k: int, ticks: int = 1500) -> dict[str, Any]:
    """CPU per tick on the loop's side, k neighbours, one new state each per tick (each sample
    taken once: a replayed one would be refused, a cheaper path)."""
    samples = _capture(k, 2 * ticks + 10)
    ticks = min(ticks, (min(len(v) for v in samples.values()) - 10) // 2)  # what came through (DROP under load)
    ids = tuple(range(1, k + 2))
    bus = SwarmBus(loopback_section(free_tcp_port()), SWARM, 1, ids, time.monotonic)
    try:
        bus.subscribe_neighbours(ids[1:])
        callback_path = hasattr(bus, "_state_callback")  # the bus before its states went through rings
        if callback_path:
            feed = {i: bus._state_callback(i) for i in ids[1:]}
        else:
            rings = {i: _Ring() for i in ids[1:]}
            with bus._subs_lock:
                for i, sub in list(bus._subs.items()):
                    sub.undeclare()
                    bus._subs[i] = rings[i]
                bus._sub_list = tuple(sorted(bus._subs.items()))
        cursor = [0]

        def tick_with_new() -> None:
            n = cursor[0]
            cursor[0] += 1
            for i in ids[1:]:
                if callback_path:
                    feed[i](samples[i][n])
                else:
                    rings[i].queue.append(samples[i][n])
            bus.snapshot()

        runs = []
        for _ in range(3):
            c = time.process_time()
            for _ in range(ticks // 3):
                tick_with_new()
            runs.append((time.process_time() - c) / (ticks // 3) * 1e6)
        out: dict[str, Any] = {
            "neighbours": k,
            "path": "callback per message + snapshot" if callback_path else "snapshot takes from the rings",
            "tick_with_new_states_us": round(min(runs), 2),
            "tick_without_new_states_us": _cpu_us(bus.snapshot, 3000),
            "dropped": bus.dropped(),
        }
        if not callback_path:
            out["pieces_us"] = _pieces({i: v[cursor[0]:] for i, v in samples.items()}, ids)
        return out
    finally:
        if not callback_path:
            with bus._subs_lock:
                bus._subs.clear()
        bus.close()


def _pieces(samples: dict[int, list[Any]], ids: tuple[int, ...]) -> dict[str, Any]:
    """Each piece of taking one new state, alone (per state, CPU us; samples not taken before)."""
    from agent.clock_offset import ClockOffsets

    first = samples[ids[1]]
    payloads = [s.payload.to_bytes() for s in first]
    allowed = frozenset(ids)
    n = len(payloads)
    it = iter(range(10**9))
    ring = _Ring()
    offs = ClockOffsets()
    rx = wire.Receiver()
    fresh = SwarmBus(loopback_section(free_tcp_port()), SWARM, 1, ids, time.monotonic)
    fresh.subscribe_neighbours([ids[1]])
    with fresh._subs_lock:
        fresh._subs[ids[1]].undeclare()
        fresh._subs[ids[1]] = ring
        fresh._sub_list = tuple(sorted(fresh._subs.items()))
    order = iter(first)

    def guard() -> None:
        rx._guard.admit((ids[1], wire.MsgType.STATE), 7, next(it))

    def take_one() -> None:
        ring.queue.append(next(order))
        fresh._take([(ids[1], ring)])

    whole = _cpu_us(take_one, n // 5)
    with fresh._subs_lock:
        fresh._subs.clear()
    fresh.close()
    return {
        "ring_try_recv_empty": _cpu_us(ring.try_recv, n)["min"],
        "payload_to_bytes": _cpu_us(lambda: first[next(it) % n].payload.to_bytes(), n)["min"],
        "check_frame": _cpu_us(lambda: wire.check_frame(ids[1], payloads[next(it) % n], allowed,
                                                        wire.MsgType.STATE), n)["min"],
        "decode": _cpu_us(lambda: wire.decode(ids[1], payloads[next(it) % n], allowed), n)["min"],
        # the plan knots are made when first read (a decoded state's plan_pos_ned_m): what the MPC pays
        "decode_and_plan": _cpu_us(lambda: wire.decode(ids[1], payloads[next(it) % n], allowed).plan_pos_ned_m,
                                   n)["min"],
        "replay_guard": _cpu_us(guard, n)["min"],
        "clock_offset": _cpu_us(lambda: offs.observe(ids[1], 7, float(next(it)), next(it) + 0.01), n)["min"],
        "clock_call": _cpu_us(time.monotonic, n)["min"],
        "take_one_state_whole": whole["min"],
    }


# ----------------------------------------------------------------------------- CPU of a receiving process


def _publishers_main(ports: list[int], connect: int, seconds: float) -> None:
    """Another process: len(ports) drones publishing state + plan at 50 Hz."""
    try:
        os.nice(-5)  # ahead of the shared machine's other jobs, like the receiver (see main)
    except OSError:
        pass
    ids = tuple(range(1, len(ports) + 2))
    buses: list[SwarmBus] = []
    try:
        for p, i in zip(ports, ids[1:]):
            buses.append(SwarmBus(loopback_section(p, [connect]), SWARM, i, ids, time.monotonic))
        t_next, end = time.monotonic(), time.monotonic() + seconds
        while t_next < end:
            for b in buses:
                b.publish_state(_state(time.monotonic(), float(b.own_id)))
            t_next += 1.0 / PUBLISH_HZ
            time.sleep(max(0.0, t_next - time.monotonic()))
    finally:
        for b in buses:
            b.close()
        sys.stdout.flush()
        os._exit(0)  # never held up at exit by a thread of a session that failed to open


def _process_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _cpu_case(variant: str, k: int, seconds: float, warmup_s: float = 3.0) -> dict[str, Any]:
    import zenoh

    ports: list[int] = []
    while len(ports) < k + 1:  # distinct: a port free a moment ago may be handed out twice
        port = free_tcp_port()
        if port not in ports:
            ports.append(port)
    own, ports = ports[0], ports[1:]
    ids = tuple(range(1, k + 2))
    proc = subprocess.Popen([sys.executable, __file__, "--publishers-only", ",".join(map(str, ports)), str(own),
                             str(seconds + warmup_s + 5.0)], start_new_session=True)
    count = [0]
    bus = session = None
    try:
        if variant == "bus":
            bus = SwarmBus(loopback_section(own), SWARM, 1, ids, time.monotonic)
            bus.subscribe_neighbours(ids[1:])
        else:
            session = zenoh.open(build_zenoh_config(loopback_section(own)))
            if variant == "zenoh-callback":
                def counting(_sample: Any) -> None:
                    count[0] += 1
                for i in ids[1:]:
                    session.declare_subscriber(f"swarm/{SWARM}/agent/{i}/state", counting)
        time.sleep(warmup_s)
        t0, c0 = time.monotonic(), _process_cpu_s()
        rx0 = bus.received()[0] if bus is not None else count[0]
        t_next, end = t0, t0 + seconds
        loop_cpu_s = 0.0
        while t_next < end:
            if bus is not None:
                c = time.thread_time()
                bus.snapshot()
                loop_cpu_s += time.thread_time() - c
            t_next += 1.0 / TICK_HZ
            time.sleep(max(0.0, t_next - time.monotonic()))
        t1, c1 = time.monotonic(), _process_cpu_s()
        rx1 = bus.received()[0] if bus is not None else count[0]
        out: dict[str, Any] = {"variant": variant, "neighbours": k,
                               "cpu_share_of_core_pct": round((c1 - c0) / (t1 - t0) * 100.0, 2),
                               "states_per_s": round((rx1 - rx0) / (t1 - t0), 1),
                               "snapshot_cpu_share_pct": round(loop_cpu_s / (t1 - t0) * 100.0, 2)}
        if bus is not None and hasattr(bus, "traffic"):
            t = bus.traffic()
            out["rx_bytes_per_s"] = {kind: round(v["bytes"] / t["window_s"], 1) for kind, v in t["rx"].items()}
            out["arrival_age_ms"] = t["arrival_age_ms"]
        return out
    finally:
        if bus is not None:
            bus.close()
        if session is not None:
            session.close()
        proc.wait(seconds + warmup_s + 30.0)


def bench_sender(seconds: float = 3.0) -> dict[str, Any]:
    """What one drone's bus puts on the bus per kind at 50 Hz states and 1 Hz health (payload bytes/s)."""
    bus = SwarmBus(loopback_section(free_tcp_port()), SWARM, 1, (1, 2), time.monotonic)
    try:
        t_next = time.monotonic()
        for n in range(int(seconds * PUBLISH_HZ)):
            bus.publish_state(_state(time.monotonic()))
            if n % int(PUBLISH_HZ) == 0:
                bus.publish_health(wire.HealthMsg(0, 0, time.monotonic(), tick_rate_hz=100.0))
            t_next += 1.0 / PUBLISH_HZ
            time.sleep(max(0.0, t_next - time.monotonic()))
        if not hasattr(bus, "traffic"):
            return {}
        t = bus.traffic()
        return {kind: {"messages_per_s": round(v["messages"] / t["window_s"], 2),
                       "payload_bytes_per_s": round(v["bytes"] / t["window_s"], 1),
                       "payload_kbit_s": round(v["bytes"] * 8e-3 / t["window_s"], 2)}
                for kind, v in t["tx"].items()}
    finally:
        bus.close()


def main() -> None:
    if len(sys.argv) == 5 and sys.argv[1] == "--publishers-only":
        _publishers_main([int(p) for p in sys.argv[2].split(",")], int(sys.argv[3]), float(sys.argv[4]))
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--neighbours", default="4,10")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--skip-cpu", action="store_true")
    args = ap.parse_args()
    ks = [int(k) for k in args.neighbours.split(",")]
    out: dict[str, Any] = {"bench": "swarm_bus", "date": time.strftime("%Y-%m-%d %H:%M:%S"),
                           "agent": str(Path(wire.__file__).resolve().parents[1]),
                           "codec": bench_codec(), "tick": [bench_tick(k) for k in ks],
                           "sender_tx": bench_sender()}
    if not args.skip_cpu:
        out["cpu"] = [_cpu_case(v, k, args.seconds) for k in ks for v in ("zenoh-session", "zenoh-callback", "bus")]
    out["loadavg_at_end"] = [round(x, 2) for x in os.getloadavg()]
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
