"""Which telemetry batches are consistent with the run, and a batch's content digest.

The observer records a batch only if it is one an agent of this run could have sent: the
sender named in the batch is the agent whose key it came on; it starts on a batch boundary
inside the run; it holds exactly the samples of that batch (batch k: steps k*size ..
min((k+1)*size, n_steps + 1) - 1; fewer in the last batch of an agent that failed, which
says why), exactly the agent's declared series, the `final` flag only in the run's last batch,
and the times t_n = n dt of its steps. A second batch for steps
already recorded must be the same batch (same digest): one that differs is a conflict, a
sign that somebody else published on the agent's key.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Sequence

from agentd.core.samples import TelemetryBatch, batch_count

# Why a batch was not recorded: a fixed set (the counters a sender can never extend).
REFUSALS = ("malformed", "wrong sender", "unknown agent", "not a batch boundary",
            "beyond the run", "wrong size", "wrong series", "wrong final flag",
            "wrong times")


def inconsistency(batch: TelemetryBatch, key_agent: str | None,
                  keys: Sequence[str] | None, n_steps: int, size: int, dt: float
                  ) -> str | None:
    """Why `batch` cannot be a batch of this run's agent `key_agent` (the agent whose key it
    arrived on; `keys` its sample columns, agentd.core.samples.column_keys; None: no such
    agent), or None if it can be."""
    if key_agent is None or batch.agent != key_agent:
        return "wrong sender"
    if keys is None:
        return "unknown agent"
    if batch.first % size:
        return "not a batch boundary"
    k = batch.first // size
    last = batch_count(n_steps, size) - 1
    if k > last:
        return "beyond the run"
    full = min(size, n_steps + 1 - batch.first)
    if batch.count != full and not (batch.failure is not None and batch.count < full):
        return "wrong size"          # a failed agent's last batch holds fewer samples
    if tuple(batch.columns) != tuple(keys):
        return "wrong series"
    if batch.final != (k == last and batch.failure is None):
        return "wrong final flag"
    times = batch.columns["t"]
    first = batch.first
    if any(t != (first + n) * dt for n, t in enumerate(times)):
        return "wrong times"
    return None


def digest(columns: Iterable[bytes]) -> bytes:
    """The digest of a batch's recorded values, column by column (`batch_digest`)."""
    h = hashlib.blake2b(digest_size=16)
    for raw in columns:
        h.update(len(raw).to_bytes(8, "little"))
        h.update(raw)
    return h.digest()


def facts_digest(facts: dict) -> str:
    """The digest of a run's facts (the recording's static `/run`), as JSON with sorted
    keys, in hex: written with the recording, checked when it is read."""
    return hashlib.blake2b(json.dumps(facts, sort_keys=True).encode(),
                           digest_size=16).hexdigest()


def batch_digest(batch: TelemetryBatch) -> bytes:
    """The digest of what the recording holds of `batch`: every series column in the
    agent's sample order (all but `t`), as float64 (the count of dropped messages is not
    part of it: a restarted agent's count differs while its samples are the same)."""
    return digest(col.tobytes() for name, col in batch.columns.items() if name != "t")


def prefix(batch: TelemetryBatch, count: int) -> TelemetryBatch:
    """The first `count` samples of `batch` (to compare a whole batch with the part of it
    a failed agent sent before)."""
    return TelemetryBatch(batch.agent, batch.first, count, False, batch.dropped,
                          {name: col[:count] for name, col in batch.columns.items()})
