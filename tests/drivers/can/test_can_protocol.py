"""The frame codecs of the layup CAN protocol: layouts as documented, round trips, ranges."""

from __future__ import annotations

import pytest

from drivers.can import protocol as p


def test_request_layout_and_round_trip():
    msg = p.Request(0x10, p.Op.HEATER_SETPOINT, 7, p.encode_celsius(45.0)).to_message()
    assert msg.arbitration_id == 0x610 and not msg.is_extended_id
    assert bytes(msg.data) == bytes([0x11, 7, 0x94, 0x11, 0, 0, 0, 0])  # 4500 = 0x1194
    back = p.Request.from_message(msg)
    assert (back.node_id, back.op, back.seq) == (0x10, p.Op.HEATER_SETPOINT, 7)
    assert p.decode_celsius(back.payload) == 45.0


def test_response_and_heartbeat_layout():
    r = p.Response(0x11, p.Op.GRIPPER_READ, 200, p.Status.ACK, bytes([2, 1])).to_message()
    assert r.arbitration_id == 0x591
    assert bytes(r.data[:5]) == bytes([0x22, 200, 0, 2, 1])
    hb = p.Heartbeat(0x11, p.NodeState.FAULT, p.FaultFlag.HOST_LOST, 300).to_message()
    assert hb.arbitration_id == 0x711 and bytes(hb.data[:3]) == bytes([3, 1, 300 & 0xFF])
    assert p.host_heartbeat(0x11, 5).arbitration_id == 0x751


@pytest.mark.parametrize("t", [-40.0, 0.0, 21.37, 45.0, 327.67])
def test_celsius_round_trip(t):
    assert p.decode_celsius(p.encode_celsius(t)) == pytest.approx(t, abs=0.005)


def test_out_of_range_values_are_refused():
    with pytest.raises(ValueError):
        p.encode_celsius(400.0)
    with pytest.raises(ValueError):
        p.encode_ms(70.0)
    with pytest.raises(ValueError):
        p.Request(1, 1, 1, bytes(7)).to_message()
    with pytest.raises(ValueError):
        p.check_node_id(0x40)


def test_identifier_ranges_do_not_overlap():
    ranges = [
        range(base + p.MIN_NODE_ID, base + p.MAX_NODE_ID + 1)
        for base in (p.RESPONSE_BASE, p.REQUEST_BASE, p.HEARTBEAT_BASE, p.HOST_HEARTBEAT_BASE)
    ]
    ids = [i for r in ranges for i in r]
    assert len(ids) == len(set(ids)) and max(ids) <= 0x7FF
