"""Runs one `agent.sim.launcher.run_sim` from a JSON argument (for the fault tests).

A subprocess rather than a thread so the test can watch its stdout ("[swarm-sim] step ..."),
find the agents among ITS children, and so a signal to the launcher does not hit pytest.
`mock_args` go to sitl-mock after the launcher's own arguments (argparse: the last one wins).
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

from agent.sim.launcher import SimOptions, run_sim


def main() -> int:
    o = json.loads(sys.argv[1])
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    summary = run_sim(SimOptions(
        drones=o["drones"], config=Path(o["config"]), mission=Path(o["mission"]), run_dir=Path(o["run_dir"]),
        headless=True, timeout_s=float(o["timeout_s"]), mock_args=tuple(o.get("mock_args", ())),
        landing_timeout_s=float(o.get("landing_timeout_s", 60.0)),
    ))
    print(json.dumps({"ok": summary.ok}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
