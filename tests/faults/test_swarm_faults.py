"""Fault tests with real processes: sitl-mock + agents over real UDP and Zenoh, run by the launcher.

Safety is judged on the mock's ground truth (truth/*.npz, truth.summary.json), never on what
an agent believes. Events are judged on the processes' own logs. Three drones (a triangle on a
ring = complete graph) keep the wall time modest on a shared 2-core machine.

  * kill -9 one agent in flight: its vehicle's offboard-loss failsafe takes over (PX4 default
    COM_OBL_RC_ACT=0 -> no RC -> Hold), the neighbours mark it lost within 1 s (liveliness),
    nobody comes closer than the safety distance, the survivors re-form and land.
  * one combined run: 20 % MAVLink packet loss both ways on every link (sitl-mock
    --fault-loss-up/--fault-loss-down 0.2), drone 2's FC link dropped for 5 s in flight and
    restored (a UDP relay between vehicle 2 and agent 2), and garbage on the Zenoh state and
    cmd keys while the swarm flies: no collision, no crash, every event in the logs, the
    mission completes and every drone lands.
"""

from __future__ import annotations

import math
import os
import signal
import struct
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from agent import wire as W
from agent.control.formation import formation_slots
from agent.sim import runreport as rr
from agent.zenoh_config import build_zenoh_config, free_tcp_port
from agent.config import ZenohSection
from faults_harness import SwarmRun, UdpLinkProxy, log_line_time, pairwise_min_separation, write_config

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(400)]

DRONES = 3
IDS = tuple(range(1, DRONES + 1))
SAFETY_M = 1.5  # config/swarm.yaml safety.safety_distance_m
ALT_M = 5.0


def _lines(text: str, needle: str) -> list[str]:
    return [ln for ln in text.splitlines() if needle in ln]


def _phase(summary: dict, name: str, nth: int = 0) -> dict:
    found = [p for p in summary["phases"] if p["name"] == name]
    assert len(found) > nth, f"no phase {name!r} #{nth} in {[p['name'] for p in summary['phases']]}"
    return found[nth]


def _shape_error_at_end(truth: rr.Truth, phase: dict, ids: tuple[int, ...], slots: np.ndarray,
                        window_s: float = 0.5) -> float:
    cols = [truth.ids.index(i) for i in ids]
    idx = np.nonzero((truth.times_s >= phase["end_s"] - window_s) & (truth.times_s <= phase["end_s"]))[0]
    assert idx.size, f"no ground truth at the end of {phase['name']}"
    errs = [rr.shape_error_m(truth.pos_ned_m[t][cols], slots) for t in idx]
    return math.sqrt(float(np.mean(np.square(errs))))


