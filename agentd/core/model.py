"""The seam every agent plugs into: a Plant and a Law, each declared as data plus pure
update functions (python-control's `nlsys`, Drake's declared state and parameters).

A plant declares its parameters, its state, its *output* (what its own law and its
neighbours see: a vector of fixed length >= 1) and the length of its input u, and gives
`derivative(t, state, u, ops)` and `output(state)`. A law declares its parameters, its own
state, the signals worth recording, and gives `derivative(t, state, own, nbrs, weights,
ops)` from the agent's own output and its in-neighbours' outputs (weights a_ij from the
graph), returning its state derivative, the input u and the signals. Where theory gives one,
a law class also gives the predicted consensus point (`predicted`).

A law sees the plant through its `Interface` only (output names, input length, order,
dimension and the parameters the plant declares public, such as a known regressor): never
the plant's hidden parameters, so a real robot can take the simulated plant's place.

`ops` is the arithmetic namespace: `MATH` (floats), `NUMPY` (arrays over many agents) or the
tracer's (agentd.core.trace: straight-line code). A law written with `ops.cos`, `ops.exp`,
... and plain arithmetic runs under all three. No I/O here.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

REQUIRED = object()
"""The default of a parameter the topology must give."""

KINDS = ("float", "int", "str", "floats", "exprs", "bool")


@dataclass(frozen=True)
class Param:
    """One declared parameter of a plant or a law (validated by agentd.core.model.validate).

    kind: "float", "int", "str" (one of `choices` if given), "bool", "floats" (a number or
    a list of numbers) or "exprs" (a regressor: an expression string or a list of them, in
    the plant's output variables, checked by agentd.core.expr, never executed)."""

    name: str
    kind: str = "float"
    default: Any = REQUIRED
    doc: str = ""
    low: float | None = None           # inclusive bounds of a number
    high: float | None = None
    positive: bool = False             # > 0
    nonzero: bool = False
    choices: tuple[str, ...] = ()
    public: bool = False               # a plant's parameter its law may know (structure)
    from_plant: bool = False           # a law's parameter taken from the plant's public one
    gain: bool = False                 # may come from the topology's [defaults] table

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"parameter {self.name!r}: kind must be one of {KINDS}")


@dataclass(frozen=True)
class Series:
    """A recorded per-step signal of an agent: a scalar (size 1) or a vector."""

    name: str                 # export column (vectors: name_0 .. name_{size-1})
    entity: str               # Rerun entity prefix: entity/<agent id>[/<k>]
    label: str                # its panel's title, <= 20 characters ("PI errors z_i (9)")
    unit: str = ""
    size: int = 1

    def keys(self) -> list[str]:
        """Its column names in samples, on the wire and in exports."""
        return [self.name] if self.size == 1 else [f"{self.name}_{k}" for k in range(self.size)]

    def entities(self, agent: str) -> list[str]:
        if self.size == 1:
            return [f"{self.entity}/{agent}"]
        return [f"{self.entity}/{agent}/{k}" for k in range(self.size)]


@dataclass(frozen=True)
class Interface:
    """What a law may know of its plant: the output's component names, the input's length,
    the order and spatial dimension, and the plant's public parameters (values as given
    and, for regressors, compiled)."""

    outputs: tuple[str, ...]
    inputs: int
    order: int
    dim: int
    public: Mapping[str, Any] = field(default_factory=dict)
    output0: tuple[float, ...] = ()    # the agent's own output at t = 0 (it measures it)


