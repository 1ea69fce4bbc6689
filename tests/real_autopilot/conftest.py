"""Fixtures of the real-autopilot tests (helpers in realkit.py)."""

from realkit import kit, netns  # noqa: F401  (pytest fixtures)
