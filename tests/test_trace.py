"""The traced stage functions (agentd.core.trace) give the laws' floats bit for bit, and the
tracer refuses what it cannot record instead of recording something else."""

from __future__ import annotations

import math
import random
import struct

import numpy as np
import pytest

from agentd.core.closed_loop import build_integrator
from agentd.core.generate import random_strongly_connected
from agentd.core.memory_network import MemoryNetwork
from agentd.core.node import AgentNode
from agentd.core.trace import Sym, Tape, Untraceable
from agentd.formats.topology import Limits, load, parse, with_overrides

from conftest import FIRST, SECOND


def received(agent, nx, nv) -> list[tuple]:
    """In-neighbours' stage values (step, stage, *output) as a node hands them over."""
    size = len(agent.plant.outputs)
    return [(0, 0, x, v)[:2 + size] for x, v in zip(nx, nv, strict=True)]


def bits(values) -> list[bytes]:
    return [struct.pack("<d", v) for v in values]


def run(topo, traced: bool) -> dict:
    nodes = {a.id: AgentNode(a, topo.graph.in_neighbours(a.id), topo.settings,
                             traced=traced) for a in topo.agents}
    MemoryNetwork(nodes).run()
    out = {}
    for i, node in nodes.items():
        columns = [c for b in node.take_batches() for c in b.columns.values()]
        out[i] = bits(node.state) + [bytes(memoryview(c)) for c in columns]
    return out


# Regressors that use every operator and helper of the whitelist, and two parameters.
ODD_PHI = {1: ["x/(1 + x**2) - sign(x)*abs(x)**0.5", "exp(-x*x) + atan2(x, 2) - tanh(x)"],
           2: ["x*v/(1 + v**2)", "log(1 + x*x) - sqrt(abs(v)) + cosh(0.1*x)"]}


def odd_topology(order: int):
    data = random_strongly_connected(6, order=order, degree=2, t_end=3.0, seed=order)
    for k, agent in enumerate(data["agents"]):
        agent["plant"] = {"b": [1.5, -0.5][k % 2], "theta": [0.3, -0.2],
                          "phi": ODD_PHI[order]}
    return parse(data, limits=Limits())


@pytest.mark.parametrize("topo", [
    with_overrides(load(FIRST), t_end=20.0),
    with_overrides(load(SECOND), t_end=20.0),
    with_overrides(load(FIRST), t_end=20.0, coupling="hold"),
    odd_topology(1), odd_topology(2)],
    ids=["case1", "case2", "case1-hold", "odd-phi-order1", "odd-phi-order2"])
def test_a_traced_run_is_bit_identical_to_the_laws_as_written(topo):
    assert run(topo, traced=True) == run(topo, traced=False)


def test_every_stage_function_is_traced_and_agrees_on_random_inputs():
    rng = random.Random(7)
    for topo in (load(FIRST), load(SECOND), odd_topology(1), odd_topology(2)):
        for a in topo.agents:
            weights = [w for _, w in topo.graph.in_neighbours(a.id)]
            fast = build_integrator(a, weights, topo.settings.dt)
            slow = build_integrator(a, weights, topo.settings.dt, traced=False)
            for fn in (fast._derivative, fast._derivative_k, fast._combine,
                       *fast._stage_inputs[1:]):
                assert fn.__code__.co_filename.startswith("<traced ")   # not the fallback
            for _ in range(200):
                y = [rng.uniform(-5, 5) for _ in fast.y]
                nx = [rng.uniform(-5, 5) for _ in weights]
                nv = [rng.uniform(-5, 5) for _ in weights]
                d1, s1 = fast._derivative(0.0, y, received(a, nx, nv))
                d2, s2 = slow._derivative(0.0, y, received(a, nx, nv))
                assert bits(d1) + bits(s1) == bits(d2) + bits(s2)
                assert bits(fast._derivative_k(0.0, y, received(a, nx, nv))) == bits(d2)
                ks = [[rng.uniform(-5, 5) for _ in y] for _ in range(4)]
                assert bits(fast._combine(y, ks)) == bits(slow._combine(y, ks))
                for s in (1, 2, 3):
                    assert (bits(fast._stage_inputs[s](y, ks[0]))
                            == bits(slow._stage_inputs[s](y, ks[0])))