class Plant:
    """Base of every plant. A subclass sets `params` and, in `__init__(**values)` (the
    validated parameters, plus `order`/`dim` if it declares them), `states`, `outputs`,
    `inputs`, `order` and `dim`; then gives `derivative` and, if its output is not its
    state, `output`. The initial state comes from the agent's x0 (and v0 for order 2),
    `dim` numbers each (`initial_state`)."""

    params: ClassVar[tuple[Param, ...]] = ()
    states: tuple[Series, ...]
    outputs: tuple[str, ...]
    inputs: int
    order: int = 1
    dim: int = 1

    def __init__(self, **values: Any) -> None:
        self.values = dict(values)

    @property
    def state_size(self) -> int:
        return sum(s.size for s in self.states)

    def problems(self) -> list[tuple[str, str]]:
        """(field, reason) for each inconsistency among the parameters."""
        return []

    def notes(self) -> dict[str, float]:
        """Values of the simulated plant worth showing beside the recorded signals (the
        paper's sign(b_i)): written into the recording for its figures, never given to
        a law."""
        return {}

    def interface(self, state0: Sequence[float]) -> Interface:
        """What a law may know of this plant, started at `state0`."""
        public = {p.name: self.values[p.name] for p in self.params if p.public}
        for p in self.params:
            if p.public and p.kind == "exprs":
                public[f"{p.name}:compiled"] = self.values[f"{p.name}:compiled"]
        return Interface(tuple(self.outputs), self.inputs, self.order, self.dim, public,
                         tuple(self.output(state0)))

    def initial_state(self, x0: Sequence[float], v0: Sequence[float]) -> list[float]:
        return [*x0, *v0] if self.order == 2 else list(x0)

    def output(self, state: Sequence[float]) -> Sequence[float]:
        """What a sensor reports (default: the whole state)."""
        return state

    def derivative(self, t: float, state: Sequence[float], u: Sequence[float],
                   ops: Any) -> list[float]:
        raise NotImplementedError


class Law:
    """Base of every law. A subclass sets `params` and, in `__init__(interface, **values)`,
    `states` (its own state, named) and `signals` (what is recorded each step besides the
    plant's state); then gives `initial_state`, `derivative` and, where theory gives one,
    the class method `predicted`. `problems()` names what of the interface it cannot act
    on (a law for scalar outputs on a planar plant)."""

    params: ClassVar[tuple[Param, ...]] = ()
    states: tuple[Series, ...] = ()
    signals: tuple[Series, ...] = ()

    def __init__(self, interface: Interface, **values: Any) -> None:
        self.interface, self.values = interface, dict(values)

    @property
    def state_size(self) -> int:
        return sum(s.size for s in self.states)

    def problems(self) -> list[tuple[str, str]]:
        """(field, reason) for each way this law cannot act on its plant's interface."""
        return []

    def initial_state(self) -> list[float]:
        return [0.0] * self.state_size

    def derivative(self, t: float, state: Sequence[float], own: Sequence[float],
                   nbrs: Sequence[Sequence[float]], weights: Sequence[float], ops: Any
                   ) -> tuple[list[float], list[float], list[float]]:
        """(d/dt own state, the plant's input u, the signals' values in declaration order)."""
        raise NotImplementedError

    @classmethod
    def predicted(cls, laws: Sequence[Law], omega: Sequence[float],
                  outputs0: Sequence[Sequence[float]], t: float) -> list[float] | None:
        """The output every agent's output converges to, at time t, from the laws of all
        agents (in topology order), omega (graph.omega) and the initial outputs; None if
        theory gives no point. Only called when every agent runs this law."""
        return None


# -- arithmetic namespaces -------------------------------------------------------------------

class _Ops:
    """Functions a law or plant may call through `ops` (the rest is plain arithmetic)."""

    FUNCTIONS = ("sin", "cos", "tan", "exp", "log", "sqrt", "tanh", "atan", "sinh", "cosh")
    pi, e = math.pi, math.e

    def __init__(self, namespace: Any, regressor: Callable) -> None:
        for name in self.FUNCTIONS:
            setattr(self, name, getattr(namespace, name))
        self.regressor = regressor


MATH = _Ops(math, lambda phi, values: phi(values))
"""Floats: the scalar runners' laws as written (math raises on a domain error: the closed
loop reports a non-finite state)."""


def numpy_ops() -> _Ops:
    """Arrays over many agents (agentd.core.vectorised, which evaluates the regressors
    itself, grouped by expression: `regressor` is not available here)."""
    import numpy as np

    def regressor(phi: Callable, values: Sequence[Any]) -> list:
        raise TypeError("the vectorised solver evaluates regressors itself")
    return _Ops(np, regressor)


