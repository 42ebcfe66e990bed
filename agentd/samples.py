"""Per-step samples of one agent's signals, in columns (what telemetry carries and Rerun shows).

Sample n is taken at t_n = n dt from the state y_n and the stage-0 evaluation of the law.
"""

from __future__ import annotations

from array import array
from collections.abc import Sequence

from agentd.control import Signals

SCALAR_FIELDS = ("t", "x", "v", "z", "s", "zeta", "n_zeta", "u")


class SampleLog:
    def __init__(self, order: int, n_params: int) -> None:
        self.order, self.n_params = order, n_params
        self.columns: dict[str, array] = {f: array("d") for f in SCALAR_FIELDS}
        self.theta_hat = array("d")   # n_params entries per sample, row-major

    def __len__(self) -> int:
        return len(self.columns["t"])

    def append(self, t: float, y: Sequence[float], sig: Signals) -> None:
        split = self.order
        c = self.columns
        c["t"].append(t)
        c["x"].append(y[0])
        c["v"].append(y[1] if split == 2 else 0.0)
        c["z"].append(sig.z)
        c["s"].append(sig.s)
        c["zeta"].append(y[-1])
        c["n_zeta"].append(sig.n_zeta)
        c["u"].append(sig.u)
        self.theta_hat.extend(y[split + 1:-1])

    def clear(self) -> None:
        for col in self.columns.values():
            del col[:]
        del self.theta_hat[:]
