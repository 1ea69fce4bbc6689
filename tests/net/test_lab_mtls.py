"""mTLS and the router's access control in the network lab (issue 23 item 5), with real sessions.

The lab's client mode as deployed (agent.sim.netlab_zenoh: deploy/zenoh/make-certs.sh's
certificates, gen_router_config.py's router config with access control, drone-client.json5 for
every client), the router on the ground host (agent.sim.netlab_router), every session in its own
namespace on the air. No flight:

* the rogue host (its own namespace, no certificate of the swarm) cannot open a session to the
  router: not without a certificate, not with one of another CA for a drone's name, not in plain
  TCP; as an uninvited peer with multicast scouting it puts on cmd/mission and agent/1/state for
  3 s and nothing of it reaches a subscriber of the swarm, while the coordinator's put does;
* drone 2's certificate publishes under agent/2/ (heard) but its puts under agent/1/ never
  reach a subscriber: the router's ACL denies them.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from agent.sim import netlab, netlab_zenoh

pytestmark = [pytest.mark.net]
SWARM = "demo"

#: A client or peer session from a config file, in one namespace: `open` (does the session
#: open?), `sub KEYEXPR SECONDS` (the keys heard), `pub KEY1,KEY2 SECONDS` (puts every 50 ms).
HOST = r"""
import json, sys, time, zenoh
cfg_path, op = sys.argv[1], sys.argv[2]
cfg = zenoh.Config.from_file(cfg_path)
try:
    s = zenoh.open(cfg)
except Exception as e:
    print(json.dumps({"open": False, "error": str(e)[:300]})); sys.exit(0)
out = {"open": True}
if op == "sub":
    heard = []
    s.declare_subscriber(sys.argv[3], lambda smp: heard.append(str(smp.key_expr)))
    print(json.dumps({"ready": True}), flush=True)
    time.sleep(float(sys.argv[4]))
    out["heard"] = sorted(set(heard)); out["n"] = len(heard)
elif op == "pub":
    pubs = [s.declare_publisher(k) for k in sys.argv[3].split(",")]
    end = time.monotonic() + float(sys.argv[4]); n = 0
    while time.monotonic() < end:
        for p in pubs:
            p.put(b"x"); n += 1
        time.sleep(0.05)
    out["puts"] = n
