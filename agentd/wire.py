"""Wire format (msgpack, versioned) and key expressions of a run. See README "Wire format".

All keys live under agentd/<run-id>/ so concurrent runs never see each other's traffic.
"""

from __future__ import annotations

import math
import sys
from array import array
from dataclasses import dataclass
from typing import NamedTuple

import msgpack

VERSION = 1
FLOAT_COLUMNS = ("t", "x", "v", "z", "s", "zeta", "n_zeta", "u")


class WireError(ValueError):
    """A message that is not a valid agentd message of this version; it is dropped."""


# --- key expressions --------------------------------------------------------------------

def stage_key(run: str, agent: str) -> str:
    return f"agentd/{run}/agent/{agent}/stage"


def telemetry_key(run: str, agent: str) -> str:
    return f"agentd/{run}/agent/{agent}/telemetry"


def telemetry_wildcard(run: str) -> str:
    return f"agentd/{run}/agent/*/telemetry"


def history_key(run: str, agent: str) -> str:
    return f"agentd/{run}/agent/{agent}/history"


def alive_key(run: str, agent: str) -> str:
    """Liveliness token of an agent: declared once its subscriptions are in place."""
    return f"agentd/{run}/alive/agent/{agent}"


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

class StageValue(NamedTuple):
    step: int
    stage: int
    x: float
    v: float


def encode_stage(agent: str, step: int, stage: int, x: float, v: float) -> bytes:
    return msgpack.packb({"ver": VERSION, "id": agent, "step": step, "stage": stage,
                          "x": x, "v": v})


def _get(msg: dict, key: str, kind: type | tuple[type, ...]):
    value = msg.get(key)
    if isinstance(value, bool) or not isinstance(value, kind):
        kinds = kind if isinstance(kind, tuple) else (kind,)
        raise WireError(f"field {key!r} missing or not {'/'.join(k.__name__ for k in kinds)}")
    return value


def _unpack(payload: bytes) -> dict:
    try:
        msg = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise WireError(f"not msgpack: {type(exc).__name__}") from None
    if not isinstance(msg, dict):
        raise WireError("not a msgpack map")
    if msg.get("ver") != VERSION:
        raise WireError(f"unsupported version {msg.get('ver')!r}")
    return msg


def decode_stage(payload: bytes, expected_sender: str) -> StageValue:
    msg = _unpack(payload)
    if msg.get("id") != expected_sender:
        raise WireError(f"sender {msg.get('id')!r} does not match key of {expected_sender!r}")
    step, stage, x, v = msg.get("step"), msg.get("stage"), msg.get("x"), msg.get("v")
    # Fast path: exact types as encode_stage writes them (the hot path of every agent).
    if not (type(step) is int and type(stage) is int and type(x) is float
            and type(v) is float):
        step, stage = _get(msg, "step", int), _get(msg, "stage", int)
        x, v = float(_get(msg, "x", (float, int))), float(_get(msg, "v", (float, int)))
    if step < 0 or not 0 <= stage < 4:
        raise WireError(f"bad tag ({step}, {stage})")
    if not (math.isfinite(x) and math.isfinite(v)):
        raise WireError("non-finite stage value")
    return StageValue(step, stage, x, v)


# --- telemetry batches ------------------------------------------------------------------

def _f64_bytes(values: array) -> bytes:
    if sys.byteorder == "big":
        values = array("d", values)
        values.byteswap()
    return values.tobytes()


def _f64_array(raw: bytes, count: int, name: str) -> array:
    if not isinstance(raw, bytes) or len(raw) != 8 * count:
        raise WireError(f"column {name!r} must be {count} little-endian float64")
    out = array("d")
    out.frombytes(raw)
    if sys.byteorder == "big":
        out.byteswap()
    return out


@dataclass
class TelemetryBatch:
    agent: str
    first: int                  # step index of the first sample
    count: int
    n_params: int
    final: bool                 # the batch holding sample n_steps
    dropped: int                # malformed messages this agent has dropped so far
    columns: dict[str, array]   # FLOAT_COLUMNS, each `count` values
    theta_hat: array            # count * n_params values, row-major


def encode_telemetry(b: TelemetryBatch) -> bytes:
    msg = {"ver": VERSION, "id": b.agent, "first": b.first, "count": b.count,
           "n_params": b.n_params, "final": b.final, "dropped": b.dropped,
           "theta_hat": _f64_bytes(b.theta_hat)}
    for name in FLOAT_COLUMNS:
        msg[name] = _f64_bytes(b.columns[name])
    return msgpack.packb(msg, use_bin_type=True)


def decode_telemetry(payload: bytes) -> TelemetryBatch:
    msg = _unpack(payload)
    agent = _get(msg, "id", str)
    first, count = _get(msg, "first", int), _get(msg, "count", int)
    n_params, dropped = _get(msg, "n_params", int), _get(msg, "dropped", int)
    final = msg.get("final")
    if not isinstance(final, bool) or first < 0 or count < 1 or n_params < 0:
        raise WireError("bad telemetry header")
    columns = {name: _f64_array(msg.get(name), count, name) for name in FLOAT_COLUMNS}
    theta = _f64_array(msg.get("theta_hat"), count * n_params, "theta_hat")
    return TelemetryBatch(agent, first, count, n_params, final, dropped, columns, theta)
