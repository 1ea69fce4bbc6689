"""deploy/zenoh/: real Zenoh sessions over TLS with mutual authentication and the generated access control.

A router (in-process, router mode) runs the config gen_router_config.py writes; drones connect
with deploy/zenoh/drone-client.json5 (paths and endpoint overridden for the temp dir). Shown:
drone 3 publishes under its own key and is heard; its spoofed publication under drone 2's key
and a spoofed liveliness token are dropped by the router; a client without a certificate, or
with one from another CA, cannot connect at all.
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import threading
import time
from pathlib import Path

import pytest
import zenoh

from agent.zenoh_config import free_tcp_port

REPO = Path(__file__).resolve().parents[2]
ZDIR = REPO / "deploy" / "zenoh"
SWARM = "demo"


def _gen_module():
    spec = importlib.util.spec_from_file_location("gen_router_config", ZDIR / "gen_router_config.py")
    assert spec and spec.loader
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _certs(d: Path, *args: str) -> None:
    subprocess.run(["bash", str(ZDIR / "make-certs.sh"), str(d), *args], check=True, capture_output=True, text=True)


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    d = tmp_path_factory.mktemp("tls")
    _certs(d, "ca")
    _certs(d, "router", "localhost", "IP:127.0.0.1")
    for cn in ("drone2", "drone3"):
        _certs(d, "client", cn)
    rogue = d / "rogue"
    _certs(rogue, "ca")
    _certs(rogue, "client", "drone3")
    return d


def _client_config(port: int, ca: Path, cert: Path | None, key: Path | None, *, wait_ms: int = 5000) -> zenoh.Config:
    cfg = zenoh.Config.from_file(str(ZDIR / "drone-client.json5"))
    cfg.insert_json5("connect/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
    cfg.insert_json5("connect/timeout_ms", json.dumps({"client": wait_ms}))
    cfg.insert_json5("connect/exit_on_failure", json.dumps({"client": True}))
    cfg.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(ca)))
    if cert is None:
        cfg.insert_json5("transport/link/tls/enable_mtls", "false")
        cfg.insert_json5("transport/link/tls/connect_private_key", "null")
        cfg.insert_json5("transport/link/tls/connect_certificate", "null")
    else:
        cfg.insert_json5("transport/link/tls/connect_certificate", json.dumps(str(cert)))
        cfg.insert_json5("transport/link/tls/connect_private_key", json.dumps(str(key)))
    return cfg


def _open_router(pki: Path, directory: Path, acl: bool) -> tuple[zenoh.Session, int]:
    gen = _gen_module()
    port = free_tcp_port()
    cfg = gen.router_config(SWARM, [1, 2, 3, 4, 5], listen=[f"tls/127.0.0.1:{port}"], connect=[],
                            tls_dir=str(pki), name="localhost", coordinator_cn="coordinator",
                            viewer_cn="viewer", peer_router_cns=[])
    cfg["access_control"]["enabled"] = acl
    path = directory / "router.json5"
    path.write_text(gen.render(cfg, []))
    return zenoh.open(zenoh.Config.from_file(str(path))), port


@pytest.fixture(scope="module")
def router(pki, tmp_path_factory):
    session, port = _open_router(pki, tmp_path_factory.mktemp("router"), acl=True)
    yield port
    session.close()


class Inbox:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.items: list[tuple[str, str]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.items.append((str(sample.key_expr), str(sample.kind)))

    def keys(self) -> set[str]:
        with self.lock:
            return {k for k, _ in self.items}


def _wait_for(pred, timeout_s: float = 8.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.05)
    return pred()


def test_committed_router_config_is_what_the_generator_writes():
    gen = _gen_module()
    committed = (ZDIR / "router.json5").read_text()
    cfg = gen.router_config(SWARM, gen.parse_ids("1-5"), listen=["tls/[::]:7447"], connect=[], tls_dir="/etc/zenoh/tls",
                            name="router", coordinator_cn="coordinator", viewer_cn="viewer", peer_router_cns=[])
    assert committed == gen.render(cfg, ["--swarm", "demo", "--ids", "1-5", "-o", "router.json5"][:4])
    zenoh.Config.from_file(str(ZDIR / "router.json5"))  # zenoh itself accepts every key


def _spoof_check(pki: Path, port: int) -> tuple[bool, bool]:
    """drone 3 publishes as itself and as drone 2; returns (spoofed state heard, spoofed token seen)."""
    d2 = zenoh.open(_client_config(port, pki / "ca.pem", pki / "drone2.pem", pki / "drone2.key"))
    d3 = zenoh.open(_client_config(port, pki / "ca.pem", pki / "drone3.pem", pki / "drone3.key"))
    try:
        states, alive = Inbox(), Inbox()
        d2.declare_subscriber(f"swarm/{SWARM}/agent/*/state", states)
        d2.liveliness().declare_subscriber(f"swarm/{SWARM}/agent/*/alive", alive, history=True)
        time.sleep(0.5)
        d3.liveliness().declare_token(f"swarm/{SWARM}/agent/3/alive")
        d3.liveliness().declare_token(f"swarm/{SWARM}/agent/4/alive")
        pub_own = d3.declare_publisher(f"swarm/{SWARM}/agent/3/state")
        pub_spoof = d3.declare_publisher(f"swarm/{SWARM}/agent/2/state")
        assert _wait_for(lambda: (pub_own.put(b"x"), pub_spoof.put(b"x"),
                                  f"swarm/{SWARM}/agent/3/state" in states.keys())[-1])
        assert _wait_for(lambda: f"swarm/{SWARM}/agent/3/alive" in alive.keys())
        for _ in range(10):
            pub_spoof.put(b"spoof")
            time.sleep(0.05)
        time.sleep(0.5)
        return f"swarm/{SWARM}/agent/2/state" in states.keys(), f"swarm/{SWARM}/agent/4/alive" in alive.keys()
    finally:
        d2.close()
        d3.close()


def test_without_access_control_the_spoof_gets_through(pki, tmp_path):
    """Control experiment: the same harness does see spoofed traffic when the router has no ACL."""
    session, port = _open_router(pki, tmp_path, acl=False)
    try:
        assert _spoof_check(pki, port) == (True, True)
    finally:
        session.close()


def test_drone_publishes_only_under_its_own_key(pki, router):
    # drone 3's own state and token arrive (asserted inside); its spoofs under 2's and 4's keys do not
    assert _spoof_check(pki, router) == (False, False)
    # and drone 2 may publish under its own key, heard by drone 3
    d2 = zenoh.open(_client_config(router, pki / "ca.pem", pki / "drone2.pem", pki / "drone2.key"))
    d3 = zenoh.open(_client_config(router, pki / "ca.pem", pki / "drone3.pem", pki / "drone3.key"))
    try:
        heard = Inbox()
        d3.declare_subscriber(f"swarm/{SWARM}/agent/2/state", heard)
        time.sleep(0.3)
        pub = d2.declare_publisher(f"swarm/{SWARM}/agent/2/state")
        assert _wait_for(lambda: (pub.put(b"ok"), f"swarm/{SWARM}/agent/2/state" in heard.keys())[-1])
    finally:
        d2.close()
        d3.close()


def test_client_without_certificate_is_refused(pki, router):
    with pytest.raises(zenoh.ZError):
        zenoh.open(_client_config(router, pki / "ca.pem", None, None, wait_ms=1500))


def test_client_with_certificate_from_another_ca_is_refused(pki, router):
    rogue = pki / "rogue"
    with pytest.raises(zenoh.ZError):
        zenoh.open(_client_config(router, pki / "ca.pem", rogue / "drone3.pem", rogue / "drone3.key", wait_ms=1500))
