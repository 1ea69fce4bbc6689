"""Hypothesis profiles for the whole suite.

`make test` (and so CI) runs the `ci` profile: derandomized, so a run explores the same examples
every time and a fresh clone cannot fail on an example no one has seen. `make explore` runs the
property tests with fresh random examples, ten times as many: that is where new edge cases are
found (three of them on 2026-12-25, each fixed with a test of its own).
"""

import os

from hypothesis import settings

settings.register_profile("ci", derandomize=True, print_blob=True)
settings.register_profile("explore", max_examples=1000, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))
