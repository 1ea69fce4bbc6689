"""Values from outside (PARAM_SET, command params) that end up in narrow MAVLink fields (issue 24's
sweep): each reply is packed by the real codec, so a value that does not fit raises here."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from agent.fc import profiles as pf
from autopilot_harness import Harness

ACCEPTED = 0


def _param_set(h: Harness, name: str, value: float, param_type: int) -> list:
    wire = h.ap.profile.encode_param_value(value, param_type) if param_type != pf.MAV_PARAM_TYPE_REAL32 else value
    return h.send(mavlink2.MAVLink_param_set_message(1, 1, name.encode(), wire, param_type))


@pytest.mark.parametrize("profile, param_type", [(pf.PX4, pf.MAV_PARAM_TYPE_INT32),
                                                 (pf.ARDUPILOT, pf.MAV_PARAM_TYPE_INT16)], ids=["px4", "ardupilot"])
@pytest.mark.parametrize("sysid", [300, 256, 0, -1])
def test_a_system_id_beyond_uint8_is_refused_and_the_reboot_keeps_the_old_one(profile, param_type, sysid):
    h = Harness(profile, startup_delay_s=0.0)
    name = profile.params.system_id
    echo = [m for m in _param_set(h, name, sysid, param_type) if m.get_type() == "PARAM_VALUE"]
    assert len(echo) == 1 and profile.decode_param_value(echo[0].param_value, param_type) == 1  # unchanged
    assert h.ack(246, 1) == ACCEPTED
    h.clear()
    h.run(1.5)
    assert {m.get_srcSystem() for m in h.take("HEARTBEAT")} == {1}  # HEARTBEAT's uint8 header still packs


def test_a_refusal_longer_than_statustext_arrives_whole():
    # 54 characters: cut at STATUSTEXT's 50 before, so the reason ("...or type") was lost.
    h = Harness(startup_delay_s=0.0)
    texts = [m for m in _param_set(h, "SYS_AUTOSTART", -5, pf.MAV_PARAM_TYPE_INT32) if m.get_type() == "STATUSTEXT"]
    assert "".join(m.text for m in texts) == "Parameter SYS_AUTOSTART not set: invalid value or type"
    assert len({m.id for m in texts}) == 1 and texts[0].id != 0


def test_request_data_stream_at_its_uint16_maximum_is_reported_in_range():
    h = Harness(pf.ARDUPILOT, startup_delay_s=0.0)
    h.send(mavlink2.MAVLink_request_data_stream_message(1, 1, 6, 65535, 1))  # POSITION group, 65535 Hz
    out = [m for m in h.command(510, 33) if m.get_type() == "MESSAGE_INTERVAL"]
    assert [m.interval_us for m in out] == [15]  # 1e6 / 65535, rounded
    assert h.ap.counters.intervals_clamped == 0


@pytest.mark.parametrize("index", [32767, -2, -32768])
def test_param_request_read_with_any_int16_index_answers_or_counts(index):
    h = Harness(startup_delay_s=0.0)
    before = h.ap.counters.invalid_fields
    out = h.send(mavlink2.MAVLink_param_request_read_message(1, 1, b"NO_SUCH_PARAM", index))
    assert out == [] and h.ap.counters.invalid_fields == before + 1
