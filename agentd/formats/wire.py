"""Wire format (versioned) and key expressions of a run. See README "Wire format".

Stage values, the lockstep's hot path, are fixed-layout little-endian records (one
struct call each way); telemetry batches, a few per second, are msgpack maps.

All keys live under agentd/<run-id>/ so concurrent runs never see each other's traffic.
"""

from __future__ import annotations

import struct
import sys
from array import array
from collections.abc import Callable

import msgpack

from agentd.core.node import StageValue
from agentd.core.rk4 import STAGES
from agentd.core.samples import TelemetryBatch
from agentd.core.window import WindowMessage

VERSION = 3
MAX_COLUMNS = 1024            # columns of one telemetry batch (a sample's scalars)
MAX_OUTPUT = 64               # components of a stage value (a plant's output)
MAX_FAILURE = 500             # characters of a failed agent's reason in its last batch
# Why a message was refused: a fixed set (the counters a sender can never extend).
WIRE_REASONS = ("bad length", "not msgpack", "not a map", "bad version", "wrong sender",
                "bad field", "bad tag", "non-finite value", "bad telemetry")


class WireError(ValueError):
    """A message that is not a valid agentd message of this version; it is dropped.
    `reason` is one of WIRE_REASONS; the text may say more (for logs, never for counters)."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


# --- key expressions --------------------------------------------------------------------

def stage_key(run: str, agent: str) -> str:
    return f"agentd/{run}/agent/{agent}/stage"


def telemetry_key(run: str, agent: str) -> str:
    return f"agentd/{run}/agent/{agent}/telemetry"


def telemetry_wildcard(run: str) -> str:
    return f"agentd/{run}/agent/*/telemetry"


def telemetry_sender(run: str, key: str) -> str | None:
    """The agent whose telemetry key (or history reply key, .../history/<k>) `key` is."""
    prefix = f"agentd/{run}/agent/"
    if not key.startswith(prefix):
        return None
    parts = key[len(prefix):].split("/")
    if len(parts) == 2 and parts[1] == "telemetry":
        return parts[0]
    if len(parts) == 3 and parts[1] == "history" and parts[2].isdigit():
        return parts[0]
    return None


def history_key(run: str, agent: str) -> str:
    """Queryable of an agent's recent telemetry batches; batch k is replied on .../k."""
    return f"agentd/{run}/agent/{agent}/history"


def batch_key(run: str, agent: str, index: int) -> str:
    return f"{history_key(run, agent)}/{index}"


def window_key(run: str, agent: str) -> str:
    """Queryable of an agent's recent stage values; tag t is replied on .../t."""
    return f"agentd/{run}/agent/{agent}/window"


# --- query parameters (bounded: a query never asks for more than MAX_PER_QUERY items) -------
MAX_PER_QUERY = 64


def iteration_parameters(window: int, iteration: int) -> str:
    """A window-exchange recovery query: the sender's message of (window, iteration)."""
    return f"window={window};iteration={iteration}"


def iteration_request(parameters: object) -> tuple[int, int] | None:
    window, iteration = _int(parameters.get("window")), _int(parameters.get("iteration"))
    if window is None or iteration is None:
        return None
    return window, iteration


def window_parameters(first: int, count: int) -> str:
    return f"from={first};count={count}"


def window_request(parameters: object) -> tuple[int, int]:
    """(first tag, count) of a window query; count is clamped to MAX_PER_QUERY."""
    first, count = _int(parameters.get("from")), _int(parameters.get("count"))
    if first is None or count is None:
        return 0, 0
    return first, min(count, MAX_PER_QUERY)


def history_parameters(indices: list[int]) -> str:
    return "batches=" + ",".join(map(str, indices[:MAX_PER_QUERY]))


def history_request(parameters: object) -> list[int]:
    raw = parameters.get("batches") or ""
    out = []
    for part in raw.split(",")[:MAX_PER_QUERY]:
        value = _int(part)
        if value is not None:
            out.append(value)
    return out


def _int(text: object) -> int | None:
    if not isinstance(text, str) or not text.isdigit() or len(text) > 18:
        return None
    return int(text)


def alive_key(run: str, agent: str) -> str:
    """Liveliness token of an agent: declared once its subscriptions are in place."""
    return f"agentd/{run}/alive/agent/{agent}"


def start_key(run: str) -> str:
    """A realtime run's start time, put by the launcher once every agent is at its barrier:
    `{"t0": seconds since the epoch}`, when tick 0 is due."""
    return f"agentd/{run}/start"


def observer_alive_key(run: str) -> str:
    return f"agentd/{run}/alive/observer"


def done_key(run: str, agent: str) -> str:
    """Liveliness token: the agent has computed its last sample (it needs nothing more)."""
    return f"agentd/{run}/done/{agent}"


def done_wildcard(run: str) -> str:
    return f"agentd/{run}/done/*"


def recorded_key(run: str, agent: str) -> str:
    """Liveliness token of the observer: every sample of `agent` is in the recording."""
    return f"agentd/{run}/recorded/{agent}"


