"""Zenoh as deployed, for the network lab: the per-drone sections, the certificates, the routers.

Three modes (`swarm-sim --net lab --net-zenoh MODE`):

* `peer`: every drone a peer with multicast scouting on its air interface (`eth0`), listening on
  its air address; the coordinator on the ground host likewise. Nothing is configured per pair:
  the drones find each other as they would on a radio network.
* `radio`: peer mode as shipped for one shared radio channel: every drone's Zenoh is
  `config/zenoh/field-radio-wlan0.json5` with its interface named `eth0` (lease 3 s, multicast
  scouting on the air, a mutual-TLS mesh: `make-certs.sh ... peer` certificates of a lab CA for
  every drone and the coordinator), and states and health on the multicast state group
  (`zenoh.state_multicast`), which the ground station also listens to.
* `client`: every drone a client of one Zenoh router on the ground host, with mutual TLS and the
  router's access control as shipped: `deploy/zenoh/make-certs.sh` makes a CA and a certificate
  per drone (CN droneN), the coordinator and the router; `deploy/zenoh/gen_router_config.py`
  writes the router's config; each drone's config is `deploy/zenoh/drone-client.json5` with only
  the router endpoints and the certificate paths changed. The router is a zenoh-python session in
  router mode (`agent.sim.netlab_router`), there being no zenohd binary here.
* `client2`: the same with two routers (10.0.0.1 and 10.0.0.2 on the ground host), router 1
  linked to router 2; every client lists both and uses the first that answers.

The transport stays a config matter: `listen` templates (`{addr}` = the host's air address)
decide what a peer listens on, e.g. `tcp/{addr}:7447` (the default) or a UDP one.
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from agent.sim import netlab

REPO_ROOT = Path(__file__).resolve().parents[2]
ZENOH_DEPLOY = REPO_ROOT / "deploy" / "zenoh"
MODES = ("peer", "radio", "client", "client2")
#: The shipped Zenoh config of a drone on one shared radio channel (the `radio` mode's).
RADIO_CONFIG = REPO_ROOT / "config" / "zenoh" / "field-radio-wlan0.json5"
#: The interface the shipped radio config names, replaced by the lab's.
RADIO_IF = "wlan0"
DEFAULT_LISTEN = ("tcp/{addr}:7447",)


class LabConfigError(ValueError):
    pass


@dataclass(frozen=True, slots=True)
class LabZenoh:
    """What the run config and the ground station need: per drone its `zenoh` section (a dict
    for the run config), the coordinator's section (agent.config.ZenohSection keywords), and per
    router (1, 2) its config file."""

    mode: str
    drones: dict[int, dict[str, Any]]
    coordinator: dict[str, Any]
    routers: dict[int, Path] = field(default_factory=dict)


def router_endpoint(layout: netlab.LabLayout, router: int) -> str:
    return f"tls/{layout.ground_addrs[router - 1]}:{netlab.ZENOH_PORT}"


def lab_zenoh(layout: netlab.LabLayout, mode: str, run_dir: Path, swarm_name: str,
              listen: Sequence[str] = DEFAULT_LISTEN, lease_s: float = 1.0, keep_alive: int = 4,
              state_multicast: dict[str, Any] | None = None) -> LabZenoh:
    """Build (and for the radio and client modes, write under `run_dir`) the lab's Zenoh
    configuration. `state_multicast`: the drones' state group, which the ground station joins."""
    if mode not in MODES:
        raise LabConfigError(f"--net-zenoh {mode!r}: one of {', '.join(MODES)}")
    watch = {} if state_multicast is None else {"state_multicast": dict(state_multicast)}
    if mode == "radio":
        tls = run_dir / "tls"
        make_pki(tls, layout, routers=0, leaf="peer")
        zdir = run_dir / "zenoh"
        zdir.mkdir(parents=True, exist_ok=True)
        drones = {}
        for i in layout.drone_ids:
            path = zdir / f"drone{i}.json5"
            write_radio_config(path, tls, f"drone{i}")
            drones[i] = {"config_file": str(path)}
        coord = zdir / "coordinator.json5"
        write_radio_config(coord, tls, "coordinator")
        return LabZenoh(mode, drones, {"config_file": str(coord), **watch})
    if mode == "peer":
        def section(addrs: Sequence[str]) -> dict[str, Any]:
            return {"mode": "peer", "multicast_scouting": True, "multicast_interface": netlab.AIR_IF,
                    "gossip_scouting": True, "listen": [t.format(addr=a) for t in listen for a in addrs],
                    "connect": [], "lease_s": lease_s, "keep_alive_per_lease": keep_alive}

        return LabZenoh(mode, {i: section([layout.drone_addr(i)]) for i in layout.drone_ids},
                        {**section(layout.ground_addrs[:1]), **watch})
    routers = 2 if mode == "client2" else 1
    if layout.ground_addr_count < routers:
        raise LabConfigError(f"{mode}: the lab needs {routers} ground addresses")
    tls = run_dir / "tls"
    make_pki(tls, layout, routers)
    zdir = run_dir / "zenoh"
    zdir.mkdir(parents=True, exist_ok=True)
    gen = _gen_module()
    router_files = {}
    for r in range(1, routers + 1):
        other = [router_endpoint(layout, 2)] if (routers == 2 and r == 1) else []
        cfg = gen.router_config(swarm_name, list(layout.drone_ids), listen=[router_endpoint(layout, r)],
                                connect=other, tls_dir=str(tls), name=f"router{r}", coordinator_cn="coordinator",
                                viewer_cn="viewer",
                                peer_router_cns=[f"router{x}" for x in range(1, routers + 1) if x != r])
        # a dead router is noticed by its clients and its peer router within about a lease
        cfg["transport"]["link"]["tx"] = {"lease": int(lease_s * 1000), "keep_alive": keep_alive}
        path = zdir / f"router{r}.json5"
        path.write_text(gen.render(cfg, ["(swarm-sim --net lab)"]))
        router_files[r] = path
    endpoints = [router_endpoint(layout, r) for r in range(1, routers + 1)]
    drones = {}
    for i in layout.drone_ids:
        path = zdir / f"drone{i}.json5"
        write_client_config(path, endpoints, tls / "ca.pem", tls / f"drone{i}.pem", tls / f"drone{i}.key")
        drones[i] = {"config_file": str(path)}
    coord = zdir / "coordinator.json5"
    write_client_config(coord, endpoints, tls / "ca.pem", tls / "coordinator.pem", tls / "coordinator.key")
    return LabZenoh(mode, drones, {"config_file": str(coord)}, router_files)