def test_non_finite_values_propagate_as_in_the_laws():
    a = load(FIRST).agents[0]
    fast = build_integrator(a, [1.0, 2.0], 0.01)
    slow = build_integrator(a, [1.0, 2.0], 0.01, traced=False)
    for y in ([math.inf, 0, 0, 0], [0, math.nan, 0, 0], [1e308, 1e308, 1e308, 1e308]):
        d1, _ = fast._derivative(0.0, y, received(a, [0.0, 0.0], [0.0, 0.0]))
        d2, _ = slow._derivative(0.0, y, received(a, [0.0, 0.0], [0.0, 0.0]))
        assert [repr(v) for v in d1] == [repr(v) for v in d2]


def test_the_tracer_refuses_branches_conversions_and_foreign_operands():
    tape = Tape()
    x = Sym("x", tape)
    for attempt in (lambda: bool(x), lambda: x < 1.0, lambda: float(x), lambda: x ** 2,
                    lambda: x == x, lambda: x + "1", lambda: x + True, lambda: {x},
                    lambda: x + Sym("y", Tape())):
        with pytest.raises((Untraceable, TypeError)):
            attempt()


def test_the_generated_code_has_no_builtins_and_only_agentds_names():
    tape = Tape()
    x = Sym("x", tape)
    y = tape.call(math.cos, x * 2.0 + math.inf)
    fn = tape.function("f", ["x"], tape.listing([y, x * -0.5]))
    assert fn.__globals__["__builtins__"] == {}
    assert set(fn.__globals__) == {"__builtins__", "_h0", "_h1"}   # inf and cos
    assert fn.__globals__["_h1"] is math.cos
    with pytest.raises(ValueError):          # math.cos(inf), as in the law itself
        fn(1.0)
    tape = Tape()
    x = Sym("x", tape)
    fn = tape.function("g", ["x"], tape.listing([x * -0.5 - 3, -x, x * np.float64(0.1)]))
    assert bits(fn(0.3)) == bits([0.3 * -0.5 - 3, -0.3, 0.3 * 0.1])
    assert "np" not in fn.__globals__


def test_a_domain_error_in_a_raw_helper_gives_the_safe_helpers_nan():
    """The traced derivative calls math's functions directly; where one raises (log of a
    negative, sqrt of a negative, exp overflowing), it runs the tape again with the safe
    helpers, so its floats stay those of the laws as written: nan where they give nan."""
    for order, phi in ((1, ["log(10 + x)", "sqrt(10 + x) + exp(x)"]),
                       (2, ["log(10 + x) * v", "sqrt(10 + x) - asin(x / 100)"])):
        data = random_strongly_connected(4, order=order, degree=2, t_end=1.0, seed=order)
        for agent in data["agents"]:
            agent["plant"] = {"b": 1.0, "theta": [0.3, -0.2], "phi": phi}
        topo = parse(data, limits=Limits())
        rng = random.Random(order)
        for a in topo.agents:
            weights = [w for _, w in topo.graph.in_neighbours(a.id)]
            fast = build_integrator(a, weights, topo.settings.dt)
            slow = build_integrator(a, weights, topo.settings.dt, traced=False)
            called = list(fast._derivative.__globals__.values())
            assert math.log in called and math.sqrt in called   # math's own, not wrapped
            fell_back = 0
            for x in (-20.0, -12.0, 0.0, 2.0, 800.0, -800.0):
                y = [x, *(rng.uniform(-2, 2) for _ in fast.y[1:])]
                nx = [rng.uniform(-2, 2) for _ in weights]
                nv = [rng.uniform(-2, 2) for _ in weights]
                d1, s1 = fast._derivative(0.0, y, received(a, nx, nv))
                d2, s2 = slow._derivative(0.0, y, received(a, nx, nv))
                assert [repr(v) for v in (*d1, *s1)] == [repr(v) for v in (*d2, *s2)]
                assert ([repr(v) for v in fast._derivative_k(0.0, y, received(a, nx, nv))]
                        == [repr(v) for v in d2])
                fell_back += any(math.isnan(v) for v in d1)
            assert fell_back >= 2                    # the domain errors were hit


def test_the_finiteness_check_agrees_with_math_isfinite():
    from agentd.core.closed_loop import _all_finite, finite_check
    rng = random.Random(3)
    odd = [math.inf, -math.inf, math.nan, -0.0, 0.0, 1e308, -1e308, 5e-324]
    for size in (1, 2, 4, 7):
        check = finite_check(size)
        assert check.__code__.co_filename == "<traced finite>"
        for _ in range(500):
            y = [rng.choice(odd) if rng.random() < 0.3 else rng.uniform(-1e300, 1e300)
                 for _ in range(size)]
            assert check(y) is _all_finite(y) is all(math.isfinite(c) for c in y)
