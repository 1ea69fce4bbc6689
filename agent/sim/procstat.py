"""CPU time of processes and their threads from /proc, over a window: for bench/loop.py and the swarm-sim display.

A functional core and a thin shell:
  * pure: `parse_stat` (one /proc/<pid>/stat or /proc/<pid>/task/<tid>/stat text),
    `cpu_share` (ticks over a wall interval, as a share of one core), `window_cpu` (a
    process's share, and its threads' shares, from samples taken in a window), `window_open`
    (whether a launcher tick is in the in-flight window);
  * I/O: `read_process` (one sample of a process, optionally with its threads) and
    `CpuSampler` (a background thread that samples a set of processes while the window is open).

Units: CPU time in clock ticks (`os.sysconf("SC_CLK_TCK")`, 100 on Linux), wall time in
seconds of `time.monotonic()`, shares as a fraction of one core (0.21 = 21 % of one core;
a process with several busy threads can exceed 1.0).
"""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

PROC = Path("/proc")

#: The launcher's mission phase during the hold step (agent.sim.mission_driver: the step kind).
HOLD_PHASE = "hold"
#: The agent phase of a drone that computes commands (agent.runtime.mission.Phase.FLY).
FLY_PHASE = "fly"


@dataclass(frozen=True, slots=True)
class ProcStat:
    """The fields we use of one stat line (proc(5) numbering in the comments)."""

    pid: int  # (1) for a task/<tid>/stat line: the tid
    comm: str  # (2) the name, at most 15 characters; for a thread, its name (pthread_setname_np)
    state: str  # (3)
    utime_ticks: int  # (14) user CPU time
    stime_ticks: int  # (15) system CPU time
    num_threads: int  # (20)
    starttime_ticks: int  # (22) start time since boot: tells a reused pid from the process we watch
    nice: int = 0  # (19) per thread on Linux
    policy: int | None = None  # (41) SCHED_OTHER 0, SCHED_FIFO 1, SCHED_RR 2, SCHED_BATCH 3, SCHED_IDLE 5
    rt_priority: int | None = None  # (40)

    @property
    def cpu_ticks(self) -> int:
        return self.utime_ticks + self.stime_ticks


def parse_stat(text: str) -> ProcStat:
    """Parse a /proc/<pid>/stat (or task/<tid>/stat) line. The name can hold spaces and
    parentheses, so it is everything between the first '(' and the LAST ')'."""
    open_paren = text.find("(")
    close_paren = text.rfind(")")
    if open_paren < 0 or close_paren < open_paren:
        raise ValueError(f"not a /proc stat line: {text[:80]!r}")
    rest = text[close_paren + 1:].split()
    if len(rest) < 20:  # fields 3..22
        raise ValueError(f"/proc stat line too short ({len(rest) + 2} fields): {text[:80]!r}")
    try:
        return ProcStat(
            pid=int(text[:open_paren]),
            comm=text[open_paren + 1:close_paren],
            state=rest[0],
            utime_ticks=int(rest[11]),
            stime_ticks=int(rest[12]),
            num_threads=int(rest[17]),
            starttime_ticks=int(rest[19]),
            nice=int(rest[16]),
            policy=int(rest[38]) if len(rest) > 38 else None,
            rt_priority=int(rest[37]) if len(rest) > 37 else None,
        )
    except ValueError as e:
        raise ValueError(f"/proc stat line with a non-integer field: {text[:80]!r}") from e


_POLICY = {0: "other", 1: "fifo", 2: "rr", 3: "batch", 5: "idle", 6: "deadline"}


def sched_name(st: ProcStat) -> str | None:
    """'other nice 10', 'rr 10', ...: how the kernel schedules this process or thread."""
    if st.policy is None:
        return None
    name = _POLICY.get(st.policy, str(st.policy))
    return f"{name} {st.rt_priority}" if st.policy in (1, 2) else f"{name} nice {st.nice}"


def cpu_share(ticks0: int, ticks1: int, t0_s: float, t1_s: float, clk_tck: int) -> float | None:
    """CPU time between two samples as a share of one core; None for an empty or reversed interval."""
    dt = t1_s - t0_s
    if not dt > 0 or clk_tck <= 0 or ticks1 < ticks0:
        return None
    return (ticks1 - ticks0) / clk_tck / dt


