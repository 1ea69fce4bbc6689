"""Helpers and fixtures for the real-autopilot tests: the SITL kit (real ArduCopter and PX4 binaries) and a
private network namespace per run.

The kit is `$SWARM_SITL_KIT`, else `../shared/sitl` beside the repository; without it every test
here is skipped with the reason. Each swarm and its clients run in their own network namespace
(`unshare -n` as root, `unshare -rn` otherwise), loopback only: the kit's ports are fixed and PX4
binds 0.0.0.0, and nothing may leave the machine.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def kit_path() -> Path:
    return Path(os.environ.get("SWARM_SITL_KIT") or (REPO.parent / "shared" / "sitl")).resolve()


def _binary(kit: Path, stack: str) -> Path:
    return kit / ("arducopter" if stack == "ardupilot" else "px4") / "bin" / ("arducopter" if stack == "ardupilot" else "px4")


def _netns_prefix() -> list[str] | None:
    """How to get a private network namespace here, or None if this machine does not allow it."""
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return None
    for prefix in (["unshare", "-n"], ["unshare", "-rn"]):
        try:
            ok = subprocess.run(prefix + ["true"], capture_output=True, timeout=10).returncode == 0
        except (OSError, subprocess.TimeoutExpired):
            ok = False
        if ok:
            return prefix
    return None


@dataclass(frozen=True)
class Netns:
    """Runs a bash script inside a fresh private network namespace with loopback up."""

    prefix: tuple[str, ...]

    def run(self, script: str, timeout_s: float, log: Path) -> subprocess.CompletedProcess:
        full = "set -u; ip link set lo up; " + script
        with open(log, "wb") as fh:
            return subprocess.run([*self.prefix, "bash", "-c", full], stdout=fh, stderr=subprocess.STDOUT,
                                  timeout=timeout_s, cwd=REPO)


@pytest.fixture(scope="session")
def kit() -> Path:
    k = kit_path()
    if not (k / "arducopter" / "start.sh").is_file() and not (k / "px4" / "start.sh").is_file():
        pytest.skip(f"no SITL kit at {k} (set SWARM_SITL_KIT to the folder holding arducopter/ and px4/)")
    return k


@pytest.fixture(scope="session")
def netns() -> Netns:
    prefix = _netns_prefix()
    if prefix is None:
        pytest.skip("no private network namespace on this machine (unshare -n / -rn refused)")
    return Netns(tuple(prefix))


def need_stack(kit: Path, stack: str) -> None:
    if not os.access(_binary(kit, stack), os.X_OK):
        pytest.skip(f"the kit at {kit} has no {stack} binary")


def run_scenario(netns: Netns, kit: Path, name: str, target: str, run_dir: Path, timeout_s: float = 420.0) -> dict:
    """One tests/real_autopilot/scenarios.py run in its own namespace; its JSON result."""
    run_dir.mkdir(parents=True, exist_ok=True)
    log = run_dir / "scenario.log"
    script = (f"exec {sys.executable} tests/real_autopilot/scenarios.py {name} --target {target} "
              f"--kit {kit} --run-dir {run_dir}")
    proc = netns.run(script, timeout_s, log)
    text = log.read_text(errors="replace")
    lines = [ln for ln in text.splitlines() if ln.startswith("{")]
    assert proc.returncode == 0 and lines, f"scenario {name} ({target}) failed:\n{text[-3000:]}"
    result = json.loads(lines[-1])
    assert "error" not in result, f"{name} ({target}): {result['error']}\n{text[-3000:]}"
    return result


#: stack -> (kit start command for 3 vehicles, the agents' FC URLs, the passive truth URLs)
SWARM = {
    "ardupilot": ('"$KIT"/arducopter/start.sh 3', "tcp:127.0.0.1:5760,tcp:127.0.0.1:5770,tcp:127.0.0.1:5780",
                  "tcp:127.0.0.1:5762,tcp:127.0.0.1:5772,tcp:127.0.0.1:5782"),
    "px4": ('"$KIT"/px4/start.sh 3 5', "udpin:127.0.0.1:14540,udpin:127.0.0.1:14541,udpin:127.0.0.1:14542",
            "udpin:127.0.0.1:14550"),
}
STOP = {"ardupilot": '"$KIT"/arducopter/stop.sh', "px4": '"$KIT"/px4/stop.sh'}


def swarm_script(stack: str, kit: Path, sitl_dir: Path, run_dir: Path, summary: Path, extra: str = "") -> str:
    """The bash that starts 3 of the kit's vehicles, flies swarm-sim against them and stops them.

    The autopilots stand in for flight-controller hardware: above the agents (SCHED_RR 10), as
    swarm-sim puts the mock; where the kernel refuses, they run as they are.
    """
    start, fc_urls, truth_urls = SWARM[stack]
    return f"""
KIT={kit}; export SITL_RUN_DIR={sitl_dir} PX4_RUN_DIR={sitl_dir}
trap '{STOP[stack]} {sitl_dir} >/dev/null 2>&1' EXIT
{start} || exit 3
for pid in $(awk '{{print $2}}' {sitl_dir}/pids); do chrt -a -r -p 20 $pid 2>/dev/null; done
{sys.executable} -c 'import sys; from agent.sim.launcher import main; sys.exit(main())' --headless \
  --fc-urls {fc_urls} --truth-urls {truth_urls} --run-dir {run_dir} --summary {summary} {extra}
"""
