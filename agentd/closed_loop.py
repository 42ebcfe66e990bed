"""One agent's closed loop (plant + controller) and its RK4 stage machine.

Both the centralised reference solver and the distributed agent process drive an
`AgentIntegrator`: read `stage_output()` (the measured x_i, v_i at the current stage input),
exchange it with the neighbours, then `advance(...)` with the neighbours' stage outputs.
Same functions, same order of floating-point operations, hence identical results.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from agentd import rk4
from agentd.control import Controller, Signals
from agentd.plant import SimulatedPlant
from agentd.topology import AgentSpec
from agentd.vec import weighted_disagreement

# Which RK4 stages exchange neighbour values, per coupling mode. "exact": every stage (the
# coupled ODE integrated exactly as one system); "hold": stage 0 only, neighbours' values held
# constant within the step (zero-order hold, a digital controller sampling once per period).
EXCHANGES = {"exact": (True, True, True, True), "hold": (True, False, False, False)}


class NonFiniteState(ArithmeticError):
    pass


class AgentDynamics:
    """Augmented state [plant state (x or x, v), w, theta_hat, zeta] of section 4."""

    def __init__(self, plant: SimulatedPlant, controller: Controller,
                 in_weights: Sequence[float]) -> None:
        self.plant, self.controller = plant, controller
        self.weights = tuple(in_weights)
        self.split = plant.state_size

    def derivative(self, y: Sequence[float], nbr_x: Sequence[float],
                   nbr_v: Sequence[float]) -> tuple[list[float], Signals]:
        plant_state, ctrl_state = y[:self.split], y[self.split:]
        measured = self.plant.measure(plant_state)
        xi = weighted_disagreement(measured[0], self.weights, nbr_x)
        xi_v = (weighted_disagreement(measured[1], self.weights, nbr_v)
                if self.split == 2 else 0.0)
        d_ctrl, signals = self.controller.evaluate(ctrl_state, measured, xi, xi_v)
        d_plant = self.plant.derivative(plant_state, signals.u)
        return d_plant + d_ctrl, signals


class AgentIntegrator:
    """Fixed-step RK4 over one agent's augmented state, one stage at a time."""

    def __init__(self, dynamics: AgentDynamics, y0: Sequence[float], dt: float) -> None:
        self.dynamics, self.dt = dynamics, dt
        self.y = list(y0)
        self.step = 0
        self.stage = 0
        self._k: list[list[float]] = []
        self._input = list(self.y)

    def stage_output(self) -> tuple[float, float]:
        """(x, v) at the current stage input; v is 0.0 for first-order agents."""
        measured = self.dynamics.plant.measure(self._input[:self.dynamics.split])
        return measured[0], (measured[1] if len(measured) > 1 else 0.0)

    def advance(self, nbr_x: Sequence[float], nbr_v: Sequence[float],
                integrate: bool = True) -> Signals:
        """Evaluate the current stage with the neighbours' stage outputs and move on.

        With integrate=False only the signals at the current state are computed (used for
        the last sample at t_end); the state does not change.
        """
        k, signals = self.dynamics.derivative(self._input, nbr_x, nbr_v)
        if not integrate:
            return signals
        self._k.append(k)
        self.stage += 1
        if self.stage == rk4.STAGES:
            self.y = rk4.combine(self.y, self._k, self.dt)
            if not all(math.isfinite(c) for c in self.y):
                raise NonFiniteState(f"state became non-finite at step {self.step + 1}")
            self._k, self.stage = [], 0
            self.step += 1
        self._input = rk4.stage_input(self.y, self._k[-1] if self._k else None, self.stage,
                                      self.dt)
        return signals


def build_integrator(spec: AgentSpec, in_weights: Sequence[float], dt: float) -> AgentIntegrator:
    """The integrator for one agent of a topology, as every runner builds it."""
    plant, controller = SimulatedPlant(spec.plant), Controller(spec.controller)
    y0 = [spec.x0, spec.v0][:plant.state_size] + controller.initial_state()
    return AgentIntegrator(AgentDynamics(plant, controller, in_weights), y0, dt)
