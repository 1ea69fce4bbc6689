"""deploy/systemd: the unit passes `systemd-analyze verify` in a temporary root, with and without
the real-time drop-in, and carries the directives the operator guide promises.

systemd-analyze is required: in CI (CI set) a missing tool FAILS the test (.ci/run installs
systemd first); on a developer machine it is skipped with the install hint.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
UNIT = REPO / "deploy" / "systemd" / "swarm-agent@.service"
DROPIN = REPO / "deploy" / "systemd" / "realtime.conf"
EXEC = "/opt/swarm-agent/venv/bin/agent"


def _tool() -> str:
    path = shutil.which("systemd-analyze")
    if path is None:
        msg = "systemd-analyze missing: apt-get install -y systemd"
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)
    return path


def _system_units() -> Path:
    for p in (Path("/usr/lib/systemd/system"), Path("/lib/systemd/system")):
        if (p / "sysinit.target").exists():
            return p
    pytest.fail("no systemd unit directory with sysinit.target on this machine")


def _root(tmp_path: Path, unit_text: str, dropin: bool = False) -> Path:
    """A minimal root: the system's own units (the targets we order against), our unit, the ExecStart binary."""
    root = tmp_path / "root"
    shutil.copytree(_system_units(), root / "usr/lib/systemd/system", symlinks=True)
    (root / "etc/systemd/system").mkdir(parents=True)
    (root / "etc/systemd/system/swarm-agent@.service").write_text(unit_text)
    if dropin:
        d = root / "etc/systemd/system/swarm-agent@.service.d"
        d.mkdir()
        shutil.copy(DROPIN, d / "realtime.conf")
    exe = root / EXEC.lstrip("/")
    exe.parent.mkdir(parents=True)
    exe.write_text("#!/bin/sh\nexit 0\n")
    exe.chmod(0o755)
    return root


def _verify(root: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([_tool(), "verify", "--man=no", f"--root={root}", "swarm-agent@3.service"],
                          capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("dropin", [False, True], ids=["unit", "unit+realtime"])
def test_systemd_analyze_verify_is_clean(tmp_path, dropin):
    r = _verify(_root(tmp_path, UNIT.read_text(), dropin))
    # verify exits 0 even for unknown keys or unparsable values; any message is a failure here
    assert r.returncode == 0 and r.stdout.strip() == "" and r.stderr.strip() == "", r.stdout + r.stderr


def test_verify_catches_a_broken_unit(tmp_path):
    """Control: the same check does flag a typo and a bad value, so the clean result above means something."""
    broken = UNIT.read_text().replace("Restart=on-failure", "Restart=sometimes\nWatchdogSecs=2s")
    r = _verify(_root(tmp_path, broken))
    out = r.stdout + r.stderr
    assert "WatchdogSecs" in out and "sometimes" in out


@pytest.mark.parametrize("dropin,limit", [(False, "20"), (True, "25")], ids=["unit", "unit+realtime"])
def test_security_exposure_stays_low(tmp_path, dropin, limit):
    root = _root(tmp_path, UNIT.read_text(), dropin)
    r = subprocess.run([_tool(), "security", "--offline=yes", f"--threshold={limit}", f"--root={root}",
                        "swarm-agent@3.service"], capture_output=True, text=True, timeout=120)
    last = (r.stdout.strip().splitlines() or [""])[-1]
    assert r.returncode == 0, last


def _directives(text: str) -> dict[tuple[str, str], list[str]]:
    out: dict[tuple[str, str], list[str]] = {}
    section = ""
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            section = line[1:-1]
            continue
        key, _, value = line.partition("=")
        out.setdefault((section, key), []).append(value)
    return out


def test_promised_directives():
    d = _directives(UNIT.read_text())

    def one(key: str, section: str = "Service") -> str:
        values = d.get((section, key))
        assert values, f"{section}.{key} missing"
        return values[-1]

    assert one("Type") == "notify" and one("NotifyAccess") == "main"
    assert one("ExecStart") == f"{EXEC} --id %i --config /etc/swarm-agent/swarm.yaml $SWARM_AGENT_ARGS"
    assert one("EnvironmentFile") == "-/etc/swarm-agent/%i.env"
    assert "SWARM_AGENT_ARGS=" in d[("Service", "Environment")]
    assert one("WatchdogSec") == "2s"
    assert one("Restart") == "on-failure" and one("RestartSec")
    assert one("StartLimitIntervalSec", "Unit") and int(one("StartLimitBurst", "Unit")) >= 1
    assert int(one("TimeoutStopSec").rstrip("s")) >= 60  # time to land
    assert one("User") == "swarm-agent" and one("SupplementaryGroups") == "dialout"
    assert one("StateDirectory") == "swarm-agent" and one("LogsDirectory") == "swarm-agent"
    for key, value in [("NoNewPrivileges", "yes"), ("ProtectSystem", "strict"), ("ProtectHome", "yes"),
                       ("PrivateTmp", "yes"), ("CapabilityBoundingSet", ""), ("AmbientCapabilities", "")]:
        assert one(key) == value, key
    assert one("WantedBy", "Install") == "multi-user.target"

    rt = _directives(DROPIN.read_text())
    assert rt[("Service", "CPUSchedulingPolicy")] == ["fifo"]
    assert 1 <= int(rt[("Service", "CPUSchedulingPriority")][0]) <= 99
    assert rt[("Service", "CPUAffinity")] and rt[("Service", "AmbientCapabilities")] == ["CAP_SYS_NICE"]