# --- stage messages ---------------------------------------------------------------------
# version u8, stage u8, step i64, then the plant's output as m f64 (10 + 8 m bytes,
# little-endian; m fixed by the topology), then the sender's id in UTF-8 (it must match the
# key the record arrived on).
_HEAD_RECORD = struct.Struct("<BBq")
_HEAD = _HEAD_RECORD.size
_new_tuple = tuple.__new__
_records: dict[int, struct.Struct] = {}


def stage_record(size: int) -> struct.Struct:
    """The fixed layout of a stage value with `size` output components."""
    record = _records.get(size)
    if record is None:
        if not 1 <= size <= MAX_OUTPUT:
            raise ValueError(f"a stage value has 1..{MAX_OUTPUT} output components")
        record = _records[size] = struct.Struct("<BBq" + "d" * size)
    return record


def encode_stage(agent: str, step: int, stage: int, *output: float) -> bytes:
    return stage_encoder(len(output))(agent, step, stage, *output)


def stage_encoder(size: int) -> Callable[..., bytes]:
    """encode_stage for records of `size` output components, bound once (the agent's hot
    path): encode(agent, step, stage, *output)."""
    pack = stage_record(size).pack
    if size == 1:
        def encode(agent: str, step: int, stage: int, x: float) -> bytes:
            return pack(VERSION, stage, step, x) + agent.encode()
    elif size == 2:
        def encode(agent: str, step: int, stage: int, x: float, v: float) -> bytes:
            return pack(VERSION, stage, step, x, v) + agent.encode()
    else:
        def encode(agent: str, step: int, stage: int, *output: float) -> bytes:
            return pack(VERSION, stage, step, *output) + agent.encode()
    return encode


def decode_stage(payload: bytes, expected_sender: str, size: int) -> StageValue:
    """The stage value (`size` output components) of a record from `expected_sender`;
    WireError if it is not one."""
    sender = expected_sender.encode()
    if size == 1:                   # the hot path, unrolled for the common sizes 1 and 2
        if len(payload) == 18 + len(sender) and sender and payload.endswith(sender):
            ver, stage, step, x = _unpack_1(payload)
            if ver == VERSION and step >= 0 and stage < STAGES and x - x == 0.0:
                return _new_tuple(StageValue, (step, stage, x))
    elif size == 2:
        if len(payload) == 26 + len(sender) and sender and payload.endswith(sender):
            ver, stage, step, x, v = _unpack_2(payload)
            if (ver == VERSION and step >= 0 and stage < STAGES and x - x == 0.0
                    and v - v == 0.0):
                return _new_tuple(StageValue, (step, stage, x, v))
    else:
        fast = _fast.get(size) or _fast_decoder(size)
        if sender and len(payload) == fast.size + len(sender) and payload.endswith(sender):
            value = fast(payload)
            if value is not None:
                return value
    return _checked_stage(payload, expected_sender, size)


_fast: dict[int, Callable[[bytes], StageValue | None]] = {}
_unpack_1, _unpack_2 = stage_record(1).unpack_from, stage_record(2).unpack_from


def _fast_decoder(size: int) -> Callable[[bytes], StageValue | None]:
    """The hot path's decoder of a well-formed record of `size` (> 2) components, None
    for any other."""
    unpack = stage_record(size).unpack_from

    def fast(payload: bytes) -> StageValue | None:
        fields = unpack(payload)
        if fields[0] != VERSION or fields[2] < 0 or fields[1] >= STAGES:
            return None
        for c in fields[3:]:
            if c - c != 0.0:              # inf or nan (cheaper than math.isfinite)
                return None
        return _new_tuple(StageValue, (fields[2], fields[1], *fields[3:]))
    fast.size = stage_record(size).size
    _fast[size] = fast
    return fast


def _checked_stage(payload: bytes, expected_sender: str, size: int) -> StageValue:
    """decode_stage with every check in turn: a record the hot path did not accept raises
    here with the first reason that applies."""
    record = stage_record(size)
    if len(payload) <= record.size:
        raise WireError("bad length")
    ver, stage, step = _HEAD_RECORD.unpack_from(payload)
    if ver != VERSION:
        raise WireError("bad version")
    if payload[record.size:] != expected_sender.encode():
        raise WireError("wrong sender")
    if step < 0 or stage >= STAGES:
        raise WireError("bad tag")
    output = record.unpack_from(payload)[3:]
    if any(c - c != 0.0 for c in output):
        raise WireError("non-finite value")
    return StageValue(step, stage, *output)


# --- window messages (exchange = "window", agentd.core.window) ----------------------------
# marker u8 (VERSION | 0x80: never a stage record's), 0 u8, agents u16, window i64,
# iteration i64, fixed i64, value bytes u32; then the streaks' firsts and lasts (i64 per
# agent each), the values (f64, little-endian), then the sender's id in UTF-8.
_WINDOW_HEAD = struct.Struct("<BBHqqqI")
WINDOW_MARK = VERSION | 0x80


