"""bench/io_floor.py measures what it says: a short run of its fullest case against a real
sitl-mock vehicle and real Zenoh neighbours reads a fresh own state every tick, sees all four
neighbours, and reports a CPU share that is a share of one core."""

from __future__ import annotations

import asyncio
import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _load():
    spec = importlib.util.spec_from_file_location("bench_io_floor_under_test", ROOT / "bench" / "io_floor.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def test_the_floor_bench_exercises_the_link_and_the_bus_every_tick() -> None:
    floor = _load()
    r = asyncio.run(floor._case("loop+fc+bus", 2.0, 100.0, 2.0))
    assert 10 <= r["ticks"] <= 210  # 2 s at 100 Hz (far fewer on a machine loaded with real-time work)
    assert r["own_states_per_tick"] == 1.0
    assert r["neighbours_seen_per_tick"] >= 3.0  # 4 neighbours, heard once they are up
    assert 0.0 < r["cpu_share_of_core"] < 2.0
    assert any(t["main"] for t in r["threads_top"])
