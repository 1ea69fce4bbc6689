"""A rogue host on the swarm's air: listen, then fuzz, flood, spoof or replay (the thin sender).

    python -m agent.sim.rogue --swarm demo --ids 1,2,3 --mode fuzz --listen-s 5 --count 10000 \
        --rate-hz 1000 --address 10.0.2.66 --report rogue.json

Run inside a host of its own on the air (the network lab's rogue namespace, `rogue:` events of a
scenario: agent.sim.netlab_scenario): no keys, no certificates. It joins the swarm's Zenoh mesh
as an uninvited peer (multicast scouting on `--iface`; peer and radio deployments) and the
multicast state group as a plain UDP socket, records what it hears for `--listen-s`, then sends
(agent.sim.rogue_mutator makes every payload; this module only moves bytes and counts):

* `listen`: nothing more (the report says what was heard where);
* `fuzz`: `--count` mutations at `--rate-hz` on every target's state and health key, both
  command keys, gets on the seen queryable and the group;
* `flood`: `--rate-hz` on each of: the first target's state key, cmd/reference, cmd/mission and
  the group (its recorded bytes, as they are);
* `spoof`: well-formed states claiming the first target's id (seq jumped, every other one a new
  boot id), `--ahead-m` ahead of drone `--ahead-of`, on its state key and the group;
* `replay`: the recorded bytes, in the order heard, where they were heard.

It stops after `--count` shots or `--duration-s`, or on SIGTERM/SIGINT, and writes its report
(JSON: what it heard, what it sent per destination and mutation, the reasons a receiver must
give, the achieved rate, send errors) to `--report` and stdout. Zenoh puts go with the default
congestion control (dropped by Zenoh when a link is full): `sent` counts the calls.
"""

from __future__ import annotations

import argparse
import errno
import json
import os
import random
import signal
import socket
import struct
import sys
import threading
import time
from collections import Counter, defaultdict, deque
from pathlib import Path
from typing import Any, Callable

from agent.sim import rogue_mutator as rm

MODES = ("listen", "fuzz", "flood", "spoof", "replay")
DEFAULT_GROUP = "224.0.0.225:7449"
#: Recorded payloads kept per destination (the newest).
KEEP_PER_DEST = 500
#: At most this many shots between two looks at the clock and the stop request.
BURST = 200
_IP_MULTICAST_ALL = getattr(socket, "IP_MULTICAST_ALL", 49)
_IP_MTU_DISCOVER = getattr(socket, "IP_MTU_DISCOVER", 10)
_IP_PMTUDISC_DONT = getattr(socket, "IP_PMTUDISC_DONT", 0)


