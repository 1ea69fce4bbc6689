"""A virtual swarm: real `Agent` tick paths flying the mock's vehicle models, in virtual time.

Deterministic and load-independent. Everything is the product's own code except the two
transports, which are the boundary fakes here:

* `VirtualFc` stands in for the MAVLink client (no UDP): the mock's multirotor model
  (`sitl_mock.vehicle.Vehicle`) sampled at 50 Hz, each sample predicted forward by the FC
  client's own `predict`, velocity setpoints applied after an optional dead time;
* `VirtualBus` / `Network` stand in for Zenoh (no Zenoh session): state, health and reference
  messages are encoded and decoded through the real wire format (`agent.wire`) and delivered
  after a delay into latest-value slots that are classified fresh / stale / lost on receipt time,
  as `agent.swarm_bus.SwarmBus.snapshot` classifies them, liveliness tokens included.

`swarm_tick` is one control period of the whole swarm: the clock, telemetry, bus delivery, then
for every running agent the real tick path (plan -> compute -> send -> publish), then the
physics. `health_tick` and `mission_tick` are what the agent's own 1 Hz health task and 10 Hz
mission task do on a real loop (publish health and re-subscribe by proximity; follow the
coordinator's reference). `flying_swarm` builds the swarm from a config, every vehicle taken
off on its model to its start. Used by tests/runtime/test_virtual_swarm.py and the traffic
battery (agent.sim.traffic, bench/traffic.py).
"""

from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Callable, Mapping, Sequence

import numpy as np

from agent import wire
from agent.config import config_for_drone
from agent.fc.telemetry import OwnState, TimedVectors, predict
from agent.runtime.app import Agent
from agent.runtime.swarm_graph import heard_reports
from agent.runtime.clock import VirtualClock
from agent.runtime.mission import Phase
from agent.swarm_bus import NeighbourSnapshot, NeighbourStatus, NeighbourView, Received, neighbour_status
from sitl_mock.vehicle import Vehicle, VehicleParams

__all__ = [
    "LINK_DELAY_S",
    "PHYSICS_DT_S",
    "TELEMETRY_PERIOD_S",
    "Network",
    "VirtualBus",
    "VirtualFc",
    "decouple_formation",
    "flying_swarm",
    "health_tick",
    "lift_solver_time_limit",
    "mission_tick",
    "swarm_tick",
    "true_min_separation",
]

TELEMETRY_PERIOD_S = 0.02
LINK_DELAY_S = 0.005
PHYSICS_DT_S = 0.005
#: The agent's health task (1 Hz) and mission task (10 Hz), as `HealthTask` / `MissionTask` run them.
HEALTH_PERIOD_S = 1.0
MISSION_PERIOD_S = 0.1
TAKEOFF_S = 8.0


class VirtualFc:
    """The FC client's read side over a vehicle model: 50 Hz samples, predicted forward."""

    def __init__(self, vehicle: Vehicle, clock: VirtualClock | None = None, dead_time_s: float = 0.0) -> None:
        self.vehicle = vehicle
        self.clock = clock
        self.dead_time_s = dead_time_s
        self._delayed: list[tuple[float, np.ndarray]] = []  # setpoints on their way (dead time)
        self.setpoint_log = TimedVectors()
        self.telemetry = SimpleNamespace(velocity_log=TimedVectors())
        self.sample: OwnState | None = None
        self.link_up = True
        self.armed = True
        self.mode = "OFFBOARD"
        self.profile = None
        self.sent: list[np.ndarray] = []

    def take_sample(self, now_s: float) -> None:
        v = self.vehicle
        self.sample = OwnState(now_s, np.array(v.pos_ned_m), np.array(v.vel_ned_m_s), 0.0, True, "OFFBOARD",
                               False, True, -float(v.pos_ned_m[2]), 100, 3)
        self.telemetry.velocity_log.append(now_s, np.array(v.vel_ned_m_s))

    def state(self) -> OwnState | None:
        return self.sample

    def predicted_state(self, now_s: float) -> OwnState | None:
        return None if self.sample is None else predict(self.sample, now_s, 0.5)

    def send_velocity_ned(self, vel) -> None:
        v = np.asarray(vel, dtype=float)
        if self.clock is not None:
            self.setpoint_log.append(self.clock.now(), v)
        if self.dead_time_s <= 0.0 or self.clock is None:
            self.vehicle.command_velocity(v)
        else:
            self._delayed.append((self.clock.now() + self.dead_time_s, v))

    def step(self, now_s: float, dt_s: float) -> None:
        """Physics, applying the setpoints whose dead time has passed."""
        while self._delayed and self._delayed[0][0] <= now_s:
            self.vehicle.command_velocity(self._delayed.pop(0)[1])
        self.vehicle.step(dt_s)


