"""The network lab's tests: skipped, with the reason, where namespaces cannot be made.

Only namespaces these tests make are used (every lab removes its own at the end of its run);
leftovers of a run that was killed are removed at the start and end of the session.
"""

from __future__ import annotations

import pytest

from agent.sim import netlab


@pytest.fixture(autouse=True)
def _lab_available() -> None:
    reason = netlab.unavailable_reason()
    if reason is not None:
        pytest.skip(f"network lab unavailable: {reason}")


@pytest.fixture(scope="session", autouse=True)
def _no_lab_leftovers():
    if netlab.unavailable_reason() is None:
        netlab.cleanup_stale()
    yield
    if netlab.unavailable_reason() is None:
        netlab.cleanup_stale()
