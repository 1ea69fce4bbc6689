"""Thread names and priorities the kernel sees. Linux only; elsewhere these do nothing.

Why: `ps -L`, `top -H` and /proc show which thread uses the CPU only if the threads are named
for the kernel (CPython 3.11 names them for Python alone); and a thread that shares the GIL
with the control loop must not be preemptible by ordinary work while it holds the GIL, nor
starved by other real-time work, or the loop waits for it (priority inversion).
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


def run_background_thread() -> str:
    """Schedule the calling background thread (one that shares the GIL with the control loop),
    and say how.

    Real time (as deployed): it keeps the loop's own real-time priority. Ordinary work (cameras,
    SLAM, CPU hogs) then never preempts it while it holds the GIL the loop waits for. Any lower
    priority is unbounded inversion when real-time work saturates the cores: a thread at the
    lowest real-time priority holding the GIL got no CPU at all while 20 agents at priority 10
    shared 2 cores, and its own loop stood still for 50 s. The kernel's real-time throttling
    leaves its 5 % only to normal threads. At normal priority it is niced, as measured on
    2026-12-13 (ed00d29: its bursts had cost five time-shared agents 16.8 % of their deadlines).
    """
    try:
        policy = os.sched_getscheduler(0)  # 0: this thread (Linux)
        if policy in (os.SCHED_FIFO, os.SCHED_RR):
            name = "SCHED_FIFO" if policy == os.SCHED_FIFO else "SCHED_RR"
            return f"{name} {os.sched_getparam(0).sched_priority} (the loop's)"
        tid = threading.get_native_id()  # Linux nice is per thread
        nice = max(os.getpriority(os.PRIO_PROCESS, tid), BACKGROUND_NICE)
        os.setpriority(os.PRIO_PROCESS, tid, nice)
        return f"nice {nice}"
    except (OSError, AttributeError):  # not Linux, or not allowed: keep the inherited policy
        return "inherited"
