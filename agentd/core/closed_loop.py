"""One agent's closed loop (plant + controller) and its RK4 stage machine.

Both the centralised reference solver and the distributed agent process drive an
`AgentIntegrator`: read `stage_output()` (the measured x_i, v_i at the current stage input),
exchange it with the neighbours, then `advance(...)` with the neighbours' stage outputs.
Same functions, same order of floating-point operations, hence identical results.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Sequence

from agentd.core import rk4
from agentd.core.control import Controller, Signals
from agentd.core.plant import SimulatedPlant
from agentd.core.spec import AgentSpec
from agentd.core.trace import Tape, Untraceable, placeholders, unpacking
from agentd.core.vector import weighted_disagreement


class NonFiniteState(ArithmeticError):
    """The agent's state (or stage output) became inf or nan at `step`."""

    def __init__(self, step: int, t: float) -> None:
        super().__init__(f"state became non-finite at step {step} (t = {t:.6g} s)")
        self.step, self.t = step, t
        self.agent: str | None = None     # set by the node that raised it


class AgentDynamics:
    """Augmented state [plant state (x or x, v), w, theta_hat, zeta] of section 4."""

    def __init__(self, plant: SimulatedPlant, controller: Controller,
                 in_weights: Sequence[float]) -> None:
        self.plant, self.controller = plant, controller
        self.weights = tuple(in_weights)
        self.split = plant.state_size

    def derivative(self, y: Sequence[float], nbr_x: Sequence[float],
                   nbr_v: Sequence[float], cos: Callable = math.cos
                   ) -> tuple[list[float], Signals]:
        plant_state, ctrl_state = y[:self.split], y[self.split:]
        measured = self.plant.measure(plant_state)
        xi = weighted_disagreement(measured[0], self.weights, nbr_x)
        xi_v = (weighted_disagreement(measured[1], self.weights, nbr_v)
                if self.split == 2 else 0.0)
        d_ctrl, signals = self.controller.evaluate(ctrl_state, measured, xi, xi_v, cos)
        d_plant = self.plant.derivative(plant_state, signals.u)
        return d_plant + d_ctrl, signals

    def traced(self, state_size: int) -> Callable[..., tuple[list[float], Signals]]:
        """`derivative` as one straight-line function (agentd.core.trace): the same floats.
        The controller's and the plant's regressors are recorded inline, each as its own
        (agentd.core.expr), or called as opaque functions. Raises Untraceable if the laws
        do not trace."""
        tape = Tape()
        y = placeholders(tape, "y", state_size)
        nbr_x = placeholders(tape, "nx", len(self.weights))
        nbr_v = placeholders(tape, "nv", len(self.weights))
        c_spec, p_params = self.controller.spec, self.plant.params

        def recording(phi: Callable, size: int) -> Callable:
            record = getattr(phi, "record", None)     # a regressor of agentd.core.expr
            if record is not None:
                return lambda vals: record(vals, tape.call)
            return lambda vals: tape.call_vector(phi, vals, size)
        recorded = AgentDynamics(
            SimulatedPlant(dataclasses.replace(
                p_params, phi=recording(p_params.phi, len(p_params.theta)))),
            Controller(dataclasses.replace(
                c_spec, phi=recording(c_spec.phi, c_spec.n_params))),
            self.weights)
        tape.lines += [unpacking(y, "y"), unpacking(nbr_x, "nbr_x")]
        if self.split == 2:
            tape.lines.append(unpacking(nbr_v, "nbr_v"))
        d, signals = recorded.derivative(y, nbr_x, nbr_v,
                                         cos=lambda k: tape.call(math.cos, k))
        result = f"{tape.listing(d)}, {tape.bind(Signals)}({tape.listing(signals)[1:-1]})"
        return tape.function("derivative", ["y", "nbr_x", "nbr_v"], result)