def encode_window(agent: str, msg: WindowMessage) -> bytes:
    n, values = len(msg.firsts), msg.values
    if sys.byteorder != "little":            # the node's values are native f64
        floats = array("d")
        floats.frombytes(values)
        floats.byteswap()
        values = floats.tobytes()
    return b"".join((_WINDOW_HEAD.pack(WINDOW_MARK, 0, n, msg.window, msg.iteration, msg.fixed,
                                       len(values)),
                     struct.pack(f"<{2 * n}q", *msg.firsts, *msg.lasts), values,
                     agent.encode()))


def decode_window(payload: bytes, expected_sender: str, agents: int, size: int,
                  most_values: int) -> WindowMessage:
    """The window message of `expected_sender` in a run of `agents` agents whose outputs
    have `size` components, at most `most_values` of them; WireError if it is not one."""
    head = _WINDOW_HEAD.size
    if len(payload) < head:
        raise WireError("bad length")
    mark, _, n, window, iteration, fixed, count = _WINDOW_HEAD.unpack_from(payload)
    if mark != WINDOW_MARK:
        raise WireError("bad version")
    if n != agents or count % (8 * size) or count > 8 * size * most_values:
        raise WireError("bad field", "agents or values")
    body = head + 16 * n + count
    if len(payload) <= body:
        raise WireError("bad length")
    if payload[body:] != expected_sender.encode():
        raise WireError("wrong sender")
    streaks = struct.unpack_from(f"<{2 * n}q", payload, head)
    if window < 0 or iteration < 0 or fixed < 0 or min(streaks, default=0) < 0:
        raise WireError("bad tag")
    values = payload[head + 16 * n:body]
    floats = array("d")
    floats.frombytes(values)
    if sys.byteorder != "little":
        floats.byteswap()
        values = floats.tobytes()
    if sum(c - c for c in floats) != 0.0:      # an inf or nan among them
        raise WireError("non-finite value")
    return WindowMessage(window, iteration, fixed, values, streaks[:n], streaks[n:])


# --- telemetry batches ------------------------------------------------------------------

def _get(msg: dict, key: str, kind: type | tuple[type, ...]):
    value = msg.get(key)
    if isinstance(value, bool) or not isinstance(value, kind):
        kinds = kind if isinstance(kind, tuple) else (kind,)
        raise WireError("bad field", f"{key!r} missing or not "
                        f"{'/'.join(k.__name__ for k in kinds)}")
    return value


def _unpack(payload: bytes) -> dict:
    try:
        msg = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise WireError("not msgpack", type(exc).__name__) from None
    if not isinstance(msg, dict):
        raise WireError("not a map")
    if msg.get("ver") != VERSION:
        raise WireError("bad version")
    return msg


def _f64_bytes(values: array) -> bytes:
    if sys.byteorder == "big":
        values = array("d", values)
        values.byteswap()
    return values.tobytes()


def _f64_array(raw: bytes, count: int, name: str) -> array:
    if not isinstance(raw, bytes) or len(raw) != 8 * count:
        raise WireError("bad telemetry", f"column {name!r} must be {count} float64")
    out = array("d")
    out.frombytes(raw)
    if sys.byteorder == "big":
        out.byteswap()
    return out


def encode_telemetry(b: TelemetryBatch) -> bytes:
    msg = {"ver": VERSION, "id": b.agent, "first": b.first, "count": b.count,
           "final": b.final, "dropped": b.dropped,
           "columns": [[name, _f64_bytes(col)] for name, col in b.columns.items()]}
    if b.failure is not None:
        msg["failure"] = b.failure[:MAX_FAILURE]
    return msgpack.packb(msg, use_bin_type=True)


def decode_telemetry(payload: bytes) -> TelemetryBatch:
    """A telemetry batch; its columns are checked for shape here (names and lengths) and
    against the sender's declared series by the observer (agentd.core.telemetry_check)."""
    msg = _unpack(payload)
    agent = _get(msg, "id", str)
    first, count = _get(msg, "first", int), _get(msg, "count", int)
    dropped = _get(msg, "dropped", int)
    final = msg.get("final")
    failure = msg.get("failure")
    if failure is not None and (not isinstance(failure, str) or len(failure) > MAX_FAILURE
                                or final):
        raise WireError("bad telemetry", "failure")
    if not isinstance(final, bool) or first < 0 or count < (0 if failure else 1):
        raise WireError("bad telemetry", "header")
    raw = msg.get("columns")
    if not isinstance(raw, list) or not 1 <= len(raw) <= MAX_COLUMNS:
        raise WireError("bad telemetry", "columns")
    columns: dict[str, array] = {}
    for item in raw:
        if (not isinstance(item, list) or len(item) != 2 or not isinstance(item[0], str)
                or len(item[0]) > 100 or item[0] in columns):
            raise WireError("bad telemetry", "column name")
        columns[item[0]] = _f64_array(item[1], count, "column")
    if next(iter(columns)) != "t":
        raise WireError("bad telemetry", "columns")
    return TelemetryBatch(agent, first, count, final, dropped, columns, failure)
