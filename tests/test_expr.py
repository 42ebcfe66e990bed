import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agentd.core.expr import ExpressionError, compile_expression, compile_vector


@pytest.mark.parametrize("text, x, v, expected", [
    ("sin(x)", 1.0, 0.0, math.sin(1.0)),
    ("cos(x**2)", 1.5, 0.0, math.cos(2.25)),
    ("0.5*x**2 + 1", 3.0, 0.0, 5.5),
    ("x*sin(x)", 2.0, 0.0, 2.0 * math.sin(2.0)),
    ("sin(x)*cos(v)", 1.0, 2.0, math.sin(1.0) * math.cos(2.0)),
    ("1 + 0.5*x*v", 2.0, 3.0, 4.0),
    ("-x + +v - (-2)", 1.0, 1.0, 2.0),
    ("tanh(x) + exp(-abs(v)) + sqrt(4) + log(e) + atan2(x, v) + pi", 0.3, -1.0,
     math.tanh(0.3) + math.exp(-1.0) + 2.0 + 1.0 + math.atan2(0.3, -1.0) + math.pi),
])
def test_allowed_expressions_evaluate_like_python_math(text, x, v, expected):
    assert compile_expression(text, ("x", "v"))([x, v]) == pytest.approx(expected, rel=1e-15)


def test_domain_errors_give_nan_not_exceptions():
    for text in ("log(-1)", "sqrt(-x)", "x/0", "exp(1000)", "(-8)**(1/3)"):
        assert math.isnan(compile_expression(text, ("x",))([1.0])), text


HOSTILE = [
    "__import__('os').system('true')",
    "x.__class__",
    "().__class__.__bases__[0].__subclasses__()",
    "open('/etc/passwd')",
    "eval('1')",
    "exec('x=1')",
    "lambda: 1",
    "[x for x in ()]",
    "(x := 1)",
    "x if x else 1",
    "x[0]",
    "'abc'",
    "b'abc'",
    "y",
    "v",                     # first-order regressors may use x only
    "sin",
    "sin(x, x)",
    "math.sin(x)",
    "sin(x=1)",
    "x < 1",
    "x and 1",
    "x // 2",
    "x % 2",
    "x @ x",
    "~x",
    "not x",
    "True",
    "None",
    "{}",
    "f'{x}'",
    "1j",
    "...",
    "x; import os",
    "import os",
    "",
    "sin(" * 3000 + "x" + ")" * 3000,
    "-" * 5000 + "x",
]


@pytest.mark.parametrize("text", HOSTILE)
def test_hostile_or_unknown_input_is_refused(text):
    with pytest.raises(ExpressionError):
        compile_expression(text, ("x",))


@settings(max_examples=300, deadline=None)
@given(st.text(alphabet=st.sampled_from(list("xv()+-*/.,_[]'\"=:;ablmdsinoctpe 0123456789")),
               max_size=40))
def test_any_text_either_compiles_to_a_float_function_or_is_refused(text):
    try:
        fn = compile_expression(text, ("x", "v"))
    except ExpressionError:
        return
    value = fn([0.7, -1.3])
    assert isinstance(value, float)


# Random expression trees, each carrying whether it uses anything outside the whitelist.
LEAVES = st.one_of(
    st.sampled_from(["x", "pi"]).map(lambda n: (n, False)),
    st.sampled_from(["os", "open", "__builtins__", "self", "globals", "t"]).map(
        lambda n: (n, True)),
    st.floats(-10, 10).map(lambda f: (repr(f), False)),
)


def _node(inner):
    binary = st.tuples(inner, st.sampled_from(["+", "-", "*", "/", "**"]), inner).map(
        lambda t: (f"({t[0][0]} {t[1]} {t[2][0]})", t[0][1] or t[2][1]))
    call = st.tuples(st.sampled_from(["sin", "cos", "exp", "system", "getattr"]), inner).map(
        lambda t: (f"{t[0]}({t[1][0]})", t[1][1] or t[0] in ("system", "getattr")))
    attribute = inner.map(lambda e: (f"({e[0]}).real", True))
    return st.one_of(binary, call, attribute)