# ----------------------------------------------------------------------------- (a) kill -9
def test_kill9_one_agent_in_flight_failsafe_neighbours_mark_lost_keep_away_and_reform(tmp_path: Path) -> None:
    victim, survivors = 3, (1, 2)
    cfg, mission = write_config(tmp_path, DRONES, [
        {"takeoff": {}},
        {"form": {"shape": "polygon", "spacing_m": 4.0}},
        {"hold": {"duration_s": 5.0}},                       # the kill happens here
        {"form": {"shape": "polygon", "spacing_m": 8.0}},    # re-form (twice as wide) without the lost drone
        {"land": {}},
    ], step_timeout_s=40.0)
    run = SwarmRun(tmp_path, drones=DRONES, config=cfg, mission=mission)
    try:
        run.wait_step("hold", 240.0)
        pid = run.agent_pid(victim)
        t_kill = time.time()
        os.kill(pid, signal.SIGKILL)
        needle = f"drone {victim} liveliness token gone: marked lost"
        run.wait_until(lambda: all(_lines(run.agent_log(i), needle) for i in survivors), 15.0,
                       f"survivors logging {needle!r}")
        summary = run.join(300.0)
    finally:
        run.stop()

    # Neighbours marked it lost within 1 s of the kill (their own log stamps).
    for i in survivors:
        t_lost = log_line_time(_lines(run.agent_log(i), needle)[0])
        assert t_lost is not None and 0.0 <= t_lost - t_kill < 1.0, (i, t_lost and t_lost - t_kill)
        print(f"drone {i} marked drone {victim} lost {t_lost - t_kill:.3f} s after kill -9 (log stamps, ms)")

    # Its vehicle entered the offboard-loss failsafe (PX4 default COM_OBL_RC_ACT 0: Position mode,
    # also without RC, holding where it is; seen on PX4 SIH).
    mock = run.mock_log()
    assert _lines(mock, "Failsafe activated: offboard signal lost") or _lines(mock, f"sys {victim}: mode OFFBOARD -> "), mock[-2000:]
    assert _lines(mock, f"sys {victim}: mode OFFBOARD -> POSCTL"), _lines(mock, f"sys {victim}:")
    assert summary["agent_exit_codes"][str(victim)] == -signal.SIGKILL

    # Ground truth: no collision, nobody ever closer than the safety distance.
    truth = run.truth()
    assert summary["collisions"] == 0
    assert summary["min_separation_m"] >= SAFETY_M, (summary["min_separation_m"], summary["min_separation_pair"])
    assert pairwise_min_separation(truth, IDS) >= SAFETY_M
    # The failsafe really held it: airborne and (nearly) still from 3 s after the kill to the end.
    hold = _phase(summary, "hold")
    v = truth.ids.index(victim)
    after = truth.times_s >= hold["start_s"] + 3.0
    track = truth.pos_ned_m[after, v]
    # (where it was when killed: on a loaded machine the formation altitude wanders around 5 m)
    assert track.shape[0] > 20 and np.all(-track[:, 2] > 1.5), "the orphaned vehicle came down"
    assert float(np.ptp(track[:, 2])) < 0.5, "the orphaned vehicle did not hold its altitude"
    assert float(np.ptp(track[:, 0])) < 1.0 and float(np.ptp(track[:, 1])) < 1.0, "the orphaned vehicle drifted"

    # The survivors re-formed (ground truth, new spacing) and landed; the mission completed.
    # Not re-forming leaves the survivors >= 2.3 m from the new slots (circumradius 2.31 -> 4.62 m);
    # 0.75 m separates the two cases with margin on a loaded machine (the coordinator moves on
    # when the agents' OWN estimates settle, and those lag the truth when ticks are missed).
    reform = _phase(summary, "form polygon", 1)
    slots = formation_slots("polygon", DRONES, 8.0, 0.0, ALT_M)[[0, 1]]
    err_old = _shape_error_at_end(truth, reform, survivors, formation_slots("polygon", DRONES, 4.0, 0.0, ALT_M)[[0, 1]])
    err_new = _shape_error_at_end(truth, reform, survivors, slots)
    assert err_new < 0.75 and err_new < err_old, (err_new, err_old)
    assert summary["mission_completed"], summary["failure_reasons"]
    assert all(summary["landed"][str(i)] for i in survivors), summary["landed"]
    assert not summary["landed"][str(victim)]  # still holding in the air: nobody told it to land
    assert all(summary["agent_exit_codes"][str(i)] == 0 for i in survivors), summary["agent_exit_codes"]


# ------------------------------------------------------------- (b)+(c)+(e) link drop, loss, garbage
def _garbage_payloads(good: bytes) -> list[bytes]:
    nan_state = bytearray(good)
    # the first float after the header is pos_ned_m[0]: make it NaN
    struct.pack_into("<d", nan_state, W.HEADER_SIZE, float("nan"))
    return [b"", b"hello", os.urandom(300), good[:20], good + b"x", good[:3] + b"\x63" + good[4:], bytes(nan_state)]


