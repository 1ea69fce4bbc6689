"""Interpreter settings for a soft-real-time control loop (process-wide, applied once at start).

Two CPython behaviours make a 5 ms tick late now and then, measured on bench/loop.py:
* the cyclic garbage collector: a full collection walks every tracked object of the process
  (pymavlink's dialect, numpy, zenoh, the config...) and can take several milliseconds. After
  start-up those objects live for the whole flight, so they are frozen out of the collector
  (`gc.freeze`): later collections only walk what the loop allocates.
* the GIL switch interval: a thread that wants the GIL waits up to 5 ms by default for the
  holder to give it up. The control loop shares the interpreter with the flight-log writer and
  Zenoh's callback threads, so a ready tick could wait a whole interval behind a log record;
  0.5 ms bounds that wait at a small cost in forced switches.
"""

from __future__ import annotations

import gc
import sys

#: Seconds a thread may hold the GIL while another waits for it (CPython's default: 0.005).
SWITCH_INTERVAL_S = 0.0005


def tune_for_control_loop() -> None:
    """Call once after start-up (imports done, adapters built), before the loop runs."""
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    gc.collect()
    gc.freeze()
