"""Network-lab scenarios: a YAML file of impairments over time, as a pure timeline.

    # every host loses 20 % of its packets each way from the start, and is capped at 128 kbit/s;
    # 25 s into the mission drones {1, 2} (and the ground) are cut from {3, 4, 5} for 15 s
    events:
      - {at: launch, loss: {hosts: all, pct: 20}}
      - {at: launch, rate: {hosts: all, kbit_s: 128}}
      - {at_s: 25, for_s: 15, partition: [[ground, 1, 2], [3, 4, 5]]}
      - {step: move, after_s: 2, for_s: 10, dark: {hosts: [3]}}
      - {at_s: 30, kill_router: 1}
      - {step: move, for_s: 20, rogue: {mode: fuzz, count: 10000, rate_hz: 1000, targets: [2]}}

An event has one trigger: `at: launch` (before any process starts), `at_s: T` (T s after the
mission starts: the coordinator's takeoff), or `step: S` (when mission step S begins: a kind
such as `move`, a phase name such as `form line`, or a 1-based step number; `nth: k` for its
k-th occurrence) with an optional `after_s`. `for_s` reverts it after that long (default: it
holds to the end). One action per event (`ACTIONS`).

Everything here is pure: `parse_scenario` validates (a bad field is named, like the config),
`ScenarioClock` turns mission events into due actions at times the caller passes in, and
`NetState` folds the active actions into what every host's rules must be. `agent.sim.netlab_rules`
renders that state as nft/tc; `agent.sim.netlab_run` applies it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

GROUND = "ground"
Host = int | str  # a drone id or "ground"

ACTIONS = ("loss", "rate", "partition", "dark", "medium", "kill_router", "rogue")
#: The rogue host's attacks (agent.sim.rogue).
ROGUE_MODES = ("listen", "fuzz", "flood", "spoof", "replay")
TRIGGERS = ("at", "at_s", "step")
#: tc tbf queue (latency) when a rate cap gives none: about what a radio modem buffers.
DEFAULT_QUEUE_MS = 100.0


class ScenarioError(ValueError):
    """A scenario file that cannot be flown; the message names the file and the field."""


@dataclass(frozen=True, slots=True)
class Loss:
    hosts: tuple[Host, ...]
    pct: float
    direction: str = "both"  # "out" (what the host sends), "in" (what it receives), "both": each way

    @property
    def out_pct(self) -> float:
        return self.pct if self.direction in ("out", "both") else 0.0

    @property
    def in_pct(self) -> float:
        return self.pct if self.direction in ("in", "both") else 0.0


@dataclass(frozen=True, slots=True)
class Rate:
    """A cap on what each host sends (tc tbf on its air interface)."""

    hosts: tuple[Host, ...]
    kbit_s: float
    queue_ms: float = DEFAULT_QUEUE_MS


@dataclass(frozen=True, slots=True)
class Partition:
    """Every group is cut from every other; hosts in no group keep all their links."""

    groups: tuple[tuple[Host, ...], ...]

    def cut_from(self, host: Host) -> frozenset[Host]:
        mine = [g for g in self.groups if host in g]
        if not mine:
            return frozenset()
        return frozenset(h for g in self.groups if g is not mine[0] for h in g if h != host)


@dataclass(frozen=True, slots=True)
class Dark:
    """Hosts whose radio goes silent (every packet in and out dropped), their agents alive."""

    hosts: tuple[Host, ...]


@dataclass(frozen=True, slots=True)
class Medium:
    """The shared medium: everything the air carries, all hosts together, capped (a policer on
    the bridge: frames over the rate are lost, as on a saturated radio channel)."""

    kbit_s: float
    burst_bytes: int = 3000


@dataclass(frozen=True, slots=True)
class KillRouter:
    router: int  # 1 or 2


@dataclass(frozen=True, slots=True)
class Rogue:
    """The rogue host (one more namespace on the air, no keys, no certificates) runs
    agent.sim.rogue: it listens `listen_s`, then attacks in `mode` until `count` shots are sent
    or for the event's `for_s` (from the end of listening; one of them must be given for an
    attack)."""

    mode: str
    listen_s: float = 5.0
    count: int | None = None
    rate_hz: float = 1000.0
    targets: tuple[int, ...] = ()  # () = every drone
    ahead_of: int | None = None
    ahead_m: float = 2.0
    seed: int = 1


Action = Loss | Rate | Partition | Dark | Medium | KillRouter | Rogue


@dataclass(frozen=True, slots=True)
class Trigger:
    kind: str  # "launch", "mission", "step"
    at_s: float = 0.0  # mission: seconds after the mission starts; step: after the step begins
    step: str | int | None = None
    nth: int = 1


@dataclass(frozen=True, slots=True)
class Event:
    index: int
    trigger: Trigger
    action: Action
    for_s: float | None = None

    def describe(self) -> str:
        return describe_action(self.action)


@dataclass(frozen=True, slots=True)
class Scenario:
    events: tuple[Event, ...] = ()
    name: str = ""
    source: str = "<scenario>"

    @property
    def needs_routers(self) -> int:
        """The most routers a `kill_router` event names (0: none)."""
        return max((e.action.router for e in self.events if isinstance(e.action, KillRouter)), default=0)

    @property
    def needs_rogue(self) -> bool:
        return any(isinstance(e.action, Rogue) for e in self.events)

    def split_rogue(self) -> tuple["Scenario", "Scenario"]:
        """(the network events, the rogue's events), each keeping its events' indexes."""
        net = tuple(e for e in self.events if not isinstance(e.action, Rogue))
        rogue = tuple(e for e in self.events if isinstance(e.action, Rogue))
        return Scenario(net, self.name, self.source), Scenario(rogue, self.name, self.source)


def describe_action(a: Action) -> str:
    def hosts(hs: Sequence[Host]) -> str:
        return ",".join(str(h) for h in hs)

    if isinstance(a, Loss):
        return f"loss {a.pct:g} % {a.direction} on {hosts(a.hosts)}"
    if isinstance(a, Rate):
        return f"rate {a.kbit_s:g} kbit/s on {hosts(a.hosts)}"
    if isinstance(a, Partition):
        return "partition " + " | ".join("{" + hosts(g) + "}" for g in a.groups)
    if isinstance(a, Dark):
        return f"dark {hosts(a.hosts)}"
    if isinstance(a, Medium):
        return f"medium {a.kbit_s:g} kbit/s"
    if isinstance(a, Rogue):
        how = f" {a.count}" if a.count is not None else ""
        on = f" on {hosts(a.targets)}" if a.targets else ""
        return f"rogue {a.mode}{how} at {a.rate_hz:g}/s{on}" if a.mode != "listen" else "rogue listen"
    return f"kill router {a.router}"


# ----------------------------------------------------------------------------- parsing
def parse_scenario(raw: Any, drone_ids: Sequence[int], source: str = "<scenario>") -> Scenario:
    """Validate a loaded scenario document against the swarm's drone ids."""
    ids = tuple(sorted(int(i) for i in drone_ids))
    if raw is None:
        return Scenario(source=source)
    if not isinstance(raw, Mapping):
        raise ScenarioError(f"{source}: the top level must be a mapping with `events:`")
    _no_unknown(raw, ("name", "events"), source, "")
    name = raw.get("name", "")
    if not isinstance(name, str):
        raise ScenarioError(f"{source}: name: must be a string")
    evs = raw.get("events", [])
    if evs is None:
        evs = []
    if not isinstance(evs, list):
        raise ScenarioError(f"{source}: events: must be a list")
    events = tuple(_parse_event(e, n, ids, source) for n, e in enumerate(evs))
    return Scenario(events, name, source)


def _no_unknown(d: Mapping[str, Any], allowed: Sequence[str], source: str, where: str) -> None:
    for k in d:
        if k not in allowed:
            raise ScenarioError(f"{source}: {where}{k}: unknown key (allowed: {', '.join(allowed)})")


def _num(v: Any, where: str, *, lo: float | None = None, hi: float | None = None, gt: float | None = None) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise ScenarioError(f"{where}: must be a finite number (got {v!r})")
    x = float(v)
    if lo is not None and x < lo:
        raise ScenarioError(f"{where}: must be >= {lo:g} (got {v!r})")
    if hi is not None and x > hi:
        raise ScenarioError(f"{where}: must be <= {hi:g} (got {v!r})")
    if gt is not None and x <= gt:
        raise ScenarioError(f"{where}: must be > {gt:g} (got {v!r})")
    return x


def _host(v: Any, ids: tuple[int, ...], where: str) -> Host:
    if v == GROUND:
        return GROUND
    if isinstance(v, bool) or not isinstance(v, int) or v not in ids:
        raise ScenarioError(f"{where}: {v!r} is not a host: use a drone id of the swarm ({', '.join(map(str, ids))}) "
                            f"or {GROUND!r}")
    return int(v)


def _hosts(v: Any, ids: tuple[int, ...], where: str) -> tuple[Host, ...]:
    if v == "all":
        return (GROUND, *ids)
    if v == "drones":
        return ids
    if not isinstance(v, list) or not v:
        raise ScenarioError(f"{where}: must be all, drones or a non-empty list of hosts (drone ids, {GROUND!r})")
    out = tuple(_host(h, ids, f"{where}[{n}]") for n, h in enumerate(v))
    if len(set(out)) != len(out):
        raise ScenarioError(f"{where}: a host is named twice")
    return out


def _parse_event(e: Any, n: int, ids: tuple[int, ...], source: str) -> Event:
    where = f"{source}: events[{n}]"
    if not isinstance(e, Mapping):
        raise ScenarioError(f"{where}: must be a mapping (a trigger and one action)")
    _no_unknown(e, (*TRIGGERS, "after_s", "nth", "for_s", *ACTIONS), source, f"events[{n}].")
    triggers = [k for k in TRIGGERS if k in e]
    if len(triggers) != 1:
        raise ScenarioError(f"{where}: needs exactly one trigger of {', '.join(TRIGGERS)} (got {triggers or 'none'})")
    actions = [k for k in ACTIONS if k in e]
    if len(actions) != 1:
        raise ScenarioError(f"{where}: needs exactly one action of {', '.join(ACTIONS)} (got {actions or 'none'})")
    if ("after_s" in e or "nth" in e) and "step" not in e:
        raise ScenarioError(f"{where}: after_s and nth go with a step trigger")
    t = triggers[0]
    if t == "at":
        if e["at"] != "launch":
            raise ScenarioError(f"{where}.at: only `launch` (before any process starts); use at_s for mission time")
        trigger = Trigger("launch")
    elif t == "at_s":
        trigger = Trigger("mission", _num(e["at_s"], f"{where}.at_s", lo=0.0, hi=86400.0))
    else:
        step = e["step"]
        if isinstance(step, bool) or not isinstance(step, (int, str)) or (isinstance(step, int) and step < 1) \
                or (isinstance(step, str) and not step.strip()):
            raise ScenarioError(f"{where}.step: a step kind (takeoff, form, move, hold, land), a phase name "
                                f"(form line) or a 1-based step number (got {step!r})")
        nth = e.get("nth", 1)
        if isinstance(nth, bool) or not isinstance(nth, int) or nth < 1:
            raise ScenarioError(f"{where}.nth: must be an integer >= 1 (got {nth!r})")
        trigger = Trigger("step", _num(e.get("after_s", 0.0), f"{where}.after_s", lo=0.0, hi=86400.0),
                          step.strip() if isinstance(step, str) else step, nth)
    for_s = None if e.get("for_s") is None else _num(e["for_s"], f"{where}.for_s", gt=0.0, hi=86400.0)
    a = actions[0]
    body = e[a]
    aw = f"{where}.{a}"
    action: Action
    if a == "loss":
        _mapping(body, aw, ("hosts", "pct", "direction"))
        direction = body.get("direction", "both")
        if direction not in ("both", "in", "out"):
            raise ScenarioError(f"{aw}.direction: both, in or out (got {direction!r})")
        action = Loss(_hosts(body.get("hosts", "all"), ids, f"{aw}.hosts"),
                      _num(_req(body, "pct", aw), f"{aw}.pct", lo=0.0, hi=100.0), direction)
    elif a == "rate":
        _mapping(body, aw, ("hosts", "kbit_s", "queue_ms"))
        action = Rate(_hosts(body.get("hosts", "all"), ids, f"{aw}.hosts"),
                      _num(_req(body, "kbit_s", aw), f"{aw}.kbit_s", lo=8.0, hi=10_000_000.0),
                      _num(body.get("queue_ms", DEFAULT_QUEUE_MS), f"{aw}.queue_ms", gt=0.0, hi=10_000.0))
    elif a == "partition":
        groups_raw = body.get("groups") if isinstance(body, Mapping) else body
        if isinstance(body, Mapping):
            _no_unknown(body, ("groups",), source, f"events[{n}].partition.")
        if not isinstance(groups_raw, list) or len(groups_raw) < 2:
            raise ScenarioError(f"{aw}: a list of at least two groups of hosts, e.g. [[1, 2], [3, 4, 5]]")
        groups = tuple(_hosts(g, ids, f"{aw}[{k}]") for k, g in enumerate(groups_raw))
        seen: set[Host] = set()
        for g in groups:
            if seen & set(g):
                raise ScenarioError(f"{aw}: host {sorted(map(str, seen & set(g)))[0]} is in two groups")
            seen |= set(g)
        action = Partition(groups)
    elif a == "dark":
        _mapping(body, aw, ("hosts",))
        action = Dark(_hosts(_req(body, "hosts", aw), ids, f"{aw}.hosts"))
    elif a == "medium":
        _mapping(body, aw, ("kbit_s", "burst_bytes"))
        burst = body.get("burst_bytes", 3000)
        if isinstance(burst, bool) or not isinstance(burst, int) or not 1500 <= burst <= 10_000_000:
            raise ScenarioError(f"{aw}.burst_bytes: an integer in [1500, 10000000] (got {burst!r})")
        action = Medium(_num(_req(body, "kbit_s", aw), f"{aw}.kbit_s", lo=8.0, hi=10_000_000.0), burst)
    elif a == "rogue":
        action = _parse_rogue(body, aw, ids, for_s)
    else:
        r = body
        if isinstance(r, bool) or r not in (1, 2):
            raise ScenarioError(f"{aw}: router 1 or 2 (got {r!r})")
        if for_s is not None:
            raise ScenarioError(f"{where}.for_s: a killed router stays dead (no for_s)")
        action = KillRouter(int(r))
    return Event(n, trigger, action, for_s)


def _parse_rogue(body: Any, aw: str, ids: tuple[int, ...], for_s: float | None) -> Rogue:
    _mapping(body, aw, ("mode", "listen_s", "count", "rate_hz", "targets", "ahead_of", "ahead_m", "seed"))
    mode = _req(body, "mode", aw)
    if mode not in ROGUE_MODES:
        raise ScenarioError(f"{aw}.mode: one of {', '.join(ROGUE_MODES)} (got {mode!r})")
    count = body.get("count")
    if count is not None and (isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= 10**9):
        raise ScenarioError(f"{aw}.count: an integer in [1, 1000000000] (got {count!r})")
    if mode != "listen" and count is None and for_s is None:
        raise ScenarioError(f"{aw}: an attack needs count or the event's for_s (how long it lasts)")
    targets: tuple[int, ...] = ()
    if "targets" in body:
        raw = _hosts(body["targets"], ids, f"{aw}.targets")
        if any(t == GROUND for t in raw):
            raise ScenarioError(f"{aw}.targets: drone ids only")
        targets = tuple(int(t) for t in raw)
    ahead = body.get("ahead_of")
    if ahead is not None:
        ahead = _host(ahead, ids, f"{aw}.ahead_of")
        if ahead == GROUND:
            raise ScenarioError(f"{aw}.ahead_of: a drone id")
        if targets and ahead == targets[0]:
            raise ScenarioError(f"{aw}.ahead_of: another drone than the one spoofed (targets[0])")
    seed = body.get("seed", 1)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ScenarioError(f"{aw}.seed: an integer (got {seed!r})")
    return Rogue(mode, _num(body.get("listen_s", 5.0), f"{aw}.listen_s", lo=0.0, hi=3600.0), count,
                 _num(body.get("rate_hz", 1000.0), f"{aw}.rate_hz", gt=0.0, hi=100_000.0), targets,
                 None if ahead is None else int(ahead), _num(body.get("ahead_m", 2.0), f"{aw}.ahead_m", lo=0.0,
                                                             hi=100.0), seed)


def _mapping(body: Any, where: str, allowed: Sequence[str]) -> None:
    if not isinstance(body, Mapping):
        raise ScenarioError(f"{where}: must be a mapping ({', '.join(allowed)})")
    for k in body:
        if k not in allowed:
            raise ScenarioError(f"{where}.{k}: unknown key (allowed: {', '.join(allowed)})")


def _req(body: Mapping[str, Any], key: str, where: str) -> Any:
    if key not in body:
        raise ScenarioError(f"{where}.{key}: required")
    return body[key]


# ----------------------------------------------------------------------------- the timeline
@dataclass(frozen=True, slots=True)
class Due:
    """An action to apply (`revert=False`) or undo now; `planned_s` is when it was due
    (launcher clock), so the adapter can record how late it really applied."""

    event: Event
    revert: bool
    planned_s: float


def step_matches(step: str | int, index: int, kind: str, phase: str) -> bool:
    """Does mission step `index` (0-based; its kind, e.g. form, and phase name, e.g. form line)
    match a trigger's `step`?"""
    if isinstance(step, int):
        return step == index + 1
    return step in (kind, phase)


@dataclass
class ScenarioClock:
    """Turns the mission's progress into due actions. Pure: the caller passes every time in
    (the launcher's monotonic clock) and asks `due(now)` each tick; each event fires once and,
    with `for_s`, is reverted once."""

    scenario: Scenario
    _fire_at: dict[int, float] = field(default_factory=dict)
    _fired: set[int] = field(default_factory=set)
    _reverted: set[int] = field(default_factory=set)
    _step_seen: dict[int, int] = field(default_factory=dict)
    mission_start_s: float | None = None

    def launch(self, now_s: float) -> list[Due]:
        """The `at: launch` events (applied before any process starts)."""
        for e in self.scenario.events:
            if e.trigger.kind == "launch":
                self._fire_at[e.index] = now_s
        return self.due(now_s)

    def mission_started(self, now_s: float) -> None:
        if self.mission_start_s is not None:
            return
        self.mission_start_s = now_s
        for e in self.scenario.events:
            if e.trigger.kind == "mission":
                self._fire_at[e.index] = now_s + e.trigger.at_s

    def step_started(self, index: int, kind: str, phase: str, now_s: float) -> None:
        for e in self.scenario.events:
            t = e.trigger
            if t.kind != "step" or e.index in self._fire_at or t.step is None:
                continue
            if step_matches(t.step, index, kind, phase):
                seen = self._step_seen.get(e.index, 0) + 1
                self._step_seen[e.index] = seen
                if seen == t.nth:
                    self._fire_at[e.index] = now_s + t.at_s

    def due(self, now_s: float) -> list[Due]:
        out: list[Due] = []
        for e in self.scenario.events:
            at = self._fire_at.get(e.index)
            if at is None:
                continue
            if e.index not in self._fired and now_s >= at:
                self._fired.add(e.index)
                out.append(Due(e, False, at))
            if e.for_s is not None and e.index in self._fired and e.index not in self._reverted \
                    and now_s >= at + e.for_s:
                self._reverted.add(e.index)
                out.append(Due(e, True, at + e.for_s))
        return sorted(out, key=lambda d: (d.planned_s, d.event.index, d.revert))

    def pending(self) -> list[Event]:
        """Events that never fired (their step never came): reported, not silently dropped."""
        return [e for e in self.scenario.events if e.index not in self._fired]


# ----------------------------------------------------------------------------- the state
@dataclass(frozen=True, slots=True)
class HostNet:
    """What one host's air interface must do right now."""

    loss_out_pct: float = 0.0
    loss_in_pct: float = 0.0
    dark: bool = False
    rate_kbit_s: float | None = None
    queue_ms: float = DEFAULT_QUEUE_MS
    #: Hosts this one cannot hear nor reach (partitions).
    cut_from: frozenset[Host] = frozenset()


@dataclass(frozen=True, slots=True)
class NetState:
    """The active events in the order they were applied; later ones win where they overlap."""

    active: tuple[Event, ...] = ()

    def apply(self, due: Due) -> "NetState":
        kept = tuple(e for e in self.active if e.index != due.event.index)
        if due.revert or isinstance(due.event.action, (KillRouter, Rogue)):
            return NetState(kept)
        return NetState(kept + (due.event,))

    def host(self, host: Host) -> HostNet:
        h = HostNet()
        for e in self.active:
            a = e.action
            if isinstance(a, Loss) and host in a.hosts:
                h = _replace(h, loss_out_pct=a.out_pct if a.direction != "in" else h.loss_out_pct,
                             loss_in_pct=a.in_pct if a.direction != "out" else h.loss_in_pct)
            elif isinstance(a, Rate) and host in a.hosts:
                h = _replace(h, rate_kbit_s=a.kbit_s, queue_ms=a.queue_ms)
            elif isinstance(a, Dark) and host in a.hosts:
                h = _replace(h, dark=True)
            elif isinstance(a, Partition):
                h = _replace(h, cut_from=h.cut_from | a.cut_from(host))
        return h

    def medium(self) -> Medium | None:
        m = None
        for e in self.active:
            if isinstance(e.action, Medium):
                m = e.action
        return m


def _replace(h: HostNet, **kw: Any) -> HostNet:
    d = {f: getattr(h, f) for f in HostNet.__slots__}  # type: ignore[attr-defined]
    d.update(kw)
    return HostNet(**d)
