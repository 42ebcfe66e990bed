"""Per-step samples of one agent's signals, in columns, and the telemetry batches they are cut
into (what the wire carries and the recording holds).

Sample n is taken at t_n = n dt from the state y_n and the stage-0 evaluation of the law.
Batch k holds samples k*size .. min((k+1)*size, n_steps+1) - 1.
"""

from __future__ import annotations

from array import array
from collections.abc import Sequence
from dataclasses import dataclass

from agentd.core.control import SIGNAL_NAMES, Signals

COLUMNS = ("t", *SIGNAL_NAMES)
"""Scalar columns of every sample (first-order agents carry v = 0 and s = z)."""
_APPEND_ORDER = ("t", "x", "v", "z", "s", "zeta", "n_zeta", "u")   # SampleLog.append's
assert sorted(_APPEND_ORDER) == sorted(COLUMNS)


@dataclass
class TelemetryBatch:
    agent: str
    first: int                  # step index of the first sample
    count: int
    n_params: int
    final: bool                 # the batch holding sample n_steps
    dropped: int                # stage messages this agent has dropped so far
    columns: dict[str, array]   # COLUMNS, each `count` values
    theta_hat: array            # count * n_params values, row-major
    failure: str | None = None  # the agent's last batch before it failed: why (the
                                # samples up to the failure; count may be 0)


def batch_count(n_steps: int, size: int) -> int:
    """Batches per agent in a run of n_steps steps (n_steps + 1 samples)."""
    return -(-(n_steps + 1) // size)


def batch_index(first: int, size: int) -> int | None:
    """Index of the batch starting at sample `first`; None if no batch starts there."""
    return None if first % size else first // size


class SampleLog:
    def __init__(self, order: int, n_params: int) -> None:
        self.order, self.n_params = order, n_params
        self.columns: dict[str, array] = {f: array("d") for f in COLUMNS}
        self.theta_hat = array("d")   # n_params entries per sample, row-major
        # The columns' append methods in append()'s order (the arrays are emptied and
        # refilled in place, never replaced, so these stay theirs).
        self._appends = tuple(self.columns[f].append for f in _APPEND_ORDER)

    def __len__(self) -> int:
        return len(self.columns["t"])

    def append(self, t: float, y: Sequence[float], sig: Signals) -> None:
        split = self.order
        at, ax, av, az, as_, azeta, an_zeta, au = self._appends
        at(t)
        ax(y[0])
        av(y[1] if split == 2 else 0.0)
        az(sig.z)
        as_(sig.s)
        azeta(y[-1])
        an_zeta(sig.n_zeta)
        au(sig.u)
        self.theta_hat.extend(y[split + 1:-1])

    def extend(self, batch: TelemetryBatch) -> None:
        for name in COLUMNS:
            self.columns[name].extend(batch.columns[name])
        self.theta_hat.extend(batch.theta_hat)

    def cut(self, agent: str, first: int, final: bool, dropped: int) -> TelemetryBatch:
        """The samples so far as one batch; the log is empty afterwards."""
        batch = TelemetryBatch(agent, first, len(self), self.n_params, final, dropped,
                               {k: array("d", v) for k, v in self.columns.items()},
                               array("d", self.theta_hat))
        for col in self.columns.values():
            del col[:]
        del self.theta_hat[:]
        return batch
