"""A Zenoh router for the network lab: a zenoh-python session in router mode, from a json5
config (deploy/zenoh's, as generated), until SIGTERM/SIGINT. There is no zenohd binary here;
the router code is the same Rust inside the Python wheel.

    python -m agent.sim.netlab_router CONFIG.json5 [--ready-file PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="netlab-router", description=__doc__.splitlines()[0])
    p.add_argument("config", help="zenoh json5 config (mode router)")
    p.add_argument("--ready-file", help="written (JSON: pid, zid) once the router listens")
    a = p.parse_args(argv)
    import zenoh

    stop = threading.Event()
    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, lambda *_: stop.set())
    try:
        session = zenoh.open(zenoh.Config.from_file(a.config))
    except Exception as e:  # zenoh's error, readable
        print(f"netlab-router: cannot open the router session from {a.config}: {e}", file=sys.stderr)
        return 1
    if a.ready_file:
        tmp = f"{a.ready_file}.tmp"
        with open(tmp, "w") as f:
            json.dump({"pid": os.getpid(), "zid": str(session.zid())}, f)
        os.replace(tmp, a.ready_file)
    print(f"netlab-router: {session.zid()} up ({a.config})", file=sys.stderr, flush=True)
    while not stop.wait(0.5):
        pass
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