@settings(max_examples=300, deadline=None)
@given(st.recursive(LEAVES, _node, max_leaves=8))
def test_only_whitelisted_names_calls_and_nodes_compile(expression):
    text, tainted = expression
    try:
        fn = compile_expression(text, ("x",))
    except ExpressionError:
        assert tainted, f"refused a whitelisted expression {text!r}"
        return
    assert not tainted, f"compiled a tainted expression {text!r}"
    assert isinstance(fn([0.5]), float)
    generated = compile_vector([text], ("x",))       # the generated source: same floats
    for x in (0.5, -3.0, 0.0, 1e300):
        assert struct_bits(generated([x])[0]) == struct_bits(fn([x])), (text, x)


def test_vector_regressor():
    phi = compile_vector(["x", "x**2", "1"], ("x",))
    assert phi([3.0]) == [3.0, 9.0, 1.0]


GENERATED_CASES = ["sin(x)", "cos(x**2)", "0.5*x**2 + 1", "x*sin(x)", "-x + +v - -1e-300",
                   "x/v", "x**v", "log(x) + sqrt(v)", "atan2(x, v) * pi - e", "1/(x - x)",
                   "sign(x) * abs(v) ** 0.5", "exp(x*1e3)", "tanh(x)*cosh(v)/sinh(x+v)",
                   "1e999 * x", "2**-1074 * x", "log10(abs(x) + 1) - asin(v/10)"]
GENERATED_VALUES = [0.0, -0.0, 1.0, -1.5, 3.25, 1e-310, 1e308, -1e308, math.inf, -math.inf,
                    math.nan, 7.0, -2.0]


def test_the_generated_regressor_gives_the_closures_floats_bit_for_bit():
    from agentd.core.expr import _generated
    generated = _generated(GENERATED_CASES, ["x", "v"])
    assert generated is not None
    closures = [compile_expression(t, ["x", "v"]) for t in GENERATED_CASES]
    for x in GENERATED_VALUES:
        for v in GENERATED_VALUES:
            got = generated([x, v])
            want = [c([x, v]) for c in closures]
            assert [struct_bits(a) for a in got] == [struct_bits(b) for b in want], (x, v)
    assert compile_vector(GENERATED_CASES, ["x", "v"]).__name__ == "phi"


def test_a_regressor_too_nested_for_the_compiler_keeps_the_closures():
    from agentd.core.expr import _generated
    chain = "+".join(["x"] * 400)          # one level in the file, 399 in generated source
    assert _generated([chain], ["x"]) is None
    phi = compile_vector(["(" * 150 + "x" + ")" * 150, chain], ["x"])
    assert phi.__name__ == "<lambda>" and phi([2.0]) == [2.0, 800.0]


def struct_bits(value: float) -> bytes:
    import struct
    return struct.pack("<d", value)


@pytest.mark.parametrize("text", ["1if x else 2", "2or x", "0x1for"])
def test_texts_python_warns_about_give_no_warning(text):
    """Python's compiler warns about these on stderr ("invalid decimal literal"); agentd
    reports a topology's problems as its own one-line errors, and nothing else."""
    import warnings
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        try:
            compile_vector([text], ("x",))
        except ExpressionError:
            pass
    assert [str(w.message) for w in seen] == []


def test_a_topology_with_such_a_text_gets_one_error_line(write_topology, tmp_path):
    from conftest import FIRST, in_process, shipped
    doc = shipped(FIRST)
    doc["agents"][2]["plant"]["phi"] = ["0.5*x**2 + 1if x else 2"]
    done = in_process("check", write_topology(doc))
    assert done.returncode == 2
    assert done.stderr.splitlines() == [line for line in done.stderr.splitlines()
                                        if line.startswith("error: ")], done.stderr
    assert "IfExp is not allowed" in done.stderr
