"""deploy/install.sh into a temporary root: checked file by file, run twice (idempotent, an edited
config survives), the installed `agent` really runs, then uninstalled (and purged).

The venv is real and the package is really built and pip-installed from the checkout; only its
dependencies are not downloaded (--no-deps): the test lets the installed venv see this
checkout's .venv for them through a .pth file, which the script itself never does.
"""

from __future__ import annotations

import hashlib
import os
import site
import subprocess
import sys
from pathlib import Path

import shutil

import pytest

CHECKOUT = Path(__file__).resolve().parents[2]
# The script runs from a snapshot of the checkout, so files others edit meanwhile in a shared
# working tree cannot change the sources between the runs this test compares.
SNAPSHOT_ITEMS = ("pyproject.toml", "README.md", "agent", "sitl_mock", "deploy", "docs")
REPO = CHECKOUT  # rebound to the snapshot by the fixture
SCRIPT = REPO / "deploy" / "install.sh"
VENV_REL = Path("opt/swarm-agent/venv")

EXPECTED = {
    # path in root: shipped source it must equal (None: just present)
    "etc/systemd/system/swarm-agent@.service": "deploy/systemd/swarm-agent@.service",
    "etc/swarm-agent/swarm.yaml": "deploy/swarm-agent.yaml",
    "etc/swarm-agent/zenoh/drone-client.json5": "deploy/zenoh/drone-client.json5",
    "etc/swarm-agent/example.env": "deploy/env/example.env",
    "opt/swarm-agent/share/doc/operations.md": "docs/operations.md",
    "opt/swarm-agent/share/systemd/realtime.conf": "deploy/systemd/realtime.conf",
    "opt/swarm-agent/share/zenoh/router.json5": "deploy/zenoh/router.json5",
    "opt/swarm-agent/share/zenoh/gen_router_config.py": "deploy/zenoh/gen_router_config.py",
    "opt/swarm-agent/share/zenoh/make-certs.sh": "deploy/zenoh/make-certs.sh",
    "opt/swarm-agent/share/dist/swarm.yaml": "deploy/swarm-agent.yaml",
    "opt/swarm-agent/share/dist/zenoh/drone-client.json5": "deploy/zenoh/drone-client.json5",
    "opt/swarm-agent/share/installed.sha256": None,
}