# -- parameter validation ---------------------------------------------------------------------

def validate(params: Sequence[Param], given: Mapping[str, Any], defaults: Mapping[str, Any],
             check_expr: Callable[[str, Any], tuple[Any, str | None]]
             ) -> tuple[dict[str, Any], list[tuple[str, str]]]:
    """The declared parameters' values from `given` (the topology's table), `defaults`
    (the [defaults] table, for gains) and the declared defaults; (values, [(name, reason)]).
    `check_expr(name, raw)` checks and compiles an "exprs" parameter: (compiled, problem).
    Unknown names are the caller's to report."""
    values: dict[str, Any] = {}
    problems: list[tuple[str, str]] = []
    for p in params:
        if p.name in given:
            raw = given[p.name]
        elif p.gain and p.name in defaults:
            raw = defaults[p.name]
        elif p.default is not REQUIRED:
            values[p.name] = p.default
            if p.kind == "exprs" and p.default is not None:
                compiled, why = check_expr(p.name, p.default)
                values[f"{p.name}:compiled"] = compiled
            continue
        else:
            problems.append((p.name, "missing" + (" (and no [defaults] value)" if p.gain
                                                  else "")))
            continue
        value, why = _checked(p, raw, check_expr)
        if why is not None:
            problems.append((p.name, why))
            continue
        if p.kind == "exprs":
            values[p.name], values[f"{p.name}:compiled"] = value
        else:
            values[p.name] = value
    return values, problems


def _checked(p: Param, raw: Any, check_expr: Callable) -> tuple[Any, str | None]:
    if p.kind == "bool":
        return (raw, None) if isinstance(raw, bool) else (None, "must be true or false")
    if p.kind == "str":
        if not isinstance(raw, str):
            return None, f"must be a string, got {type(raw).__name__}"
        if p.choices and raw not in p.choices:
            return None, f"must be one of {', '.join(map(repr, p.choices))}, got {raw!r}"
        return raw, None
    if p.kind == "exprs":
        texts = raw if isinstance(raw, list) else [raw]
        if not texts or not all(isinstance(t, str) for t in texts):
            return None, "must be an expression string or a non-empty list of them"
        compiled, why = check_expr(p.name, texts)
        return ((texts, compiled), None) if why is None else (None, why)
    if p.kind == "floats":
        items = raw if isinstance(raw, list) else [raw]
        out = []
        for k, item in enumerate(items):
            value, why = _number(p, item)
            if why is not None:
                return None, f"[{k}] {why}"
            out.append(value)
        return tuple(out), None
    value, why = _number(p, raw)
    if why is None and p.kind == "int":
        if isinstance(raw, float) and not raw.is_integer():
            return None, f"must be an integer, got {raw!r}"
        value = int(raw)
    return value, why


def _number(p: Param, raw: Any) -> tuple[float | None, str | None]:
    if isinstance(raw, bool) or not isinstance(raw, int | float):
        return None, f"must be a number, got {type(raw).__name__} {raw!r}"
    try:
        value = float(raw)
    except OverflowError:
        return None, "number too large"
    if not math.isfinite(value):
        return None, f"must be finite, got {value!r}"
    if p.positive and value <= 0:
        return None, f"must be > 0, got {value!r}"
    if p.nonzero and value == 0:
        return None, "must be nonzero"
    if p.low is not None and value < p.low:
        return None, f"must be >= {p.low:g}, got {value!r}"
    if p.high is not None and value > p.high:
        return None, f"must be <= {p.high:g}, got {value!r}"
    return value, None


def series_of(plant: Plant, law: Law) -> tuple[Series, ...]:
    """Every recorded series of an agent, in sample order: the plant's state, then the
    law's signals."""
    return (*plant.states, *law.signals)


def sample_keys(plant: Plant, law: Law) -> tuple[str, ...]:
    """The sample's columns after `t` (Series.keys of series_of, flattened)."""
    return tuple(k for s in series_of(plant, law) for k in s.keys())
