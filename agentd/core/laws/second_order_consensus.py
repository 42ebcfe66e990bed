"""Second-order consensus (Ren and Beard), component-wise on double integrators:

    u_i = -sum_j a_ij [k_x (x_i - x_j) + k_v (v_i - v_j)]

With common gains large enough for the graph (k_v^2 / k_x above a bound set by the
Laplacian's eigenvalues), every agent converges to x(t) = omega^T x(0) + t omega^T v(0),
v(t) = omega^T v(0).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from agentd.core.model import Interface, Law, Param, Series
from agentd.core.vector import weighted_disagreement


class SecondOrderConsensus(Law):
    params = (
        Param("kx", positive=True, gain=True, default=1.0, doc="gain on position differences"),
        Param("kv", positive=True, gain=True, default=1.0, doc="gain on velocity differences"),
    )

    def __init__(self, interface: Interface, **values: Any) -> None:
        super().__init__(interface, **values)
        self.kx, self.kv = values["kx"], values["kv"]
        self.dim = interface.inputs
        self.signals = (Series("u", "u", "control input u_i", size=self.dim),)

    def problems(self) -> list[tuple[str, str]]:
        i = self.interface
        if i.order != 2 or len(i.outputs) != 2 * i.inputs:
            return [("law", f"second-order-consensus needs a plant of order 2 whose output "
                            f"is its positions and velocities; the plant has outputs "
                            f"{list(i.outputs)} and {i.inputs} inputs")]
        return []

    def derivative(self, t: Any, state: Sequence, own: Sequence, nbrs: Sequence[Sequence],
                   weights: Sequence[float], ops: Any) -> tuple[list, list, list]:
        kx, kv, d = self.kx, self.kv, self.dim
        u = [-(kx * weighted_disagreement(own[k], weights, [n[k] for n in nbrs])
               + kv * weighted_disagreement(own[d + k], weights, [n[d + k] for n in nbrs]))
             for k in range(d)]
        return [], u, u

    @classmethod
    def predicted(cls, laws: Sequence[Law], omega: Sequence[float],
                  outputs0: Sequence[Sequence[float]], t: float) -> list[float] | None:
        if len({(law.kx, law.kv) for law in laws}) != 1:
            return None          # theory here assumes common gains
        d = laws[0].dim
        xs = [sum(w * y0[k] for w, y0 in zip(omega, outputs0, strict=True)) for k in range(d)]
        vs = [sum(w * y0[d + k] for w, y0 in zip(omega, outputs0, strict=True))
              for k in range(d)]
        return [x + t * v for x, v in zip(xs, vs, strict=True)] + vs
