"""The vectorised solver, the "hold" coupling and the generated topologies."""

import pytest

from agentd.core import reference, vectorised
from agentd.core.generate import random_strongly_connected, ring_with_chords
from agentd.core.graph import is_strongly_connected, omega
from agentd.formats.topology import load, parse, to_toml, with_overrides

from conftest import FIRST, SECOND


def max_difference(a: dict, b: dict) -> float:
    return max(abs(p - q) for i in a for p, q in zip(a[i], b[i], strict=True))


@pytest.mark.parametrize("path", [FIRST, SECOND], ids=["first-order", "second-order"])
@pytest.mark.parametrize("coupling", ["exact", "hold"])
def test_vectorised_solver_agrees_with_the_reference_solver(path, coupling):
    topo = with_overrides(load(path), t_end=10.0, coupling=coupling)
    got = vectorised.simulate(topo).final_state
    want = reference.simulate(topo).final_state
    assert max_difference(got, want) <= 1e-12


def test_vectorised_solver_handles_mixed_parameter_counts_and_regressors():
    data = random_strongly_connected(12, order=2, degree=3, t_end=2.0, seed=3)
    data["agents"][5]["plant"] = {"b": -1.0, "theta": [1.0, -0.5], "phi": ["x", "sin(v)"]}
    data["agents"][9]["plant"] = {"b": 0.5, "theta": [2.0, 0.1], "phi": ["1", "x*v"]}
    data["agents"][2]["controller"] = {"rho": 0.3, "xbar": 2.0}
    topo = parse(data)
    assert {a.law.n_params for a in topo.agents} == {1, 2}
    got = vectorised.simulate(topo).final_state
    want = reference.simulate(topo).final_state
    assert max_difference(got, want) <= 1e-12


def test_hold_coupling_converges_to_the_consensus_point_as_dt_shrinks():
    deviations = []
    for dt in (0.02, 0.01):
        topo = with_overrides(load(FIRST), coupling="hold", dt=dt)
        final = vectorised.simulate(topo).final_state
        xs = [final[a.id][0] for a in topo.agents]
        assert max(xs) - min(xs) < 1e-6                       # consensus among agents
        deviations.append(max(abs(x - topo.predicted_consensus()) for x in xs))
    # The zero-order hold shifts the consensus point by O(dt): halving dt halves it.
    assert deviations[0] / deviations[1] == pytest.approx(2.0, rel=0.05)
    assert deviations[1] < 3e-3


def test_hold_differs_from_exact_but_only_slightly_on_a_short_run():
    exact = with_overrides(load(SECOND), t_end=5.0)
    hold = with_overrides(exact, coupling="hold")
    a = reference.simulate(exact).final_state
    b = reference.simulate(hold).final_state
    positions = max(abs(a[i][0] - b[i][0]) for i in a)
    assert 0 < positions < 1e-2


@pytest.mark.parametrize("make", [ring_with_chords, random_strongly_connected])
@pytest.mark.parametrize("n", [4, 16, 64, 1000])
def test_generated_topologies_are_valid_and_strongly_connected(make, n, tmp_path):
    data = make(n, order=2, t_end=1.0)
    topo = parse(data)
    assert len(topo.agents) == n and is_strongly_connected(topo.graph)
    w = omega(topo.graph)
    assert (w > 0).all() and w.sum() == pytest.approx(1.0)
    path = tmp_path / "generated.toml"
    path.write_text(to_toml(data))
    assert load(path).graph == topo.graph                    # written and read back
