"""Config loader: every key documented, unknown/duplicate keys and bad values are errors naming the path."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest

from agent import config as C
from agent.config import ConfigError, config_for_drone, load_config, load_config_text

ROOT = Path(__file__).resolve().parents[2]


def _err(text: str) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        load_config_text(text, "cfg.yaml")
    return info.value


# ----------------------------------------------------------------------------- documentation


def test_every_key_path_is_documented_in_docs_config_md() -> None:
    doc = (ROOT / "docs" / "config.md").read_text(encoding="utf-8")
    documented = set(re.findall(r"^\| `([^`]+)` \|", doc, flags=re.MULTILINE))
    paths = C.documented_key_paths()
    missing = [p for p in paths if p not in documented]
    assert not missing, f"keys missing from docs/config.md: {missing}"
    stale = sorted(documented - set(paths))
    assert not stale, f"docs/config.md documents keys the loader does not know: {stale}"


def test_documented_paths_cover_every_dataclass_field() -> None:
    """The walker itself must not skip fields (else the docs test would pass vacuously)."""
    paths = set(C.documented_key_paths())
    for name, cls in C.SECTION_TYPES.items():
        for f in dataclasses.fields(cls):
            assert f"{name}.{f.name}" in paths
    for f in dataclasses.fields(C.StageBudget):
        assert f"control.stage_budget_s.{f.name}" in paths
    for kind, cls in C.STEP_TYPES.items():
        for f in dataclasses.fields(cls):
            assert f"mission.steps[].{kind}.{f.name}" in paths


def _default_at(defaults: C.SwarmConfig, path: str) -> object:
    """The default at a key path. Inside a section that is null by default (zenoh.state_multicast)
    it is that section's own dataclass default: what a file gets when it turns the section on."""
    obj: object = defaults
    cls: type = type(defaults)
    for part in path.split("."):
        if obj is None:
            obj = next(f.default for f in dataclasses.fields(cls) if f.name == part)
        else:
            obj = getattr(obj, part)
        cls = C._strip_optional(C._hints(cls)[part])
    return obj


def test_documented_defaults_match_the_dataclasses() -> None:
    """Scalar defaults in the docs tables are the real defaults (docs cannot drift silently)."""
    doc = (ROOT / "docs" / "config.md").read_text(encoding="utf-8")
    rows = re.findall(r"^\| `([^`]+)` \| [^|]* \| `([^`]*)` \|", doc, flags=re.MULTILINE)
    defaults = C.default_config()
    checked = 0
    for path, text in rows:
        if "[]" in path or path == "drones":
            continue
        if path.startswith("swarm.origin."):
            obj = getattr(C.Origin(lat_deg=0.0, lon_deg=0.0), path.rsplit(".", 1)[1])
        else:
            obj = _default_at(defaults, path)
        if isinstance(obj, (bool, int, float, str)) or obj is None:
            expected = {"true": True, "false": False, "null": None}.get(text, text)
            if isinstance(obj, (int, float)) and not isinstance(obj, bool):
                expected = float(text)
            assert obj == expected, f"{path}: docs say {text!r}, default is {obj!r}"
            checked += 1
    assert checked > 50


# ----------------------------------------------------------------------------- shipped files


def test_shipped_swarm_yaml_loads_as_a_five_drone_pentagon() -> None:
    cfg = load_config(ROOT / "config" / "swarm.yaml")
    assert cfg.swarm.ids == (1, 2, 3, 4, 5)
    assert cfg.formation.shape == "polygon" and cfg.graph.kind == "ring"
    d3 = config_for_drone(cfg, 3)
    assert d3.fc.url == "udpin:127.0.0.1:14543"  # where `sitl-mock` vehicle 3 sends
    assert d3.zenoh.listen == ("tcp/127.0.0.1:7453",)
    # one connector per pair: drone 3 dials 1 and 2; 4 and 5 dial 3
    assert d3.zenoh.connect == ("tcp/127.0.0.1:7451", "tcp/127.0.0.1:7452")
    assert d3.zenoh.multicast_scouting is False


@pytest.mark.parametrize("name", sorted(p.name for p in (ROOT / "config" / "missions").glob("*.yaml")))
def test_shipped_missions_load(name: str) -> None:
    cfg = load_config(ROOT / "config" / "swarm.yaml")
    mission = C.load_mission(ROOT / "config" / "missions" / name, cfg)
    assert isinstance(mission.steps[0], C.TakeoffStep) and isinstance(mission.steps[-1], C.LandStep)
    assert C.with_mission(cfg, mission).resolved[2].mission == mission


def test_default_mission_file_equals_the_builtin_default() -> None:
    assert C.load_mission(ROOT / "config" / "missions" / "default.yaml") == C.MissionSection()


