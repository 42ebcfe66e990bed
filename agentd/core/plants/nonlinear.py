"""The paper's agents, eqs. (5) and (6): the plant alone holds the hidden b_i and theta_i.

    x' = b u + theta^T phi(x)                  (5)
    x' = v,  v' = b u + theta^T phi(x, v)      (6)

The regressor phi_i is known structure (public: psillakis may use it); b_i (nonzero, either
sign: the unknown control direction) and theta_i are hidden from every law.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from agentd.core.model import Param, Plant, Series
from agentd.core.vector import dot


def plant_derivative(order: int, b: float, theta: Sequence[float], phi: Sequence[float],
                     state: Sequence[float], u: float) -> list[float]:
    """Right-hand side of (5) or (6); floats or numpy arrays over many agents."""
    drift = b * u + dot(theta, phi)
    if order == 1:
        return [drift]
    return [state[1], drift]


class NonlinearPlant(Plant):
    params = (
        Param("order", "int", low=1, high=2, doc="1: eq. (5), 2: eq. (6)"),
        Param("b", nonzero=True, doc="high-frequency gain b_i (hidden; Assumption 1: != 0)"),
        Param("theta", "floats", doc="unknown parameters theta_i in R^l_i (hidden)"),
        Param("phi", "exprs", public=True,
              doc="known regressor phi_i(x) or phi_i(x, v), l_i expressions"),
    )

    def __init__(self, **values: Any) -> None:
        super().__init__(**values)
        self.order = values["order"]
        self.b, self.theta = values["b"], tuple(values["theta"])
        self.phi = values["phi:compiled"]
        self.states = (Series("x", "x", "positions x_i"),) + (
            (Series("v", "v", "velocities v_i"),) if self.order == 2 else ())
        self.outputs = ("x", "v")[:self.order]
        self.inputs = 1

    def problems(self) -> list[tuple[str, str]]:
        if len(self.theta) != len(self.values["phi"]):
            return [("theta", f"has {len(self.theta)} entries but phi has "
                              f"{len(self.values['phi'])} (theta_i and phi_i must both be "
                              "in R^l_i)")]
        return []

    def notes(self) -> dict[str, float]:
        """sign(b_i), the unknown control direction, beside N(zeta_i) in the figures."""
        return {"sign b": 1.0 if self.b > 0 else -1.0}

    def derivative(self, t: float, state: Sequence[float], u: Sequence[float],
                   ops: Any) -> list[float]:
        return plant_derivative(self.order, self.b, self.theta,
                                ops.regressor(self.phi, state), state, u[0])
