"""Kernel-visible thread names and the background-thread priority rule (Linux)."""

from __future__ import annotations

import os
import sys
import threading

import pytest

from agent.threads import BACKGROUND_NICE, name_os_thread, run_background_thread

linux = pytest.mark.skipif(sys.platform != "linux", reason="Linux thread names and priorities")


def _in_thread(fn):
    out: dict = {}

    def run() -> None:
        out["value"] = fn()
        out["tid"] = threading.get_native_id()
        out["policy"] = os.sched_getscheduler(0)
        out["param"] = os.sched_getparam(0).sched_priority
        out["nice"] = os.getpriority(os.PRIO_PROCESS, out["tid"])
        with open(f"/proc/self/task/{out['tid']}/comm") as f:
            out["comm"] = f.read().strip()

    t = threading.Thread(target=run)
    t.start()
    t.join()
    return out


@linux
def test_name_shows_in_proc() -> None:
    got = _in_thread(lambda: name_os_thread("control-worker-long-name"))
    assert got["comm"] == "control-worker-"  # the kernel keeps 15 bytes


@linux
def test_at_normal_priority_a_background_thread_is_niced() -> None:
    if os.sched_getscheduler(0) != os.SCHED_OTHER:
        pytest.skip("the test process itself runs real time")
    got = _in_thread(run_background_thread)
    assert got["value"].startswith("nice") and got["nice"] >= BACKGROUND_NICE


@linux
def test_real_time_background_thread_keeps_the_loops_priority() -> None:
    try:
        os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(10))
    except PermissionError:
        pytest.skip("no permission for real-time scheduling here")
    try:
        got = _in_thread(run_background_thread)  # the thread inherits RR 10 and keeps it
    finally:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    assert got["policy"] == os.SCHED_RR and got["param"] == 10
    assert got["value"] == "SCHED_RR 10 (the loop's)"


@linux
def test_importing_the_agent_keeps_blas_to_one_thread() -> None:
    import subprocess

    code = "import os, agent, numpy; numpy.ones((50, 50)) @ numpy.ones((50, 3)); print(len(os.listdir('/proc/self/task')))"
    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert out.stdout.strip() == "1"  # no BLAS worker thread spinning beside the control loop
