import math
import random
import struct
from array import array

import msgpack
import pytest

from agentd.core.node import StageValue
from agentd.core.samples import TelemetryBatch
from agentd.formats import wire

from conftest import stage_record


def test_stage_round_trip_is_exact():
    x, v = 2.666666666666667, -1.2345678901234567e-300
    got = wire.decode_stage(wire.encode_stage("4", 17, 3, x, v), "4", 2)
    assert (got.step, got.stage, *got.output) == (17, 3, x, v)
    planar = wire.decode_stage(wire.encode_stage("4", 1, 0, 1.0, 2.0, 3.0, 4.0), "4", 4)
    assert planar == StageValue(1, 0, 1.0, 2.0, 3.0, 4.0) and planar.output == (1, 2, 3, 4)


def test_a_stage_value_of_another_length_is_refused():
    payload = wire.encode_stage("4", 17, 3, 1.0, 2.0)
    for size in (1, 3):
        with pytest.raises(wire.WireError) as info:
            wire.decode_stage(payload, "4", size)
        assert info.value.reason in ("bad length", "wrong sender")


def test_stage_message_is_the_documented_record():
    payload = wire.encode_stage("a7", 1, 2, 0.5, -0.0)
    assert len(payload) == 26 + 2
    assert struct.unpack("<BBqdd", payload[:26]) == (wire.VERSION, 2, 1, 0.5, -0.0)
    assert payload[26:] == b"a7"


BAD_STAGE = [
    (b"", "bad length"),
    (b"\xc1garbage", "bad length"),
    (stage_record()[:26], "bad length"),              # no sender id
    (stage_record()[:25], "bad length"),              # cut inside the record
    (msgpack.packb({"ver": 1, "id": "1", "step": 0, "stage": 0, "x": 0.0, "v": 0.0}),
     "bad version"),                                  # a version-1 peer's map
    (stage_record(ver=1), "bad version"),
    (stage_record(ver=2), "bad version"),
    (stage_record(ver=0), "bad version"),
    (stage_record(sender=b"2"), "wrong sender"),
    (stage_record(sender=b"11"), "wrong sender"),
    (stage_record(sender=b"1\x00"), "wrong sender"),
    (stage_record(stage=4), "bad tag"),
    (stage_record(stage=255), "bad tag"),
    (stage_record(step=-1), "bad tag"),
    (stage_record(x=math.nan), "non-finite value"),
    (stage_record(v=math.inf), "non-finite value"),
    (stage_record(x=-math.inf), "non-finite value"),
]


@pytest.mark.parametrize(("payload", "reason"), BAD_STAGE)
def test_malformed_stage_messages_raise_wire_error_with_a_fixed_reason(payload, reason):
    with pytest.raises(wire.WireError) as info:
        wire.decode_stage(payload, "1", 2)
    assert info.value.reason == reason and reason in wire.WIRE_REASONS


def test_the_hot_path_decodes_exactly_what_the_full_checks_accept():
    """decode_stage takes a shortcut for a well-formed record; on any other it runs every
    check in turn. Both ways, the same value or the same reason, for mutated records."""
    rng = random.Random(5)
    good = [stage_record(), stage_record(sender=b"12"), stage_record(step=2**62, stage=3),
            stage_record(x=-0.0, v=1e308)]
    for _ in range(3000):
        payload = bytearray(rng.choice(good + [p for p, _ in BAD_STAGE]))
        for _ in range(rng.randrange(3)):
            if payload and rng.random() < 0.7:
                payload[rng.randrange(len(payload))] = rng.randrange(256)
            else:
                payload += bytes([rng.randrange(256)])
        for sender in ("1", "12", ""):
            got = []
            for decode in (wire.decode_stage, wire._checked_stage):
                try:
                    got.append(decode(bytes(payload), sender, 2))
                except wire.WireError as exc:
                    got.append(exc.reason)
            assert got[0] == got[1]
            assert not isinstance(got[0], tuple) or type(got[0]) is StageValue


def test_query_parameters_are_bounded():
    class Params(dict):
        pass
    assert wire.window_request(Params({"from": "8", "count": "4"})) == (8, 4)
    assert wire.window_request(Params({"from": "8", "count": "100000"})) == (8,
                                                                             wire.MAX_PER_QUERY)
    assert wire.window_request(Params({"from": "-1", "count": "4"})) == (0, 0)
    assert wire.window_request(Params({"from": "9" * 400, "count": "4"})) == (0, 0)
    many = ",".join(map(str, range(1000)))
    assert wire.history_request(Params({"batches": many})) == list(range(wire.MAX_PER_QUERY))
    assert wire.history_request(Params({"batches": "1,x,,3"})) == [1, 3]


COLUMNS = ("t", "x", "z", "zeta", "n_zeta", "u", "theta_hat_0", "theta_hat_1")


def test_telemetry_round_trip():
    cols = {name: array("d", [k + 0.5, k + 1.5]) for k, name in enumerate(COLUMNS)}
    batch = TelemetryBatch("7", 200, 2, True, 5, cols)
    got = wire.decode_telemetry(wire.encode_telemetry(batch))
    assert got == batch and list(got.columns) == list(COLUMNS)


def test_truncated_telemetry_is_refused():
    cols = {name: array("d", [1.0]) for name in COLUMNS}
    raw = msgpack.unpackb(wire.encode_telemetry(TelemetryBatch("1", 0, 1, False, 0, cols)))
    raw["columns"][1][1] = raw["columns"][1][1][:4]
    with pytest.raises(wire.WireError):
        wire.decode_telemetry(msgpack.packb(raw))


@pytest.mark.parametrize("columns", [[], [["x", b""]], [["t", b"\0" * 8], ["t", b"\0" * 8]],
                                     [[1, b"\0" * 8]], [["t", b"\0" * 8]] * 2000, "t"])
def test_telemetry_columns_are_bounded_and_named_once(columns):
    raw = {"ver": wire.VERSION, "id": "1", "first": 0, "count": 1, "final": False,
           "dropped": 0, "columns": columns}
    with pytest.raises(wire.WireError):
        wire.decode_telemetry(msgpack.packb(raw))


def test_keys_carry_the_run_id():
    assert wire.stage_key("r1", "3") == "agentd/r1/agent/3/stage"
    assert wire.telemetry_wildcard("r1") == "agentd/r1/agent/*/telemetry"
    assert wire.alive_key("r1", "3") != wire.alive_key("r2", "3")