def test_link_drop_on_one_drone_packet_loss_and_zenoh_garbage_swarm_still_flies_and_lands(tmp_path: Path) -> None:
    dropped_id = 2
    cfg, mission = write_config(tmp_path, DRONES, [
        {"takeoff": {}},
        {"form": {"shape": "polygon", "spacing_m": 4.0}},
        {"hold": {"duration_s": 14.0}},   # link drop + garbage happen here
        {"land": {}},
    ], step_timeout_s=40.0)
    proxy = UdpLinkProxy(IDS)
    run = SwarmRun(tmp_path, drones=DRONES, config=cfg, mission=mission, mock_args=(
        "--remote-port-base", str(proxy.base),  # vehicle N streams to the relay, which forwards to agent N
        "--fault-loss-up", "0.2", "--fault-loss-down", "0.2",
    ))
    garbage_session = None
    injected = 0
    try:
        rc = run.run_config()
        swarm = rc["swarm"]["name"]
        proxy.set_agent_ports({i: int(rc["drones"][i]["fc"]["url"].rsplit(":", 1)[1]) for i in IDS})
        run.wait_step("hold", 240.0)

        # Garbage on the Zenoh keys from a foreign session connected to every agent.
        endpoints = [rc["drones"][i]["zenoh"]["listen"][0] for i in IDS]
        garbage_session = zenoh.open(build_zenoh_config(ZenohSection(
            listen=(f"tcp/127.0.0.1:{free_tcp_port()}",), connect=tuple(endpoints),
            multicast_scouting=False, gossip_scouting=True)))
        good = W.encode(W.StateMsg(sender_id=1, seq=1, stamp_s=1.0, pos_ned_m=(0.0, 0.0, -5.0),
                                   vel_ned_m_s=(0.0, 0.0, 0.0), plan_dt_s=0.05), sender_id=1, boot_id=7, seq=1)
        spoof = W.encode(W.StateMsg(sender_id=3, seq=1, stamp_s=1.0, pos_ned_m=(0.0, 0.0, -5.0),
                                    vel_ned_m_s=(0.0, 0.0, 0.0), plan_dt_s=0.05), sender_id=3, boot_id=7, seq=1)

        # Drop drone 2's FC link for 5 s while injecting garbage.
        t_drop = time.time()
        proxy.set_down(dropped_id, True)
        while time.time() - t_drop < 5.0:
            for i in IDS:
                for g in _garbage_payloads(good):
                    garbage_session.put(f"swarm/{swarm}/agent/{i}/state", g)
                    injected += 1
            garbage_session.put(f"swarm/{swarm}/agent/1/state", spoof)  # id 3 on drone 1's key
            garbage_session.put(f"swarm/{swarm}/cmd/mission", b"\x00garbage")
            garbage_session.put(f"swarm/{swarm}/cmd/reference", os.urandom(64))
            garbage_session.put(f"swarm/{swarm}/cmd/nonsense", b"x")
            injected += 4
            time.sleep(0.1)
        proxy.set_down(dropped_id, False)
        t_restore = time.time()
        summary = run.join(300.0)
    finally:
        if garbage_session is not None:
            garbage_session.close()
        run.stop()
        proxy.close()
    assert injected > 100
    assert proxy.legs[dropped_id].dropped > 50  # the relay really cut it

    # Safety on ground truth: no collision, never closer than the safety distance; everyone landed.
    truth = run.truth()
    assert summary["collisions"] == 0
    assert summary["min_separation_m"] >= SAFETY_M, (summary["min_separation_m"], summary["min_separation_pair"])
    assert pairwise_min_separation(truth, IDS) >= SAFETY_M
    assert summary["mission_completed"], summary["failure_reasons"]
    assert summary["all_landed"], summary["landed"]
    assert truth.armed is None or not truth.armed[-1].any()
    # No crash: every agent exited cleanly at the end.
    assert all(summary["agent_exit_codes"][str(i)] == 0 for i in IDS), summary["agent_exit_codes"]

    # Drone 2 logged the loss (no heartbeat for 3 s) and the recovery after the link came back.
    log2 = run.agent_log(dropped_id)
    lost = [log_line_time(ln) for ln in _lines(log2, "LOST: no autopilot heartbeat")]
    back = [log_line_time(ln) for ln in _lines(log2, "RECOVERED")]
    # (3 s without a 1 Hz heartbeat, the last one up to ~1-2 s before the cut with 20 % loss)
    assert any(t is not None and t_drop + 0.5 <= t <= t_restore + 1.0 for t in lost), (t_drop, lost)
    assert any(t is not None and t_restore <= t <= t_restore + 10.0 for t in back), (t_restore, back)
    # The vehicle's own offboard-loss failsafe fired during the drop, and it flies offboard again
    # (PX4 main returns to OFFBOARD once setpoints come back; else the agent re-enters it).
    mock = run.mock_log()
    assert _lines(mock, f"sys {dropped_id}: mode OFFBOARD -> POSCTL"), _lines(mock, f"sys {dropped_id}:")
    back_lines = _lines(mock, f"sys {dropped_id}: mode POSCTL -> OFFBOARD")
    assert back_lines, _lines(mock, f"sys {dropped_id}:")
    # 20 % loss really happened (the mock counts it) and the swarm flew through it.
    assert "dropped_up_loss" in mock and "dropped_down_loss" in mock, _lines(mock, "counters")

    # Garbage: dropped, counted and logged by the agents; nothing crashed.
    for i in IDS:
        text = run.agent_log(i)
        drops = _lines(text, "dropped message on swarm/")
        assert drops, f"agent {i} logged no dropped garbage"
        assert "Traceback" not in text, f"agent {i} raised:\n{text[text.index('Traceback'):][:2000]}"
        stats = (run.run_dir / "agents" / f"agent-{i}" / "loop_stats.json")
        counters = __import__("json").loads(stats.read_text()).get("bus_counters") or {}
        if counters:  # the agent exports its bus drop counters (see the report if it does not)
            assert sum(counters.values()) > 0, counters
    # Drone 1 is subscribed to by its neighbours: they dropped the spoofed id and the bad payloads.
    neighbours_of_1 = "\n".join(run.agent_log(i) for i in IDS if i != 1)
    assert "id_mismatch" in neighbours_of_1 or "spoof" in neighbours_of_1
    assert "bad_magic" in neighbours_of_1 or "truncated" in neighbours_of_1
