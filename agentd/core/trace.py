"""Straight-line Python traced from the shared laws, for the scalar runners' hot path.

The laws (control.py, plant.py, vector.py, rk4.py) are plain arithmetic written once. Called
with `Sym` placeholders instead of floats, they record every operation they perform, in the
order they perform it, as one assignment each; the recorded tape becomes one Python function
without calls between the pieces. It performs the same floating-point operations on the same
operands in the same order as the laws themselves (constants are the same floats, written
with repr, which round-trips), so it gives the same floats, bit for bit
(tests/test_trace.py).

The source is written by agentd from its own tape only: temporaries, float literals and
names of agentd's own helpers (the regressor functions, cos). No text of a topology file
enters it, and it is compiled with no builtins. Anything the tracer cannot record (a
comparison, a float() of a placeholder, an unknown operand type) raises `Untraceable`, and
the caller keeps the laws as they are.
"""

from __future__ import annotations

import math
import types
from collections.abc import Callable, Sequence

from agentd.core.expr import DOMAIN_ERRORS


class Untraceable(TypeError):
    """The traced code did something other than recordable arithmetic."""


class Tape:
    """The recorded operations and the helper objects the generated code refers to."""

    def __init__(self) -> None:
        self.lines: list[str] = []
        self.names: dict[str, object] = {}
        self._count = 0

    def temp(self, expression: str) -> Sym:
        name = f"t{self._count}"
        self._count += 1
        self.lines.append(f"{name} = {expression}")
        return Sym(name, self)

    def bind(self, value: object) -> str:
        """A name in the generated function's globals for a helper or an odd constant."""
        name = f"_h{len(self.names)}"
        self.names[name] = value
        return name

    def operand(self, value: object) -> str:
        if isinstance(value, Sym):
            if value.tape is not self:
                raise Untraceable("a placeholder of another tape")
            return value.name
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise Untraceable(f"operand of type {type(value).__name__}")
        if isinstance(value, int):
            return f"({int(value)!r})"
        number = float(value)                # a float subclass (numpy's) as a plain float
        return f"({number!r})" if math.isfinite(number) else self.bind(number)

    def call(self, fn: Callable, *args: object) -> Sym:
        """Record fn(*args) for a helper that takes and returns floats (cos)."""
        helper = self.bind(fn)
        return self.temp(f"{helper}({', '.join(self.operand(a) for a in args)})")

    def call_vector(self, fn: Callable, args: Sequence[object], size: int) -> list[Sym]:
        """Record fn(args) for a helper that takes a sequence and returns `size` floats (a
        regressor phi); the unpacking checks the size as the laws' strict zips do."""
        helper = self.bind(fn)
        outs = [Sym(f"t{self._count + k}", self) for k in range(size)]
        self._count += size
        targets = ", ".join(o.name for o in outs) + ("," if size == 1 else "")
        items = ", ".join(self.operand(a) for a in args) + ("," if len(args) == 1 else "")
        self.lines.append(f"{targets} = {helper}(({items}))")
        return outs

    def function(self, name: str, params: Sequence[str], result: str) -> Callable:
        """The tape as `def name(params): ...; return result`, compiled with no builtins.

        Where the tape calls safe helpers (agentd.core.expr: domain errors give nan) that
        have a raw function, the function returned calls the raw ones, and runs the tape
        with the safe helpers instead, from the same inputs, if anything raises a domain
        error: the same floats, without a wrapper's frame per call."""
        args = ", ".join(params)
        body = "".join(f"    {line}\n" for line in self.lines)
        safe = _compiled(name, f"def {name}({args}):\n{body}    return {result}\n",
                         self.names)
        raw = {k: getattr(v, "raw", None) for k, v in self.names.items()}
        if not any(raw.values()):
            return safe
        body = "".join(f"        {line}\n" for line in self.lines)
        source = (f"def {name}({args}):\n    try:\n{body}    except _domain_errors:\n"
                  f"        return _safe_{name}({args})\n    return {result}\n")
        names = {k: raw[k] or v for k, v in self.names.items()}
        return _compiled(name, source, {**names, "_domain_errors": DOMAIN_ERRORS,
                                        f"_safe_{name}": safe})

    def listing(self, items: Sequence[object]) -> str:
        return "[" + ", ".join(self.operand(v) for v in items) + "]"


def _compiled(name: str, source: str, names: dict[str, object]) -> Callable:
    try:
        code = compile(source, f"<traced {name}>", "exec")
    except (SyntaxError, RecursionError, MemoryError, ValueError):
        raise Untraceable("the traced function does not compile") from None
    fn_code = next(c for c in code.co_consts if isinstance(c, types.CodeType))
    return types.FunctionType(fn_code, {"__builtins__": {}, **names}, name)


class Sym:
    """A float-valued placeholder: arithmetic on it is recorded on its tape."""

    __slots__ = ("name", "tape")

    def __init__(self, name: str, tape: Tape) -> None:
        self.name, self.tape = name, tape

    def _binary(self, symbol: str, left: object, right: object) -> Sym:
        t = self.tape
        return t.temp(f"{t.operand(left)} {symbol} {t.operand(right)}")

    def __add__(self, o: object) -> Sym:
        return self._binary("+", self, o)

    def __radd__(self, o: object) -> Sym:
        return self._binary("+", o, self)

    def __sub__(self, o: object) -> Sym:
        return self._binary("-", self, o)

    def __rsub__(self, o: object) -> Sym:
        return self._binary("-", o, self)

    def __mul__(self, o: object) -> Sym:
        return self._binary("*", self, o)

    def __rmul__(self, o: object) -> Sym:
        return self._binary("*", o, self)

    def __truediv__(self, o: object) -> Sym:
        return self._binary("/", self, o)

    def __rtruediv__(self, o: object) -> Sym:
        return self._binary("/", o, self)

    def __neg__(self) -> Sym:
        return self.tape.temp(f"-{self.name}")

    def __pos__(self) -> Sym:
        return self

    def _refuse(self, *_: object) -> None:
        raise Untraceable("a comparison, truth value or conversion of a traced value")

    __bool__ = __float__ = __int__ = __index__ = _refuse
    __lt__ = __le__ = __gt__ = __ge__ = __pow__ = __rpow__ = __mod__ = _refuse
    __eq__ = __ne__ = _refuse  # type: ignore[assignment]
    __hash__ = None  # type: ignore[assignment]


def placeholders(tape: Tape, prefix: str, size: int) -> list[Sym]:
    return [Sym(f"{prefix}{k}", tape) for k in range(size)]


def unpacking(names: Sequence[Sym], source: str) -> str:
    """`a, b, = source` (checks the length, as the laws' strict zips do)."""
    return ", ".join(n.name for n in names) + ", = " + source


class TraceOps:
    """The arithmetic namespace of agentd.core.model for a tape: each function is recorded
    as a call of math's, a regressor of agentd.core.expr inline (its `record`), any other
    regressor as one opaque call."""

    pi, e = math.pi, math.e

    def __init__(self, tape: Tape) -> None:
        self._tape = tape
        for name in ("sin", "cos", "tan", "exp", "log", "sqrt", "tanh", "atan", "sinh",
                     "cosh"):
            fn = getattr(math, name)
            setattr(self, name, lambda k, fn=fn: tape.call(fn, k))

    def regressor(self, phi: Callable, values: Sequence[object]) -> list:
        record = getattr(phi, "record", None)
        if record is not None:
            return record(values, self._tape.call)
        size = getattr(phi, "size", None)
        if size is None:
            raise Untraceable("a regressor of unknown size")
        return self._tape.call_vector(phi, values, size)
