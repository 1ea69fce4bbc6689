"""swarm-sim --net lab's run plan: the generated config for every drone host and the ground
station, as deployed (no namespace is made here: files and configs only)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml
import zenoh

from agent.config import config_for_drone, load_config
from agent.sim.netlab import LabLayout
from agent.sim.runplan import SimError, SimOptions, prepare_run

REPO = Path(__file__).resolve().parents[2]


def _plan(tmp_path: Path, zenoh_mode: str = "peer", cfg_edit=None, drones: int = 3):
    cfg = yaml.safe_load((REPO / "config" / "swarm.yaml").read_text())
    if cfg_edit:
        cfg_edit(cfg)
    tmp_path.mkdir(parents=True, exist_ok=True)
    path = tmp_path / "base.yaml"
    path.write_text(yaml.safe_dump(cfg))
    layout = LabLayout("swlT", tuple(range(1, drones + 1)), ground_addr_count=2 if zenoh_mode == "client2" else 1)
    return prepare_run(SimOptions(drones=drones, config=path, run_dir=tmp_path / "run", net="lab",
                                  net_zenoh=zenoh_mode), lab_layout=layout)


def test_peer_mode_every_drone_on_the_air_with_multicast_scouting_and_its_own_fc_cable(tmp_path: Path) -> None:
    plan = _plan(tmp_path)
    cfg = load_config(plan.config_path)
    for i in (1, 2, 3):
        d = config_for_drone(cfg, i)
        assert d.fc.url == f"udpin:10.201.{i}.2:{14540 + i}"
        z = d.zenoh
        assert (z.mode, z.multicast_scouting, z.multicast_interface) == ("peer", True, "eth0")
        assert z.listen == (f"tcp/10.0.1.{i}:7447",) and z.connect == ()
    assert plan.lab_zenoh.coordinator["listen"] == ["tcp/10.0.0.1:7447"]
    assert plan.reservation.tcp == [] and plan.reservation.udp == []  # no loopback port is held


def test_client_mode_is_mtls_through_routers_as_shipped(tmp_path: Path) -> None:
    plan = _plan(tmp_path, "client2")
    lz = plan.lab_zenoh
    assert sorted(lz.routers) == [1, 2]
    r1 = zenoh.Config.from_file(str(lz.routers[1]))  # zenoh itself takes every file
    assert json.loads(r1.get_json("mode")) == "router"
    assert json.loads(r1.get_json("listen/endpoints")) == ["tls/10.0.0.1:7447"]
    assert json.loads(r1.get_json("connect/endpoints")) == ["tls/10.0.0.2:7447"]  # router 1 links to router 2
    assert json.loads(r1.get_json("access_control/enabled")) is True
    assert json.loads(r1.get_json("transport/link/tls/enable_mtls")) is True
    cfg = load_config(plan.config_path)
    for i in (1, 2, 3):
        d = config_for_drone(cfg, i)
        client = zenoh.Config.from_file(d.zenoh.config_file)
        assert json.loads(client.get_json("mode")) == "client"
        assert json.loads(client.get_json("connect/endpoints")) == ["tls/10.0.0.1:7447", "tls/10.0.0.2:7447"]
        cert = json.loads(client.get_json("transport/link/tls/connect_certificate"))
        assert cert.endswith(f"drone{i}.pem") and Path(cert).exists()
    coord = zenoh.Config.from_file(lz.coordinator["config_file"])
    assert json.loads(coord.get_json("transport/link/tls/connect_certificate")).endswith("coordinator.pem")


def test_the_state_multicast_transport_is_kept_on_the_air_interface_and_refused_in_client_mode(tmp_path: Path) -> None:
    def edit(cfg):
        cfg["zenoh"]["state_multicast"] = {"interface": "wlan0", "port": 7450}

    cfg = load_config(_plan(tmp_path / "a", cfg_edit=edit).config_path)
    sm = config_for_drone(cfg, 2).zenoh.state_multicast
    assert (sm.interface, sm.port) == ("eth0", 7450)
    with pytest.raises(SimError, match="zenoh.state_multicast: refused with --net-zenoh client"):
        _plan(tmp_path / "b", "client", cfg_edit=edit)


def test_a_link_lease_of_the_base_config_reaches_every_drone(tmp_path: Path) -> None:
    def edit(cfg):
        cfg["zenoh"]["lease_s"] = 3.0
        cfg["zenoh"]["keep_alive_per_lease"] = 3

    d = config_for_drone(load_config(_plan(tmp_path, cfg_edit=edit).config_path), 1)
    assert (d.zenoh.lease_s, d.zenoh.keep_alive_per_lease) == (3.0, 3)


def test_radio_mode_flies_the_shipped_radio_config_with_states_on_the_group_the_ground_joins(tmp_path: Path) -> None:
    plan = _plan(tmp_path, "radio")
    cfg = load_config(plan.config_path)
    shipped = zenoh.Config.from_file(str(REPO / "config" / "zenoh" / "field-radio-wlan0.json5"))
    for i in (1, 2, 3):
        d = config_for_drone(cfg, i)
        assert (d.zenoh.state_multicast.interface, d.zenoh.state_multicast.group) == ("eth0", "224.0.0.225")
        z = zenoh.Config.from_file(d.zenoh.config_file)
        assert json.loads(z.get_json("scouting/multicast/interface")) == "eth0"
        assert json.loads(z.get_json("listen/endpoints")) == ["tls/0.0.0.0:7447#iface=eth0"]
        for key in ("transport/link/tx", "scouting/multicast/enabled", "mode"):  # the rest as shipped
            assert json.loads(z.get_json(key)) == json.loads(shipped.get_json(key))
        # a mutual-TLS mesh with this lab's CA: the drone's own peer certificate, both ways
        t = json.loads(z.get_json("transport/link/tls"))
        assert t["enable_mtls"] is True and t["root_ca_certificate"] == str(plan.run_dir / "tls" / "ca.pem")
        assert t["listen_certificate"] == t["connect_certificate"] == str(plan.run_dir / "tls" / f"drone{i}.pem")
        assert t["connect_private_key"] == str(plan.run_dir / "tls" / f"drone{i}.key")
        assert Path(t["listen_certificate"]).exists() and Path(t["listen_private_key"]).stat().st_mode & 0o077 == 0
    coordinator = plan.lab_zenoh.coordinator
    assert coordinator["state_multicast"] == {"interface": "eth0"}  # the ground station listens there
    # a fresh command key for the run, the owner's alone: commands are tagged and also go on the group
    key = Path(cfg.swarm.command_key_file)
    assert key.parent == plan.run_dir / "keys" and key.stat().st_mode & 0o077 == 0
    assert plan.command_key_file == str(key) and len(bytes.fromhex(key.read_text())) == 32
    # and each drone's own state key beside it: states and health are tagged (docs/swarm_bus.md)
    keys = Path(cfg.swarm.state_keys_dir)
    assert keys == plan.run_dir / "keys" and plan.state_keys_dir == str(keys)
    for i in (1, 2, 3):
        k = keys / f"drone-{i}.key"
        assert k.stat().st_mode & 0o077 == 0 and len(bytes.fromhex(k.read_text())) == 32
    z = zenoh.Config.from_file(coordinator["config_file"])
    assert json.loads(z.get_json("transport/link/tls/connect_certificate")).endswith("/tls/coordinator.pem")
