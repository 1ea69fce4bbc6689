"""Thread names and priorities the kernel sees. Linux only; elsewhere these do nothing.

Why: `ps -L`, `top -H` and /proc show which thread uses the CPU only if the threads are named
for the kernel (CPython 3.11 names them for Python alone); and a thread that shares the GIL
with the control loop must not be preemptible by ordinary work while it holds the GIL, or the
loop waits for it (priority inversion).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
import threading

_PR_SET_NAME = 15
_libc: ctypes.CDLL | None = None
#: Nice value of a background thread when the process runs at normal priority.
BACKGROUND_NICE = 10


def name_os_thread(name: str) -> None:
    """Name the calling thread for the kernel (15 bytes at most): ps, top and /proc show it."""
    global _libc
    if sys.platform != "linux":
        return
    try:
        if _libc is None:
            _libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        _libc.prctl(_PR_SET_NAME, name.encode()[:15], 0, 0, 0)
    except (OSError, AttributeError):
        pass


def run_below_control_loop() -> str:
    """Put the calling (background) thread below the control loop, and say where.

    Real time (as deployed): the lowest real-time priority of the same policy. Ordinary work
    (cameras, SLAM, logging daemons) then never preempts it while it holds the GIL, so it
    cannot stall the loop; the loop's own threads still preempt it. At normal priority it is
    niced, as a real-time slot is not there to take.
    """
    try:
        policy = os.sched_getscheduler(0)  # 0: this thread (Linux)
        if policy in (os.SCHED_FIFO, os.SCHED_RR):
            low = os.sched_get_priority_min(policy)
            os.sched_setscheduler(0, policy, os.sched_param(low))
            return f"{'SCHED_FIFO' if policy == os.SCHED_FIFO else 'SCHED_RR'} {low}"
        tid = threading.get_native_id()  # Linux nice is per thread
        nice = max(os.getpriority(os.PRIO_PROCESS, tid), BACKGROUND_NICE)
        os.setpriority(os.PRIO_PROCESS, tid, nice)
        return f"nice {nice}"
    except (OSError, AttributeError):  # not Linux, or not allowed: keep the inherited policy
        return "inherited"