@dataclass(frozen=True, slots=True)
class ProcSample:
    """One reading of one process: its own stat and (optionally) each thread's, at `mono_s`."""

    mono_s: float
    stat: ProcStat
    threads: Mapping[int, ProcStat] | None = None  # tid -> stat; None: threads not read


def _r(x: float | None, nd: int = 4) -> float | None:
    return None if x is None else round(x, nd)


def window_cpu(samples: Sequence[ProcSample], clk_tck: int, top_threads: int = 8) -> dict[str, Any]:
    """One process's CPU over the window its samples cover (oldest first).

    The share is over the first and the last sample of the same process (same start time: a
    pid reused by another process ends the series). Threads come from the first and last
    samples that read them: a thread alive at both counts its difference; a thread started in
    the window counts from zero (its time starts at 0); a thread that ended inside the window
    is not seen (its time is in the process's total, hence `threads_unaccounted_share_of_core`).
    `max_interval_share_of_core`: the busiest interval between consecutive samples.

    Thread rows carry what /proc tells about a thread besides its name, since on CPython
    before 3.14 Python thread names do not reach the kernel (every Python thread is `python`):
    `main` (tid == pid: the event loop's thread), `sched` (policy and nice: a niced writer
    thread stands out) and `started_s` (seconds after the process started). The process
    total and the threads' sum are rounded to ticks separately, so `unaccounted` can be a
    tick's worth below zero.
    """
    if not samples:
        return {"cpu_share_of_core": None, "note": "no sample in the window"}
    first = samples[0]
    series = [s for s in samples if s.stat.starttime_ticks == first.stat.starttime_ticks]
    last = series[-1]
    share = cpu_share(first.stat.cpu_ticks, last.stat.cpu_ticks, first.mono_s, last.mono_s, clk_tck)
    out: dict[str, Any] = {
        "cpu_share_of_core": _r(share),
        "user_share_of_core": _r(cpu_share(first.stat.utime_ticks, last.stat.utime_ticks, first.mono_s,
                                           last.mono_s, clk_tck)),
        "system_share_of_core": _r(cpu_share(first.stat.stime_ticks, last.stat.stime_ticks, first.mono_s,
                                             last.mono_s, clk_tck)),
        "window_s": round(last.mono_s - first.mono_s, 3),
        "samples": len(series),
    }
    if len(series) < len(samples):
        out["note"] = "the pid was reused inside the window: figures up to the last sample of the process"
    elif share is None:
        out["note"] = "fewer than two samples in the window"
    intervals = [cpu_share(a.stat.cpu_ticks, b.stat.cpu_ticks, a.mono_s, b.mono_s, clk_tck)
                 for a, b in zip(series, series[1:])]
    intervals = [x for x in intervals if x is not None]
    out["max_interval_share_of_core"] = _r(max(intervals)) if intervals else None
    with_threads = [s for s in series if s.threads is not None]
    if len(with_threads) >= 2:
        t_first, t_last = with_threads[0], with_threads[-1]
        pid = first.stat.pid
        rows = []
        for tid, st in (t_last.threads or {}).items():
            before = (t_first.threads or {}).get(tid)
            if before is not None and before.starttime_ticks != st.starttime_ticks:
                before = None  # tid reused: a new thread
            s = cpu_share(before.cpu_ticks if before is not None else 0, st.cpu_ticks,
                          t_first.mono_s, t_last.mono_s, clk_tck)
            if s is not None:
                rows.append((s, tid, st))
        rows.sort(key=lambda r: (-r[0], r[1]))
        seen = sum(r[0] for r in rows)
        out["threads_top"] = [{"tid": tid, "comm": st.comm, "main": tid == pid, "sched": sched_name(st),
                               "started_s": round((st.starttime_ticks - first.stat.starttime_ticks) / clk_tck, 2),
                               "cpu_share_of_core": _r(s)}
                              for s, tid, st in rows[:top_threads]]
        out["threads_other_share_of_core"] = _r(sum(r[0] for r in rows[top_threads:]))
        out["threads_seen"] = len(rows)
        whole = cpu_share(t_first.stat.cpu_ticks, t_last.stat.cpu_ticks, t_first.mono_s, t_last.mono_s, clk_tck)
        out["threads_unaccounted_share_of_core"] = _r(None if whole is None else whole - seen)
    return out


def window_open(mission_phase: str, agent_phases: Mapping[int, str], ids: Iterable[int]) -> bool:
    """The in-flight window: the mission's hold step, with every agent reporting phase `fly`."""
    ids = list(ids)
    return (mission_phase == HOLD_PHASE and bool(ids)
            and all(agent_phases.get(i) == FLY_PHASE for i in ids))


