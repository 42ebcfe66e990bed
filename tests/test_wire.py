import math
from array import array

import msgpack
import pytest

from agentd import wire
from agentd.mailbox import Mailbox, NeighbourLost


def test_stage_round_trip_is_exact():
    x, v = 2.666666666666667, -1.2345678901234567e-300
    got = wire.decode_stage(wire.encode_stage("4", 17, 3, x, v), "4")
    assert (got.step, got.stage, got.x, got.v) == (17, 3, x, v)


def test_stage_message_is_the_documented_msgpack_map():
    msg = msgpack.unpackb(wire.encode_stage("a", 1, 2, 0.5, 0.0))
    assert msg == {"ver": 1, "id": "a", "step": 1, "stage": 2, "x": 0.5, "v": 0.0}


BAD_STAGE = [
    b"",
    b"\xc1garbage",
    msgpack.packb([1, 2, 3]),
    msgpack.packb({"ver": 2, "id": "1", "step": 0, "stage": 0, "x": 0.0, "v": 0.0}),
    msgpack.packb({"ver": 1, "id": "2", "step": 0, "stage": 0, "x": 0.0, "v": 0.0}),
    msgpack.packb({"ver": 1, "id": "1", "step": 0, "stage": 4, "x": 0.0, "v": 0.0}),
    msgpack.packb({"ver": 1, "id": "1", "step": -1, "stage": 0, "x": 0.0, "v": 0.0}),
    msgpack.packb({"ver": 1, "id": "1", "step": 0, "stage": 0, "x": "1", "v": 0.0}),
    msgpack.packb({"ver": 1, "id": "1", "step": 0, "stage": 0, "x": math.nan, "v": 0.0}),
    msgpack.packb({"ver": 1, "id": "1", "step": True, "stage": 0, "x": 0.0, "v": 0.0}),
    msgpack.packb({"ver": 1, "id": "1", "stage": 0, "x": 0.0, "v": 0.0}),
    msgpack.packb({1: 2}),
]


@pytest.mark.parametrize("payload", BAD_STAGE)
def test_malformed_stage_messages_raise_wire_error(payload):
    with pytest.raises(wire.WireError):
        wire.decode_stage(payload, "1")


def test_telemetry_round_trip():
    cols = {name: array("d", [k + 0.5, k + 1.5]) for k, name in enumerate(wire.FLOAT_COLUMNS)}
    batch = wire.TelemetryBatch("7", 200, 2, 3, True, 5, cols, array("d", range(6)))
    got = wire.decode_telemetry(wire.encode_telemetry(batch))
    assert got == batch


def test_truncated_telemetry_is_refused():
    cols = {name: array("d", [1.0]) for name in wire.FLOAT_COLUMNS}
    raw = msgpack.unpackb(wire.encode_telemetry(
        wire.TelemetryBatch("1", 0, 1, 1, False, 0, cols, array("d", [0.0]))))
    raw["x"] = raw["x"][:4]
    with pytest.raises(wire.WireError):
        wire.decode_telemetry(msgpack.packb(raw))


def test_keys_carry_the_run_id():
    assert wire.stage_key("r1", "3") == "agentd/r1/agent/3/stage"
    assert wire.telemetry_wildcard("r1") == "agentd/r1/agent/*/telemetry"
    assert wire.alive_key("r1", "3") != wire.alive_key("r2", "3")


def scripted(messages: dict[str, list[bytes]]):
    """A receive function that hands out each neighbour's payloads in order."""
    queues = {j: list(m) for j, m in messages.items()}

    def receive(j: str) -> bytes:
        if not queues[j]:
            raise AssertionError(f"mailbox blocked on {j} with nothing left to receive")
        return queues[j].pop(0)
    return receive, queues


def test_mailbox_buffers_early_values_and_returns_them_in_neighbour_order():
    receive, _ = scripted({
        "a": [wire.encode_stage("a", 0, 1, 3.0, 0.0), wire.encode_stage("a", 0, 0, 1.0, 0.0)],
        "b": [wire.encode_stage("b", 0, 0, 2.0, 0.5), wire.encode_stage("b", 0, 1, 4.0, 0.0)],
    })
    box = Mailbox(["b", "a"], max_lead_steps=2, receive=receive)
    assert box.collect(0, 0) == ([2.0, 1.0], [0.5, 0.0])     # a's stage 1 came early
    assert box.collect(0, 1) == ([4.0, 3.0], [0.0, 0.0])
    assert box.dropped == 0 and box.current == 2


def test_mailbox_drops_and_counts_bad_messages():
    bad = [payload.replace(b"\xa11", b"\xa1a") for payload in BAD_STAGE]
    receive, left = scripted({"a": [
        *bad,
        wire.encode_stage("a", 99, 0, 1.0, 0.0),              # too far ahead
        wire.encode_stage("a", 0, 1, 5.0, 0.0),               # early
        wire.encode_stage("a", 0, 1, 9.0, 0.0),               # duplicate of the early one
        wire.encode_stage("a", 0, 0, 1.0, 0.0),
        wire.encode_stage("a", 0, 0, 1.0, 0.0),               # stale once 0 is collected
        wire.encode_stage("a", 0, 2, 7.0, 0.0),
    ]})
    box = Mailbox(["a"], max_lead_steps=1, receive=receive)
    assert box.collect(0, 0) == ([1.0], [0.0])
    assert box.collect(0, 1) == ([5.0], [0.0])
    assert box.collect(0, 2) == ([7.0], [0.0])
    assert not left["a"]
    assert box.dropped == len(BAD_STAGE) + 3
    assert box.drop_reasons["duplicate tag"] == 1
    assert box.drop_reasons["stale tag"] == 1
    assert box.drop_reasons["tag too far ahead"] == 1
    assert box.drop_reasons["unsupported version 2"] == 1


def test_mailbox_abort_stops_a_blocked_collect():
    box: Mailbox

    def receive(j: str) -> bytes:
        box.abort(NeighbourLost("in-neighbour 'b' left the run"))   # as the control plane
        return b"agentd-wake"
    box = Mailbox(["a", "b"], max_lead_steps=1, receive=receive)
    with pytest.raises(NeighbourLost, match="'b' left"):
        box.collect(0, 0)
    assert box.dropped == 0                                   # the wake-up is not counted
