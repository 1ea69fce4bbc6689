"""Start and stop the launcher's child processes without ever leaving orphans.

Each child runs in its own process group (so a stop reaches anything it spawned), with its
stdout+stderr captured to a log file in the run folder. Stopping is SIGTERM to the group,
then SIGKILL after a timeout. Three layers make sure nothing outlives the launcher:

1. the normal path: `Supervisor.stop_all()` (also from `atexit` and the launcher's signal handlers);
2. `PR_SET_PDEATHSIG` (Linux): the kernel sends the child SIGTERM when the launcher dies,
   even by SIGKILL;
3. a watchdog process that holds a pipe from the launcher and knows every child's process
   group: when the pipe reaches EOF (the launcher died, however) it sends SIGTERM to every
   group still registered, waits a grace period and SIGKILLs what is left. This also catches
   grandchildren and children that ignore SIGTERM, which PDEATHSIG alone cannot.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import select
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Mapping, Sequence

log = logging.getLogger(__name__)

_PR_SET_PDEATHSIG = 1


def _libc() -> ctypes.CDLL | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    except OSError:
        return None


_LIBC = _libc()


def _make_preexec(parent_pid: int, death_signal: int, rt_priority: int | None = None, nice: int = 0):
    """preexec_fn for Popen: ask the kernel to signal us when the launcher dies, and set the
    child's scheduling before exec, so every thread it starts inherits it.

    Runs in the child between fork and exec: only plain syscalls (prctl, sched_setscheduler,
    setpriority). If the parent already died before prctl took effect we exit at once.
    rt_priority: SCHED_RR at this priority if the kernel allows it, else `nice`.
    """
    libc = _LIBC

    def preexec() -> None:
        if libc is not None:
            libc.prctl(_PR_SET_PDEATHSIG, death_signal, 0, 0, 0)
        if os.getppid() != parent_pid:
            os._exit(1)
        if rt_priority is not None:
            try:
                os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(rt_priority))
                return
            except OSError:
                pass
        if nice:
            try:
                os.setpriority(os.PRIO_PROCESS, 0, nice)
            except OSError:
                pass

    return preexec


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
        return True
    except ProcessLookupError:
        return False
    except PermissionError:
        return True


def _signal_group(pgid: int, sig: int) -> None:
    try:
        os.killpg(pgid, sig)
    except (ProcessLookupError, PermissionError):
        pass


@dataclass
class Child:
    """One started child process."""

    name: str
    argv: tuple[str, ...]
    popen: subprocess.Popen[bytes]
    log_path: Path | None
    started_monotonic_s: float
    _log_file: IO[bytes] | None = field(default=None, repr=False)

    @property
    def pid(self) -> int:
        return self.popen.pid

    @property
    def pgid(self) -> int:
        # The child is its own group leader (start_new_session), so pgid == pid.
        return self.popen.pid

    def poll(self) -> int | None:
        return self.popen.poll()

    @property
    def running(self) -> bool:
        return self.popen.poll() is None

    def send_signal(self, sig: int) -> None:
        """Signal the child process only (not its group), e.g. SIGUSR1 to the mock."""
        if self.running:
            try:
                self.popen.send_signal(sig)
            except ProcessLookupError:
                pass

    def log_tail(self, max_bytes: int = 2000) -> str:
        if self.log_path is None or not self.log_path.exists():
            return ""
        with open(self.log_path, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - max_bytes))
            return f.read().decode("utf-8", "replace")


class _Watchdog:
    """Handle on the watchdog process: register/unregister child process groups."""

    def __init__(self, grace_s: float) -> None:
        self._lock = threading.Lock()
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "agent.sim.processes", "--watchdog", f"{grace_s:.3f}"],
            stdin=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,  # Ctrl-C on the terminal must not kill the watchdog first
            close_fds=True,
        )

    def _send(self, line: str) -> None:
        with self._lock:
            if self._proc.stdin is None or self._proc.stdin.closed:
                return
            try:
                self._proc.stdin.write(line.encode("ascii") + b"\n")
                self._proc.stdin.flush()
            except (BrokenPipeError, OSError):
                log.warning("watchdog pipe broken; relying on PDEATHSIG")

    def register(self, pgid: int) -> None:
        self._send(f"+{pgid}")

    def unregister(self, pgid: int) -> None:
        self._send(f"-{pgid}")

    def close(self) -> None:
        """Normal end: everything is stopped, tell the watchdog to exit without acting."""
        self._send("quit")
        with self._lock:
            if self._proc.stdin is not None and not self._proc.stdin.closed:
                try:
                    self._proc.stdin.close()
                except OSError:
                    pass
        try:
            self._proc.wait(timeout=2.0)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()

    @property
    def pid(self) -> int:
        return self._proc.pid


class Supervisor:
    """Owns every child the launcher starts; `stop_all()` leaves nothing running.

    Children are started from the thread that creates the Supervisor (PDEATHSIG fires when
    the *thread* that forked the child exits, so forking from a short-lived thread would kill
    children early).
    """

    def __init__(self, *, watchdog: bool = True, watchdog_grace_s: float = 5.0) -> None:
        self._children: list[Child] = []
        self._lock = threading.Lock()
        self._watchdog = _Watchdog(watchdog_grace_s) if watchdog else None
        self._closed = False
        self._forgotten: set[int] = set()

    @property
    def children(self) -> tuple[Child, ...]:
        with self._lock:
            return tuple(self._children)

    @property
    def watchdog_pid(self) -> int | None:
        return self._watchdog.pid if self._watchdog else None

    def start(
        self,
        name: str,
        argv: Sequence[str],
        *,
        log_path: Path | None = None,
        env: Mapping[str, str] | None = None,
        cwd: Path | None = None,
        death_signal: int = signal.SIGTERM,
        rt_priority: int | None = None,
        nice: int = 0,
    ) -> Child:
        """Start `argv` in its own process group, output to `log_path` (or discarded).

        rt_priority / nice: the child's scheduling (see `_make_preexec`); the defaults leave it.
        """
        if self._closed:
            raise RuntimeError("supervisor already stopped")
        log_file: IO[bytes] | None = None
        if log_path is not None:
            log_path.parent.mkdir(parents=True, exist_ok=True)
            log_file = open(log_path, "ab", buffering=0)
        full_env = dict(os.environ)
        if env:
            full_env.update(env)
        try:
            popen = subprocess.Popen(
                list(argv),
                stdin=subprocess.DEVNULL,
                stdout=log_file if log_file is not None else subprocess.DEVNULL,
                stderr=subprocess.STDOUT,
                env=full_env,
                cwd=str(cwd) if cwd else None,
                start_new_session=True,
                preexec_fn=_make_preexec(os.getpid(), int(death_signal), rt_priority, nice),
                close_fds=True,
            )
        except OSError:
            if log_file is not None:
                log_file.close()
            raise
        child = Child(name, tuple(argv), popen, log_path, time.monotonic(), log_file)
        with self._lock:
            self._children.append(child)
        if self._watchdog is not None:
            self._watchdog.register(child.pgid)
        log.debug("started %s pid=%d: %s", name, child.pid, " ".join(argv))
        return child

    def exited(self) -> list[tuple[Child, int]]:
        """Children that have exited, with their return codes. A reaped child whose group is
        empty is forgotten by the watchdog at once, so a later process reusing that id is safe."""
        out = []
        for c in self.children:
            rc = c.poll()
            if rc is not None:
                out.append((c, rc))
                if self._watchdog is not None and c.pgid not in self._forgotten and not _group_alive(c.pgid):
                    self._watchdog.unregister(c.pgid)
                    self._forgotten.add(c.pgid)
        return out

    def stop(self, child: Child, *, timeout_s: float = 5.0, sig: int = signal.SIGTERM) -> int:
        """SIGTERM the child's group, wait up to `timeout_s`, then SIGKILL. Returns the exit code."""
        return self.stop_many([child], timeout_s=timeout_s, sig=sig)[child.name]

    def stop_many(
        self, children: Sequence[Child], *, timeout_s: float = 5.0, sig: int = signal.SIGTERM
    ) -> dict[str, int]:
        """Stop several children in parallel (one shared timeout), then reap them."""
        for c in children:
            if c.running:
                _signal_group(c.pgid, sig)
        deadline = time.monotonic() + timeout_s
        for c in children:
            remaining = max(0.0, deadline - time.monotonic())
            try:
                c.popen.wait(timeout=remaining)
            except subprocess.TimeoutExpired:
                log.warning("%s (pid %d) did not exit within %.1f s: SIGKILL", c.name, c.pid, timeout_s)
        rcs: dict[str, int] = {}
        for c in children:
            # Kill the whole group: the leader may be gone while something it spawned lives on.
            if c.running or _group_alive(c.pgid):
                _signal_group(c.pgid, signal.SIGKILL)
            rcs[c.name] = c.popen.wait()
            if self._watchdog is not None and c.pgid not in self._forgotten:
                self._watchdog.unregister(c.pgid)
                self._forgotten.add(c.pgid)
            if c._log_file is not None:
                c._log_file.close()
                c._log_file = None
        return rcs

    def stop_all(self, *, timeout_s: float = 5.0) -> dict[str, int]:
        """Stop every child (idempotent), then the watchdog."""
        with self._lock:
            if self._closed:
                return {}
            self._closed = True
        rcs = self.stop_many(self.children, timeout_s=timeout_s)
        if self._watchdog is not None:
            self._watchdog.close()
        return rcs

    def __enter__(self) -> "Supervisor":
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop_all()