# ----------------------------------------------------------------------------- I/O shell
def _read_text(path: Path) -> str | None:
    try:
        return path.read_text()
    except (FileNotFoundError, ProcessLookupError):
        return None  # gone
    except OSError:
        return None


def read_process(pid: int, *, threads: bool = False, proc_root: Path = PROC,
                 clock: Callable[[], float] = time.monotonic) -> ProcSample | None:
    """One sample of `pid` (None if it is gone). The time is taken just before its stat is read.
    Threads are read from task/<tid>/stat, whose name field is the same 15-character name as
    task/<tid>/comm, so one read per thread is enough."""
    t = clock()
    text = _read_text(proc_root / str(pid) / "stat")
    if text is None:
        return None
    try:
        stat = parse_stat(text)
    except ValueError:
        return None
    task_stats: dict[int, ProcStat] | None = None
    if threads:
        task_stats = {}
        try:
            tids = [int(n) for n in os.listdir(proc_root / str(pid) / "task") if n.isdigit()]
        except OSError:
            tids = []
        for tid in tids:
            tt = _read_text(proc_root / str(pid) / "task" / str(tid) / "stat")
            if tt is None:
                continue
            try:
                task_stats[tid] = parse_stat(tt)
            except ValueError:
                continue
    return ProcSample(t, stat, task_stats)


class CpuSampler:
    """Samples named processes every `period_s` while the window is open, in a background thread.

    Drive it from the launcher's `on_tick` hook (`SimOptions.on_tick`, 5 Hz, the launcher's
    thread): `set_targets` with the pids, `set_window(open)` with the window state. Opening the
    window wakes the sampler at once (first sample at the edge); closing it wakes it for one
    last sample, still counted in the window. Threads are read at those two edge samples only
    (what `window_cpu` uses), so a 0.5 s sample reads one stat file per process.
    """

    def __init__(self, period_s: float = 0.5, *, proc_root: Path = PROC,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.period_s = period_s
        self._proc_root = proc_root
        self._clock = clock
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._targets: dict[str, tuple[int, bool]] = {}  # name -> (pid, read threads)
        self._state = "before"  # before -> window -> after
        self._closing = False
        self._opened_at: float | None = None
        self._closed_at: float | None = None
        self.samples: dict[str, list[ProcSample]] = {}
        self.pids: dict[str, int] = {}
        self.sample_wall_s: list[float] = []
        self._thread_cpu_s = 0.0
        self._thread = threading.Thread(target=self._run, name="bench-cpu-sampler", daemon=True)

    def start(self) -> "CpuSampler":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=5.0)

    def set_targets(self, targets: Mapping[str, tuple[int, bool]]) -> None:
        with self._lock:
            for name, t in targets.items():
                self._targets.setdefault(name, t)  # first pid wins: a later one would be another process

    def set_window(self, is_open: bool) -> None:
        with self._lock:
            if is_open and self._state == "before":
                self._state = "window"
                self._opened_at = self._clock()
                self._wake.set()
            elif not is_open and self._state == "window" and not self._closing:
                self._closing = True
                self._closed_at = self._clock()
                self._wake.set()

    @property
    def window(self) -> dict[str, Any]:
        with self._lock:
            return {"state": self._state, "opened_mono_s": self._opened_at, "closed_mono_s": self._closed_at,
                    "closed": self._state == "after"}

    @property
    def sampler_cpu_s(self) -> float:
        return self._thread_cpu_s

    def _run(self) -> None:
        edge = True  # the next window sample is an edge one (reads threads)
        while not self._stop.is_set():
            self._wake.clear()
            with self._lock:
                state, closing = self._state, self._closing
                targets = dict(self._targets)
            if state == "window":
                c0, w0 = time.thread_time(), time.perf_counter()
                for name, (pid, threads) in targets.items():
                    s = read_process(pid, threads=threads and (edge or closing), proc_root=self._proc_root,
                                     clock=self._clock)
                    if s is not None:
                        self.samples.setdefault(name, []).append(s)
                        self.pids[name] = pid
                self.sample_wall_s.append(time.perf_counter() - w0)
                self._thread_cpu_s += time.thread_time() - c0
                edge = False
                if closing:
                    with self._lock:
                        self._state, self._closing = "after", False
                    continue
            self._wake.wait(self.period_s)