def _install(root: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("DESTDIR", "SWARM_AGENT_WHEEL", "VIRTUAL_ENV")}
    r = subprocess.run(["bash", str(SCRIPT), "--prefix", str(root), *extra], capture_output=True, text=True,
                       env=env, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    return r


def _files(root: Path) -> dict[str, str]:
    """Every file outside the venv -> sha256 (the venv's own internals vary and are checked separately)."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root)
        if p.is_file() and not str(rel).startswith(str(VENV_REL)):
            out[str(rel)] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _user_exists() -> bool:
    return subprocess.run(["getent", "passwd", "swarm-agent"], capture_output=True).returncode == 0


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    global REPO, SCRIPT
    base = tmp_path_factory.mktemp("inst")
    src = base / "src"
    src.mkdir()
    ignore = shutil.ignore_patterns("__pycache__", "*.egg-info", "*.pyc", "build")
    for item in SNAPSHOT_ITEMS:
        p = CHECKOUT / item
        if p.is_dir():
            shutil.copytree(p, src / item, ignore=ignore)
        elif p.exists():
            shutil.copy2(p, src / item)
    REPO, SCRIPT = src, src / "deploy" / "install.sh"
    root = base / "root"
    user_before = _user_exists()
    first = _install(root, "--no-deps", "--python", sys.executable)
    assert _user_exists() == user_before, "a --prefix install must not create the system user"
    return root, first


def test_first_install_file_by_file(installed):
    root, first = installed
    files = _files(root)
    assert set(files) == set(EXPECTED), sorted(set(files) ^ set(EXPECTED))
    for rel, src in EXPECTED.items():
        if src is not None:
            assert files[rel] == _sha(REPO / src), rel
    assert (root / "etc/swarm-agent/tls").stat().st_mode & 0o777 == 0o750
    for exe in ("opt/swarm-agent/share/zenoh/make-certs.sh", "opt/swarm-agent/share/zenoh/gen_router_config.py"):
        assert os.access(root / exe, os.X_OK), exe
    assert "systemctl enable --now swarm-agent@3" in first.stdout  # prints the next step
    assert "created venv" in first.stdout and "installed swarm-agent" in first.stdout


def test_installed_agent_runs(installed):
    root, _ = installed
    venv = root / VENV_REL
    agent = venv / "bin" / "agent"
    assert os.access(agent, os.X_OK)
    assert agent.read_text().splitlines()[0] == f"#!{venv}/bin/python"
    # the package is the installed copy, not this checkout
    r = subprocess.run([str(venv / "bin/python"), "-c",
                        "import agent, importlib.metadata as m; print(agent.__file__); print(m.version('swarm-agent'))"],
                       capture_output=True, text=True, check=True, cwd=root)
    where, version = r.stdout.split()
    assert where.startswith(str(venv)) and version
    # with dependencies made visible (test only), the console script works end to end
    purelib = Path(subprocess.run([str(venv / "bin/python"), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                                  capture_output=True, text=True, check=True).stdout.strip())
    (purelib / "zz_test_deps.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    help_ = subprocess.run([str(agent), "--help"], capture_output=True, text=True, timeout=120, cwd=root)
    assert help_.returncode == 0 and "--id" in help_.stdout, help_.stderr
    check = subprocess.run([str(agent), "check-config", str(root / "etc/swarm-agent/swarm.yaml")],
                           capture_output=True, text=True, timeout=120, cwd=root)
    assert check.returncode == 0, check.stdout + check.stderr


def test_second_run_is_idempotent_and_keeps_an_edited_config(installed):
    root, _ = installed
    cfg = root / "etc/swarm-agent/swarm.yaml"
    edited = cfg.read_text().replace("name: field", "name: orchard")
    assert edited != cfg.read_text()
    cfg.write_text(edited)
    before = _files(root)
    second = _install(root, "--no-deps", "--python", sys.executable)
    after = _files(root)
    assert cfg.read_text() == edited, "edited config overwritten"
    assert "kept your edited" in second.stdout and "up to date" in second.stdout
    assert "created venv" not in second.stdout
    dist = "etc/swarm-agent/swarm.yaml.dist"
    assert after[dist] == _sha(REPO / "deploy/swarm-agent.yaml")
    assert {k: v for k, v in after.items() if k != dist} == before  # nothing else changed
    # a third run changes nothing at all
    _install(root, "--no-deps", "--python", sys.executable)
    assert _files(root) == after


def test_uninstall_keeps_operator_files_then_purge_removes_them(installed):
    root, _ = installed
    env3 = root / "etc/swarm-agent/3.env"
    env3.write_text("SWARM_AGENT_ARGS=--fc udpin:0.0.0.0:14543\n")
    r = subprocess.run(["bash", str(SCRIPT), "--prefix", str(root), "--uninstall"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    left = set(_files(root))
    assert left == {"etc/swarm-agent/swarm.yaml", "etc/swarm-agent/3.env"}, left
    assert not (root / "opt/swarm-agent").exists()
    assert not (root / "etc/systemd/system/swarm-agent@.service").exists()
    assert "kept edited" in r.stdout
    r = subprocess.run(["bash", str(SCRIPT), "--prefix", str(root), "--uninstall", "--purge"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert _files(root) == {} and not (root / "etc/swarm-agent").exists()


def test_bad_arguments_are_refused(tmp_path):
    r = subprocess.run(["bash", str(SCRIPT), "--prefix", str(tmp_path), "--bogus"], capture_output=True, text=True)
    assert r.returncode != 0 and "unknown option" in r.stderr
    r = subprocess.run(["bash", str(SCRIPT), "--prefix", str(tmp_path), "--purge"], capture_output=True, text=True)
    assert r.returncode != 0 and "--purge only goes with --uninstall" in r.stderr
    r = subprocess.run(["bash", str(SCRIPT), "--prefix", str(tmp_path), "--python", "/nonexistent/python"],
                       capture_output=True, text=True)
    assert r.returncode != 0 and "no python interpreter" in r.stderr
