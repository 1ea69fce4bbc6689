"""Live terminal progress for swarm-sim: phase, per-drone state, formation error, min separation.

`render(frame)` is pure (a frame in, lines out) so it is testable; `LiveDisplay` redraws
those lines in place with plain ANSI (cursor up + clear line), and is off with --headless
or when stdout is not a TTY. When off, phase changes and warnings are still printed as
ordinary `[swarm-sim] ...` lines on stderr (`note()`), so a CI log tells the story too and
stdout carries only the final report.
"""

from __future__ import annotations

import math
import re
import shutil
import sys
import time
from dataclasses import dataclass, field
from typing import TextIO


_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


@dataclass(frozen=True, slots=True)
class DroneRow:
    drone_id: int
    state: str  # e.g. "fly", "takeoff", "landed", "lost", "no data"
    pos_ned_m: tuple[float, float, float] | None = None
    speed_m_s: float | None = None
    age_s: float | None = None  # age of the latest state message
    miss_ratio: float | None = None
    tick_p99_ms: float | None = None
    alive: bool = True
    note: str = ""
    cpu_share: float | None = None  # the agent process's CPU, share of one core (from /proc)


@dataclass(frozen=True, slots=True)
class DisplayFrame:
    elapsed_s: float
    phase: str
    step_index: int
    step_count: int
    drones: tuple[DroneRow, ...]
    formation_error_m: float | None = None
    min_separation_m: float | None = None
    safety_distance_m: float | None = None
    messages: tuple[str, ...] = field(default_factory=tuple)  # the latest notes, newest last


def _f(v: float | None, fmt: str, width: int) -> str:
    if v is None or not math.isfinite(v):
        return "-".rjust(width)
    return format(v, fmt).rjust(width)


def render(frame: DisplayFrame, *, color: bool = False) -> list[str]:
    """The progress screen as lines (no trailing newlines)."""
    red, green, dim, reset = ("\x1b[31m", "\x1b[32m", "\x1b[2m", "\x1b[0m") if color else ("", "", "", "")
    sep = frame.min_separation_m
    sep_txt = _f(sep, ".2f", 6).strip() + " m"
    if sep is not None and frame.safety_distance_m is not None and math.isfinite(sep):
        sep_txt = (red if sep < frame.safety_distance_m else green) + sep_txt + reset
        sep_txt += f" (safety {frame.safety_distance_m:g} m)"
    step = f"{frame.step_index + 1}/{frame.step_count}" if frame.step_index >= 0 else "-"
    lines = [
        f"swarm-sim  t={frame.elapsed_s:6.1f} s  phase: {frame.phase}  step {step}",
        f"formation error {_f(frame.formation_error_m, '.2f', 6).strip()} m (vs the reference)   "
        f"min separation {sep_txt}   [agents' own positions; ground truth in the report]",
        f"{'id':>3} {'state':<10} {'north':>7} {'east':>7} {'alt':>6} {'speed':>6} {'age':>6} "
        f"{'miss%':>6} {'p99ms':>6} {'cpu%':>5}  note",
    ]
    for d in frame.drones:
        n = e = alt = None
        if d.pos_ned_m is not None:
            n, e, alt = d.pos_ned_m[0], d.pos_ned_m[1], -d.pos_ned_m[2]
        state = d.state if d.alive else "lost"
        row = (
            f"{d.drone_id:>3} {state[:10]:<10} {_f(n, '.1f', 7)} {_f(e, '.1f', 7)} {_f(alt, '.1f', 6)} "
            f"{_f(d.speed_m_s, '.1f', 6)} {_f(d.age_s, '.2f', 6)} "
            f"{_f(None if d.miss_ratio is None else 100.0 * d.miss_ratio, '.2f', 6)} "
            f"{_f(d.tick_p99_ms, '.1f', 6)} {_f(None if d.cpu_share is None else 100.0 * d.cpu_share, '.0f', 5)}  {d.note}"
        )
        if not d.alive:
            row = red + row + reset
        elif d.age_s is not None and d.age_s > 1.0:
            row = dim + row + reset
        lines.append(row)
    for m in frame.messages[-4:]:
        lines.append(f"  {m}")
    return lines


class LiveDisplay:
    """In-place redraw on a TTY; on anything else only `note()` lines are written."""

    def __init__(self, *, enabled: bool, stream: TextIO | None = None, min_interval_s: float = 0.2,
                 note_stream: TextIO | None = None) -> None:
        self.stream = stream or sys.stdout
        #: Headless notes go to stderr by default: stdout stays the final report only.
        self.note_stream = note_stream if note_stream is not None else (stream or sys.stderr)
        self.enabled = enabled and _isatty(self.stream)
        self._drawn = 0
        self._last_draw = 0.0
        self._min_interval_s = min_interval_s
        self._messages: list[str] = []

    @property
    def messages(self) -> tuple[str, ...]:
        return tuple(self._messages[-4:])

    def note(self, text: str) -> None:
        """An event worth keeping on screen (live) or in the log (headless)."""
        self._messages.append(text)
        if not self.enabled:
            print(f"[swarm-sim] {text}", file=self.note_stream, flush=True)

    def update(self, frame: DisplayFrame, *, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now - self._last_draw < self._min_interval_s:
            return
        self._last_draw = now
        width = shutil.get_terminal_size((120, 40)).columns
        # A wrapped line would take two rows and break the in-place redraw: cut to the width
        # (dropping that line's colours, which are only hints).
        lines = [ln if len(_ANSI.sub("", ln)) < width else _ANSI.sub("", ln)[: max(1, width - 1)]
                 for ln in render(frame, color=True)]
        out = []
        if self._drawn:
            out.append(f"\x1b[{self._drawn}F")  # up to the first line we drew
        for line in lines:
            out.append("\x1b[2K" + line + "\n")
        for _ in range(max(0, self._drawn - len(lines))):  # clear leftovers of a longer frame
            out.append("\x1b[2K\n")
        self.stream.write("".join(out))
        self.stream.flush()
        self._drawn = max(len(lines), self._drawn)

    def close(self) -> None:
        """Leave the last frame on screen and move below it."""
        self._drawn = 0


def _isatty(stream: TextIO) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False