def test_empty_file_gives_the_defaults() -> None:
    cfg = load_config_text("", "x.yaml")
    assert cfg.control == C.ControlSection() and cfg.swarm.ids == (1, 2, 3, 4, 5)


# ----------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    "text, key_path",
    [
        ("bogus: 1", "bogus"),
        ("control: {rate_hz: 100, typo_hz: 3}", "control.typo_hz"),
        ("control: {stage_budget_s: {mpcc: 0.001}}", "control.stage_budget_s.mpcc"),
        ("mission: {steps: [{takeoff: {altitude: 3}}]}", "mission.steps[0].takeoff.altitude"),
        ("drones: {2: {fc: {urll: x}}}", "drones.2.fc.urll"),
        ("drones: {2: {wat: {}}}", "drones.2.wat"),
    ],
)
def test_unknown_key_error_names_the_path(text: str, key_path: str) -> None:
    err = _err(text)
    assert err.key_path == key_path
    assert str(err).startswith(f"cfg.yaml: {key_path}: ")
    assert "unknown" in err.message


@pytest.mark.parametrize(
    "text, key_path, fragment",
    [
        ("control: {rate_hz: 500}", "control.rate_hz", "<= 200"),
        ("control: {rate_hz: 10}", "control.rate_hz", ">= 50"),
        ("control: {rate_hz: fast}", "control.rate_hz", "number"),
        ("control: {rate_hz: .nan}", "control.rate_hz", "finite"),
        # 1e-4 Hz would ask ArduCopter for a 1e10 us interval, past int32: its SITL aborts.
        ("fc: {telemetry_rate_hz: 0.0001}", "fc.telemetry_rate_hz", ">= 1"),
        ("control: {horizon_steps: 2.5}", "control.horizon_steps", "integer"),
        ("control: {horizon_steps: true}", "control.horizon_steps", "integer"),
        ("zenoh: {multicast_scouting: 1}", "zenoh.multicast_scouting", "true or false"),
        ("graph: {kind: star}", "graph.kind", "one of"),
        ("swarm: {ids: [1, 2, 2]}", "swarm.ids", "unique"),
        ("swarm: {ids: [1, 300, 2]}", "swarm.ids[1]", "1..255"),
        ("swarm: {ids: []}", "swarm.ids", "at least one"),
        ("swarm: {name: a/b}", "swarm.name", "key-expression"),
        ("graph: {kind: edges, edges: [[1, 9]]}", "graph.edges[0]", "not in swarm.ids"),
        ("graph: {kind: edges, edges: [[1, 1]]}", "graph.edges[0]", "self-loop"),
        ("graph: {kind: edges, edges: [[1, 2], [2, 1]]}", "graph.edges[1]", "duplicate"),
        ("graph: {kind: edges, edges: [[1, 2], [2, 3], [4, 5]]}", "graph.edges", "not connected"),
        ("graph: {kind: ring, edges: [[1, 2]]}", "graph.edges", "only used"),
        ("graph: {kind: edges, edges: [[1, 2, 3]]}", "graph.edges[0]", "2 items"),
        ("graph: {kind: k_nearest, k: 5}", "graph.k", "between 1 and 4"),
        ("graph: {kind: proximity, radius_m: 3.0}", "graph.radius_m", "split"),
        ("swarm: {ids: [1,2,3,4,5,6]}\nformation: {shape: points, points: [[0,0,0],[2,0,0],[0,2,0],"
         "[50,0,0],[52,0,0],[50,2,0]]}\ngraph: {kind: k_nearest, k: 2}", "graph.k", "split"),
        ("swarm: {ids: [1, 2]}", "graph.kind", "ring needs at least 3"),
        ("formation: {shape: points}", "formation.points", "one point per drone"),
        ("formation: {spacing_m: 1.0}", "formation.spacing_m", "safety_distance_m"),
        ("formation: {altitude_m: 100}", "formation.altitude_m", "max_altitude_m"),
        ("formation: {shape: circle, spacing_m: 1.2}", "formation.spacing_m", "apart"),
        ("formation: {shape: grid, spacing_m: 1.4}", "formation.spacing_m", "apart"),
        ("formation: {shape: points, points: [[0,0,0],[1,0,0],[5,0,0],[9,0,0],[13,0,0]]}",
         "formation.points", "apart"),
        ("mission: {steps: [{form: {shape: line, spacing_m: 1.0}}]}", "mission.steps[0].form.spacing_m", "apart"),
        ("mission: {steps: [{jump: {}}]}", "mission.steps[0]", "unknown step"),
        ("mission: {steps: [{land: {}, hold: {}}]}", "mission.steps[0]", "one key"),
        ("mission: {on_signal: explode}", "mission.on_signal", "one of"),
        ("control: {mpc_time_limit_s: 0.004}", "control.mpc_time_limit_s", "stage_budget_s.mpc"),
        ("control: {rate_hz: 200, stage_budget_s: {mpc: 0.004}, mpc_time_limit_s: 0.003}",
         "control.stage_budget_s", "tick period"),
        ("neighbours: {stale_after_s: 2.0}", "neighbours.stale_after_s", "lost_after_s"),
        ("safety: {geofence_ned_m: [[0, -1], [0, 1], [-5, 0]]}", "safety.geofence_ned_m", "min must be below"),
        ("zenoh: {listen: [localhost]}", "zenoh.listen[0]", "tcp/"),
        ("zenoh: {listen: ['tcp/127.0.0.1:{port}']}", "zenoh.listen[0]", "port_base"),
        ("fc: {url: 'udpin:0.0.0.0:{prt}'}", "fc.url", "unknown placeholder"),
        ("zenoh: {config_file: does-not-exist.json5}", "zenoh.config_file", "no such file"),
        ("swarm: {origin: {lat_deg: 47.0}}", "swarm.origin.lon_deg", "required"),
        ("swarm: {origin: {lat_deg: 91, lon_deg: 8}}", "swarm.origin.lat_deg", "<= 90"),
        ("control: 5", "control", "mapping"),
        ("drones: {9: {}}", "drones.9", "not in swarm.ids"),
        ("zenoh: {mode: client}", "zenoh.connect", "router"),
        ("zenoh: {listen: ['tcp/127.0.0.1:7000']}", "zenoh.listen[0]", "also drone 1"),
        ("drones: {4: {zenoh: {listen: ['tcp/127.0.0.1:7451']}}}\nzenoh: {port_base: 7450}",
         "drones.4.zenoh.listen[0]", "also drone"),
        ("drones: {3: {graph: {kind: path}}}", "drones.3.graph", "swarm-wide"),
        ("drones: {3: {control: {rate_hz: 500}}}", "drones.3.control.rate_hz", "<= 200"),
        ("drones: {3: {control: {mpc_time_limit_s: 0.01}}}", "drones.3.control.mpc_time_limit_s", "stage_budget"),
    ],
)
def test_bad_values_name_the_field(text: str, key_path: str, fragment: str) -> None:
    err = _err(text)
    assert err.key_path == key_path, str(err)
    assert fragment in err.message, str(err)
    assert str(err) == f"cfg.yaml: {key_path}: {err.message}"