class VirtualBus:
    """One drone's swarm bus: latest-value slots fed through the real wire format, after a delay.

    Classified as `SwarmBus.snapshot` does (`neighbour_status`): fresh up to `stale_after_s`,
    stale up to `lost_after_s`, then lost; stale at once and lost shortly after when the
    sender's liveliness token went after its last message. One clock and a fixed delay: the
    receipt age is the judged age (the real bus's `now - (stamp + offset)`). Unsubscribing
    drops the slot (as `SwarmBus.subscribe_neighbours` does).
    """

    def __init__(self, own_id: int, ids: tuple[int, ...], network: "Network", *, stale_after_s: float = 0.15,
                 lost_after_s: float = 1.0) -> None:
        self.own_id, self.ids, self.network = own_id, ids, network
        self.stale_after_s, self.lost_after_s = stale_after_s, lost_after_s
        self.slots: dict[int, tuple[wire.StateMsg, float]] = {}
        self.health: dict[int, Received] = {}
        self.reference: wire.ReferenceMsg | None = None
        self.subscribed: set[int] = set()
        self.seq = 0
        self.health_seq = 0
        self.rx_messages = 0
        self.rx_bytes = 0

    def subscribe_neighbours(self, ids) -> None:
        wanted = {i for i in ids if i in self.ids and i != self.own_id}
        for gone in self.subscribed - wanted:
            self.slots.pop(gone, None)
        self.subscribed = wanted

    def publish_state(self, msg: wire.StateMsg) -> bool:
        self.seq += 1
        payload = wire.encode(msg, sender_id=self.own_id, boot_id=1, seq=self.seq)
        self.network.send(self.own_id, payload)
        return True

    def publish_health(self, msg: wire.HealthMsg, at_once: bool = False) -> bool:
        self.health_seq += 1
        self.network.send(self.own_id, wire.encode(msg, sender_id=self.own_id, boot_id=1, seq=self.health_seq),
                          at_once)
        return True

    def deliver(self, sender: int, msg: wire.Msg, now_s: float, size: int = 0) -> None:
        """A message (decoded from its wire payload by the network) arriving now."""
        if isinstance(msg, wire.StateMsg):
            if sender in self.subscribed:
                self.slots[sender] = (msg, now_s)
                self.rx_messages += 1
                self.rx_bytes += size
        elif isinstance(msg, wire.HealthMsg):
            self.health[sender] = Received(msg, now_s)
        elif isinstance(msg, wire.ReferenceMsg):
            if self.reference is None or msg.ref_version >= self.reference.ref_version:
                self.reference = msg

    def snapshot(self, now_s: float) -> NeighbourSnapshot:
        views = {}
        alive = self.network.alive
        for i in sorted(self.subscribed):
            token = alive.get(i)
            alive_flag = None if token is None else token[0]
            if i not in self.slots:
                views[i] = NeighbourView(i, NeighbourStatus.LOST, None, None, math.inf, alive_flag)
                continue
            msg, received = self.slots[i]
            age = max(0.0, now_s - received)
            status = neighbour_status(age, received, token, self.stale_after_s, self.lost_after_s, now_s)
            views[i] = NeighbourView(i, status, msg, received, age, alive_flag, age, now_s - msg.stamp_s)
        return NeighbourSnapshot(now_s, views, {}, 0, frozenset(i for i, (a, _) in alive.items() if a))

    def latest_reference(self):
        return self.reference

    def pop_mission_cmds(self):
        return []

    def latest_health(self):
        return dict(self.health)

    def received(self) -> tuple[int, int]:
        return self.rx_messages, self.rx_bytes


