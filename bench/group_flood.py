"""CPU a state-group flood costs a drone's bus: a receiver process (a SwarmBus with its state
channel on a loopback socket, subscribed to drone 1, a tick of snapshot() at 50 Hz), flooded
with 10 000 forged states of drone 1 a second from this process; its CPU from /proc, idle and
flooded. Run it with PYTHONPATH at the tree to measure (main, a branch) on a quiet machine:
    python bench/group_flood.py [rate_hz] [seconds]   ->  one JSON line
"""
import json, os, socket, subprocess, sys, time

RECEIVER = r"""
import socket, sys, time
from agent.swarm_bus import SwarmBus
from agent.mcast_channel import MulticastChannel
from agent.zenoh_config import free_tcp_port, loopback_section
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); sock.bind(("127.0.0.1", 0))
f = lambda on, clock: MulticastChannel.over_socket(sock, ("127.0.0.1", 9), on_datagram=on, clock=clock)
bus = SwarmBus(loopback_section(free_tcp_port(), []), "b", 2, (1, 2, 3), time.monotonic, channel_factory=f)
bus.subscribe_neighbours([1]); print(sock.getsockname()[1], flush=True)
while True: bus.snapshot(); time.sleep(0.02)
"""


def cpu_s(pid: int) -> float:
    f = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def window(pid: int, seconds: float, send=None) -> float:
    c0, t0 = cpu_s(pid), time.monotonic()
    while time.monotonic() - t0 < seconds:
        send() if send else time.sleep(0.01)
    return 100.0 * (cpu_s(pid) - c0) / (time.monotonic() - t0)


def main() -> None:
    rate, seconds = (float(sys.argv[1]) if len(sys.argv) > 1 else 10_000.0), (float(sys.argv[2]) if len(sys.argv) > 2 else 5.0)
    rx = subprocess.Popen([sys.executable, "-c", RECEIVER], stdout=subprocess.PIPE, text=True)
    try:
        port = int(rx.stdout.readline())
        from agent import wire as W
        forged = W.encode(W.StateMsg(1, 0, time.monotonic(), (9.0, 0.0, -5.0), (0.0, 0.0, 0.0), 0.0), sender_id=1, boot_id=0xBAD, seq=2**31)
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); tx.bind(("127.0.0.2", 0))
        sent, t0 = [0], time.monotonic()

        def send() -> None:  # paced: sent so far follows rate x elapsed
            due = int((time.monotonic() - t0) * rate)
            while sent[0] < due:
                tx.sendto(forged, ("127.0.0.1", port)); sent[0] += 1
            time.sleep(0.001)
        time.sleep(2.0)  # the receiver's start-up is not what we measure
        idle = window(rx.pid, seconds)
        t0 = time.monotonic()
        flooded = window(rx.pid, seconds, send)
        print(json.dumps({"rate_hz": rate, "sent_per_s": sent[0] / seconds, "idle_cpu_pct": round(idle, 1),
                          "flood_cpu_pct": round(flooded, 1), "rise_pct": round(flooded - idle, 1),
                          "tree": os.environ.get("PYTHONPATH", "."), "loadavg": open("/proc/loadavg").read().split()[:3]}))
    finally:
        rx.kill()


if __name__ == "__main__":
    main()
