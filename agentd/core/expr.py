"""Whitelist evaluator for regressor expressions phi_i(x) / phi_i(x, v).

A topology file never executes code: an expression is parsed with `ast`, every node is checked
against a whitelist, and the checked tree is turned into Python: closures (the numpy backend)
or, for the scalar backend, one function whose source agentd writes itself from the checked
nodes only (numbers as float literals, the variables, and calls of agentd's own safe
helpers), compiled once with no builtins; and `phi.record(vals, call)`, the closures'
evaluation with every helper called through `call`, which agentd.core.trace uses to inline
a regressor into the traced stage function. Allowed: numbers,
the variables given (x, and v for second-order agents), the constants pi and e, the operators
+ - * / ** and unary +/-, and the functions in FUNCTIONS. Everything else is refused.

Evaluation never raises: a domain error (log(-1), overflow) gives nan, which the runners
detect as a non-finite state and report.
"""

from __future__ import annotations

import ast
import math
import types
import warnings
from collections.abc import Callable, Sequence

MAX_LENGTH = 1000


DOMAIN_ERRORS = (ValueError, OverflowError, ZeroDivisionError)


def _safe(fn: Callable[..., float], returns_float: bool = True) -> Callable[..., float]:
    """fn with domain errors turned into nan. `wrapped.raw` is fn itself when fn always
    returns a float (so that float(fn(...)) is fn(...)): agentd.core.trace calls it directly
    and falls back to the wrapped helper only if it raises."""
    def wrapped(*args: float) -> float:
        try:
            return float(fn(*args))
        except DOMAIN_ERRORS:
            return math.nan

    if returns_float:
        wrapped.raw = fn
    return wrapped


def _sign(a: float) -> float:
    return math.copysign(1.0, a) if a != 0 else 0.0


FUNCTIONS: dict[str, tuple[int, Callable[..., float]]] = {
    name: (arity, _safe(fn, returns_float=fn.__module__ == "math"))
    for name, arity, fn in [
        ("sin", 1, math.sin), ("cos", 1, math.cos), ("tan", 1, math.tan),
        ("asin", 1, math.asin), ("acos", 1, math.acos), ("atan", 1, math.atan),
        ("atan2", 2, math.atan2),
        ("sinh", 1, math.sinh), ("cosh", 1, math.cosh), ("tanh", 1, math.tanh),
        ("exp", 1, math.exp), ("log", 1, math.log), ("log10", 1, math.log10),
        ("sqrt", 1, math.sqrt), ("abs", 1, abs), ("sign", 1, _sign),
    ]
}
CONSTANTS = {"pi": math.pi, "e": math.e}

Evaluator = Callable[[Sequence[float]], float]


class ExpressionError(ValueError):
    """An expression that is not in the whitelist; the message says why."""


