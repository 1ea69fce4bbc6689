"""systemd readiness and watchdog notifications (the sd_notify protocol), spoken directly.

Why no library: the protocol is one AF_UNIX datagram of newline-separated KEY=VALUE
lines sent to the socket named in $NOTIFY_SOCKET (a leading '@' means the Linux abstract
namespace). That is smaller than any dependency. When $NOTIFY_SOCKET is unset (run from
a shell, from a test, under swarm-sim) every call is a cheap no-op, so the runtime can
call the notifier unconditionally.

A notification must never take the agent down: send errors are counted, not raised.

`WatchdogGate` is the pure part: it decides, from the control loop's tick history and an
injected clock, whether a WATCHDOG=1 may be sent now. It allows one only while the loop is
healthy (recent ticks arrived, few deadline misses), so a hung or starved loop stops
feeding systemd's WatchdogSec= and systemd restarts the service.
"""

from __future__ import annotations

import os
import socket
from collections import deque
from dataclasses import dataclass
from typing import Callable, Mapping

__all__ = ["Notifier", "SystemdWatchdog", "WatchdogGate", "WatchdogPolicy", "watchdog_interval_s",
           "notify_socket_address"]


def notify_socket_address(value: str | None) -> str | bytes | None:
    """$NOTIFY_SOCKET -> an address for socket.sendto, or None if unusable.

    '@name' is the abstract namespace (a leading NUL byte on the wire); an absolute path
    is a filesystem socket. Anything else (empty, relative, vsock:) is not supported here.
    """
    if not value:
        return None
    if value.startswith("@"):
        return b"\0" + value[1:].encode()
    if value.startswith("/"):
        return value
    return None


def watchdog_interval_s(environ: Mapping[str, str] | None = None, pid: int | None = None) -> float | None:
    """The watchdog period systemd expects (WatchdogSec=), or None if no watchdog is asked of us.

    $WATCHDOG_USEC is microseconds; $WATCHDOG_PID, when set, names the process that must
    send WATCHDOG=1 — if that is not us, the watchdog is not ours to feed.
    """
    env = os.environ if environ is None else environ
    usec = env.get("WATCHDOG_USEC")
    if not usec:
        return None
    try:
        usec_i = int(usec)
    except ValueError:
        return None
    if usec_i <= 0:
        return None
    wpid = env.get("WATCHDOG_PID")
    if wpid:
        try:
            if int(wpid) != (os.getpid() if pid is None else pid):
                return None
        except ValueError:
            return None
    return usec_i / 1e6