class Network:
    """Every bus of the swarm: payloads delivered `delay_s` after they are sent, decoded once
    (`wire.decode`, fully validated) and handed to every other bus. Liveliness tokens per drone:
    `alive[id] = (present, when it last changed)`. `cut(sender, receiver, now_s)`, when set, says
    which deliveries the network loses (a partition, a drone gone dark)."""

    def __init__(self, delay_s: float = LINK_DELAY_S) -> None:
        self.delay_s = delay_s
        self.in_flight: list[tuple[float, int, bytes]] = []
        self.buses: dict[int, VirtualBus] = {}
        self.alive: dict[int, tuple[bool, float]] = {}
        self.now_s = 0.0
        self.coordinator_seq = 0
        self.cut: Callable[[int, int, float], bool] | None = None

    def send(self, sender: int, payload: bytes, at_once: bool = False) -> None:
        if at_once:
            self._deliver(sender, payload, self.now_s)
        else:
            self.in_flight.append((self.now_s + self.delay_s, sender, payload))

    def publish_reference(self, msg: wire.ReferenceMsg, at_once: bool = False) -> None:
        """A coordinator's reference (sender COORDINATOR_ID) through the wire; `at_once`: delivered now."""
        self.coordinator_seq += 1
        payload = wire.encode(msg, sender_id=wire.COORDINATOR_ID, boot_id=1, seq=self.coordinator_seq)
        self.send(wire.COORDINATOR_ID, payload, at_once)

    def drop_liveliness(self, drone_id: int, now_s: float) -> None:
        """The drone's liveliness token goes (its process died, or its link lease expired)."""
        self.alive[drone_id] = (False, now_s)

    def deliver_due(self, now_s: float) -> None:
        if not self.in_flight or self.in_flight[0][0] > now_s:
            return
        due = [m for m in self.in_flight if m[0] <= now_s]
        self.in_flight = [m for m in self.in_flight if m[0] > now_s]
        for _, sender, payload in due:
            self._deliver(sender, payload, now_s)

    def _deliver(self, sender: int, payload: bytes, now_s: float) -> None:
        ids = next(iter(self.buses.values())).ids if self.buses else ()
        allowed = (wire.COORDINATOR_ID,) if sender == wire.COORDINATOR_ID else ids
        msg = wire.decode(None if sender == wire.COORDINATOR_ID else sender, payload, allowed)
        for bus in self.buses.values():
            if bus.own_id != sender and (self.cut is None or not self.cut(sender, bus.own_id, now_s)):
                bus.deliver(sender, msg, now_s, len(payload))


def swarm_tick(agents: dict[int, Agent], fcs: dict[int, VirtualFc], net: Network, clock: VirtualClock,
               tick: int, runs: Callable[[int, float], bool] = lambda i, t: True,
               outputs: dict[int, object] | None = None) -> dict[int, object]:
    """One control period of the virtual swarm: the clock, 50 Hz telemetry, bus delivery, the
    real tick path of every agent that `runs(i, t)`, then the physics. Returns their outputs
    (into `outputs` if given)."""
    period = next(iter(agents.values())).period_s
    t = tick * period
    clock._now_s = net.now_s = t  # the agents' clock is the simulation's
    if tick % max(1, int(round(TELEMETRY_PERIOD_S / period))) == 0:
        for fc in fcs.values():
            fc.take_sample(t)
    net.deliver_due(t)
    outs: dict[int, object] = {} if outputs is None else outputs
    for i, agent in agents.items():
        if not runs(i, t):
            continue
        pipeline = agent.tick
        plan = pipeline.plan(t)
        if plan.mode != "control":
            out = pipeline.hold_output()
        else:  # what ControlLoop runs: the solve in the worker, or the tick between solves inline
            out = pipeline.compute(plan.inp) if plan.solve else pipeline.between(plan.inp)
        outs[i] = out
        pipeline.send(out, t)
        pipeline.publish(out, t, tick)
    for k in range(int(round(period / PHYSICS_DT_S))):
        for fc in fcs.values():
            fc.step(t + k * PHYSICS_DT_S, PHYSICS_DT_S)
    return outs


def health_tick(agents: Mapping[int, Agent], now_s: float, runs: Callable[[int, float], bool] = lambda i, t: True,
                *, prime: bool = False) -> None:
    """What each running agent's 1 Hz health task does for the swarm: re-subscribe to the drones
    near it (`Neighbourhood.update`, from the health positions received so far) and publish its
    coarse position and whom it hears (wire HealthMsg), and take the others' reports for its
    graph certificate (`SwarmGraph.note_reports`).

    `prime`: only publish, delivered at once, own state sampled now: the health a swarm that has
    been flying for a while has already exchanged. Without it, the first re-subscription of a run
    sees nobody's health and drops every drone whose slot is far from its own, however near."""
    for i, agent in agents.items():
        if not runs(i, now_s):
            continue
        if prime:
            agent.fc.take_sample(now_s)
        own = agent.fc.state()
        if not prime:
            agent.neighbourhood.update(agent.view.reference, own)
            agent.graph.note_reports(heard_reports(agent.bus.latest_health(), now_s))
        pos = tuple(float(x) for x in own.pos_ned_m) if own is not None else (0.0, 0.0, 0.0)
        vel = tuple(float(x) for x in own.vel_ned_m_s) if own is not None else (0.0, 0.0, 0.0)
        agent.bus.publish_health(wire.HealthMsg(sender_id=i, seq=0, stamp_s=now_s, tick_rate_hz=1.0 / agent.period_s,
                                                fc_link_up=True, armed=True, pos_ned_m=pos, vel_ned_m_s=vel,
                                                heard_ids=tuple(sorted(agent.view.alive or ()))),
                                 at_once=prime)


