"""Provision the MAVLink signing key on an autopilot once, on the bench: `agent setup-signing`.

Why: the agent signs what it sends and refuses unsigned input (`fc.signing_key_file`), but an
autopilot only refuses unsigned commands once it holds the same key, and both ArduPilot and PX4
take it from a SETUP_SIGNING message, which carries the key in clear. So the operator sends it
once over a trusted link (USB, or the companion's own wire to the FC), never over a radio.

What it does: waits for the autopilot's HEARTBEAT, refuses an armed vehicle (ArduPilot refuses
too: "Won't setup signing when armed"), sends SETUP_SIGNING signed with the new key itself (so a
re-run is accepted by an autopilot that already holds it), then proves the key took: its own
HEARTBEATs are signed too, and it waits for one of the autopilot's frames to arrive signed with that key and
verified. ArduCopter 4.7 signs its output on a port only once a signed frame has arrived there,
which the heartbeats provide. An autopilot without signing support (e.g. the PX4 build of the
SITL kit: no SETUP_SIGNING handling, no MAV_SIGN_CFG) never signs, and the setup fails saying so.
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agent.fc.link import MavlinkLink
from agent.fc.signing import SigningKey, enable_signing, mavlink_timestamp_now, setup_signing_message

__all__ = ["SetupResult", "SigningSetupError", "setup_signing"]

_ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED


class SigningSetupError(RuntimeError):
    """The key could not be provisioned; the message says why (never the key)."""


@dataclass(slots=True)
class SetupResult:
    system_id: int
    fingerprint: str
    seconds: float
    autopilot_texts: list[str] = field(default_factory=list)


async def setup_signing(url: str, key: SigningKey, *, timeout_s: float = 15.0, link_id: int = 0) -> SetupResult:
    """Send SETUP_SIGNING over `url` and confirm the autopilot signs with `key` (see module doc)."""
    link = MavlinkLink(url, heartbeat_period_s=0.5)
    # Everything we send is signed with the new key (an autopilot that holds it already, or none,
    # takes it; on UDP an unsigned sender is not even answered once keyed). allow_unsigned: until
    # it holds the key the autopilot speaks unsigned (we still want its HEARTBEAT and STATUSTEXT);
    # a frame signed with another key is refused all the same.
    enable_signing(link.mav, key, link_id, allow_unsigned=True)
    texts: list[str] = []
    signed_seen = asyncio.Event()

    def on_msg(msg: object, _stamp: float) -> None:
        if msg.get_type() == "STATUSTEXT":
            texts.append(str(msg.text))
        if msg.get_srcComponent() == 1 and msg.get_signed():
            signed_seen.set()  # a signed frame that reached us passed our check: this key

    link.subscribe(on_msg)
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    await link.start()
    try:
        try:
            await asyncio.wait_for(link.wait_connected(), timeout_s)
        except asyncio.TimeoutError:
            raise SigningSetupError(f"no autopilot HEARTBEAT on {url} within {timeout_s:.0f} s") from None
        hb = link.last_autopilot_heartbeat
        if hb is not None and hb.base_mode & _ARMED:
            raise SigningSetupError("the vehicle is armed: disarm it first (autopilots refuse a key change when armed)")
        system_id = int(link.target_system)
        # The autopilot takes initial_timestamp as its own (ArduPilot adds 60 s) and refuses a new
        # stream whose frames are over a minute behind it: so ours must not be behind what we send.
        # (pymavlink moves a codec's timestamp on by one per frame, not with the clock.)
        stamp = max(link.mav.signing.timestamp, mavlink_timestamp_now())
        link.mav.signing.timestamp = stamp
        link.send(setup_signing_message(link.mav, system_id, link.target_component, key, initial_timestamp=stamp))
        remaining = timeout_s - (loop.time() - t0)
        try:
            await asyncio.wait_for(signed_seen.wait(), max(1.0, remaining))
        except asyncio.TimeoutError:
            said = f"; it said: {' | '.join(texts[-3:])}" if texts else ""
            raise SigningSetupError(
                f"system {system_id} sent nothing signed with this key within {timeout_s:.0f} s{said}. Likely: "
                "it has no MAVLink signing (PX4 without signing support), it already holds another key and this "
                "is not its USB/SERIAL0 port (send it there, or with the old key), or it is armed") from None
        return SetupResult(system_id, key.fingerprint(), loop.time() - t0, texts)
    finally:
        await link.close()
