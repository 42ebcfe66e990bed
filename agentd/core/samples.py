"""Per-step samples of one agent's recorded series, in columns, and the telemetry batches
they are cut into (what the wire carries and the recording holds).

Sample n is taken at t_n = n dt from the state y_n and the stage-0 evaluation of the law:
column `t`, then the plant's state, then the law's signals (agentd.core.model.sample_keys).
Batch k holds samples k*size .. min((k+1)*size, n_steps+1) - 1.
"""

from __future__ import annotations

from array import array
from collections.abc import Sequence
from dataclasses import dataclass

from agentd.core.model import Series
from agentd.core.trace import Tape


@dataclass
class TelemetryBatch:
    agent: str
    first: int                  # step index of the first sample
    count: int
    final: bool                 # the batch holding sample n_steps
    dropped: int                # stage messages this agent has dropped so far
    columns: dict[str, array]   # "t" and the agent's sample keys, each `count` values
    failure: str | None = None  # the agent's last batch before it failed: why (the
                                # samples up to the failure; count may be 0)


def batch_count(n_steps: int, size: int) -> int:
    """Batches per agent in a run of n_steps steps (n_steps + 1 samples)."""
    return -(-(n_steps + 1) // size)


def batch_index(first: int, size: int) -> int | None:
    """Index of the batch starting at sample `first`; None if no batch starts there."""
    return None if first % size else first // size


def column_keys(series: Sequence[Series]) -> tuple[str, ...]:
    """The columns of a sample of these series: "t", then each series' keys."""
    return ("t", *(k for s in series for k in s.keys()))


class SampleLog:
    """The samples of one agent: `split` plant-state entries of y, then the law's signals."""

    def __init__(self, split: int, series: Sequence[Series]) -> None:
        self.split = split
        self.keys = column_keys(series)
        self.columns: dict[str, array] = {k: array("d") for k in self.keys}
        # append() as straight-line code calling the columns' append methods in sample
        # order (the arrays are emptied and refilled in place, never replaced, so these
        # stay theirs).
        tape = Tape()
        names = [tape.bind(self.columns[k].append) for k in self.keys]
        n_signals = len(self.keys) - 1 - split
        tape.lines += [f"{names[0]}(t)",
                       *(f"{names[1 + k]}(y[{k}])" for k in range(split)),
                       *(f"{names[1 + split + k]}(signals[{k}])" for k in range(n_signals))]
        self._append = tape.function("append", ["t", "y", "signals"], "None")
        self._n_signals = n_signals

    def __len__(self) -> int:
        return len(self.columns["t"])

    def append(self, t: float, y: Sequence[float], signals: Sequence[float]) -> None:
        """One sample: t, the plant's state (the first entries of y), the law's signals."""
        if len(signals) != self._n_signals:
            raise ValueError(f"{len(signals)} signals, the law declares {self._n_signals}")
        self._append(t, y, signals)

    def extend(self, batch: TelemetryBatch) -> None:
        for name in self.keys:
            self.columns[name].extend(batch.columns[name])

    def cut(self, agent: str, first: int, final: bool, dropped: int,
            failure: str | None = None) -> TelemetryBatch:
        """The samples so far as one batch; the log is empty afterwards. With `failure`:
        the agent's last batch, up to the failure, marked with why it failed."""
        batch = TelemetryBatch(agent, first, len(self), final, dropped,
                               {k: array("d", v) for k, v in self.columns.items()}, failure)
        for col in self.columns.values():
            del col[:]
        return batch
