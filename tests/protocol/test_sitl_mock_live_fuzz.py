"""Hostile SET/GET_MESSAGE_INTERVAL and REQUEST_MESSAGE sequences against a live `sitl-mock`
process over real UDP (hypothesis, bounded): the process stays up, answers every command with
exactly one COMMAND_ACK, and still beats and answers afterwards.

Issue 24 was a SET then a GET: a sequence, which the single-datagram fuzz tests cannot find. The
process is shared by every example of a profile, so state carries over as it did in that run.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path
from typing import Iterator

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings, strategies as st

from mavclient import MavClient, messages_of

pytestmark = pytest.mark.protocol

F32_MAX = float(np.finfo(np.float32).max)
HOSTILE = [0.0, -0.0, 1.0, -1.0, -2.0, 0.5, 2999.0, 3000.0, 60_000_001.0, 2147483520.0, 2.0 ** 31, -(2.0 ** 31),
           -3e9, 1e6, 70000.0, 2.0 ** 24, 33.5, F32_MAX, -F32_MAX, math.inf, -math.inf, math.nan]
MSG_IDS = [0.0, 1.0, 30.0, 33.0, 148.0, 242.0, 9999.0]  # HEARTBEAT, SYS_STATUS, ATTITUDE, ..., none
COMMANDS = st.tuples(
    st.sampled_from([510, 511, 512]),
    st.sampled_from(MSG_IDS + HOSTILE) | st.floats(width=32),
    st.sampled_from(HOSTILE) | st.floats(width=32),
)
SEQUENCES = st.lists(COMMANDS, min_size=1, max_size=6)
ACK_TIMEOUT_S = 2.0
QUIET_S = 0.1  # after a sequence: long enough for a duplicate ACK to show up on loopback


class LiveMock:
    """A `python -m sitl_mock` process on ephemeral ports, and one client of it."""

    def __init__(self, profile: str, run_dir: Path) -> None:
        self.profile = profile
        ready = run_dir / f"ready-{profile}.json"
        self.log_path = run_dir / f"sitl-mock-{profile}.log"
        self.log = open(self.log_path, "w")  # never a full pipe: a file
        self._log_seen = 0
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sitl_mock", "--id", "1", "--profile", profile, "--speedup", "1",
             "--startup-delay-s", "0.5", "--local-port-base", "0", "--remote-port-base", "0",
             "--ready-file", str(ready), "--log-level", "WARNING"],
            stdout=subprocess.DEVNULL, stderr=self.log)
        end = time.monotonic() + 30.0
        while not (ready.exists() and ready.stat().st_size > 0):
            assert self.proc.poll() is None, "sitl-mock exited at start"
            assert time.monotonic() < end, "sitl-mock wrote no ready file"
            time.sleep(0.05)
        port = json.loads(ready.read_text())["vehicles"][0]["local_port"]
        self.client = MavClient(target=("127.0.0.1", port))
        self.client.heartbeat()
        self.client.heartbeat_from(1, 5.0)

    def new_log(self) -> str:
        """What the process logged since the last call."""
        text = self.log_path.read_text()
        new, self._log_seen = text[self._log_seen:], len(text)
        return new

    def close(self) -> int | None:
        self.client.close()
        self.proc.terminate()
        try:
            return self.proc.wait(20)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
            self.log.close()


@pytest.fixture(scope="module", params=["px4", "ardupilot"])
def live(request, tmp_path_factory) -> Iterator[LiveMock]:
    mock = LiveMock(request.param, tmp_path_factory.mktemp("live-fuzz"))
    yield mock
    assert mock.close() == 0  # a clean exit: it never died under the fuzz


def _replies_until(c: MavClient, command: int | None, timeout_s: float) -> list:
    """ACKs and MESSAGE_INTERVALs read straight off the socket until an ACK for `command` arrives
    (None: until the timeout). The mock sends a command's replies in one datagram."""
    out: list = []
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        try:
            data, _ = c.sock.recvfrom(65535)
        except (TimeoutError, BlockingIOError):
            continue
        out += [m for m in c.mav.parse_buffer(data) or [] if m.get_type() in ("COMMAND_ACK", "MESSAGE_INTERVAL")]
        if command is not None and any(m.get_type() == "COMMAND_ACK" and m.command == command for m in out):
            break
    return out


def _valid_msg_id(value: float) -> bool:
    return math.isfinite(value) and value == int(value) and 0 <= value < 2 ** 24


def _run_sequence(mock: LiveMock, sequence: list[tuple[int, float, float]]) -> None:
    c = mock.client
    c.heartbeat()  # stay its client (it forgets a client silent for 5 s)
    _replies_until(c, None, 0.0)
    for command, param1, param2 in sequence:
        what = f"{command} {param1!r} {param2!r}"
        c.command_long(1, command, param1, param2)
        replies = _replies_until(c, command, ACK_TIMEOUT_S)
        assert [m.command for m in replies if m.get_type() == "COMMAND_ACK"] == [command], f"{what}: {replies}"
        if command == 510 and _valid_msg_id(param1):  # both stacks answer every GET of a message id
            assert len([m for m in replies if m.get_type() == "MESSAGE_INTERVAL"]) == 1, f"{what}: {replies}"
        assert mock.proc.poll() is None, f"sitl-mock died on {what}"
    late = [m for m in _replies_until(c, None, QUIET_S) if m.get_type() == "COMMAND_ACK"]
    assert not late, f"more than one ACK: {[(m.command, m.result) for m in late]} after {sequence}"
    log = mock.new_log()
    for sign in ("cannot encode", "handler failed", "Traceback"):  # a reply lost or a handler broken
        assert sign not in log, f"after {sequence}:\n{log[-3000:]}"


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                   HealthCheck.too_slow])
@example([(511, 0.0, F32_MAX), (510, 0.0, 0.0)])  # issue 24
@example([(511, 33.0, math.nan), (511, 33.0, 2.0 ** 31), (510, 33.0, 0.0), (510, 1e6, 0.0), (512, 70000.0, 0.0)])
@given(SEQUENCES)
def test_hostile_interval_sequences_get_one_ack_each_and_never_kill_the_process(live, sequence):
    _run_sequence(live, sequence)


def test_after_the_fuzz_it_still_beats_streams_and_answers(live):
    """Runs after the fuzz on the same process: whatever the sequences set, it recovers on request."""
    c = live.client
    # HEARTBEAT back to its default (ArduCopter lets -1 stop it; PX4 refuses to touch it: FAILED).
    assert c.ack(1, 511, 0, 0).result == (4 if live.profile == "px4" else 0)
    assert c.ack(1, 511, 30, 100_000).result == 0  # ATTITUDE at 10 Hz, whatever the fuzz left
    c.drain()
    msgs = c.collect(1.5)
    assert len(messages_of(msgs, "HEARTBEAT")) >= 1 and len(messages_of(msgs, "ATTITUDE")) >= 8
    assert c.ack(1, 512, 148).result == 0 and c.wait("AUTOPILOT_VERSION", 1.0).uid
    assert live.proc.poll() is None
