"""Simulated agent plants, eqs. (5) and (6). They alone hold the hidden parameters b_i, theta_i.

A plant exposes `measure` (what a sensor would report) and `derivative`; the controller only
ever sees the measurement, so a real robot can take the simulated plant's place.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

from agentd.core.vector import dot


@dataclass(frozen=True)
class PlantParams:
    """Hidden from the controller: high-frequency gain b (nonzero, either sign) and theta."""

    order: int
    b: float
    theta: tuple[float, ...]
    phi: Callable[[Sequence[float]], list[float]]


def plant_derivative(order: int, b: float, theta: Sequence[float], phi: Sequence[float],
                     state: Sequence[float], u: float) -> list[float]:
    """Right-hand side of (5) or (6); floats or numpy arrays over many agents."""
    drift = b * u + dot(theta, phi)
    if order == 1:
        return [drift]
    return [state[1], drift]


class SimulatedPlant:
    """x' = b u + theta^T phi(x)                  (5)
    x' = v,  v' = b u + theta^T phi(x, v)       (6)"""

    def __init__(self, params: PlantParams) -> None:
        self._p = params
        self.state_size = params.order

    @property
    def params(self) -> PlantParams:
        """The hidden parameters: for the closed-loop simulation (and its tracer) only."""
        return self._p

    def measure(self, state: Sequence[float]) -> Sequence[float]:
        """(x,) or (x, v): a perfect position/velocity sensor."""
        return state

    def derivative(self, state: Sequence[float], u: float) -> list[float]:
        p = self._p
        return plant_derivative(p.order, p.b, p.theta, p.phi(state), state, u)
