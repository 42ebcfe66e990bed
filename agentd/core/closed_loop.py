"""One agent's closed loop (plant + law, agentd.core.model) and its RK4 stage machine.

Both the centralised reference solver and the distributed agent process drive an
`AgentIntegrator`: read `stage_output()` (the plant's output at the current stage input),
exchange it with the neighbours, then `advance(...)` with the neighbours' stage values.
Same functions, same order of floating-point operations, hence identical results.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from typing import Any

from agentd.core import rk4
from agentd.core.model import MATH, Law, Plant
from agentd.core.rk4 import STAGE_OFFSETS, STAGES
from agentd.core.spec import AgentSpec
from agentd.core.trace import Sym, Tape, TraceOps, placeholders, unpacking

LAW_ERRORS = (OverflowError, ZeroDivisionError, ValueError)
"""What a law or plant evaluated in floats raises instead of returning inf or nan."""


class NonFiniteState(ArithmeticError):
    """The agent's state (or stage output) became inf or nan at `step`."""

    def __init__(self, step: int, t: float, what: str = "state became non-finite") -> None:
        super().__init__(f"{what} at step {step} (t = {t:.6g} s)")
        self.step, self.t, self.what = step, t, what
        self.agent: str | None = None     # set by the node that raised it


class LawFailed(NonFiniteState):
    """A law or plant (a plug-in) raised something other than a float domain error: the
    run stops as for a non-finite state, naming the exception."""

    def __init__(self, step: int, t: float, exc: BaseException) -> None:
        text = str(exc).splitlines()[0][:200] if str(exc) else ""
        super().__init__(step, t, f"the law or plant raised {type(exc).__name__}"
                                  + (f": {text}" if text else ""))


class AgentDynamics:
    """One agent's closed loop: augmented state [plant state, law state], the plant's
    output fed to its law with the in-neighbours' outputs, the law's u fed to the plant."""

    def __init__(self, plant: Plant, law: Law, in_weights: Sequence[float]) -> None:
        self.plant, self.law = plant, law
        self.weights = tuple(in_weights)
        self.split = plant.state_size
        self.output_size = len(plant.outputs)

    def derivative(self, t: float, y: Sequence[float], nbrs: Sequence[Sequence[float]],
                   ops: Any = MATH) -> tuple[list[float], list[float]]:
        """d/dt y and the law's signals, from the in-neighbours' outputs `nbrs`."""
        plant_state, law_state = y[:self.split], y[self.split:]
        own = self.plant.output(plant_state)
        d_law, u, signals = self.law.derivative(t, law_state, own, nbrs, self.weights, ops)
        d_plant = self.plant.derivative(t, plant_state, u, ops)
        return [*d_plant, *d_law], signals

    def traced(self, state_size: int) -> tuple[Callable[..., tuple[list[float], list]],
                                               Callable[..., list[float]]]:
        """`derivative` as one straight-line function of (t, y, values), `values` the
        in-neighbours' stage values (step, stage, *output) as received: the same floats;
        and the same function returning the derivative alone (RK4 stages 1-3, which take
        no sample, need no signals). Regressors of agentd.core.expr are recorded inline,
        other ones called as opaque functions. Raises Untraceable if the laws do not
        trace."""
        tape = Tape()
        y = placeholders(tape, "y", state_size)
        t = Sym("t", tape)
        m = self.output_size
        nbrs = [placeholders(tape, f"n{j}_", m) for j in range(len(self.weights))]
        tape.lines.append(unpacking(y, "y"))
        if nbrs:
            tape.lines.append(", ".join(f"(_, _, {', '.join(s.name for s in n)},)"
                                        for n in nbrs) + ", = values")
        d, signals = self.derivative(t, y, nbrs, TraceOps(tape))
        result = f"{tape.listing(d)}, {tape.listing(signals)}"
        params = ["t", "y", "values"]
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
        self._output, self._split = dynamics.plant.output, dynamics.split
        self._whole_state = type(dynamics.plant).output is Plant.output   # output = state
        self._offsets = tuple(c * dt for c in STAGE_OFFSETS)
        self._times = self._stage_times()         # t of each stage of the current step

    def _stage_functions(self, traced: bool) -> tuple[Callable, Callable, Callable,
                                                      tuple[Callable, ...]]:
        """The derivative (with the signals, and alone), the RK4 combine and the stage
        inputs, traced into straight-line code for this state size (agentd.core.trace), or
        the shared functions themselves (if `traced` is False or they do not trace)."""
        dyn, dt, size = self.dynamics, self.dt, len(self.y)

        def derivative(t: float, y: Sequence[float], values: Sequence[Sequence[float]]
                       ) -> tuple[list[float], list[float]]:
            return dyn.derivative(t, y, [value[2:] for value in values])

        def derivative_k(t: float, y: Sequence[float], values: Sequence[Sequence[float]]
                         ) -> list[float]:
            return derivative(t, y, values)[0]
        plain = (derivative, derivative_k, functools.partial(rk4.combine, dt=dt),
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

    def _stage_times(self) -> tuple[float, ...]:
        """t_n + c_s dt of the four stages of the current step n (the time a law and a
        plant are evaluated at)."""
        t = self.step * self.dt
        return tuple(t + h for h in self._offsets)

    def stage_output(self) -> tuple[float, ...]:
        """The plant's output at the current stage input."""
        try:
            out = (tuple(self._input[:self._split]) if self._whole_state
                   else tuple(self._output(self._input[:self._split])))
        except LAW_ERRORS:
            raise NonFiniteState(self.step, self.step * self.dt) from None
        except Exception as exc:   # a plug-in's output() may raise anything
            raise LawFailed(self.step, self.step * self.dt, exc) from None
        for c in out:
            if c - c != 0.0:                  # inf or nan (cheaper than math.isfinite)
                raise NonFiniteState(self.step, self.step * self.dt)
        return out

    def advance(self, values: Sequence[Sequence[float]], integrate: bool = True
                ) -> list[float] | None:
        """Evaluate the current stage with the in-neighbours' stage values (step, stage,
        *output) and move on; the law's signals at stage 0 (the sample's), None at 1-3.

        With integrate=False only the signals at the current state are computed (used for
        the last sample at t_end); the state does not change.
        """
        stage = self.stage
        t = self._times[stage]
        try:
            if stage and integrate:
                k, signals = self._derivative_k(t, self._input, values), None
            else:
                k, signals = self._derivative(t, self._input, values)
                if not integrate:
                    return signals
        except LAW_ERRORS:
            # math raises where float arithmetic gives inf or nan (exp(1e3), a domain
            # error): the same outcome, a state that is not a number any more.
            raise NonFiniteState(self.step, self.step * self.dt) from None
        except Exception as exc:   # a plug-in may raise anything: the run stops, named
            raise LawFailed(self.step, self.step * self.dt, exc) from None
        ks = self._k
        ks.append(k)
        stage += 1
        if stage == STAGES:                   # y_{n+1} (RK4 combine), then stage 0 from it
            y = self.y = self._combine(self.y, ks)
            if not self._finite(y):
                raise NonFiniteState(self.step + 1, (self.step + 1) * self.dt)
            self._k, self.stage = [], 0
            self.step += 1
            self._times = self._stage_times()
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
    y0 = [*spec.state0, *spec.law.initial_state()]
    return AgentIntegrator(AgentDynamics(spec.plant, spec.law, in_weights), y0, dt, traced)