s.close()
print(json.dumps(out), flush=True)
"""


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    run = tmp_path_factory.mktemp("mtls")
    layout = netlab.LabLayout.new([1, 2], ground_addr_count=1, rogue=True)
    lz = netlab_zenoh.lab_zenoh(layout, "client", run, SWARM)
    with netlab.Lab.create(layout) as lb:
        ready = run / "router1.ready.json"
        router = subprocess.Popen(netlab.ns_argv(layout.ground_ns, [
            sys.executable, "-m", "agent.sim.netlab_router", str(lz.routers[1]), "--ready-file", str(ready)]),
            stderr=subprocess.PIPE, text=True)
        try:
            deadline = time.monotonic() + 30
            while not ready.exists():
                assert router.poll() is None and time.monotonic() < deadline, router.stderr.read()
                time.sleep(0.05)
            yield lb, lz, run
        finally:
            router.terminate()
            router.wait(timeout=10)


def _client(run: Path, name: str, cert: Path | None, key: Path | None, endpoint: str,
            ca: Path | None = None, wait_ms: int = 3000) -> Path:
    """deploy/zenoh/drone-client.json5 with this certificate (None: none) and endpoint."""
    import zenoh

    cfg = zenoh.Config.from_file(str(netlab_zenoh.ZENOH_DEPLOY / "drone-client.json5"))
    tls = run / "tls"
    for k, v in (("connect/endpoints", [endpoint]), ("connect/timeout_ms", {"client": wait_ms}),
                 ("connect/exit_on_failure", {"client": True}),
                 ("transport/link/tls/root_ca_certificate", str(ca or tls / "ca.pem"))):
        cfg.insert_json5(k, json.dumps(v))
    if cert is None:
        for k, v in (("transport/link/tls/enable_mtls", False), ("transport/link/tls/connect_private_key", None),
                     ("transport/link/tls/connect_certificate", None)):
            cfg.insert_json5(k, json.dumps(v))
    else:
        cfg.insert_json5("transport/link/tls/connect_certificate", json.dumps(str(cert)))
        cfg.insert_json5("transport/link/tls/connect_private_key", json.dumps(str(key)))
    path = run / f"{name}.json5"
    path.write_text(str(cfg))
    return path


def _run(ns: str, cfg: Path, *args: str, timeout_s: float = 60.0) -> dict:
    cp = subprocess.run(netlab.ns_argv(ns, [sys.executable, "-c", HOST, str(cfg), *args]), capture_output=True,
                        text=True, timeout=timeout_s)
    assert cp.returncode == 0, cp.stderr[-2000:]
    return json.loads(cp.stdout.strip().splitlines()[-1])


def _sub_while(ns: str, cfg: Path, keyexpr: str, seconds: float, *publishers: tuple[str, Path, str, float]) -> dict:
    """A subscriber in `ns` for `seconds`, while each publisher (ns, cfg, keys, seconds) puts."""
    sub = subprocess.Popen(netlab.ns_argv(ns, [sys.executable, "-c", HOST, str(cfg), "sub", keyexpr, str(seconds)]),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert sub.stdout is not None
    first = json.loads(sub.stdout.readline())
    assert first.get("ready"), first
    pubs = [subprocess.Popen(netlab.ns_argv(pns, [sys.executable, "-c", HOST, str(pcfg), "pub", keys, str(secs)]),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for pns, pcfg, keys, secs in publishers]
    results = [json.loads(p.communicate(timeout=60)[0].strip().splitlines()[-1]) for p in pubs]
    out, err = sub.communicate(timeout=60)
    got = json.loads(out.strip().splitlines()[-1])
    got["publishers"] = results
    return got


def test_the_rogue_host_cannot_connect_to_the_router(lab) -> None:
    lb, lz, run = lab
    lay = lb.layout
    ep = netlab_zenoh.router_endpoint(lay, 1)
    # no certificate at all
    got = _run(lay.rogue_ns, _client(run, "rogue-nocert", None, None, ep), "open")
    assert got["open"] is False, got
    # a certificate for drone 1's name, from a CA of its own
    other = run / "rogue-ca"
    for args in (["ca"], ["client", "drone1"]):
        subprocess.run(["bash", str(netlab_zenoh.ZENOH_DEPLOY / "make-certs.sh"), str(other), *args], check=True,
                       capture_output=True)
    got = _run(lay.rogue_ns, _client(run, "rogue-otherca", other / "drone1.pem", other / "drone1.key", ep), "open")
    assert got["open"] is False, got
    # plain TCP to the router's port
    got = _run(lay.rogue_ns, _client(run, "rogue-tcp", None, None, ep.replace("tls/", "tcp/")), "open")
    assert got["open"] is False, got
    # positive control: drone 1's own certificate, from its own host, does open
    got = _run(lay.drone_ns(1), lz.drones[1]["config_file"], "open")
    assert got["open"] is True, got


def test_an_uninvited_peer_gets_nothing_through_the_router(lab) -> None:
    lb, lz, run = lab
    lay = lb.layout
    from agent.sim.rogue import zenoh_config

    peer = run / "rogue-peer.json5"
    peer.write_text(str(zenoh_config(netlab.ROGUE_ADDR, netlab.AIR_IF)))
    coord = Path(lz.coordinator["config_file"])
    got = _sub_while(lay.drone_ns(1), Path(lz.drones[1]["config_file"]), f"swarm/{SWARM}/**", 6.0,
                     (lay.rogue_ns, peer, f"swarm/{SWARM}/cmd/mission,swarm/{SWARM}/agent/1/state", 3.0),
                     (lay.ground_ns, coord, f"swarm/{SWARM}/cmd/reference", 3.0))
    rogue, coordinator = got["publishers"]
    assert rogue["open"] is True and rogue["puts"] > 50, rogue  # it sent, to nobody
    assert coordinator["open"] is True and coordinator["puts"] > 20, coordinator
    assert got["heard"] == [f"swarm/{SWARM}/cmd/reference"], got  # the coordinator's only


def test_drone_2s_certificate_cannot_publish_under_drone_1s_keys(lab) -> None:
    lb, lz, run = lab
    lay = lb.layout
    got = _sub_while(lay.ground_ns, Path(lz.coordinator["config_file"]), f"swarm/{SWARM}/agent/*/*", 5.0,
                     (lay.drone_ns(2), Path(lz.drones[2]["config_file"]),
                      ",".join(f"swarm/{SWARM}/agent/{i}/{k}" for i in (1, 2) for k in ("state", "health")), 3.0))
    (pub,) = got["publishers"]
    assert pub["open"] is True and pub["puts"] > 100, pub
    # its own keys are heard; every put under agent/1/ was denied by the router
    assert got["heard"] == [f"swarm/{SWARM}/agent/2/health", f"swarm/{SWARM}/agent/2/state"], got
