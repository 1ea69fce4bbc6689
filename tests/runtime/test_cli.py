"""The `agent` command line: clear errors and exit codes, check-config, unreachable FC, SIGTERM."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from agent.cli import main
from agent.zenoh_config import free_tcp_port

REPO = Path(__file__).resolve().parents[2]
SHIPPED = REPO / "config" / "swarm.yaml"


def _write(tmp_path: Path, mutate) -> Path:
    cfg = yaml.safe_load(SHIPPED.read_text())
    mutate(cfg)
    path = tmp_path / "swarm.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def test_check_config_prints_lambda_2_and_slots(capsys) -> None:
    assert main(["check-config", str(SHIPPED)]) == 0
    out = capsys.readouterr().out
    assert "lambda_2 = 1.3820" in out and "connected" in out
    assert out.count("drone ") >= 5


def test_a_configured_split_graph_is_refused(tmp_path: Path, capsys) -> None:
    path = _write(tmp_path, lambda c: c["graph"].update({"kind": "edges", "edges": [[1, 2], [2, 3], [4, 5]]}))
    assert main(["check-config", str(path)]) == 2
    err = capsys.readouterr().err
    assert "graph.edges" in err and "not connected" in err


def test_bad_config_names_file_and_key_path_without_traceback(tmp_path: Path, capsys) -> None:
    path = _write(tmp_path, lambda c: c["control"].update({"rate_hz": 500}))
    assert main(["--id", "1", "--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"{path}: control.rate_hz" in err and "Traceback" not in err
    path = _write(tmp_path, lambda c: c["safety"].update({"safety_distanse_m": 2.0}))
    assert main(["check-config", str(path)]) == 2
    assert "safety.safety_distanse_m" in capsys.readouterr().err


def test_a_command_key_anybody_can_read_is_refused_by_name(tmp_path: Path, capsys) -> None:
    key = tmp_path / "command.key"
    key.write_text("ab" * 32 + "\n")
    key.chmod(0o644)
    path = _write(tmp_path, lambda c: c["swarm"].update({"command_key_file": "command.key"}))  # beside the config
    assert main(["--id", "1", "--config", str(path), "--fc", "udpin:127.0.0.1:0"]) == 2
    err = capsys.readouterr().err
    assert "swarm.command_key_file" in err and "chmod 600" in err and "Traceback" not in err


def test_a_missing_or_loose_drone_state_key_is_refused_by_name_and_drone(tmp_path: Path, capsys) -> None:
    keys = tmp_path / "state-keys"
    keys.mkdir()
    for i in (1, 2, 3, 4):  # the shipped swarm has five drones: drone-5.key is missing
        (keys / f"drone-{i}.key").write_text("cd" * 32 + "\n")
        (keys / f"drone-{i}.key").chmod(0o600)
    path = _write(tmp_path, lambda c: c["swarm"].update({"state_keys_dir": "state-keys"}))  # beside the config
    assert main(["--id", "1", "--config", str(path), "--fc", "udpin:127.0.0.1:0"]) == 2
    err = capsys.readouterr().err
    assert "swarm.state_keys_dir" in err and "drone 5" in err and "Traceback" not in err
    (keys / "drone-5.key").write_text("cd" * 32 + "\n")
    (keys / "drone-5.key").chmod(0o640)
    assert main(["--id", "1", "--config", str(path), "--fc", "udpin:127.0.0.1:0"]) == 2
    err = capsys.readouterr().err
    assert "swarm.state_keys_dir" in err and "drone 5" in err and "chmod 600" in err


def test_missing_origin_for_a_swarm_is_refused(tmp_path: Path, capsys) -> None:
    path = _write(tmp_path, lambda c: c["swarm"].update({"origin": None}))
    assert main(["--id", "1", "--config", str(path)]) == 2
    assert "swarm.origin" in capsys.readouterr().err


def test_bad_arguments_exit_2(capsys) -> None:
    assert main(["--id", "seven"]) == 2
    assert main([]) == 2
    assert main(["--id", "1", "--fc", "carrier-pigeon:coop:1", "--config", str(SHIPPED)]) == 2
    assert "carrier-pigeon" in capsys.readouterr().err


@pytest.mark.timeout(60)
def test_unreachable_flight_controller_is_retried_and_sigterm_exits_cleanly(tmp_path: Path) -> None:
    port = free_tcp_port()
    path = _write(
        tmp_path,
        lambda c: (
            c["zenoh"].update({"port_base": port - 2}),  # drone 2 listens on the free port
            c["logging"].update({"dir": str(tmp_path / "logs")}),
        ),
    )
    udp = free_tcp_port()  # any number nobody sends MAVLink to
    log_path = tmp_path / "agent.log"
    with log_path.open("w") as log_file:
        proc = subprocess.Popen(
            [sys.executable, "-c", "import sys; from agent.cli import main; sys.exit(main())",
             "--id", "2", "--config", str(path), "--fc", f"udpin:127.0.0.1:{udp}"],
            stdout=log_file, stderr=subprocess.STDOUT, text=True, cwd=REPO,
        )
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and "waiting for" not in log_path.read_text().lower():
            time.sleep(0.2)
        text = log_path.read_text()
        assert any("waiting for" in l.lower() and str(udp) in l for l in text.splitlines()), text
        assert proc.poll() is None  # still retrying, not crashed
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=20)
        text = log_path.read_text()
        assert rc == 0, text
        assert "Traceback" not in text
        stats = tmp_path / "logs" / "agent-2" / "loop_stats.json"
        assert stats.is_file()
    finally:
        if proc.poll() is None:
            proc.kill()