class Recorder:
    """What the rogue hears: per destination the newest payloads, in arrival order overall."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.by_dest: dict[str, deque[bytes]] = defaultdict(lambda: deque(maxlen=KEEP_PER_DEST))
        self.order: deque[rm.Sample] = deque(maxlen=KEEP_PER_DEST * 8)
        self.heard: Counter[str] = Counter()
        self.recording = True
        self.latest: dict[int, bytes] = {}  # newest state bytes per sender id (kept for spoof)

    def add(self, dest: str, payload: bytes) -> None:
        with self.lock:
            self.heard[dest] += 1
            if len(payload) >= 6 and payload[3] == 1 and payload[:2] == b"SW":
                self.latest[payload[4] | payload[5] << 8] = payload
            if self.recording:
                self.by_dest[dest].append(payload)
                self.order.append(rm.Sample(dest, payload))

    def corpus(self) -> list[rm.Sample]:
        with self.lock:
            return list(self.order)


class Group:
    """The multicast state group as a plain UDP socket on one interface (no loop of our own
    sends back to us; fragments allowed: a rogue does not care for the radio)."""

    def __init__(self, group: str, port: int, iface: str, on_datagram: Callable[[bytes], None]) -> None:
        self.dest = (group, port)
        ifindex = socket.if_nametoindex(iface)
        mreqn = struct.pack("=4s4si", socket.inet_aton(group), bytes(4), ifindex)
        self.rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.rx.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.rx.bind((group, port))
        self.rx.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreqn)
        self.rx.setsockopt(socket.IPPROTO_IP, _IP_MULTICAST_ALL, 0)
        self.rx.settimeout(0.2)
        self.tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, mreqn)
        self.tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
        self.tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 0)
        self.tx.setsockopt(socket.IPPROTO_IP, _IP_MTU_DISCOVER, _IP_PMTUDISC_DONT)
        self.errors: Counter[str] = Counter()
        self._stop = threading.Event()
        self._on = on_datagram
        self._thread = threading.Thread(target=self._loop, name="rogue-group", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.rx.recv(65536)
            except socket.timeout:
                continue
            except OSError:
                if self._stop.is_set():
                    return
                continue
            self._on(data)

    def send(self, payload: bytes) -> bool:
        try:
            self.tx.sendto(payload, self.dest)
            return True
        except OSError as e:
            self.errors[errno.errorcode.get(e.errno or 0, str(e.errno))] += 1
            return False

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.rx.close()
        self.tx.close()


def zenoh_config(address: str, iface: str) -> Any:
    import zenoh

    c = zenoh.Config()
    for k, v in (("mode", "peer"), ("listen/endpoints", [f"tcp/{address}:7447"] if address else []),
                 ("connect/endpoints", []), ("scouting/multicast/enabled", True),
                 ("scouting/multicast/interface", iface),
                 ("scouting/multicast/autoconnect", {"peer": ["router", "peer"]}),
                 ("scouting/gossip/enabled", True)):
        c.insert_json5(k, json.dumps(v))
    return c


class Rogue:
    def __init__(self, a: argparse.Namespace) -> None:
        self.a = a
        self.ids = tuple(a.ids)
        self.prefix = f"swarm/{a.swarm}/"
        self.rec = Recorder()
        self.stop = threading.Event()
        self.sent: Counter[str] = Counter()
        self.sent_by_kind: Counter[str] = Counter()
        self.expect: dict[str, Counter[str]] = defaultdict(Counter)
        self.frame: Counter[str] = Counter()
        self.put_errors: Counter[str] = Counter()
        self.seen_replies = 0
        self._reply_lock = threading.Lock()
        self.session: Any = None
        self.group: Group | None = None
        self.pubs: dict[str, Any] = {}
        self.sub: Any = None
        self.times: dict[str, float] = {"started_s": time.monotonic()}

    # --- I/O ------------------------------------------------------------------------------------
    def open(self) -> None:
        if not self.a.no_zenoh:
            import zenoh

            self.session = zenoh.open(zenoh_config(self.a.address, self.a.iface))
            self.sub = self.session.declare_subscriber(self.prefix + "**", self._on_sample)
        if self.a.group:
            g, _, p = self.a.group.rpartition(":")
            self.group = Group(g, int(p), self.a.iface, lambda d: self.rec.add(rm.DEST_GROUP, d))

    def _zenoh_peers(self) -> int | None:
        if self.session is None:
            return None
        try:
            return len(list(self.session.info.peers_zid()))
        except Exception:  # noqa: BLE001 - a closed session: not known
            return None

    def _on_sample(self, sample: Any) -> None:
        key = str(sample.key_expr)
        if key.startswith(self.prefix):
            self.rec.add(key[len(self.prefix):], sample.payload.to_bytes())

    def _on_reply(self, reply: Any) -> None:
        with self._reply_lock:
            self.seen_replies += 1

    def send(self, dest: str, payload: bytes, rng: random.Random | None = None) -> None:
        if dest == rm.DEST_GROUP:
            if self.group is None:
                return
            ok = self.group.send(payload)
        elif self.session is None:
            return
        elif dest == rm.DEST_SEEN:
            params = rm.seen_parameters(rng or random.Random(0), self.ids)
            try:
                self.session.get(f"{self.prefix}agent/*/seen/*" + (f"?{params}" if params else ""), self._on_reply,
                                 payload=payload, timeout=0.5)
                ok = True
            except Exception as e:  # noqa: BLE001 - counted, the rogue goes on
                self.put_errors[type(e).__name__] += 1
                ok = False
        else:
            pub = self.pubs.get(dest)
            try:
                if pub is None:
                    pub = self.pubs[dest] = self.session.declare_publisher(self.prefix + dest)
                pub.put(payload)
                ok = True
            except Exception as e:  # noqa: BLE001
                self.put_errors[type(e).__name__] += 1
                ok = False
        if ok:
            self.sent[dest] += 1

    def close(self) -> None:
        for p in self.pubs.values():
            try:
                p.undeclare()
            except Exception:  # noqa: BLE001
                pass
        if self.session is not None:
            try:
                self.session.close()
            except Exception:  # noqa: BLE001
                pass
        if self.group is not None:
            self.group.close()

    # --- the run --------------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        self.open()
        self.stop.wait(self.a.listen_s)
        corpus = self.rec.corpus()
        self.rec.recording = self.a.mode == "listen"
        self.times["attack_start_s"] = time.monotonic()
        tagged = rm.commands_tagged(corpus)
        if self.a.mode == "listen":
            self.stop.wait(max(0.0, self.a.duration_s))
        elif self.a.mode == "fuzz":
            targets = self.a.targets or self.ids
            fz = rm.Fuzzer(corpus, rm.fuzz_dests(targets, self.group is not None), self.ids, self.a.seed,
                           commands_tagged=bool(tagged))
            self._paced(self.a.rate_hz, self.a.count, lambda: self._fuzz_one(fz))
        elif self.a.mode == "flood":
            self._flood(corpus)
        elif self.a.mode == "spoof":
            self._spoof(corpus)
        elif self.a.mode == "replay":
            order = rm.replay_order(corpus, self.a.count)
            it = iter(order)

            def one() -> bool:
                s = next(it, None)
                if s is None:
                    return False
                self.send(s.dest, s.payload)
                self.sent_by_kind["replay"] += 1
                return True

            self._paced(self.a.rate_hz, len(order), one)
        self.times["attack_end_s"] = time.monotonic()
        self.stop.wait(0.5)  # the last replies to gets
        report = self.report(corpus, tagged)
        self.close()
        return report

    def _paced(self, rate_hz: float, count: int | None, one: Callable[[], bool]) -> None:
        """Send at `rate_hz` (a rogue that falls behind sends what is due in bursts of at most
        BURST, checking the clock and the stop between bursts) until `count` or `--duration-s`."""
        start = time.monotonic()
        end = start + self.a.duration_s if self.a.duration_s > 0 else None
        done = 0
        while not self.stop.is_set():
            now = time.monotonic()
            if end is not None and now >= end:
                break
            n = min(BURST, rm.due_count(now - start, rate_hz, done, count))
            if n == 0:
                if count is not None and done >= count:
                    break
                time.sleep(min(0.002, 1.0 / rate_hz))
                continue
            for _ in range(n):
                if not one():
                    return
                done += 1

    def _fuzz_one(self, fz: rm.Fuzzer) -> bool:
        shot = fz.next_shot()
        self.send(shot.dest, shot.payload, fz.rng)
        self.sent_by_kind[shot.kind] += 1
        self.expect[shot.dest][shot.expect or "any"] += 1
        if shot.frame:
            self.frame[shot.dest] += 1
        return True

    def _flood(self, corpus: list[rm.Sample]) -> None:
        victim = (self.a.targets or self.ids)[0]
        state = self.rec.latest.get(victim) or rm.template_payloads(self.ids, victim)[rm.MsgType.STATE]
        cmds = {d: next((s.payload for s in reversed(corpus) if s.dest == d), None)
                for d in (rm.DEST_REFERENCE, rm.DEST_MISSION)}
        t = rm.template_payloads(self.ids)
        streams = [(rm.DEST_STATE.format(id=victim), state),
                   (rm.DEST_REFERENCE, cmds[rm.DEST_REFERENCE] or t[rm.MsgType.REFERENCE]),
                   (rm.DEST_MISSION, cmds[rm.DEST_MISSION] or t[rm.MsgType.MISSION_CMD])]
        if self.group is not None:
            streams.append((rm.DEST_GROUP, state))
        k = 0

        def one() -> bool:
            nonlocal k
            dest, payload = streams[k % len(streams)]
            k += 1
            self.send(dest, payload)
            self.sent_by_kind["flood"] += 1
            return True

        self._paced(self.a.rate_hz * len(streams), self.a.count, one)

    def _spoof(self, corpus: list[rm.Sample]) -> None:
        victim_id = (self.a.targets or self.ids)[0]
        ahead_id = self.a.ahead_of if self.a.ahead_of is not None else next(i for i in self.ids if i != victim_id)
        states = rm.latest_states(corpus, self.ids)
        victim = states.get(victim_id)
        if victim is None or ahead_id not in states:
            self.put_errors[f"no state heard from drone {victim_id if victim is None else ahead_id}"] += 1
            return
        import agent.wire as wire

        n = 0
        dests = [rm.DEST_STATE.format(id=victim_id)] + ([rm.DEST_GROUP] if self.group is not None else [])

        def one() -> bool:
            nonlocal n
            with self.rec.lock:
                raw = self.rec.latest.get(ahead_id)
            try:
                ahead = rm.decode_heard(raw, self.ids) if raw is not None else states[ahead_id]
            except wire.WireError:
                ahead = states[ahead_id]
            payload = rm.forge_state(victim, ahead, n, ahead_m=self.a.ahead_m)  # type: ignore[arg-type]
            n += 1
            for d in dests:
                self.send(d, payload)
            self.sent_by_kind["spoof"] += 1
            return True

        self._paced(self.a.rate_hz, self.a.count, one)

    def report(self, corpus: list[rm.Sample], tagged: bool | None) -> dict[str, Any]:
        t0, t1 = self.times.get("attack_start_s"), self.times.get("attack_end_s")
        secs = (t1 - t0) if t0 is not None and t1 is not None else None
        total = sum(self.sent.values())
        by_class: dict[str, dict[str, int]] = {}
        for dest, c in self.expect.items():
            row: Counter[str] = Counter()
            for reason, n in c.items():
                row["any" if reason == "any" else rm.reason_class(reason)] += n
            by_class[dest] = dict(row)
        return {
            "mode": self.a.mode,
            "swarm": self.a.swarm,
            "address": self.a.address,
            "pid": os.getpid(),
            "targets": list(self.a.targets or self.ids),
            "ahead_of": self.a.ahead_of,
            "seed": self.a.seed,
            "rate_hz_asked": self.a.rate_hz,
            "count_asked": self.a.count,
            "listen_s": self.a.listen_s,
            "heard": dict(self.rec.heard),
            # the drones' Zenoh sessions this rogue's was admitted to (none behind mutual TLS)
            "zenoh_peers": self._zenoh_peers(),
            "recorded": len(corpus),
            "commands_tagged": tagged,
            "sent": dict(self.sent),
            "sent_total": total,
            "sent_by_kind": dict(self.sent_by_kind),
            "expected_reasons": {d: dict(c) for d, c in self.expect.items()},
            "expected_classes": by_class,
            "frame_refused": dict(self.frame),
            "seen_replies": self.seen_replies,
            "send_errors": {**(dict(self.group.errors) if self.group else {}), **dict(self.put_errors)},
            "attack_s": secs,
            "achieved_rate_hz": total / secs if secs else None,
            "started_s": self.times["started_s"],
            "attack_start_s": t0,
            "attack_end_s": t1,
        }


def _ids(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="rogue", description=__doc__.splitlines()[0])
    p.add_argument("--mode", choices=MODES, required=True)
    p.add_argument("--swarm", required=True, help="the swarm's name (its keys are swarm/<name>/...)")
    p.add_argument("--ids", type=_ids, required=True, help="the swarm's drone ids, e.g. 1,2,3")
    p.add_argument("--targets", type=_ids, default=None, help="drones whose keys are attacked (default: all)")
    p.add_argument("--ahead-of", type=int, default=None, help="spoof: the drone the phantom is placed ahead of")
    p.add_argument("--ahead-m", type=float, default=2.0)
    p.add_argument("--listen-s", type=float, default=5.0)
    p.add_argument("--duration-s", type=float, default=0.0, help="stop the attack after this long (0: no limit)")
    p.add_argument("--count", type=int, default=None, help="stop after this many shots")
    p.add_argument("--rate-hz", type=float, default=1000.0)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--address", default="", help="the address the Zenoh peer listens on (tcp/ADDR:7447)")
    p.add_argument("--iface", default="eth0")
    p.add_argument("--group", default=DEFAULT_GROUP, help="the multicast state group, '' for none")
    p.add_argument("--no-zenoh", action="store_true", help="the group only")
    p.add_argument("--report", type=Path, default=None)
    a = p.parse_args(argv)
    if a.rate_hz <= 0:
        p.error("--rate-hz must be > 0")
    if a.mode != "listen" and a.count is None and a.duration_s <= 0:
        p.error("an attack needs --count or --duration-s")
    return a


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    rogue = Rogue(a)
    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, lambda *_: rogue.stop.set())
    report = rogue.run()
    text = json.dumps(report, default=str)
    if a.report is not None:
        tmp = a.report.with_suffix(".tmp")
        tmp.write_text(text + "\n")
        os.replace(tmp, a.report)
    print(text, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
