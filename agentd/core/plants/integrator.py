"""Integrators in `dim` dimensions: x' = u (order 1) or x' = v, v' = u (order 2), each
component on its own. The output is the whole state (positions, then velocities)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from agentd.core.model import Param, Plant, Series


class IntegratorPlant(Plant):
    params = (
        Param("order", "int", low=1, high=2, doc="1: x' = u, 2: x'' = u"),
        Param("dim", "int", default=1, low=1, high=64, doc="components of the position"),
    )

    def __init__(self, **values: Any) -> None:
        super().__init__(**values)
        self.order, self.dim = values["order"], values["dim"]
        d = self.dim
        self.states = (Series("x", "x", "positions x_i", size=d),) + (
            (Series("v", "v", "velocities v_i", size=d),) if self.order == 2 else ())
        names = [k for s in self.states for k in s.keys()]
        self.outputs = tuple(names)
        self.inputs = d

    def derivative(self, t: float, state: Sequence[float], u: Sequence[float],
                   ops: Any) -> list[float]:
        if self.order == 1:
            return list(u)
        return [*state[self.dim:], *u]
