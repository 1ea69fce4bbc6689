"""Hostile frames for a flight-controller link: what a writer without the key can inject.

Why: MAVLink signing is only worth what it refuses. The tests that judge it (against sitl-mock in
tests/protocol/, against real ArduCopter in tests/real_autopilot/) inject the same frames, built
here without I/O: commands that would end a flight at once (a forced disarm, LAND by command, by
DO_SET_MODE and by SET_MODE) and a velocity setpoint, each

* `unsigned`: as a GCS or script without signing sends it;
* `wrong_key`: signed with a key that is not the vehicle's, once with a timestamp near the end of
  time (a forged frame like that locked pymavlink receivers out before agent.fc.signing fixed
  the order of the checks);
* `replayed`: signed with the right key but with an old timestamp, as a frame recorded earlier
  and played back: refused because its stream (link id, system, component) has moved on, or, for
  a stream the receiver has not seen, because it is more than a minute old.

All of them claim the agent's own identity (the vehicle's system id, component 191, link id 0),
so a replay collides with the agent's real stream. Frames towards the agent (a fake autopilot
HEARTBEAT in LAND, a position 50 m away) test the agent's side of the same link.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from agent.fc.profiles import profile_named  # noqa: E402
from agent.fc.signing import enable_signing, mavlink_timestamp_now  # noqa: E402

__all__ = ["Injected", "KINDS", "attack_frames", "frames_towards_agent", "now_timestamp", "one_drone_config", "AGENT_COMPONENT_ID"]

AGENT_COMPONENT_ID = 191
KINDS = ("unsigned", "wrong_key", "replayed")
FORCE_DISARM_MAGIC = 21196
END_OF_TIME = 2**48 - 2


@dataclass(frozen=True, slots=True)
class Injected:
    kind: str        # one of KINDS
    message: str     # MAVLink message name (what the receiver counts by)
    what: str        # the intent, for logs: force_disarm, land, mode_land, set_mode_land, velocity
    frame: bytes


def _codec(system_id: int, component_id: int, kind: str, *, right_key: bytes, wrong_key: bytes,
           replay_timestamp: int | None, link_id: int, far_future: bool = False) -> mavlink.MAVLink:
    mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
    if kind == "wrong_key":
        enable_signing(mav, wrong_key, link_id, initial_timestamp=END_OF_TIME if far_future else None)
    elif kind == "replayed":
        if replay_timestamp is None:
            raise ValueError("a replayed frame needs replay_timestamp")
        enable_signing(mav, right_key, link_id, initial_timestamp=replay_timestamp)
        mav.signing.timestamp = replay_timestamp  # enable_signing keeps the later of now and this
    return mav


def _pack(mav: mavlink.MAVLink, msg: object) -> bytes:
    frame = bytes(msg.pack(mav))
    mav.seq = (mav.seq + 1) & 0xFF
    return frame


def attack_frames(target_system: int, profile: str, kind: str, *, right_key: bytes, wrong_key: bytes,
                  replay_timestamp: int | None = None, link_id: int = 0) -> list[Injected]:
    """The five flight-ending frames of one kind, addressed to the autopilot `target_system`."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    prof = profile_named(profile)
    out: list[Injected] = []
    mav = _codec(target_system, AGENT_COMPONENT_ID, kind, right_key=right_key, wrong_key=wrong_key,
                 replay_timestamp=replay_timestamp, link_id=link_id)

    def add(what: str, msg: object, codec: mavlink.MAVLink = mav) -> None:
        out.append(Injected(kind, msg.get_type(), what, _pack(codec, msg)))

    add("force_disarm", mavlink.MAVLink_command_long_message(
        target_system, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, FORCE_DISARM_MAGIC, 0, 0, 0, 0, 0))
    add("land", mavlink.MAVLink_command_long_message(
        target_system, 1, mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0))
    p1, p2, p3 = prof.set_mode_params("LAND")
    add("mode_land", mavlink.MAVLink_command_long_message(
        target_system, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, p1, p2, p3, 0, 0, 0, 0))
    add("set_mode_land", mavlink.MAVLink_set_mode_message(target_system, int(p1), int(p2)))
    add("velocity", mavlink.MAVLink_set_position_target_local_ned_message(
        0, target_system, 1, mavlink.MAV_FRAME_LOCAL_NED, prof.velocity_type_mask,
        0, 0, 0, 3.0, 3.0, 1.0, 0, 0, 0, 0, 0))
    if kind == "wrong_key":  # and one that would poison the agent's stream with the end of time
        poison = _codec(target_system, AGENT_COMPONENT_ID, kind, right_key=right_key, wrong_key=wrong_key,
                        replay_timestamp=None, link_id=link_id, far_future=True)
        add("force_disarm", mavlink.MAVLink_command_long_message(
            target_system, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, FORCE_DISARM_MAGIC, 0, 0, 0, 0, 0), poison)
    return out


def frames_towards_agent(system_id: int, profile: str, kind: str, *, right_key: bytes, wrong_key: bytes,
                         autopilot_link_id: int, replay_timestamp: int | None = None) -> list[Injected]:
    """A fake autopilot: HEARTBEAT disarmed in LAND, GLOBAL_POSITION_INT 50 m north, 10 m lower."""
    prof = profile_named(profile)
    mav = _codec(system_id, 1, kind, right_key=right_key, wrong_key=wrong_key,
                 replay_timestamp=replay_timestamp, link_id=autopilot_link_id, far_future=(kind == "wrong_key"))
    hb = mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR, prof.mav_autopilot, prof.base_mode("LAND", False),
        prof.encode_custom_mode("LAND"), mavlink.MAV_STATE_STANDBY, 3)
    gpi = mavlink.MAVLink_global_position_int_message(
        0, int(47.4 * 1e7), int(8.5 * 1e7), 400_000, -10_000, 0, 0, 0, 0)
    return [Injected(kind, "HEARTBEAT", "fake_heartbeat", _pack(mav, hb)),
            Injected(kind, "GLOBAL_POSITION_INT", "fake_position", _pack(mav, gpi))]


def now_timestamp() -> int:
    return mavlink_timestamp_now()


def one_drone_config(base: dict, *, fc_url: str, profile: str, signing_key_file: str, hold_s: float,
                     log_dir: str, zenoh_port: int) -> dict:
    """A copy of the swarm config `base` for drone 1 alone, flying take off, hold `hold_s`, land,
    with signing on: what the injection tests run the agent with."""
    import copy

    cfg = copy.deepcopy(base)
    cfg["swarm"]["ids"] = [1]
    cfg["swarm"]["origin"] = None
    cfg["graph"] = {"kind": "complete"}
    cfg["formation"]["shape"] = "points"
    cfg["formation"]["points"] = [[0.0, 0.0, 0.0]]
    cfg["mission"] = {"steps": [{"takeoff": {}}, {"hold": {"duration_s": hold_s}}, {"land": {}}],
                      "coordinator_wait_s": 0.0, "coordinated_start_timeout_s": 0.0}
    cfg["zenoh"] = {"mode": "peer", "multicast_scouting": False, "gossip_scouting": False,
                    "listen": [f"tcp/127.0.0.1:{zenoh_port}"]}
    cfg["fc"]["url"] = fc_url
    cfg["fc"]["profile"] = profile
    cfg["fc"]["signing_key_file"] = signing_key_file
    cfg["logging"]["dir"] = log_dir
    return cfg
