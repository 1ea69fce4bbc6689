"""One lab host for the multicast channel tests: a MulticastChannel driven by JSON lines on stdin.

Run inside a test-made network namespace only (`nsenter --net=/run/netns/hN python
tests/net/mcast_host.py ...`): it refuses to start in the namespace named by --root-netns-ino, so
nothing is ever sent on the root namespace's interfaces. Each payload is (host id u16, seq u32)
padded to `size` bytes.

Requests -> replies (one JSON object a line):
    {"op": "send", "n": N, "size": S, "rate_hz": R}
        -> {"ok": k, "failed": N - k, "seqs": [first, last], "elapsed_s": t} (rate 0: at once)
    {"op": "received"}  -> {"received": [[host, seq], ...]} (and forgets them)
    {"op": "counters"}  -> the channel's counters, send_errors and recv_errors as dicts
    {"op": "tx"}        -> {"tx_bytes": b, "tx_packets": p} of eth0 in this namespace (/proc/net/dev)
    {"op": "quit"}      -> {"closed": true}; the process exits
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import struct
import sys
import threading
import time

from agent.mcast_channel import MulticastChannel

_ID = struct.Struct("<HI")


def _eth0_tx() -> dict[str, int]:
    """eth0's tx_bytes/tx_packets (Ethernet frames) from /proc/net/dev, which follows this process's
    network namespace (/sys/class/net does so only where sysfs was mounted for it)."""
    with open("/proc/net/dev") as f:
        for line in f:
            name, _, rest = line.partition(":")
            if name.strip() == "eth0":
                v = [int(x) for x in rest.split()]
                return {"tx_bytes": v[8], "tx_packets": v[9]}
    return {"error": "no eth0"}  # type: ignore[dict-item]


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--host-id", type=int, required=True)
    ap.add_argument("--group", default="224.0.0.225")
    ap.add_argument("--port", type=int, default=7449)
    ap.add_argument("--iface", default="eth0")
    ap.add_argument("--loop", action="store_true")
    ap.add_argument("--max-datagram", type=int, default=1400)
    ap.add_argument("--root-netns-ino", type=int, required=True)
    args = ap.parse_args()
    if os.stat("/proc/self/ns/net").st_ino == args.root_netns_ino:
        print(json.dumps({"error": "refusing to run in the root network namespace"}), flush=True)
        return 2
    got: list[list[int]] = []
    lock = threading.Lock()

    def on_datagram(payload: bytes, receipt_s: float) -> None:
        host, seq = _ID.unpack_from(payload)
        with lock:
            got.append([host, seq])

    ch = MulticastChannel(args.group, args.port, args.iface, loop=args.loop, on_datagram=on_datagram,
                          clock=time.monotonic, max_datagram=args.max_datagram)
    print(json.dumps({"ready": True}), flush=True)
    seq = 0
    for line in sys.stdin:
        req = json.loads(line)
        op = req["op"]
        if op == "send":
            n, size, rate = int(req["n"]), int(req["size"]), float(req.get("rate_hz", 0.0))
            ok, t0, first = 0, time.monotonic(), seq + 1
            for k in range(n):
                if rate > 0:
                    delay = t0 + k / rate - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                seq += 1
                payload = _ID.pack(args.host_id, seq).ljust(size, b"\0")
                ok += ch.send(payload)
            reply = {"ok": ok, "failed": n - ok, "seqs": [first, seq], "elapsed_s": time.monotonic() - t0}
        elif op == "received":
            with lock:
                reply = {"received": list(got)}
                got.clear()
        elif op == "counters":
            reply = dataclasses.asdict(ch.counters())
        elif op == "tx":
            reply = _eth0_tx()
        elif op == "quit":
            ch.close()
            print(json.dumps({"closed": True, "thread_alive": ch._thread.is_alive()}), flush=True)
            return 0
        else:
            reply = {"error": f"unknown op {op!r}"}
        print(json.dumps(reply), flush=True)
    ch.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
