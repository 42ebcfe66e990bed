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
from agentd.core.rk4 import STAGES
from agentd.core.spec import AgentSpec
from agentd.core.trace import Tape, placeholders, unpacking
from agentd.core.vector import weighted_disagreement

LAW_ERRORS = (OverflowError, ZeroDivisionError, ValueError)
"""What a law or plant evaluated in floats raises instead of returning inf or nan."""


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

    def traced(self, state_size: int) -> tuple[Callable[..., tuple[list[float], Signals]],
                                               Callable[..., list[float]]]:
        """`derivative` as one straight-line function (agentd.core.trace): the same floats;
        and the same function returning the derivative alone (RK4 stages 1-3, which take
        no sample, need no Signals). The controller's and the plant's regressors are
        recorded inline, each as its own (agentd.core.expr), or called as opaque functions.
        Raises Untraceable if the laws do not trace."""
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
        recorded = AgentDynamics(           # the same classes: a subclass's own laws
            type(self.plant)(dataclasses.replace(
                p_params, phi=recording(p_params.phi, len(p_params.theta)))),
            type(self.controller)(dataclasses.replace(
                c_spec, phi=recording(c_spec.phi, c_spec.n_params))),
            self.weights)
        tape.lines += [unpacking(y, "y"), unpacking(nbr_x, "nbr_x")]
        if self.split == 2:
            tape.lines.append(unpacking(nbr_v, "nbr_v"))
        d, signals = recorded.derivative(y, nbr_x, nbr_v,
                                         cos=lambda k: tape.call(math.cos, k))
        # Signals(...) as tuple.__new__(Signals, (...)): the same tuple, without the
        # namedtuple's Python-level __new__ (half the cost of a Signals per stage).
        result = (f"{tape.listing(d)}, {tape.bind(tuple.__new__)}({tape.bind(Signals)}, "
                  f"({tape.listing(signals)[1:-1]},))")
        params = ["y", "nbr_x", "nbr_v"]
        return (tape.function("derivative", params, result),
                tape.function("derivative_k", params, tape.listing(d)))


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
        (self._derivative, self._derivative_k, self._combine,
         self._stage_inputs) = self._stage_functions(traced)
        self._finite = finite_check(len(self.y)) if traced else _all_finite
        self._measure, self._split = dynamics.plant.measure, dynamics.split

    def _stage_functions(self, traced: bool) -> tuple[Callable, Callable, Callable,
                                                      tuple[Callable, ...]]:
        """The derivative (with the signals, and alone), the RK4 combine and the stage
        inputs, traced into straight-line code for this state size (agentd.core.trace), or
        the shared functions themselves (if `traced` is False or they do not trace)."""
        dyn, dt, size = self.dynamics, self.dt, len(self.y)

        def derivative_k(y: Sequence[float], nbr_x: Sequence[float],
                         nbr_v: Sequence[float]) -> list[float]:
            return dyn.derivative(y, nbr_x, nbr_v)[0]
        plain = (dyn.derivative, derivative_k, functools.partial(rk4.combine, dt=dt),
                 tuple(functools.partial(rk4.stage_input, stage=s, dt=dt)
                       for s in range(rk4.STAGES)))
        if not traced:
            return plain
        try:
            derivative, derivative_k = dyn.traced(size)
            tape = Tape()
            y = placeholders(tape, "y", size)
            ks = [placeholders(tape, f"k{s}_", size) for s in range(rk4.STAGES)]
            tape.lines += [unpacking(y, "y"), *(unpacking(k, f"k[{s}]")
                                                for s, k in enumerate(ks))]
            combine = tape.function("combine", ["y", "k"],
                                    tape.listing(rk4.combine(y, ks, dt)))
            inputs = [plain[3][0]]
            for s in range(1, rk4.STAGES):
                tape = Tape()
                y, k = placeholders(tape, "y", size), placeholders(tape, "k", size)
                tape.lines += [unpacking(y, "y"), unpacking(k, "k")]
                inputs.append(tape.function(f"stage_input_{s}", ["y", "k"],
                                            tape.listing(rk4.stage_input(y, k, s, dt))))
        except (TypeError, ArithmeticError, ValueError, RecursionError):
            # Untraceable (a TypeError), or anything else the placeholders met that floats
            # would not (abs() of a placeholder, math.exp of one): the laws as written.
            return plain
        return derivative, derivative_k, combine, tuple(inputs)

    def stage_output(self) -> tuple[float, float]:
        """(x, v) at the current stage input; v is 0.0 for first-order agents."""
        try:
            measured = self._measure(self._input[:self._split])
        except LAW_ERRORS:
            raise NonFiniteState(self.step, self.step * self.dt) from None
        x, v = measured[0], (measured[1] if len(measured) > 1 else 0.0)
        if x - x != 0.0 or v - v != 0.0:          # inf or nan (cheaper than math.isfinite)
            raise NonFiniteState(self.step, self.step * self.dt)
        return x, v

    def advance(self, nbr_x: Sequence[float], nbr_v: Sequence[float],
                integrate: bool = True) -> Signals | None:
        """Evaluate the current stage with the neighbours' stage outputs and move on; the
        signals of stage 0 (the sample's), None at stages 1-3.

        With integrate=False only the signals at the current state are computed (used for
        the last sample at t_end); the state does not change.
        """
        stage = self.stage
        try:
            if stage and integrate:
                k, signals = self._derivative_k(self._input, nbr_x, nbr_v), None
            else:
                k, signals = self._derivative(self._input, nbr_x, nbr_v)
                if not integrate:
                    return signals
        except LAW_ERRORS:
            # math raises where float arithmetic gives inf or nan (exp(1e3), a domain
            # error): the same outcome, a state that is not a number any more.
            raise NonFiniteState(self.step, self.step * self.dt) from None
        ks = self._k
        ks.append(k)
        stage += 1
        if stage == STAGES:                   # y_{n+1} (RK4 combine), then stage 0 from it
            y = self.y = self._combine(self.y, ks)
            if not self._finite(y):
                raise NonFiniteState(self.step + 1, (self.step + 1) * self.dt)
            self._k, self.stage = [], 0
            self.step += 1
            self._input = self._stage_inputs[0](y, None)
        else:
            self.stage = stage
            self._input = self._stage_inputs[stage](self.y, k)
        return signals


    def snapshot(self) -> dict:
        return {"y": list(self.y), "step": self.step, "stage": self.stage,
                "k": [list(k) for k in self._k], "input": list(self._input)}

    def restore(self, snap: dict) -> None:
        self.y, self.step, self.stage = list(snap["y"]), snap["step"], snap["stage"]
        self._k = [list(k) for k in snap["k"]]
        self._input = list(snap["input"])


def _all_finite(y: Sequence[float]) -> bool:
    return all(map(math.isfinite, y))


def finite_check(size: int) -> Callable[[Sequence[float]], bool]:
    """_all_finite for a state of `size` floats, as straight-line code: c - c is 0.0 for
    every finite c and nan for inf or nan, so the sum is 0.0 exactly when all are finite."""
    tape = Tape()
    y = placeholders(tape, "y", size)
    tape.lines.append(unpacking(y, "y"))
    total = y[0] - y[0]
    for c in y[1:]:
        total = total + (c - c)
    return tape.function("finite", ["y"], f"{tape.operand(total)} == 0.0")


def build_integrator(spec: AgentSpec, in_weights: Sequence[float], dt: float,
                     traced: bool = True) -> AgentIntegrator:
    """The integrator for one agent of a topology, as every runner builds it (`traced`
    False: the laws as written, for tests and benchmarks; the same floats)."""
    plant, controller = SimulatedPlant(spec.plant), Controller(spec.controller)
    y0 = [spec.x0, spec.v0][:plant.state_size] + controller.initial_state()
    return AgentIntegrator(AgentDynamics(plant, controller, in_weights), y0, dt, traced)