def write_drone_keys(keys_dir: Path, ids: Sequence[int]) -> Path:
    """Fresh state keys for a run (swarm.state_keys_dir): `drone-<id>.key`, 64 hex digits each,
    mode 0600, as deploy/make-drone-keys.sh provisions them."""
    import os
    import secrets

    keys_dir.mkdir(parents=True, exist_ok=True)
    for i in ids:
        fd = os.open(keys_dir / f"drone-{i}.key", os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(secrets.token_hex(32) + "\n")
    return keys_dir


def write_client_config(path: Path, endpoints: Sequence[str], ca: Path, cert: Path, key: Path) -> None:
    """deploy/zenoh/drone-client.json5 as shipped, with the router endpoints and certificate
    paths of this lab (zenoh itself parses and re-writes it, so every key stays as zenoh reads it)."""
    import zenoh

    cfg = zenoh.Config.from_file(str(ZENOH_DEPLOY / "drone-client.json5"))
    for key_path, value in (
        ("connect/endpoints", list(endpoints)),
        ("transport/link/tls/root_ca_certificate", str(ca)),
        ("transport/link/tls/connect_certificate", str(cert)),
        ("transport/link/tls/connect_private_key", str(key)),
    ):
        cfg.insert_json5(key_path, json.dumps(value))
    path.write_text("// GENERATED by swarm-sim --net lab from deploy/zenoh/drone-client.json5\n" + str(cfg) + "\n")


#: Where the shipped radio config reads its certificates (deploy/: /etc/swarm-agent/tls).
RADIO_TLS = {"/etc/swarm-agent/tls/ca.pem": "ca.pem", "/etc/swarm-agent/tls/drone.pem": "{name}.pem",
             "/etc/swarm-agent/tls/drone.key": "{name}.key"}


def write_radio_config(path: Path, tls: Path, name: str) -> None:
    """config/zenoh/field-radio-wlan0.json5 as shipped, its radio interface named as the lab's and
    its certificates this lab's (`name`'s, signed by the lab's CA)."""
    text = RADIO_CONFIG.read_text()
    if text.count(RADIO_IF) < 2:
        raise LabConfigError(f"{RADIO_CONFIG}: no longer names its interface {RADIO_IF!r}")
    for shipped, lab in RADIO_TLS.items():
        if shipped not in text:
            raise LabConfigError(f"{RADIO_CONFIG}: no longer reads {shipped}")
        text = text.replace(shipped, str(tls / lab.format(name=name)))
    path.write_text("// GENERATED by swarm-sim --net lab from config/zenoh/field-radio-wlan0.json5 "
                    f"({RADIO_IF} -> {netlab.AIR_IF}, this lab's certificates)\n"
                    + text.replace(RADIO_IF, netlab.AIR_IF))


def make_pki(tls: Path, layout: netlab.LabLayout, routers: int, leaf: str = "client") -> None:
    """A CA and the certificates of this lab with deploy/zenoh/make-certs.sh (openssl): the
    routers', and the drones' and the coordinator's as `leaf` (client of a router, or peer)."""
    script = ZENOH_DEPLOY / "make-certs.sh"
    jobs = [["ca"]]
    jobs += [["router", f"router{r}", f"IP:{layout.ground_addrs[r - 1]}"] for r in range(1, routers + 1)]
    jobs += [[leaf, f"drone{i}"] for i in layout.drone_ids] + [[leaf, "coordinator"]]
    for args in jobs:
        try:
            cp = subprocess.run(["bash", str(script), str(tls), *args], capture_output=True, text=True, timeout=60)
        except (OSError, subprocess.TimeoutExpired) as e:
            raise LabConfigError(f"{script} {' '.join(args)}: {e}") from None
        if cp.returncode != 0:
            raise LabConfigError(f"{script} {' '.join(args)} failed: {cp.stderr.strip() or cp.stdout.strip()}")


def _gen_module() -> Any:
    spec = importlib.util.spec_from_file_location("gen_router_config", ZENOH_DEPLOY / "gen_router_config.py")
    assert spec and spec.loader
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