def mission_tick(agents: Mapping[int, Agent], now_s: float, runs: Callable[[int, float], bool] = lambda i, t: True
                 ) -> None:
    """What each running agent's mission task does in flight at 10 Hz: follow the coordinator
    (`Coordination.update`: a new reference version becomes the agent's reference)."""
    for i, agent in agents.items():
        if runs(i, now_s):
            agent.coordination.update(now_s)


def true_min_separation(fcs: Mapping[int, VirtualFc]) -> float:
    p = np.stack([fc.vehicle.pos_ned_m for fc in fcs.values()])
    d = np.linalg.norm(p[:, None] - p[None], axis=2) + np.eye(len(p)) * 1e9
    return float(d.min())


def lift_solver_time_limit(agent: Agent, time_limit_s: float = 10.0) -> None:
    """OSQP's own time limit runs on the wall clock, the one thing in a virtual swarm that does:
    lifted, a run is deterministic (only the iteration cap, `control.mpc_max_iter`, still ends a
    solve early). In virtual time no stage ever runs over its budget either, so this is the same
    assumption: an agent has the CPU it needs."""
    agent.step._mpc.set_solver_limits(time_limit_s=time_limit_s)


def decouple_formation(agent: Agent) -> None:
    """Formation coupling off for one agent: no drone is its formation neighbour, so no offset
    pulls it toward anyone (no MPC coupling term, no consensus term in the fallback), and every
    drone it hears is an avoidance-only neighbour (NeighbourInput.formation_neighbour=False).
    The config cannot say this (an edgeless graph is refused); this is the harness's override."""
    agent.graph.neighbours = []


StartFn = Callable[[np.ndarray], Sequence[float]]


def flying_swarm(cfg, clock: VirtualClock, start: StartFn | Mapping[int, Sequence[float]],
                 probe: bool = True, *, coupled: bool = True, delay_s: float = LINK_DELAY_S,
                 deterministic: bool = False) -> tuple[dict[int, Agent], dict[int, VirtualFc], Network]:
    """Every drone of `cfg` taken off on its model, its agent in phase fly (without the
    identification probe unless `probe`; decoupled from the formation unless `coupled`; with
    `deterministic`, OSQP's wall-clock time limit lifted: `lift_solver_time_limit`).

    `start` is either a function of the drone's slot in the config's formation giving its
    (north, east) start, taken off to the slot's altitude, or a mapping id -> (north, east) or
    (north, east, altitude_m) (default altitude: the slot's)."""
    ids = tuple(sorted(cfg.swarm.ids))
    net = Network(delay_s)
    agents: dict[int, Agent] = {}
    fcs: dict[int, VirtualFc] = {}
    nb = cfg.neighbours
    for i in ids:
        dcfg = config_for_drone(cfg, i)
        probe_agent = Agent(dcfg, SimpleNamespace(), SimpleNamespace(subscribe_neighbours=lambda ids: None), clock,
                            runner=None)
        geometry = probe_agent.geometry
        slot = geometry.slots_ned_m(probe_agent.view.reference)[geometry.index_of(i)]
        where = start(slot) if callable(start) else start[i]
        north, east = float(where[0]), float(where[1])
        altitude = float(where[2]) if len(where) > 2 else -float(slot[2])
        vehicle = Vehicle(VehicleParams(), np.array([north, east, 0.0]), seed=i)
        vehicle.set_armed(True)
        vehicle.command_takeoff(altitude)
        fcs[i] = VirtualFc(vehicle, clock)
        net.buses[i] = bus = VirtualBus(i, ids, net, stale_after_s=nb.stale_after_s, lost_after_s=nb.lost_after_s)
        net.alive[i] = (True, clock.now())
        agents[i] = agent = Agent(dcfg, fcs[i], bus, clock, runner=None)
        agent.view.phase = Phase.FLY
        if not probe:
            agent.identification.probe = None
        if not coupled:
            decouple_formation(agent)
        if deterministic:
            lift_solver_time_limit(agent)
    for _ in range(int(TAKEOFF_S / PHYSICS_DT_S)):  # climb to altitude on the model's own takeoff
        for fc in fcs.values():
            fc.vehicle.step(PHYSICS_DT_S)
    return agents, fcs, net