class AgentIntegrator:
    """Fixed-step RK4 over one agent's augmented state, one stage at a time."""

    def __init__(self, dynamics: AgentDynamics, y0: Sequence[float], dt: float,
                 traced: bool = True) -> None:
        self.dynamics, self.dt = dynamics, dt
        self.y = list(y0)
        self.step = 0
        self.stage = 0
        self._k: list[list[float]] = []
        self._input = list(self.y)
        self._derivative, self._combine, self._stage_inputs = self._stage_functions(traced)

    def _stage_functions(self, traced: bool) -> tuple[Callable, Callable, tuple[Callable, ...]]:
        """The derivative and the RK4 stage functions, traced into straight-line code for
        this state size (agentd.core.trace), or the shared functions themselves (if
        `traced` is False or they do not trace)."""
        dyn, dt, size = self.dynamics, self.dt, len(self.y)
        plain = (dyn.derivative, functools.partial(rk4.combine, dt=dt),
                 tuple(functools.partial(rk4.stage_input, stage=s, dt=dt)
                       for s in range(rk4.STAGES)))
        if not traced:
            return plain
        try:
            derivative = dyn.traced(size)
            tape = Tape()
            y = placeholders(tape, "y", size)
            ks = [placeholders(tape, f"k{s}_", size) for s in range(rk4.STAGES)]
            tape.lines += [unpacking(y, "y"), *(unpacking(k, f"k[{s}]")
                                                for s, k in enumerate(ks))]
            combine = tape.function("combine", ["y", "k"],
                                    tape.listing(rk4.combine(y, ks, dt)))
            inputs = [plain[2][0]]
            for s in range(1, rk4.STAGES):
                tape = Tape()
                y, k = placeholders(tape, "y", size), placeholders(tape, "k", size)
                tape.lines += [unpacking(y, "y"), unpacking(k, "k")]
                inputs.append(tape.function(f"stage_input_{s}", ["y", "k"],
                                            tape.listing(rk4.stage_input(y, k, s, dt))))
        except (Untraceable, RecursionError):
            return plain
        return derivative, combine, tuple(inputs)

    def stage_output(self) -> tuple[float, float]:
        """(x, v) at the current stage input; v is 0.0 for first-order agents."""
        measured = self.dynamics.plant.measure(self._input[:self.dynamics.split])
        x, v = measured[0], (measured[1] if len(measured) > 1 else 0.0)
        if x - x != 0.0 or v - v != 0.0:          # inf or nan (cheaper than math.isfinite)
            raise NonFiniteState(self.step, self.step * self.dt)
        return x, v

    def advance(self, nbr_x: Sequence[float], nbr_v: Sequence[float],
                integrate: bool = True) -> Signals:
        """Evaluate the current stage with the neighbours' stage outputs and move on.

        With integrate=False only the signals at the current state are computed (used for
        the last sample at t_end); the state does not change.
        """
        k, signals = self._derivative(self._input, nbr_x, nbr_v)
        if not integrate:
            return signals
        self._k.append(k)
        self.stage += 1
        if self.stage == rk4.STAGES:
            self.y = self._combine(self.y, self._k)
            if not all(math.isfinite(c) for c in self.y):
                raise NonFiniteState(self.step + 1, (self.step + 1) * self.dt)
            self._k, self.stage = [], 0
            self.step += 1
        self._input = self._stage_inputs[self.stage](self.y, self._k[-1] if self._k else None)
        return signals


    def snapshot(self) -> dict:
        return {"y": list(self.y), "step": self.step, "stage": self.stage,
                "k": [list(k) for k in self._k], "input": list(self._input)}

    def restore(self, snap: dict) -> None:
        self.y, self.step, self.stage = list(snap["y"]), snap["step"], snap["stage"]
        self._k = [list(k) for k in snap["k"]]
        self._input = list(snap["input"])


def build_integrator(spec: AgentSpec, in_weights: Sequence[float], dt: float,
                     traced: bool = True) -> AgentIntegrator:
    """The integrator for one agent of a topology, as every runner builds it (`traced`
    False: the laws as written, for tests and benchmarks; the same floats)."""
    plant, controller = SimulatedPlant(spec.plant), Controller(spec.controller)
    y0 = [spec.x0, spec.v0][:plant.state_size] + controller.initial_state()
    return AgentIntegrator(AgentDynamics(plant, controller, in_weights), y0, dt, traced)