def _watchdog_main(grace_s: float) -> int:
    """Watchdog process body: on EOF of stdin (launcher gone), end every registered group."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # only the pipe tells us when to act
    groups: set[int] = set()
    buf = b""
    fd = sys.stdin.fileno()
    while True:
        readable, _, _ = select.select([fd], [], [], 1.0)
        if not readable:
            continue
        chunk = os.read(fd, 4096)
        if not chunk:
            break  # EOF: the launcher died (or closed without "quit")
        buf += chunk
        while b"\n" in buf:
            line, buf = buf.split(b"\n", 1)
            text = line.decode("ascii", "replace").strip()
            if text == "quit":
                return 0
            try:
                if text.startswith("+"):
                    groups.add(int(text[1:]))
                elif text.startswith("-"):
                    groups.discard(int(text[1:]))
            except ValueError:
                continue
    for g in groups:
        _signal_group(g, signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    while time.monotonic() < deadline and any(_group_alive(g) for g in groups):
        time.sleep(0.05)
    for g in groups:
        if _group_alive(g):
            _signal_group(g, signal.SIGKILL)
    return 0


if __name__ == "__main__":
    if len(sys.argv) >= 2 and sys.argv[1] == "--watchdog":
        sys.exit(_watchdog_main(float(sys.argv[2]) if len(sys.argv) > 2 else 5.0))
    print("usage: python -m agent.sim.processes --watchdog GRACE_S", file=sys.stderr)
    sys.exit(2)