def test_duplicate_keys_are_rejected_with_their_line() -> None:
    err = _err("control:\n  rate_hz: 100\n  rate_hz: 50\n")
    assert "duplicate key 'rate_hz'" in str(err) and "line 3" in str(err)
    err = _err("control: {}\ncontrol: {}\n")
    assert "duplicate key 'control'" in str(err)


def test_yaml_syntax_error_and_missing_file_are_config_errors(tmp_path: Path) -> None:
    err = _err("control: [1, 2\n")
    assert err.message.startswith("invalid YAML")
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "nope.yaml")
    with pytest.raises(ConfigError, match="top level must be a mapping"):
        load_config_text("- 1\n- 2\n", "x.yaml")


# ----------------------------------------------------------------------------- overrides


def test_per_drone_overrides_deep_merge_and_leave_others_alone() -> None:
    cfg = load_config_text(
        """
control: {rate_hz: 100, max_speed_xy_m_s: 2.0}
fc: {profile: px4}
drones:
  3:
    control: {max_speed_xy_m_s: 1.0, stage_budget_s: {mpc: 0.004}, mpc_time_limit_s: 0.004}
    fc: {url: "serial:/dev/ttyAMA0:921600", profile: ardupilot}
  "4":
    zenoh: {listen: ["tcp/127.0.0.1:{port}"], port_base: 8000}
""",
        "cfg.yaml",
    )
    d3, d2, d4 = (config_for_drone(cfg, i) for i in (3, 2, 4))
    assert d3.control.max_speed_xy_m_s == 1.0 and d3.control.rate_hz == 100
    assert d3.control.stage_budget_s.mpc == 0.004 and d3.control.stage_budget_s.filter == C.StageBudget().filter
    assert d3.fc.url == "serial:/dev/ttyAMA0:921600" and d3.fc.profile == "ardupilot"
    assert d2.control.max_speed_xy_m_s == 2.0 and d2.fc.profile == "px4" and d2.fc.url == "udpin:127.0.0.1:14542"
    assert d4.zenoh.listen == ("tcp/127.0.0.1:8004",)
    assert cfg.control.max_speed_xy_m_s == 2.0  # the top level is the file as written
    assert set(cfg.drones) == {3, 4}
    with pytest.raises(ConfigError, match=r"swarm.ids: drone id 7 is not in the swarm"):
        config_for_drone(cfg, 7)


