"""The textbook linear consensus protocol, component-wise:

    u_i = -c_i sum_j a_ij (y_i - y_j)

on a plant whose input has as many components as its output (integrators of order 1 in
`dim` dimensions). Over a strongly connected digraph x' = -C L x converges to
sum_i (omega_i / c_i) x_i(0) / sum_i (omega_i / c_i): omega^T x(0) with a common gain.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from agentd.core.model import Interface, Law, Param, Series
from agentd.core.vector import weighted_disagreement


class LinearConsensus(Law):
    params = (Param("c", positive=True, gain=True, default=1.0, doc="coupling gain c_i"),)

    def __init__(self, interface: Interface, **values: Any) -> None:
        super().__init__(interface, **values)
        self.c = values["c"]
        self.signals = (Series("u", "u", "inputs u_i", size=interface.inputs),)

    def problems(self) -> list[tuple[str, str]]:
        i = self.interface
        if len(i.outputs) != i.inputs:
            return [("law", f"linear-consensus needs as many inputs as outputs (an "
                            f"integrator of order 1); the plant has outputs "
                            f"{list(i.outputs)} and {i.inputs} inputs")]
        return []

    def derivative(self, t: Any, state: Sequence, own: Sequence, nbrs: Sequence[Sequence],
                   weights: Sequence[float], ops: Any) -> tuple[list, list, list]:
        c = self.c
        u = [-c * weighted_disagreement(own[k], weights, [n[k] for n in nbrs])
             for k in range(len(own))]
        return [], u, u

    @classmethod
    def predicted(cls, laws: Sequence[Law], omega: Sequence[float],
                  outputs0: Sequence[Sequence[float]], t: float) -> list[float] | None:
        weights = [w / law.c for w, law in zip(omega, laws, strict=True)]
        total = sum(weights)
        return [sum(w * y0[k] for w, y0 in zip(weights, outputs0, strict=True)) / total
                for k in range(len(outputs0[0]))]
