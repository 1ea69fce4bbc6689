"""The agent's interpreter tuning: a short GIL switch interval and a frozen start-up heap."""

from __future__ import annotations

import gc
import sys

from agent.runtime.interpreter import SWITCH_INTERVAL_S, tune_for_control_loop


def test_tuning_shortens_the_switch_interval_and_freezes_the_start_up_objects() -> None:
    before = sys.getswitchinterval()
    try:
        tune_for_control_loop()
        assert sys.getswitchinterval() == SWITCH_INTERVAL_S < before
        assert gc.get_freeze_count() > 1000  # the imported modules' objects, at least
        assert gc.isenabled()  # the loop's own garbage is still collected
    finally:
        gc.unfreeze()
        sys.setswitchinterval(before)