@pytest.mark.parametrize("shape", ["polygon", "circle", "line", "wedge", "grid"])
def test_every_shape_loads_at_a_spacing_just_above_the_safety_distance(shape: str) -> None:
    spacing = 1.6 if shape != "circle" else 1.6 / (2 * 0.5878) + 0.01  # circle: spacing is the radius
    cfg = load_config_text(f"formation: {{shape: {shape}, spacing_m: {spacing}}}\nmission: {{steps: [land]}}", "x")
    assert cfg.formation.shape == shape


def test_connected_k_nearest_and_proximity_graphs_load() -> None:
    assert load_config_text("graph: {kind: proximity, radius_m: 4.5}", "x").graph.kind == "proximity"
    assert load_config_text("graph: {kind: k_nearest, k: 2}", "x").graph.k == 2


def test_coordinator_zenoh_connects_to_every_drone() -> None:
    cfg = load_config(ROOT / "config" / "swarm.yaml")
    z = C.coordinator_zenoh(cfg)
    assert z.connect == tuple(f"tcp/127.0.0.1:{7450 + i}" for i in (1, 2, 3, 4, 5))
    assert z.listen == ("tcp/127.0.0.1:0",) and z.multicast_scouting is False
    field = load_config_text("zenoh: {listen: ['tcp/0.0.0.0:7447'], connect: ['tcp/10.0.0.9:7447']}\n"
                             "drones: {2: {zenoh: {listen: ['tcp/10.0.0.2:7447#iface=wlan0']}}}", "x")
    assert C.coordinator_zenoh(field).connect == ("tcp/10.0.0.9:7447", "tcp/10.0.0.2:7447#iface=wlan0")


def test_empty_override_sections_are_harmless() -> None:
    cfg = load_config_text("drones: {2: {control: null}, 3: null}", "x.yaml")
    assert config_for_drone(cfg, 2).control == cfg.control


def test_sections_are_frozen() -> None:
    cfg = C.default_config()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.control.rate_hz = 5  # type: ignore[misc]


def test_points_shape_and_edges_graph_load() -> None:
    cfg = load_config_text(
        """
swarm: {ids: [10, 20, 30]}
graph: {kind: edges, edges: [[10, 20], [20, 30]]}
formation: {shape: points, points: [[0, 0, 0], [3, 0, 0], [0, 3, 0]]}
mission: {steps: [takeoff, {form: {shape: line, spacing_m: 2}}, land]}
""",
        "cfg.yaml",
    )
    assert cfg.graph.edges == ((10, 20), (20, 30))
    assert cfg.formation.points[1] == (3.0, 0.0, 0.0)
    assert [s.kind for s in cfg.mission.steps] == ["takeoff", "form", "land"]
    assert config_for_drone(cfg, 30).fc.url == "udpin:127.0.0.1:14570"


def test_relative_zenoh_config_file_resolves_against_the_config_dir(tmp_path: Path) -> None:
    (tmp_path / "z.json5").write_text("{}")
    (tmp_path / "s.yaml").write_text("zenoh: {config_file: z.json5}\n")
    cfg = load_config(tmp_path / "s.yaml")
    assert config_for_drone(cfg, 1).zenoh.config_file == str(tmp_path / "z.json5")


# ----------------------------------------------------------------------------- fuzz

from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402

_KEYS = sorted({p.split(".")[-1].replace("[]", "") for p in C.documented_key_paths()} | {"bogus", "3"})
_scalars = (st.none() | st.booleans() | st.integers(-10, 300) | st.floats(allow_nan=True)
            | st.sampled_from(["ring", "polygon", "line", "edges", "points", "peer", "x", "tcp/1.2.3.4:5", "{port}"]))
_values = st.recursive(
    _scalars,
    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.sampled_from(_KEYS) | st.integers(1, 6), c, max_size=4),
    max_leaves=12,
)


def _section(cls: type) -> st.SearchStrategy:
    names = [f.name for f in dataclasses.fields(cls)]
    return st.dictionaries(st.sampled_from(names), _values, max_size=3)


# Mostly well-formed sections with wild values, so the checks past "unknown key" get exercised.
_docs = st.fixed_dictionaries({}, optional={
    **{name: _section(cls) | _values for name, cls in C.SECTION_TYPES.items()},
    "drones": st.dictionaries(st.integers(0, 6), st.dictionaries(
        st.sampled_from(sorted(C.SECTION_TYPES)), st.one_of(*[_section(c) for c in C.SECTION_TYPES.values()]),
        max_size=2), max_size=2),
})


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_docs)
def test_any_document_gives_a_config_or_a_config_error(doc: dict) -> None:
    try:
        cfg = C._from_raw(doc, "fuzz.yaml", ROOT)
    except ConfigError as err:
        assert str(err).startswith("fuzz.yaml: ")
        return
    assert all(isinstance(i, int) for i in cfg.swarm.ids)
    for drone_id in cfg.swarm.ids:
        assert config_for_drone(cfg, drone_id).drone_id == drone_id