class Notifier:
    """Sends sd_notify datagrams to $NOTIFY_SOCKET; a no-op when it is unset.

    Not thread-safe by design: call it from the runtime's event loop only.
    """

    def __init__(self, environ: Mapping[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        self._address = notify_socket_address(env.get("NOTIFY_SOCKET"))
        self._sock: socket.socket | None = None
        self.sent_count = 0
        self.error_count = 0
        self.last_error: str | None = None

    @property
    def enabled(self) -> bool:
        return self._address is not None

    def notify(self, **fields: str | int) -> bool:
        """Send KEY=VALUE lines in one datagram. True if sent (False when disabled or on error)."""
        if self._address is None:
            return False
        payload = "\n".join(f"{k}={_one_line(str(v))}" for k, v in fields.items()).encode()
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)
            self._sock.sendto(payload, self._address)
        except OSError as exc:
            self.error_count += 1
            self.last_error = f"{type(exc).__name__}: {exc}"
            self._close_socket()
            return False
        self.sent_count += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        """READY=1 (plus MAINPID, so NotifyAccess=main holds even if we were exec'ed by a wrapper)."""
        fields: dict[str, str | int] = {"READY": 1, "MAINPID": os.getpid()}
        if status is not None:
            fields["STATUS"] = status
        return self.notify(**fields)

    def status(self, text: str) -> bool:
        return self.notify(STATUS=text)

    def stopping(self, status: str | None = None) -> bool:
        fields: dict[str, str | int] = {"STOPPING": 1}
        if status is not None:
            fields["STATUS"] = status
        return self.notify(**fields)

    def reloading(self) -> bool:
        return self.notify(RELOADING=1)

    def watchdog(self) -> bool:
        return self.notify(WATCHDOG=1)

    def watchdog_trigger(self) -> bool:
        """Ask systemd to act as if the watchdog expired (used on an unrecoverable internal fault)."""
        return self.notify(WATCHDOG="trigger")

    def extend_timeout(self, seconds: float) -> bool:
        """EXTEND_TIMEOUT_USEC: e.g. while landing during stop, so TimeoutStopSec is not hit mid-descent."""
        return self.notify(EXTEND_TIMEOUT_USEC=max(0, int(seconds * 1e6)))

    def close(self) -> None:
        self._close_socket()

    def _close_socket(self) -> None:
        if self._sock is not None:
            try:
                self._sock.close()
            finally:
                self._sock = None

    def __enter__(self) -> "Notifier":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _one_line(text: str) -> str:
    # A newline inside a value would start a new (possibly meaningful) assignment.
    return text.replace("\n", " ").replace("\r", " ")


@dataclass(frozen=True, slots=True)
class WatchdogPolicy:
    """When the loop counts as healthy.

    ping_interval_s:  how often WATCHDOG=1 is sent while healthy (systemd advises half of WatchdogSec).
    stall_after_s:    no tick for this long = stalled (hung or starved loop).
    window_ticks:     how many recent ticks are judged.
    max_missed_fraction: more deadline misses than this fraction of the window = unhealthy.
    """

    ping_interval_s: float
    stall_after_s: float
    window_ticks: int = 50
    max_missed_fraction: float = 0.5

    def __post_init__(self) -> None:
        if self.ping_interval_s <= 0 or self.stall_after_s <= 0:
            raise ValueError("ping_interval_s and stall_after_s must be > 0")
        if self.window_ticks < 1:
            raise ValueError("window_ticks must be >= 1")
        if not 0.0 <= self.max_missed_fraction <= 1.0:
            raise ValueError("max_missed_fraction must be in [0, 1]")

    @classmethod
    def for_watchdog(cls, watchdog_s: float, tick_period_s: float) -> "WatchdogPolicy":
        """Defaults derived from WatchdogSec and the loop period.

        Ping at half the watchdog; call the loop stalled after 20 missed periods (but at
        most a quarter of the watchdog), so systemd sees silence well before it expires;
        call it starved when more than 80 % of the last second's ticks overran.
        """
        stall = min(max(20 * tick_period_s, 0.05), watchdog_s / 4)
        window = max(1, int(round(1.0 / tick_period_s)))  # about one second of ticks
        # Starved = more than 80 % of the last second's ticks overran. A loop that misses some
        # deadlines still commands hold safely; restarting it in flight is worse than that.
        return cls(ping_interval_s=watchdog_s / 2, stall_after_s=stall, window_ticks=window,
                   max_missed_fraction=0.8)


class WatchdogGate:
    """Decides whether WATCHDOG=1 may be sent. Pure: time comes in as an argument.

    Feed it every tick with `feed(now_s, on_time)`; it returns True when a ping is due and
    the loop is healthy. `poll(now_s)` answers the same question without a tick, for a side
    task — it refuses when the last tick is older than stall_after_s, so a stalled loop
    cannot be hidden by a task that still runs.
    """

    def __init__(self, policy: WatchdogPolicy) -> None:
        self.policy = policy
        self._recent: deque[bool] = deque(maxlen=policy.window_ticks)
        self._misses_in_window = 0
        self._last_tick_s: float | None = None
        self._last_ping_s: float | None = None
        self.pings = 0
        self.withheld = 0

    def feed(self, now_s: float, on_time: bool) -> bool:
        """Record one completed tick (on_time: it met its deadline); True = send WATCHDOG=1 now."""
        if len(self._recent) == self._recent.maxlen and not self._recent[0]:
            self._misses_in_window -= 1
        self._recent.append(on_time)
        if not on_time:
            self._misses_in_window += 1
        self._last_tick_s = now_s
        return self.poll(now_s)

    def healthy(self, now_s: float) -> bool:
        if self._last_tick_s is None:
            return False
        if now_s - self._last_tick_s > self.policy.stall_after_s:
            return False
        return self._misses_in_window <= self.policy.max_missed_fraction * len(self._recent)

    def poll(self, now_s: float) -> bool:
        """True if a ping is due now and the loop is healthy (then the ping is counted as sent)."""
        due = self._last_ping_s is None or now_s - self._last_ping_s >= self.policy.ping_interval_s
        if not due:
            return False
        if not self.healthy(now_s):
            self.withheld += 1
            return False
        self._last_ping_s = now_s
        self.pings += 1
        return True


class SystemdWatchdog:
    """Notifier + WatchdogGate + clock in one object the control loop calls once per tick.

    `tick(timing)` takes the runtime's per-tick timing (anything with a boolean
    `deadline_missed`) and sends WATCHDOG=1 when the gate allows. Build it with
    `from_env(...)`, which returns None when systemd asked for no watchdog (then the
    loop has nothing to call).
    """

    def __init__(self, notifier: Notifier, gate: WatchdogGate, clock: Callable[[], float]) -> None:
        self.notifier = notifier
        self.gate = gate
        self._clock = clock

    @classmethod
    def from_env(cls, notifier: Notifier, clock: Callable[[], float], tick_period_s: float,
                 environ: Mapping[str, str] | None = None) -> "SystemdWatchdog | None":
        if not notifier.enabled:
            return None
        interval = watchdog_interval_s(environ)
        if interval is None:
            return None
        return cls(notifier, WatchdogGate(WatchdogPolicy.for_watchdog(interval, tick_period_s)), clock)

    def tick(self, timing: object, healthy: bool | None = None) -> bool:
        """Feed one finished tick; True if WATCHDOG=1 was sent.

        healthy: the caller's verdict on this tick; None means "met its deadline". Pass
        False for a tick that only held because an injected compute worker is stuck (such a
        tick is on time, yet the loop is not doing its job; a restart may recover it). The
        shipped loop computes inline: a hung compute stops the ticks, so this is not fed at all.
        """
        on_time = (not bool(getattr(timing, "deadline_missed", False))) if healthy is None else bool(healthy)
        if self.gate.feed(self._clock(), on_time):
            return self.notifier.watchdog()
        return False

    def poll(self) -> bool:
        """From a side task: ping only if the loop's recent ticks are healthy and recent."""
        if self.gate.poll(self._clock()):
            return self.notifier.watchdog()
        return False