def _parse(text: str) -> ast.Expression:
    """The expression's syntax tree. Python's compiler warns about some accepted texts
    (`1if x else 2`: "invalid decimal literal") on stderr; a topology's problems are
    reported as agentd's own one-line errors, so its warnings are not printed."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SyntaxWarning)
        return ast.parse(text.strip(), mode="eval")


def _pow(a: float, b: float) -> float:
    return math.pow(a, b)


_BINARY: dict[type, Callable[[float, float], float]] = {
    ast.Add: lambda a, b: a + b,
    ast.Sub: lambda a, b: a - b,
    ast.Mult: lambda a, b: a * b,
    ast.Div: _safe(lambda a, b: a / b),
    ast.Pow: _safe(_pow),
}


def _numpy_tables() -> tuple[dict, dict]:
    import numpy as np
    funcs = {"sin": np.sin, "cos": np.cos, "tan": np.tan, "asin": np.arcsin,
             "acos": np.arccos, "atan": np.arctan, "atan2": np.arctan2, "sinh": np.sinh,
             "cosh": np.cosh, "tanh": np.tanh, "exp": np.exp, "log": np.log,
             "log10": np.log10, "sqrt": np.sqrt, "abs": np.abs, "sign": np.sign}
    binary = {ast.Add: np.add, ast.Sub: np.subtract, ast.Mult: np.multiply,
              ast.Div: np.divide, ast.Pow: np.power}
    return {k: (FUNCTIONS[k][0], f) for k, f in funcs.items()}, binary


def compile_expression(text: str, variables: Sequence[str], backend: str = "math"
                       ) -> Evaluator:
    """Compile `text` into f(values) where values[k] is the value of variables[k].

    backend "math": floats in, float out, domain errors give nan. backend "numpy": numpy
    arrays in and out (the vectorised solver; call under numpy.errstate to silence domain
    warnings). Both accept exactly the same whitelist."""
    if not isinstance(text, str):
        raise ExpressionError(f"expected a string, got {type(text).__name__}")
    if len(text) > MAX_LENGTH:
        raise ExpressionError(f"longer than {MAX_LENGTH} characters")
    try:
        tree = _parse(text)
    except SyntaxError as exc:
        raise ExpressionError(f"syntax error: {exc.msg}") from None
    except (RecursionError, MemoryError, ValueError):
        raise ExpressionError("expression too deeply nested") from None
    slots = {name: k for k, name in enumerate(variables)}
    tables = (FUNCTIONS, _BINARY) if backend == "math" else _numpy_tables()
    try:
        return _build(tree.body, slots, *tables)
    except RecursionError:
        raise ExpressionError("expression too deeply nested") from None


def _build(node: ast.AST, slots: dict[str, int], functions: dict, binary: dict) -> Evaluator:
    if isinstance(node, ast.Constant):
        value = node.value
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ExpressionError(f"only numbers are allowed as constants, not {value!r}")
        try:
            number = float(value)
        except OverflowError:           # an integer literal beyond the largest float
            raise ExpressionError(f"{_digits(value)} is too large for a float"
                                  ) from None
        return lambda vals: number
    if isinstance(node, ast.Name):
        if node.id in slots:
            k = slots[node.id]
            return lambda vals: vals[k]
        if node.id in CONSTANTS:
            number = CONSTANTS[node.id]
            return lambda vals: number
        allowed = ", ".join([*slots, *CONSTANTS])
        raise ExpressionError(f"unknown name {node.id!r} (allowed: {allowed})")
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub | ast.UAdd):
        inner = _build(node.operand, slots, functions, binary)
        if isinstance(node.op, ast.USub):
            return lambda vals: -inner(vals)
        return inner
    if isinstance(node, ast.BinOp) and type(node.op) in binary:
        op = binary[type(node.op)]
        left = _build(node.left, slots, functions, binary)
        right = _build(node.right, slots, functions, binary)
        return lambda vals: op(left(vals), right(vals))
    if isinstance(node, ast.Call):
        if not isinstance(node.func, ast.Name) or node.func.id not in FUNCTIONS:
            name = node.func.id if isinstance(node.func, ast.Name) else ast.unparse(node.func)
            raise ExpressionError(
                f"call of {name!r} is not allowed (allowed: {', '.join(FUNCTIONS)})")
        if node.keywords:
            raise ExpressionError(f"{node.func.id}() takes no keyword arguments")
        arity, fn = functions[node.func.id]
        if len(node.args) != arity:
            raise ExpressionError(f"{node.func.id}() takes {arity} argument(s)")
        args = [_build(a, slots, functions, binary) for a in node.args]
        if arity == 1:
            (a0,) = args
            return lambda vals: fn(a0(vals))
        return lambda vals: fn(*[a(vals) for a in args])
    raise ExpressionError(f"{type(node).__name__} is not allowed: {ast.unparse(node)!r}")


def _digits(value: int) -> str:
    """How an integer literal too large for a float is named in a message (not echoed
    whole: Python refuses to print one of over 4300 digits)."""
    return f"an integer literal of about {int(value.bit_length() * math.log10(2)) + 1} digits"


def compile_vector(texts: Sequence[str], variables: Sequence[str], backend: str = "math"
                   ) -> Callable[..., list[float]]:
    """phi(values) -> [phi_1, ..., phi_l] from one expression per component. The scalar
    backend gives one generated function (the same operations in the same order as the
    closures, so the same floats); the numpy backend gives the closures."""
    parts = [compile_expression(t, variables, backend) for t in texts]
    if backend != "math":
        return lambda vals: [p(vals) for p in parts]
    phi = _generated(texts, variables) or (lambda vals: [p(vals) for p in parts])
    phi.record = _recorder(texts, variables)
    phi.size = len(parts)
    return phi


def _recorder(texts: Sequence[str], variables: Sequence[str]) -> Callable[..., list]:
    """record(vals, call): the closures' evaluation of the vector, with every helper call
    (the functions, / and **) made through call(helper, *args) instead: agentd.core.trace
    passes placeholders as vals and its recording call, and so inlines the regressor. The
    texts are parsed again only then (once per traced agent), not whenever a topology is
    loaded."""
    texts, slots = tuple(texts), {name: k for k, name in enumerate(variables)}

    def record(vals: Sequence, call: Callable) -> list:
        functions = {name: (arity, lambda *a, fn=fn: call(fn, *a))
                     for name, (arity, fn) in FUNCTIONS.items()}
        binary = {op: (lambda a, b, fn=fn: call(fn, a, b)) if op in (ast.Div, ast.Pow)
                  else fn for op, fn in _BINARY.items()}
        return [_build(_parse(t).body, slots, functions, binary)(vals) for t in texts]
    return record


def _generated(texts: Sequence[str], variables: Sequence[str]
               ) -> Callable[..., list[float]] | None:
    """Python source for the whole vector, written from the already-checked trees."""
    names: dict[str, object] = {}

    def bind(value: object) -> str:
        name = f"_k{len(names)}"
        names[name] = value
        return name
    slots = {name: f"_v{k}" for k, name in enumerate(variables)}
    helpers = {op: bind(fn) for op, fn in _BINARY.items() if op in (ast.Div, ast.Pow)}
    calls = {name: bind(fn) for name, (_, fn) in FUNCTIONS.items()}
    symbols = {ast.Add: "+", ast.Sub: "-", ast.Mult: "*"}

    def source(node: ast.AST) -> str:
        if isinstance(node, ast.Constant):
            number = float(node.value)
            return repr(number) if math.isfinite(number) else bind(number)
        if isinstance(node, ast.Name):
            return slots[node.id] if node.id in slots else bind(CONSTANTS[node.id])
        if isinstance(node, ast.UnaryOp):
            inner = source(node.operand)
            return f"(-{inner})" if isinstance(node.op, ast.USub) else inner
        if isinstance(node, ast.BinOp):
            left, right = source(node.left), source(node.right)
            if type(node.op) in symbols:
                return f"({left} {symbols[type(node.op)]} {right})"
            return f"{helpers[type(node.op)]}({left}, {right})"
        if isinstance(node, ast.Call):
            return f"{calls[node.func.id]}({', '.join(source(a) for a in node.args)})"
        raise ExpressionError(f"{type(node).__name__} is not allowed")  # checked before

    try:
        body = ", ".join(source(_parse(t).body) for t in texts)
        unpack = "".join(f"    {slot} = vals[{k}]\n" for k, slot in enumerate(slots.values()))
        code = compile(f"def phi(vals):\n{unpack}    return [{body}]\n", "<regressor>",
                       "exec")
    except (SyntaxError, RecursionError, MemoryError):
        return None              # nested beyond the compiler's limits: keep the closures
    # The function object is made from the compiled body directly: nothing is executed,
    # and its only globals are agentd's own helpers and constants (no builtins).
    body_code = next(c for c in code.co_consts if isinstance(c, types.CodeType))
    return types.FunctionType(body_code, {"__builtins__": {}, **names}, "phi")
