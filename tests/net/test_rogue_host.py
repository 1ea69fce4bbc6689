"""A rogue host on the air while a swarm flies (issue 23 items 1 and 3), judged on ground truth.

One flight: 3 drones fly the demo mission in the network lab as deployed on one shared radio
(`--net-zenoh radio`, control.rate_hz 50), with one more host on the air that nobody invited
(agent.sim.rogue: no keys, no certificates; a Zenoh peer found by multicast scouting and a plain
socket on the state group). From the first formation it listens 3 s, then sends 10 000
mutations of what it heard at 1000/s on every drone's state and health keys, both command keys,
the seen queryable and the state group; 33 s into the mission (in a clean flight: the change to a
line) it listens 2 s and then sends 300 well-formed states claiming drone 2's id (seq jumped,
every other one a new boot id), 2 m ahead of drone 1, at 50/s.

`test_the_swarm_survives_and_counts_the_rogues_garbage`: no agent crashes, every shot that
reaches an agent's process is counted in its reason class (the rogue's datagrams on the state
group are far over any source's budget, so most are `flood`, dropped before decoding, then by the
kernel's socket filter, uncounted, the episode logged once with its rate and source; on the Zenoh
mesh, mutual TLS, the rogue is admitted to no session at all), every drone lands.

`test_nobody_is_locked_out_the_mission_completes_and_the_swarm_stays_safe`: the lab's radio mode
authenticates states (per-drone keys, `swarm.state_keys_dir`), so no forged boot or seq reaches
the sequence guard: no real state is dropped as `old_boot`, nobody is lost, the spoofed states are
`unauthenticated`, the mission completes and no sample falls below the safety distance. It is
skipped, with the flight's figures, for a run config without state keys. Before the state keys
(main at c3a056d, 2026-12-25) the fuzz's new boot ids and live ids took over the sequence guard:
28 697 of the real drones' states dropped as `old_boot`, 32 neighbour-lost events, steps 2-4
timed out, min true separation 0.95 m (safety 1.5 m).

The mission is the demo's with `step_timeout_s: 30` (the demo leaves the 60 s default; its steps
took 3-17 s in a clean lab flight) and the flight's timeout is 150 s (a clean one takes about 90 s):
before the state keys the fuzz locked the ground station's coordinator out too and a flight ran
into the 300 s timeout; this caps what a regression costs the suite.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from agent.sim.launcher import SimOptions, run_sim

REPO = Path(__file__).resolve().parents[2]
MISSION = REPO / "config" / "missions" / "default.yaml"
RATE_HZ = 50.0
DRONES = 3
FUZZ_COUNT = 10_000
SPOOF_COUNT = 300

pytestmark = [pytest.mark.net]

SCENARIO = {
    "name": "rogue-fuzz-then-spoof",
    "events": [
        {"step": "form", "nth": 1, "for_s": 20,
         "rogue": {"mode": "fuzz", "listen_s": 3, "count": FUZZ_COUNT, "rate_hz": 1000, "seed": 23}},
        {"at_s": 33, "for_s": 12,
         "rogue": {"mode": "spoof", "listen_s": 2, "count": SPOOF_COUNT, "rate_hz": 50, "targets": [2],
                   "ahead_of": 1}},
    ],
}


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rogue")
    mission = yaml.safe_load(MISSION.read_text())
    mission["step_timeout_s"] = 30.0
    mission_path = tmp / "mission.yaml"
    mission_path.write_text(yaml.safe_dump(mission, sort_keys=False))
    cfg = yaml.safe_load((REPO / "config" / "swarm.yaml").read_text())
    cfg["control"]["rate_hz"] = RATE_HZ
    config = tmp / "swarm.yaml"
    config.write_text(yaml.safe_dump(cfg))
    scen = tmp / "rogue.yaml"
    scen.write_text(yaml.safe_dump(SCENARIO))
    s = run_sim(SimOptions(drones=DRONES, mission=mission_path, config=config, headless=True, run_dir=tmp / "run",
                           timeout_s=150.0, net="lab", net_zenoh="radio", net_scenario=scen))
    ag = s.network.get("agents") or {}
    print(json.dumps({"min_separation_m": s.min_separation_m, "pair": s.min_separation_pair,
                      "violations": s.separation_violations, "mission_completed": s.mission_completed,
                      "neighbour_lost_events": s.network.get("neighbour_lost_events"),
                      "dropped_total": ag.get("dropped_total"), "by_class": ag.get("dropped_total_by_class"),
                      "agents": {i: {k: a.get(k) for k in ("in_flight_deadline_miss_ratio", "cpu_share_of_core",
                                                           "exit_code")} for i, a in (ag.get("agents") or {}).items()},
                      "rogue": [{k: r.get(k) for k in ("action", "sent", "achieved_rate_hz", "commands_tagged",
                                                        "expected_classes", "send_errors", "error")}
                                for r in ag.get("reports") or []],
                      "run": s.run_dir}, indent=1, default=str))
    return s


def _reports(s) -> dict[str, dict]:
    reps = {r["action"].split()[1]: r for r in s.network["agents"]["reports"]}
    for mode, r in reps.items():
        assert "error" not in r, (mode, r.get("error"))
    return reps


def _shots(report: dict, dests: tuple[str, ...], cls: str) -> int:
    return sum(int((report["expected_classes"].get(d) or {}).get(cls, 0)) for d in dests)


@pytest.mark.timeout(480)
def test_the_swarm_survives_and_counts_the_rogues_garbage(flight) -> None:
    s = flight
    reps = _reports(s)
    fuzz, spoof = reps["fuzz"], reps["spoof"]
    # the rogue did what it was told, at about the rate asked (it runs beside 3 real-time agents)
    assert fuzz["sent_total"] == FUZZ_COUNT, fuzz["sent"]
    assert fuzz["achieved_rate_hz"] > 500, fuzz["achieved_rate_hz"]
    assert fuzz["heard"].get("group", 0) > 50 and fuzz["commands_tagged"] is True, fuzz["heard"]
    assert spoof["sent_by_kind"].get("spoof") == SPOOF_COUNT, spoof
    # zero crashes: every agent ran to the end and exited cleanly
    ag = s.network["agents"]
    assert not s.agents_exited_early, s.agents_exited_early
    assert ag["crashed"] == [] and all(rc == 0 for rc in s.agent_exit_codes.values()), s.agent_exit_codes
    # every bad message that reaches an agent's process is counted by reason class. The rogue
    # sends from one address far over any drone's own rate, so its datagrams on the group are
    # dropped before decoding (`flood`, then by the kernel's socket filter for 4 s at a time,
    # uncounted, with the episode's rate logged) and its commands on Zenoh over the per-key budget
    # (`flood`); what is within a budget is judged (frame, value, auth: radio mode tags states and
    # commands, so an untagged or mutated one is `unauthenticated` first).
    # The Zenoh mesh is mutual TLS (the shipped radio config): the rogue, without a certificate of
    # the swarm's CA, is admitted to no drone's session (nor the ground's), so nothing it puts or
    # queries there reaches an agent (it hears only its own puts there).
    assert fuzz["zenoh_peers"] == 0 and spoof["zenoh_peers"] == 0, (fuzz["zenoh_peers"], spoof["zenoh_peers"])
    run = Path(s.run_dir)
    for i, a in ag["agents"].items():
        c = a["dropped_by_class"]
        assert c["frame"] > 0 and c["auth"] > 0 and c["flood"] > 0, (i, a["dropped"])
        log = (run / "logs" / f"agent-{i}.log").read_text()
        floods = [ln for ln in log.splitlines() if "FLOOD: " in ln]
        # the flood is logged once per episode with its rate and source, not once per message
        assert any("multicast" in ln and fuzz["address"] in ln for ln in floods), (i, floods)
        assert len(floods) <= 4, (i, floods)
    # every drone ended on the ground (the agents' own landing; whether the mission completed is
    # the next test's: on main the forged boot ids lock drones out)
    assert s.all_landed, s.landed


@pytest.mark.timeout(480)
def test_nobody_is_locked_out_the_mission_completes_and_the_swarm_stays_safe(flight) -> None:
    s = flight
    run_cfg = yaml.safe_load((Path(s.run_dir) / "swarm.yaml").read_text())
    if not (run_cfg.get("swarm") or {}).get("state_keys_dir"):
        ag = s.network["agents"]
        pytest.skip("needs the state authentication of issue 23 (swarm.state_keys_dir, per-drone keys; the lab's "
                    "radio mode sets it once it exists). This flight without it: min true separation "
                    f"{s.min_separation_m:.2f} m (safety {s.safety_distance_m} m), {s.separation_violations} "
                    f"violations, mission completed {s.mission_completed}, neighbour-lost events "
                    f"{s.network.get('neighbour_lost_events')}, sequence-guard drops "
                    f"{ {r: n for r, n in ag['dropped_total'].items() if r in ('replayed', 'old_boot')} }")
    _reports(s)
    ag = s.network["agents"]
    # every forged or mutated state is refused on its tag before the sequence guard sees it: no
    # real drone's state is dropped as an old boot (a drone does not restart in flight), nobody
    # is lost, and the forgeries are counted
    assert ag["dropped_total"].get("old_boot", 0) == 0, ag["dropped_total"]
    assert s.network["neighbour_lost_events"] == 0, s.network["neighbour_events"]
    assert ag["dropped_total"].get("unauthenticated", 0) >= (DRONES - 1) * SPOOF_COUNT * 0.8, ag["dropped_total"]
    # judged on ground truth: never below the safety distance, nobody collided
    assert s.collisions == 0, s.failure_reasons
    assert s.separation_violations == 0, (s.min_separation_m, s.min_separation_pair, s.min_separation_time_s)
    assert s.min_separation_m is not None and s.min_separation_m >= s.safety_distance_m
    assert s.mission_completed and s.all_landed, s.failure_reasons
